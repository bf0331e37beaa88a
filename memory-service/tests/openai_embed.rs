//! The OpenAI-compatible embedder against a scripted embeddings server on loopback: the
//! dimension probe, the input order, and what failing, stalling and hostile endpoints
//! give. The server is the one of the agent's chat-client tests (`agent/tests/openai.rs`),
//! cut down to what an embeddings client needs.

// The scripted server's helpers are test code too.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_memory::embed::openai::{OpenAiEmbedConfig, OpenAiEmbedder};
use convoy_memory::embed::{EmbedError, Embedder};
use convoy_memory::EmbedderInfo;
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
    Stream { len: usize },
    /// Never answer; hold the connection until the server stops.
    Stall,
}

fn answer(status: u16, body: &str) -> Reply {
    Reply::Answer {
        status,
        body: body.as_bytes().to_vec(),
    }
}

/// A 200 with `vectors` as `data`, each given the `index` at the same place in `indices`
/// (no `index` field when `indices` is empty).
fn vectors(vectors: &[&[f32]], indices: &[usize]) -> Reply {
    let data: Vec<serde_json::Value> = vectors
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let mut item = serde_json::json!({"object": "embedding", "embedding": v});
            if let Some(index) = indices.get(i) {
                item["index"] = serde_json::json!(index);
            }
            item
        })
        .collect();
    let body = serde_json::json!({
        "object": "list",
        "data": data,
        "model": "nomic-embed-text",
        "usage": {"prompt_tokens": 4, "total_tokens": 4},
    });
    answer(200, &body.to_string())
}

/// The probe's answer: one vector of dimension 3.
fn probe() -> Reply {
    vectors(&[&[0.5, 0.5, 0.5]], &[0])
}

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

/// An embeddings server on `127.0.0.1:0` answering each connection with the next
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
        Reply::Stream { len } => {
            let head = "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\
                        Connection: close\r\n\r\n{\"data\":[{\"embedding\":[";
            let _ = stream.write_all(head.as_bytes());
            let chunk = b"0.5,".repeat(16 * 1024);
            let mut left = len;
            while left > 0 {
                let n = left.min(chunk.len());
                if stream.write_all(&chunk[..n]).is_err() {
                    return;
                }
                left -= n;
            }
        }
        Reply::Stall => {
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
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

/// The embedder's settings for `server`, with short waits so failing tests stay fast.
fn config(base_url: String) -> OpenAiEmbedConfig {
    OpenAiEmbedConfig {
        timeout: Duration::from_secs(2),
        retries: 2,
        backoff: Duration::from_millis(10),
        ..OpenAiEmbedConfig::new(base_url, "nomic-embed-text")
    }
}

/// An embedder connected to a server whose probe is answered with dimension 3, and the
/// server, which then acts out `then`.
fn connected(then: Vec<Reply>) -> (OpenAiEmbedder, Server) {
    let server = Server::start([vec![probe()], then].concat());
    let embedder = OpenAiEmbedder::connect(config(server.base_url())).unwrap();
    (embedder, server)
}

fn endpoint_error<T: std::fmt::Debug>(r: Result<T, EmbedError>) -> String {
    match r {
        Err(EmbedError::Endpoint(why)) => why,
        other => panic!("expected an endpoint error, got {other:?}"),
    }
}

#[test]
fn the_dimension_is_probed_and_vectors_keep_the_input_order() {
    let server = Server::start(vec![
        probe(),
        // Answered out of order: `index` says where each goes.
        vectors(
            &[&[3.0, 3.0, 3.0], &[1.0, 1.0, 1.0], &[2.0, 2.0, 2.0]],
            &[2, 0, 1],
        ),
    ]);
    let mut embedder = OpenAiEmbedder::connect(OpenAiEmbedConfig {
        api_key: Some("sk-test".to_owned()),
        ..config(server.base_url())
    })
    .unwrap();

    assert_eq!(
        embedder.info(),
        EmbedderInfo {
            name: "openai:nomic-embed-text".to_owned(),
            dim: 3
        }
    );
    let got = embedder.embed(&["first", "second", "third"]).unwrap();

    assert_eq!(
        got,
        vec![vec![1.0; 3], vec![2.0; 3], vec![3.0; 3]],
        "in the order of the inputs"
    );
    assert_eq!(embedder.last_requests(), 1);
    let requests = server.requests();
    assert_eq!(requests.len(), 2);
    for request in &requests {
        assert_eq!(request.request_line(), "POST /v1/embeddings HTTP/1.1");
        assert_eq!(
            request.header("authorization").as_deref(),
            Some("Bearer sk-test")
        );
        assert_eq!(
            request.header("content-type").as_deref(),
            Some("application/json")
        );
    }
    assert_eq!(
        requests[0].json(),
        serde_json::json!({"model": "nomic-embed-text", "input": ["convoy"]})
    );
    assert_eq!(
        requests[1].json(),
        serde_json::json!({"model": "nomic-embed-text", "input": ["first", "second", "third"]})
    );
}

#[test]
fn no_texts_no_request_and_no_index_means_input_order() {
    // A trailing slash is tolerated; no key, no `Authorization`.
    let server = Server::start(vec![
        probe(),
        vectors(&[&[1.0, 0.0, 0.0], &[0.0, 1.0, 0.0]], &[]),
    ]);
    let mut embedder = OpenAiEmbedder::connect(config(format!("{}/", server.base_url()))).unwrap();

    assert_eq!(embedder.embed(&[]).unwrap(), Vec::<Vec<f32>>::new());
    assert_eq!(embedder.last_requests(), 0);
    assert_eq!(server.requests().len(), 1, "the probe only");

    let got = embedder.embed(&["a", "b"]).unwrap();
    assert_eq!(got, vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0]]);
    let requests = server.requests();
    assert_eq!(requests[1].request_line(), "POST /v1/embeddings HTTP/1.1");
    assert_eq!(requests[1].header("authorization"), None);
}

#[test]
fn a_wrong_count_is_refused_and_not_retried() {
    let (mut embedder, server) = connected(vec![vectors(&[&[1.0, 1.0, 1.0]], &[0])]);

    let why = endpoint_error(embedder.embed(&["a", "b"]));

    assert!(why.contains("1 embeddings for 2 inputs"), "{why}");
    assert!(why.contains("nomic-embed-text"), "with an excerpt: {why}");
    assert_eq!(embedder.last_requests(), 1);
    assert_eq!(server.requests().len(), 2);
}

#[test]
fn mixed_or_changed_dimensions_are_refused() {
    let (mut embedder, _server) = connected(vec![
        vectors(&[&[1.0, 1.0, 1.0], &[1.0, 1.0]], &[0, 1]),
        vectors(&[&[1.0, 1.0, 1.0, 1.0]], &[0]),
    ]);

    let why = endpoint_error(embedder.embed(&["a", "b"]));
    assert!(why.contains("has 2 values, not 3"), "{why}");
    // The endpoint now answers in another dimension than it was probed with.
    let why = endpoint_error(embedder.embed(&["a"]));
    assert!(why.contains("has 4 values, not 3"), "{why}");
    assert_eq!(embedder.info().dim, 3);
}

#[test]
fn a_probe_of_mixed_dimensions_is_refused() {
    // One text, two vectors: the probe itself is checked.
    let server = Server::start(vec![vectors(&[&[1.0, 1.0], &[1.0]], &[0, 1])]);

    let why = endpoint_error(OpenAiEmbedder::connect(config(server.base_url())));

    assert!(
        why.starts_with("probing the dimension: 2 embeddings for 1 inputs"),
        "{why}"
    );
}

#[test]
fn non_finite_values_are_refused() {
    let (mut embedder, _server) = connected(vec![
        // Finite as JSON, infinite as f32.
        answer(200, r#"{"data":[{"index":0,"embedding":[0.1,1e39,0.2]}]}"#),
        answer(200, r#"{"data":[{"index":0,"embedding":[0.1,NaN,0.2]}]}"#),
        answer(200, r#"{"data":[{"index":0,"embedding":[0.1,null,0.2]}]}"#),
    ]);

    let why = endpoint_error(embedder.embed(&["a"]));
    assert!(
        why.contains("embedding[1] = 1e+39 is not a finite f32"),
        "{why}"
    );
    let why = endpoint_error(embedder.embed(&["a"]));
    assert!(why.starts_with("not JSON"), "{why}");
    let why = endpoint_error(embedder.embed(&["a"]));
    assert!(why.contains("embedding[1] = null"), "{why}");
}

#[test]
fn http_500_then_200_is_retried() {
    let server = Server::start(vec![answer(500, "overloaded"), probe()]);

    let embedder = OpenAiEmbedder::connect(config(server.base_url())).unwrap();

    assert_eq!(embedder.info().dim, 3);
    assert_eq!(embedder.last_requests(), 2);
    assert_eq!(server.requests().len(), 2);
}

#[test]
fn http_400_is_not_retried_and_its_body_is_quoted() {
    let (mut embedder, server) = connected(vec![
        answer(400, r#"{"error":{"message":"input too long"}}"#),
        probe(),
    ]);

    let why = endpoint_error(embedder.embed(&["a"]));

    assert!(why.starts_with("HTTP 400: "), "{why}");
    assert!(why.contains("input too long"), "{why}");
    assert_eq!(embedder.last_requests(), 1);
    assert_eq!(server.requests().len(), 2);
}

#[test]
fn a_failed_probe_says_so() {
    let server = Server::start(vec![answer(404, "model \"nope\" not found")]);

    let why = endpoint_error(OpenAiEmbedder::connect(config(server.base_url())));

    assert!(
        why.starts_with("probing the dimension: HTTP 404: "),
        "{why}"
    );
    assert!(why.contains("not found"), "{why}");
}

#[test]
fn a_stalled_endpoint_times_out_once() {
    let server = Server::start(vec![Reply::Stall, probe()]);
    let timeout = Duration::from_millis(300);

    let started = Instant::now();
    let r = OpenAiEmbedder::connect(OpenAiEmbedConfig {
        timeout,
        ..config(server.base_url())
    });
    let elapsed = started.elapsed();

    let why = endpoint_error(r);
    assert!(why.contains("no answer within 300ms"), "{why}");
    // No retry after a timeout: one request. It did wait for the deadline, and it did
    // not hang (a generous bound: timing belongs in benchmarks, not tests).
    assert_eq!(server.requests().len(), 1);
    assert!(elapsed >= Duration::from_millis(250), "{elapsed:?}");
    assert!(elapsed < Duration::from_secs(20), "{elapsed:?}");
}

#[test]
fn a_stall_after_connecting_times_out() {
    let server = Server::start(vec![probe(), Reply::Stall]);
    let mut embedder = OpenAiEmbedder::connect(OpenAiEmbedConfig {
        timeout: Duration::from_millis(300),
        ..config(server.base_url())
    })
    .unwrap();

    let why = endpoint_error(embedder.embed(&["a"]));

    assert!(why.contains("no answer within 300ms"), "{why}");
    assert_eq!(embedder.last_requests(), 1);
}

#[test]
fn a_2_mib_body_is_refused() {
    // Declared: refused before reading it.
    let declared = format!(
        r#"{{"data":[{{"index":0,"embedding":[{}0.5]}}]}}"#,
        "0.5,".repeat(512 * 1024)
    );
    assert!(declared.len() > 2 * 1024 * 1024);
    let (mut embedder, _server) = connected(vec![
        answer(200, &declared),
        // Not declared: refused once the cap is read.
        Reply::Stream {
            len: 2 * 1024 * 1024,
        },
    ]);

    for _ in 0..2 {
        let why = endpoint_error(embedder.embed(&["a"]));
        assert_eq!(why, "response larger than 1 MiB");
        assert_eq!(embedder.last_requests(), 1);
    }
}

#[test]
fn a_refused_connection_is_an_endpoint_error_after_the_retries() {
    let port = {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.local_addr().unwrap().port()
    };

    let why = endpoint_error(OpenAiEmbedder::connect(config(format!(
        "http://127.0.0.1:{port}/v1"
    ))));

    assert!(why.contains("cannot reach the endpoint"), "{why}");
}
