//! `convoy-fake-llm`: a misbehaving OpenAI-compatible chat endpoint on loopback, for the
//! end-to-end tests. It prints `port <n>` once listening, then answers each
//! `POST /v1/chat/completions` by its request number n (from 0), in turn:
//!
//! - a checker re-prompt (the last message asks for just the line, or the reference
//!   profile's checker asks for the id alone): `#### 1`;
//! - n % 6 == 0: a good answer, `#### 3`;
//! - n % 6 == 1: an answer without `####` (the checker re-prompt then succeeds);
//! - n % 6 == 2: an out-of-range id, `#### 9`;
//! - n % 6 == 3: HTTP 500 (the client retries);
//! - n % 6 == 4: a body that is not JSON;
//! - n % 6 == 5: a stall longer than any sane timeout, then the connection is dropped.
//!
//! With `--good`, every request gets a good answer (`#### 1`) after `--delay-ms` (0),
//! for runs that need a well-behaved, slow-enough model.
//!
//! Usage: `convoy-fake-llm [--stall-ms N] [--good] [--delay-ms N]`.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let number = |flag: &str, default: u64| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .map_or(Ok(default), |s| s.parse::<u64>())
    };
    let stall_ms = number("--stall-ms", 3000)?;
    let delay_ms = number("--delay-ms", 0)?;
    let good = args.iter().any(|a| a == "--good");
    let listener = TcpListener::bind("127.0.0.1:0")?;
    println!("port {}", listener.local_addr()?.port());
    std::io::stdout().flush()?;
    let counter = Arc::new(AtomicU64::new(0));
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let counter = Arc::clone(&counter);
        std::thread::spawn(move || {
            let _ = serve(stream, &counter, stall_ms, good.then_some(delay_ms));
        });
    }
    Ok(())
}

fn serve(
    stream: TcpStream,
    counter: &AtomicU64,
    stall_ms: u64,
    good: Option<u64>,
) -> anyhow::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    loop {
        let mut head = String::new();
        let mut length = 0usize;
        loop {
            let mut line = String::new();
            if reader.read_line(&mut line)? == 0 {
                return Ok(());
            }
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse()?;
            }
            if line == "\r\n" {
                break;
            }
            head.push_str(&line);
        }
        let mut body = vec![0u8; length];
        reader.read_exact(&mut body)?;
        let request: serde_json::Value = serde_json::from_slice(&body)?;
        let last = request["messages"]
            .as_array()
            .and_then(|m| m.last())
            .and_then(|m| m["content"].as_str())
            .unwrap_or("");
        let mut out = stream.try_clone()?;
        if let Some(delay) = good {
            std::thread::sleep(Duration::from_millis(delay));
            respond(&mut out, 200, &chat("Keep the lane.\n#### 1"))?;
            continue;
        }
        // Ours asks for just the line; the reference profile's is a fresh message.
        if last.contains("Reply with just that line")
            || last.contains("Answer as `#### <action id>`")
        {
            respond(&mut out, 200, &chat("#### 1"))?;
            continue;
        }
        let n = counter.fetch_add(1, Ordering::SeqCst);
        match n % 6 {
            0 => respond(&mut out, 200, &chat("The lane ahead is free.\n#### 3"))?,
            1 => respond(&mut out, 200, &chat("I would keep going as I am."))?,
            2 => respond(&mut out, 200, &chat("#### 9"))?,
            3 => respond(&mut out, 500, "{\"error\": \"overloaded\"}")?,
            4 => respond(&mut out, 200, "<html>not json</html>")?,
            _ => {
                std::thread::sleep(Duration::from_millis(stall_ms));
                return Ok(());
            }
        }
    }
}

fn chat(content: &str) -> String {
    serde_json::json!({
        "choices": [{"message": {"role": "assistant", "content": content}}],
        "usage": {"prompt_tokens": 321, "completion_tokens": 12},
    })
    .to_string()
}

fn respond(out: &mut TcpStream, status: u16, body: &str) -> std::io::Result<()> {
    let reason = if status == 200 { "OK" } else { "Error" };
    write!(
        out,
        "HTTP/1.1 {status} {reason}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    out.flush()
}
