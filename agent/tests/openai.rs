//! The OpenAI-compatible client against a scripted chat-completions server on loopback:
//! what `OpenAi::complete` returns for good answers, failing, stalling and hostile
//! endpoints, and how many requests it spent.

// The scripted server's helpers are test code too.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_agent::reasoning::model::{ChatModel, ModelError};
use convoy_agent::reasoning::openai::{OpenAi, OpenAiConfig};
use convoy_proto::{ChatMessage, Role};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// What the server does with one connection, after reading its request.
#[derive(Debug, Clone)]
enum Reply {
    /// A complete answer with `Content-Length`.
    Answer { status: u16, body: Vec<u8> },
    /// 200, then `len` bytes until the connection closes, no `Content-Length`.
    Stream { prefix: Vec<u8>, len: usize },
    /// 200 declaring `Content-Length: len`, then as much as the client reads.
    Declared { len: usize },
    /// Never answer; hold the connection until the server stops.
    Stall,
    /// Send the head and a few body bytes, then hold the connection.
    StallInBody,
}

fn answer(status: u16, body: &str) -> Reply {
    Reply::Answer {
        status,
        body: body.as_bytes().to_vec(),
    }
}

const GOOD: &str = r##"{"id":"x","object":"chat.completion","choices":[{"index":0,
  "message":{"role":"assistant","content":"Keep the lane. #### 1"},"finish_reason":"stop"}],
  "usage":{"prompt_tokens":42,"completion_tokens":7,"total_tokens":49}}"##;

/// One request as the server read it.
#[derive(Debug, Clone)]
struct Recorded {
    head: String,
    body: Vec<u8>,
}

impl Recorded {
    fn request_line(&self) -> &str {
        self.head.lines().next().unwrap_or("")
    }

    fn header(&self, name: &str) -> Option<String> {
        self.head.lines().skip(1).find_map(|line| {
            let (k, v) = line.split_once(':')?;
            k.trim()
                .eq_ignore_ascii_case(name)
                .then(|| v.trim().to_owned())
        })
    }

    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).expect("request body is JSON")
    }
}

/// A chat-completions server on `127.0.0.1:0` answering each connection with the next
/// scripted reply (`Connection: close`; a 500 once the script is spent). Stops its thread
/// on drop.
struct Server {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    requests: Arc<Mutex<Vec<Recorded>>>,
    thread: Option<JoinHandle<()>>,
}

impl Server {
    fn start(replies: Vec<Reply>) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let addr = listener.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let requests = Arc::new(Mutex::new(Vec::new()));
        let thread = std::thread::spawn({
            let stop = stop.clone();
            let requests = requests.clone();
            move || {
                let mut replies = replies.into_iter();
                while !stop.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, _)) => {
                            let reply = replies
                                .next()
                                .unwrap_or_else(|| answer(500, "unscripted request"));
                            serve(stream, reply, &stop, &requests);
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                            std::thread::sleep(Duration::from_millis(2));
                        }
                        Err(_) => break,
                    }
                }
            }
        });
        Self {
            addr,
            stop,
            requests,
            thread: Some(thread),
        }
    }

    fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    fn requests(&self) -> Vec<Recorded> {
        self.requests.lock().unwrap().clone()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Read one request, record it, act out `reply`. I/O errors end the connection quietly:
/// the client hanging up early is what some tests are about.
fn serve(mut stream: TcpStream, reply: Reply, stop: &AtomicBool, requests: &Mutex<Vec<Recorded>>) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
    let Some(request) = read_request(&mut stream) else {
        return;
    };
    requests.lock().unwrap().push(request);
    let hold = |stream: TcpStream| {
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(5));
        }
        drop(stream);
    };
    match reply {
        Reply::Answer { status, body } => {
            let head = format!(
                "HTTP/1.1 {status} Scripted\r\nContent-Type: application/json\r\n\
                 Content-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = stream.write_all(head.as_bytes());
            let _ = stream.write_all(&body);
        }
        Reply::Stream { prefix, len } => {
            let head = "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\
                        Connection: close\r\n\r\n";
            let _ = stream.write_all(head.as_bytes());
            let _ = stream.write_all(&prefix);
            write_filler(&mut stream, len.saturating_sub(prefix.len()));
        }
        Reply::Declared { len } => {
            let head = format!(
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\
                 Content-Length: {len}\r\nConnection: close\r\n\r\n"
            );
            let _ = stream.write_all(head.as_bytes());
            write_filler(&mut stream, len);
        }
        Reply::Stall => hold(stream),
        Reply::StallInBody => {
            let head = "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\
                        Content-Length: 500\r\nConnection: close\r\n\r\n{\"choices\":[";
            let _ = stream.write_all(head.as_bytes());
            let _ = stream.flush();
            hold(stream);
        }
    }
}

/// `len` bytes of `a`, until the client stops reading.
fn write_filler(stream: &mut TcpStream, mut len: usize) {
    let chunk = vec![b'a'; 64 * 1024];
    while len > 0 {
        let n = len.min(chunk.len());
        if stream.write_all(&chunk[..n]).is_err() {
            return;
        }
        len -= n;
    }
}

fn read_request(stream: &mut TcpStream) -> Option<Recorded> {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        let n = stream.read(&mut chunk).ok().filter(|&n| n > 0)?;
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let mut recorded = Recorded {
        head,
        body: Vec::new(),
    };
    let len: usize = recorded
        .header("content-length")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let mut body = buf[head_end..].to_vec();
    while body.len() < len {
        let n = stream.read(&mut chunk).ok().filter(|&n| n > 0)?;
        body.extend_from_slice(&chunk[..n]);
    }
    recorded.body = body;
    Some(recorded)
}

/// The client of `server` with short waits, so failing tests stay fast.
fn config(base_url: String) -> OpenAiConfig {
    OpenAiConfig {
        timeout: Duration::from_secs(2),
        retries: 2,
        backoff: Duration::from_millis(10),
        ..OpenAiConfig::new(base_url, "llama3.3")
    }
}

fn client(config: OpenAiConfig) -> OpenAi {
    OpenAi::new(config).unwrap()
}

fn prompt() -> Vec<ChatMessage> {
    vec![
        ChatMessage::new(Role::System, "You drive a connected vehicle."),
        ChatMessage::new(Role::User, "Obstacle ahead in lane 1. Action? ####"),
    ]
}

#[test]
fn good_answer_with_the_request_the_api_expects() {
    let server = Server::start(vec![answer(200, GOOD)]);
    let mut model = client(OpenAiConfig {
        api_key: Some("sk-test".to_owned()),
        ..config(server.base_url())
    });

    let completion = model.complete(&prompt()).unwrap();

    assert_eq!(completion.text, "Keep the lane. #### 1");
    assert_eq!(
        (completion.prompt_tokens, completion.completion_tokens),
        (42, 7)
    );
    assert!(completion.scores.is_empty());
    assert_eq!(model.last_requests(), 1);
    assert_eq!(model.model(), "llama3.3");

    let requests = server.requests();
    assert_eq!(requests.len(), 1);
    let request = &requests[0];
    assert_eq!(request.request_line(), "POST /v1/chat/completions HTTP/1.1");
    assert_eq!(
        request.header("authorization").as_deref(),
        Some("Bearer sk-test")
    );
    assert_eq!(
        request.header("content-type").as_deref(),
        Some("application/json")
    );
    let body = request.json();
    assert_eq!(body["model"], "llama3.3");
    assert_eq!(body["temperature"], 0.0);
    assert_eq!(body["max_tokens"], 256);
    assert_eq!(body["stream"], false);
    assert_eq!(
        body["messages"],
        serde_json::json!([
            {"role": "system", "content": "You drive a connected vehicle."},
            {"role": "user", "content": "Obstacle ahead in lane 1. Action? ####"},
        ])
    );
}

#[test]
fn no_key_no_authorization_header_and_a_trailing_slash_is_tolerated() {
    let server = Server::start(vec![answer(
        200,
        r#"{"choices":[{"message":{"content":"Go left. #### 0"}}]}"#,
    )]);
    let mut model = client(config(format!("{}/", server.base_url())));

    let completion = model.complete(&prompt()).unwrap();

    assert_eq!(completion.text, "Go left. #### 0");
    // No usage in the answer: zero tokens, not an error.
    assert_eq!(
        (completion.prompt_tokens, completion.completion_tokens),
        (0, 0)
    );
    let requests = server.requests();
    assert_eq!(
        requests[0].request_line(),
        "POST /v1/chat/completions HTTP/1.1"
    );
    assert_eq!(requests[0].header("authorization"), None);
}

#[test]
fn http_500_then_200_is_retried() {
    let server = Server::start(vec![answer(500, "overloaded"), answer(200, GOOD)]);
    let mut model = client(config(server.base_url()));

    let completion = model.complete(&prompt()).unwrap();

    assert_eq!(completion.text, "Keep the lane. #### 1");
    assert_eq!(model.last_requests(), 2);
    assert_eq!(server.requests().len(), 2);
}

#[test]
fn http_429_then_200_is_retried() {
    let server = Server::start(vec![answer(429, "slow down"), answer(200, GOOD)]);
    let mut model = client(config(server.base_url()));

    assert!(model.complete(&prompt()).is_ok());
    assert_eq!(model.last_requests(), 2);
}

#[test]
fn a_persistent_503_gives_up_after_the_retries() {
    let server = Server::start(vec![answer(503, "down"); 5]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    assert_eq!(
        error,
        ModelError::Http {
            status: 503,
            body: "down".to_owned()
        }
    );
    assert_eq!(model.last_requests(), 3);
    assert_eq!(server.requests().len(), 3);
}

#[test]
fn http_400_is_not_retried_and_its_body_is_cut() {
    let long = format!(r#"{{"error":"bad request {}"}}"#, "x".repeat(1000));
    let server = Server::start(vec![answer(400, &long), answer(200, GOOD)]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    let ModelError::Http { status, body } = &error else {
        panic!("expected an HTTP error, got {error:?}");
    };
    assert_eq!(*status, 400);
    assert!(body.starts_with(r#"{"error":"bad request xxx"#), "{body}");
    assert!(
        body.chars().count() <= 200,
        "{} chars",
        body.chars().count()
    );
    assert_eq!(error.reason(), "HTTP 400");
    assert_eq!(model.last_requests(), 1);
    assert_eq!(server.requests().len(), 1);
}

#[test]
fn a_large_error_body_still_gives_the_status_and_an_excerpt() {
    let server = Server::start(vec![Reply::Answer {
        status: 404,
        body: vec![b'e'; 2 * 1024 * 1024],
    }]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    let ModelError::Http { status, body } = &error else {
        panic!("expected an HTTP error, got {error:?}");
    };
    assert_eq!(*status, 404);
    assert!(body.starts_with("eeee"), "{body}");
    assert_eq!(model.last_requests(), 1);
}

#[test]
fn a_redirect_is_reported_not_followed() {
    let server = Server::start(vec![Reply::Answer {
        status: 307,
        body: Vec::new(),
    }]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    assert!(
        matches!(error, ModelError::Http { status: 307, .. }),
        "{error:?}"
    );
    assert_eq!(server.requests().len(), 1);
}

#[test]
fn a_stalled_endpoint_times_out_once() {
    let server = Server::start(vec![Reply::Stall, answer(200, GOOD)]);
    let timeout = Duration::from_millis(300);
    let mut model = client(OpenAiConfig {
        timeout,
        ..config(server.base_url())
    });

    let started = Instant::now();
    let error = model.complete(&prompt()).unwrap_err();
    let elapsed = started.elapsed();

    assert_eq!(error, ModelError::Timeout(timeout));
    // No retry after a timeout: one request. It did wait for the deadline, and it did
    // not hang (a generous bound: timing belongs in benchmarks, not tests).
    assert_eq!(model.last_requests(), 1);
    assert!(elapsed >= Duration::from_millis(250), "{elapsed:?}");
    assert!(elapsed < Duration::from_secs(20), "{elapsed:?}");
}

#[test]
fn a_body_that_stalls_midway_times_out() {
    let server = Server::start(vec![Reply::StallInBody]);
    let timeout = Duration::from_millis(300);
    let mut model = client(OpenAiConfig {
        timeout,
        ..config(server.base_url())
    });

    let started = Instant::now();
    let error = model.complete(&prompt()).unwrap_err();

    assert_eq!(error, ModelError::Timeout(timeout));
    assert_eq!(model.last_requests(), 1);
    assert!(started.elapsed() < Duration::from_secs(20));
}

#[test]
fn a_body_that_is_not_json_is_malformed() {
    let server = Server::start(vec![answer(200, "<html>It works!</html>")]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    let ModelError::Malformed(detail) = &error else {
        panic!("expected Malformed, got {error:?}");
    };
    assert!(detail.contains("<html>It works!</html>"), "{detail}");
    assert!(detail.len() < 400, "{detail}");
    // Asking again would get the same page.
    assert_eq!(model.last_requests(), 1);
}

#[test]
fn a_10_mb_body_is_refused_without_reading_it_all() {
    let prefix = br#"{"choices":[{"message":{"content":""#.to_vec();
    let server = Server::start(vec![Reply::Stream {
        prefix,
        len: 10 * 1024 * 1024,
    }]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    assert_eq!(
        error,
        ModelError::Malformed("response larger than 1 MiB".to_owned())
    );
    assert_eq!(model.last_requests(), 1);
}

#[test]
fn a_declared_10_mb_body_is_refused_before_reading() {
    let server = Server::start(vec![Reply::Declared {
        len: 10 * 1024 * 1024,
    }]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    assert_eq!(
        error,
        ModelError::Malformed("response larger than 1 MiB".to_owned())
    );
}

#[test]
fn a_refused_connection_is_a_transport_error_after_the_retries() {
    let port = {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.local_addr().unwrap().port()
    };
    let mut model = client(config(format!("http://127.0.0.1:{port}/v1")));

    let error = model.complete(&prompt()).unwrap_err();

    assert!(matches!(error, ModelError::Transport(_)), "{error:?}");
    assert_eq!(error.reason(), "transport error");
    assert_eq!(model.last_requests(), 3);
}

#[test]
fn json_without_choices_is_malformed() {
    let server = Server::start(vec![answer(
        200,
        r#"{"object":"chat.completion","choices":[],"usage":{"prompt_tokens":3}}"#,
    )]);
    let mut model = client(config(server.base_url()));

    let error = model.complete(&prompt()).unwrap_err();

    assert!(matches!(error, ModelError::Malformed(_)), "{error:?}");
    assert_eq!(model.last_requests(), 1);
}

#[test]
fn the_count_is_per_call() {
    let server = Server::start(vec![answer(500, ""), answer(200, GOOD), answer(200, GOOD)]);
    let mut model = client(config(server.base_url()));

    model.complete(&prompt()).unwrap();
    assert_eq!(model.last_requests(), 2);
    model.complete(&prompt()).unwrap();
    assert_eq!(model.last_requests(), 1);
}
