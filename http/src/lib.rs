//! `convoy-http`: [`JsonEndpoint`], a blocking client of one JSON-over-HTTP endpoint, the transport under
//! every OpenAI-compatible client in the fleet (the agent's chat model, the memory
//! service's embedder). It POSTs a JSON body and hands back the answer's bytes; what the
//! bytes mean is the caller's business.
//!
//! The endpoint is untrusted input: every answer is read with a size cap and a deadline,
//! and whatever it sends becomes an [`HttpError`], never a panic. Blocking, because its
//! callers are synchronous loops: do not create, use or drop a [`JsonEndpoint`] inside an
//! async runtime (a Zenoh callback), as the blocking client runs its own runtime on a
//! thread of its own.

use reqwest::blocking::{Client, Response};
use reqwest::header::{HeaderValue, AUTHORIZATION, CONTENT_TYPE};
use std::io::Read;
use std::time::{Duration, Instant};
use tracing::warn;

/// The longest excerpt of a body quoted in an error.
pub const EXCERPT_CHARS: usize = 200;

/// How much of an error body is read (the excerpt keeps [`EXCERPT_CHARS`] of it).
const MAX_ERROR_BODY_BYTES: usize = 4 * 1024;

/// Why a [`JsonEndpoint`] gave no answer body.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HttpError {
    /// The URL, the API key or the HTTP client is unusable; nothing was sent.
    #[error("{0}")]
    Config(String),
    /// No complete answer within the per-request timeout.
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    /// Refused, reset or otherwise broken connection, with its causes.
    #[error("cannot reach the endpoint: {0}")]
    Transport(String),
    /// A status other than 2xx (redirects included: they are reported, not followed),
    /// with an excerpt of its body.
    #[error("HTTP {status}: {body}")]
    Status { status: u16, body: String },
    /// A 2xx answer longer than the cap, declared or sent.
    #[error("response larger than {}", size_text(.limit))]
    TooLarge { limit: usize },
}

impl HttpError {
    /// Whether asking again may help: transport errors and HTTP 429 and 5xx. Not a
    /// timeout (the request already spent the time its caller had), not other statuses,
    /// not an oversized answer (asking again gets the same).
    pub fn is_retryable(&self) -> bool {
        match self {
            HttpError::Transport(_) => true,
            HttpError::Status { status, .. } => *status == 429 || (500..600).contains(status),
            HttpError::Config(_) | HttpError::Timeout(_) | HttpError::TooLarge { .. } => false,
        }
    }
}

/// `1 MiB`, `4 KiB`, `1000 bytes`.
fn size_text(bytes: &usize) -> String {
    const KIB: usize = 1024;
    const MIB: usize = 1024 * 1024;
    match *bytes {
        n if n >= MIB && n % MIB == 0 => format!("{} MiB", n / MIB),
        n if n >= KIB && n % KIB == 0 => format!("{} KiB", n / KIB),
        n => format!("{n} bytes"),
    }
}

/// The first non-empty of the environment variables `vars`: an API key.
pub fn api_key_from_env(vars: &[&str]) -> Option<String> {
    api_key_from(vars, |name| std::env::var(name).ok())
}

/// The first non-empty of `vars` as `lookup` finds them ([`api_key_from_env`] with the
/// environment passed in).
pub fn api_key_from(vars: &[&str], lookup: impl Fn(&str) -> Option<String>) -> Option<String> {
    vars.iter()
        .filter_map(|name| lookup(name))
        .find(|key| !key.is_empty())
}

pub use convoy_node::retry::{backoff_before, worst_case};

/// A client of one JSON endpoint (`POST url`, `Content-Type: application/json`).
///
/// One [`JsonEndpoint::post`] makes at most `retries + 1` HTTP requests
/// ([`JsonEndpoint::last_requests`] tells how many it made). It retries, after
/// `backoff × 2^n`, on transport errors (refused or reset connections) and on HTTP 429
/// and 5xx; not on other statuses and **not on a timeout**: a request that ran out its
/// `timeout` has already spent the time the caller had. Each request is bounded by
/// `timeout` from connecting to the last byte of the answer, so a call lasts at most
/// [`JsonEndpoint::worst_case`]. That bound is reached only by an endpoint that fails
/// slowly with 5xx; one that stalls costs `timeout` once.
pub struct JsonEndpoint {
    client: Client,
    url: reqwest::Url,
    /// `url` without user name or password, for logs and `Debug`.
    shown: String,
    /// `Bearer {api_key}`, marked sensitive.
    auth: Option<HeaderValue>,
    timeout: Duration,
    retries: u32,
    backoff: Duration,
    max_body_bytes: usize,
    last_requests: u32,
}

impl std::fmt::Debug for JsonEndpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JsonEndpoint")
            .field("url", &self.shown)
            .field("api_key", &self.auth.as_ref().map(|_| "<redacted>"))
            .field("timeout", &self.timeout)
            .field("retries", &self.retries)
            .field("backoff", &self.backoff)
            .field("max_body_bytes", &self.max_body_bytes)
            .field("last_requests", &self.last_requests)
            .finish_non_exhaustive()
    }
}

impl JsonEndpoint {
    /// A client POSTing to `url`, with `Authorization: Bearer {api_key}` when a key is
    /// given, answers of at most `max_body_bytes` bytes, each request within `timeout`.
    /// Fails ([`HttpError::Config`]) when `url` is not an http(s) URL, the key is not a
    /// valid header value, or the HTTP client cannot be built; nothing is sent yet.
    pub fn new(
        url: &str,
        api_key: Option<&str>,
        timeout: Duration,
        retries: u32,
        backoff: Duration,
        max_body_bytes: usize,
        user_agent: &str,
    ) -> Result<Self, HttpError> {
        let parsed = reqwest::Url::parse(url)
            .map_err(|e| HttpError::Config(format!("invalid URL {url:?}: {e}")))?;
        if !matches!(parsed.scheme(), "http" | "https") {
            return Err(HttpError::Config(format!(
                "URL {url:?} is not http or https"
            )));
        }
        let mut shown = parsed.clone();
        // Only fails for URLs that cannot have credentials, which then have none.
        let _ = shown.set_username("");
        let _ = shown.set_password(None);
        let auth = match api_key {
            Some(key) => {
                let mut value = HeaderValue::try_from(format!("Bearer {key}")).map_err(|_| {
                    HttpError::Config("the API key is not a valid header value".to_owned())
                })?;
                value.set_sensitive(true);
                Some(value)
            }
            None => None,
        };
        let client = Client::builder()
            .timeout(timeout)
            .connect_timeout(timeout)
            // A redirect would turn the POST into a GET somewhere else: report it instead.
            .redirect(reqwest::redirect::Policy::none())
            .user_agent(user_agent)
            .build()
            .map_err(|e| HttpError::Config(format!("cannot build the HTTP client: {e}")))?;
        Ok(Self {
            client,
            url: parsed,
            shown: shown.into(),
            auth,
            timeout,
            retries,
            backoff,
            max_body_bytes,
            last_requests: 0,
        })
    }

    /// The URL requests go to, without credentials.
    pub fn url(&self) -> &str {
        &self.shown
    }

    /// HTTP requests of the last [`JsonEndpoint::post`], retries included (0 before the
    /// first).
    pub fn last_requests(&self) -> u32 {
        self.last_requests
    }

    /// The worst-case duration of one [`JsonEndpoint::post`] (see [`worst_case`]).
    pub fn worst_case(&self) -> Duration {
        worst_case(self.timeout, self.retries, self.backoff)
    }

    /// POSTs `body` (JSON) and returns the 2xx answer's body, retrying as the type's
    /// documentation says.
    pub fn post(&mut self, body: &[u8]) -> Result<Vec<u8>, HttpError> {
        self.last_requests = 0;
        let mut retry = 0;
        loop {
            self.last_requests += 1;
            match self.request(body) {
                Ok(bytes) => return Ok(bytes),
                Err(error) if retry < self.retries && error.is_retryable() => {
                    let wait = backoff_before(self.backoff, retry);
                    warn!(
                        endpoint = %self.shown,
                        %error,
                        retry = retry + 1,
                        wait_ms = u64::try_from(wait.as_millis()).unwrap_or(u64::MAX),
                        "request failed, retrying"
                    );
                    std::thread::sleep(wait);
                    retry += 1;
                }
                Err(error) => return Err(error),
            }
        }
    }

    /// One HTTP request and its answer's body.
    fn request(&self, body: &[u8]) -> Result<Vec<u8>, HttpError> {
        let timeout = self.timeout;
        let started = Instant::now();
        let mut request = self
            .client
            .post(self.url.clone())
            // The per-request timeout also bounds reading the body, as one deadline.
            .timeout(timeout)
            .header(CONTENT_TYPE, "application/json")
            .body(body.to_vec());
        if let Some(auth) = &self.auth {
            request = request.header(AUTHORIZATION, auth.clone());
        }
        let response = request
            .send()
            .map_err(|e| send_error(&e, timeout, started))?;
        let status = response.status();
        if !status.is_success() {
            // The excerpt is best effort: an error body that cannot be read is no reason
            // to hide the status.
            let body = read_capped(response, MAX_ERROR_BODY_BYTES, timeout, started)
                .map(|(bytes, _)| excerpt(&bytes))
                .unwrap_or_default();
            return Err(HttpError::Status {
                status: status.as_u16(),
                body,
            });
        }
        let limit = self.max_body_bytes;
        // A declared length past the cap is refused before reading.
        if response.content_length().is_some_and(|n| n > limit as u64) {
            return Err(HttpError::TooLarge { limit });
        }
        let (bytes, complete) = read_capped(response, limit, timeout, started)?;
        if !complete {
            return Err(HttpError::TooLarge { limit });
        }
        Ok(bytes)
    }
}

/// A send error as the caller should see it: a timeout (also one reqwest reports in other
/// words once the deadline has passed) or a transport error with its causes.
fn send_error(error: &reqwest::Error, timeout: Duration, started: Instant) -> HttpError {
    if error.is_timeout() || started.elapsed() >= timeout {
        HttpError::Timeout(timeout)
    } else {
        HttpError::Transport(error_chain(error))
    }
}

/// Up to `limit` bytes of the body, and whether that was all of it: never more than
/// `limit + 1` bytes are read or buffered.
fn read_capped(
    response: Response,
    limit: usize,
    timeout: Duration,
    started: Instant,
) -> Result<(Vec<u8>, bool), HttpError> {
    let capacity = response
        .content_length()
        .map_or(8 * 1024, |n| n.min(limit as u64) as usize);
    let mut bytes = Vec::with_capacity(capacity);
    let read = response.take(limit as u64 + 1).read_to_end(&mut bytes);
    match read {
        Ok(_) if bytes.len() > limit => {
            bytes.truncate(limit);
            Ok((bytes, false))
        }
        Ok(_) => Ok((bytes, true)),
        Err(e) if is_timeout_io(&e) || started.elapsed() >= timeout => {
            Err(HttpError::Timeout(timeout))
        }
        Err(e) => Err(HttpError::Transport(format!(
            "reading the answer: {}",
            error_chain(&e)
        ))),
    }
}

fn is_timeout_io(error: &std::io::Error) -> bool {
    if error.kind() == std::io::ErrorKind::TimedOut {
        return true;
    }
    let mut source = error
        .get_ref()
        .map(|e| e as &(dyn std::error::Error + 'static));
    while let Some(e) = source {
        if e.downcast_ref::<reqwest::Error>()
            .is_some_and(reqwest::Error::is_timeout)
        {
            return true;
        }
        source = e.source();
    }
    false
}

/// At most [`EXCERPT_CHARS`] characters of a body (`…` ending a cut one), lossily
/// decoded, control characters escaped so an excerpt stays one log line.
pub fn excerpt(bytes: &[u8]) -> String {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(EXCERPT_CHARS * 4)]);
    let mut chars = text.chars().flat_map(|c| {
        let escaped: Vec<char> = if c.is_control() {
            c.escape_default().collect()
        } else {
            vec![c]
        };
        escaped
    });
    let mut out: String = chars.by_ref().take(EXCERPT_CHARS).collect();
    if chars.next().is_some() || bytes.len() > EXCERPT_CHARS * 4 {
        out.pop();
        out.push('…');
    }
    out
}

/// An error and its causes, `: `-separated, without repeats.
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut out = error.to_string();
    let mut source = error.source();
    while let Some(e) = source {
        let text = e.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = e.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn endpoint(url: &str, api_key: Option<&str>) -> Result<JsonEndpoint, HttpError> {
        JsonEndpoint::new(
            url,
            api_key,
            Duration::from_secs(1),
            1,
            Duration::from_millis(10),
            1024,
            "convoy-test",
        )
    }

    #[test]
    fn api_key_takes_the_first_non_empty_variable() {
        fn vars<'a>(pairs: &'a [(&str, &str)]) -> impl Fn(&str) -> Option<String> + 'a {
            move |name: &str| {
                pairs
                    .iter()
                    .find(|(k, _)| *k == name)
                    .map(|(_, v)| (*v).to_owned())
            }
        }
        let names = ["FIRST", "SECOND"];
        let both = [("FIRST", "c"), ("SECOND", "o")];
        assert_eq!(api_key_from(&names, vars(&both)), Some("c".to_owned()));
        assert_eq!(
            api_key_from(&names, vars(&[("SECOND", "o")])),
            Some("o".to_owned())
        );
        let empty = [("FIRST", ""), ("SECOND", "o")];
        assert_eq!(api_key_from(&names, vars(&empty)), Some("o".to_owned()));
        assert_eq!(api_key_from(&names, vars(&[])), None);
        assert_eq!(api_key_from(&[], vars(&both)), None);
    }

    #[test]
    fn only_transport_errors_429_and_5xx_are_retried() {
        let status = |status| HttpError::Status {
            status,
            body: String::new(),
        };
        assert!(HttpError::Transport("reset".into()).is_retryable());
        assert!(status(429).is_retryable());
        assert!(status(500).is_retryable());
        assert!(status(503).is_retryable());
        assert!(!status(400).is_retryable());
        assert!(!status(307).is_retryable());
        assert!(!HttpError::Timeout(Duration::from_secs(1)).is_retryable());
        assert!(!HttpError::TooLarge { limit: 1 }.is_retryable());
        assert!(!HttpError::Config("bad".into()).is_retryable());
    }

    #[test]
    fn too_large_names_the_cap_readably() {
        let text = |limit| HttpError::TooLarge { limit }.to_string();
        assert_eq!(text(1024 * 1024), "response larger than 1 MiB");
        assert_eq!(text(4 * 1024), "response larger than 4 KiB");
        assert_eq!(text(1000), "response larger than 1000 bytes");
    }

    #[test]
    fn excerpt_is_short_and_one_line() {
        let long = "é".repeat(1000) + "\n";
        let e = excerpt(long.as_bytes());
        assert_eq!(e.chars().count(), EXCERPT_CHARS);
        assert!(e.ends_with('…'));
        assert_eq!(excerpt(b"short"), "short");
        assert!(excerpt(b"a\nb\xff").starts_with("a\\nb"));
        assert_eq!(excerpt(b""), "");
    }

    #[test]
    fn error_chain_names_each_cause_once() {
        #[derive(Debug, thiserror::Error)]
        #[error("outer: inner")]
        struct Repeats(#[source] std::io::Error);
        #[derive(Debug, thiserror::Error)]
        #[error("request failed")]
        struct Wraps(#[source] Repeats);
        let e = Wraps(Repeats(std::io::Error::other("inner")));
        assert_eq!(error_chain(&e), "request failed: outer: inner");
    }

    #[test]
    fn construction_checks_the_url_and_key_but_sends_nothing() {
        assert!(matches!(
            endpoint("not a url", None),
            Err(HttpError::Config(_))
        ));
        assert!(matches!(
            endpoint("ftp://host/v1", None),
            Err(HttpError::Config(_))
        ));
        assert!(matches!(
            endpoint("http://localhost:1/v1", Some("line\nbreak")),
            Err(HttpError::Config(_))
        ));
        let ok = endpoint("http://localhost:11434/v1/embeddings", Some("k")).unwrap();
        assert_eq!(ok.url(), "http://localhost:11434/v1/embeddings");
        assert_eq!(ok.last_requests(), 0);
        assert_eq!(ok.worst_case(), Duration::from_millis(2_010));
    }

    #[test]
    fn debug_and_url_hide_the_credentials() {
        let e = endpoint("http://user:pw-secret@localhost:1/v1", Some("sk-secret")).unwrap();
        let shown = format!("{e:?}");
        assert!(
            !shown.contains("sk-secret") && !shown.contains("pw-secret"),
            "{shown}"
        );
        assert_eq!(e.url(), "http://localhost:1/v1");
    }
}
