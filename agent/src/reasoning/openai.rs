//! [`OpenAi`]: a [`ChatModel`] that is a client of any OpenAI-compatible chat-completions
//! endpoint (Ollama's `/v1`, vLLM, the llama.cpp server, OpenAI). Blocking: the agent's
//! step loop is synchronous, so a decision waits for its answer on the calling thread.
//!
//! The endpoint is untrusted input: every answer is read with a size cap and a deadline,
//! and whatever it sends becomes a [`ModelError`], never a panic.

use super::model::{ChatModel, Completion, ModelError};
use convoy_http::{self as http, excerpt, HttpError, JsonEndpoint};
use convoy_proto::ChatMessage;
use serde::Serialize;
use std::time::Duration;
use tracing::{debug, warn};

pub use convoy_http::EXCERPT_CHARS;

/// The largest answer body read: a chat answer is a few KiB, anything past this is a
/// misbehaving endpoint and is not buffered.
pub const MAX_RESPONSE_BYTES: usize = 1024 * 1024;

/// The environment variables read by [`OpenAiConfig::api_key_from_env`], first set wins.
pub const API_KEY_VARS: [&str; 2] = ["CONVOY_LLM_API_KEY", "OPENAI_API_KEY"];

/// Where and how to ask. [`OpenAiConfig::new`] gives the defaults.
#[derive(Clone, PartialEq)]
pub struct OpenAiConfig {
    /// The API root, e.g. `http://localhost:11434/v1`; requests go to
    /// `{base_url}/chat/completions` (a trailing slash is tolerated).
    pub base_url: String,
    /// The model name sent in every request and reported by [`ChatModel::model`].
    pub model: String,
    /// Sent as `Authorization: Bearer …` when set; never printed by `Debug`.
    pub api_key: Option<String>,
    /// Sampling temperature (default 0: the most likely answer).
    pub temperature: f32,
    /// Longest answer, tokens (default 256).
    pub max_tokens: u32,
    /// Deadline of one HTTP request: connect, send, and the whole answer (default 20 s).
    pub timeout: Duration,
    /// Further requests after a retryable failure (default 1).
    pub retries: u32,
    /// Wait before the first retry, doubled for each next one (default 0.5 s).
    pub backoff: Duration,
}

impl OpenAiConfig {
    /// The defaults for `model` at `base_url`, with no API key.
    pub fn new(base_url: impl Into<String>, model: impl Into<String>) -> Self {
        Self {
            base_url: base_url.into(),
            model: model.into(),
            api_key: None,
            temperature: 0.0,
            max_tokens: 256,
            timeout: Duration::from_secs(20),
            retries: 1,
            backoff: convoy_config::reasoning::OPENAI_BACKOFF,
        }
    }

    /// The API key from `CONVOY_LLM_API_KEY`, else `OPENAI_API_KEY`; an empty variable
    /// counts as unset.
    pub fn api_key_from_env() -> Option<String> {
        http::api_key_from_env(&API_KEY_VARS)
    }

    /// The worst-case duration of one [`ChatModel::complete`] call:
    /// `(retries + 1) × timeout + backoff × (2^retries − 1)`.
    pub fn worst_case(&self) -> Duration {
        http::worst_case(self.timeout, self.retries, self.backoff)
    }
}

impl std::fmt::Debug for OpenAiConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiConfig")
            .field("base_url", &self.base_url)
            .field("model", &self.model)
            .field("api_key", &self.api_key.as_ref().map(|_| "<redacted>"))
            .field("temperature", &self.temperature)
            .field("max_tokens", &self.max_tokens)
            .field("timeout", &self.timeout)
            .field("retries", &self.retries)
            .field("backoff", &self.backoff)
            .finish()
    }
}

/// A client of an OpenAI-compatible chat-completions endpoint.
///
/// One [`ChatModel::complete`] call makes at most `retries + 1` HTTP requests
/// ([`ChatModel::last_requests`] tells how many it made). It retries, after
/// `backoff × 2^n`, on transport errors (refused or reset connections) and on HTTP 429
/// and 5xx; not on other 4xx, not on a malformed answer (asking again gets the same), and
/// **not on a timeout**: a request that ran out its `timeout` has already spent the time
/// the decision had, and another would overrun the step's decision deadline. Each request
/// is bounded by `timeout` from connecting to the last byte of the answer, so a call
/// lasts at most `(retries + 1) × timeout + backoff × (2^retries − 1)`
/// ([`OpenAiConfig::worst_case`]): 40.5 s with the defaults. That bound is reached only
/// by an endpoint that fails slowly with 5xx; one that stalls costs `timeout` once.
pub struct OpenAi {
    config: OpenAiConfig,
    /// `POST {base_url}/chat/completions`, checked at construction.
    endpoint: JsonEndpoint,
    last_requests: u32,
}

impl std::fmt::Debug for OpenAi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAi")
            .field("config", &self.config)
            .field("endpoint", &self.endpoint.url())
            .field("last_requests", &self.last_requests)
            .finish_non_exhaustive()
    }
}

impl OpenAi {
    /// A client for `config`. Fails when the base URL is not a URL, the API key is not a
    /// valid header value, or the HTTP client cannot be built; nothing is sent yet.
    ///
    /// Do not create, use or drop it inside an async runtime (a Zenoh callback): the
    /// blocking client runs its own runtime on a thread of its own.
    pub fn new(config: OpenAiConfig) -> Result<Self, ModelError> {
        let url = format!("{}/chat/completions", config.base_url.trim_end_matches('/'));
        let endpoint = JsonEndpoint::new(
            &url,
            config.api_key.as_deref(),
            config.timeout,
            config.retries,
            config.backoff,
            MAX_RESPONSE_BYTES,
            concat!("convoy-agent/", env!("CARGO_PKG_VERSION")),
        )
        .map_err(model_error)?;
        Ok(Self {
            config,
            endpoint,
            last_requests: 0,
        })
    }

    pub fn config(&self) -> &OpenAiConfig {
        &self.config
    }
}

impl ChatModel for OpenAi {
    fn model(&self) -> &str {
        &self.config.model
    }

    /// HTTP requests of the last call, retries included (0 before the first).
    fn last_requests(&self) -> u32 {
        self.last_requests
    }

    fn complete(&mut self, messages: &[ChatMessage]) -> Result<Completion, ModelError> {
        self.last_requests = 0;
        let body = request_body(&self.config, messages)?;
        let answer = self.endpoint.post(&body);
        self.last_requests = self.endpoint.last_requests();
        // A malformed answer is not retried: asking again gets the same.
        match answer
            .map_err(model_error)
            .and_then(|bytes| parse_completion(&bytes))
        {
            Ok(completion) => {
                debug!(
                    model = %self.config.model,
                    requests = self.last_requests,
                    prompt_tokens = completion.prompt_tokens,
                    completion_tokens = completion.completion_tokens,
                    "chat completion"
                );
                Ok(completion)
            }
            Err(error) => {
                warn!(
                    model = %self.config.model,
                    %error,
                    requests = self.last_requests,
                    "chat completion failed"
                );
                Err(error)
            }
        }
    }
}

/// The transport's error as the decision log knows it: a bad URL or key is a transport
/// error (the model cannot be reached), an oversized answer a malformed one.
fn model_error(error: HttpError) -> ModelError {
    match error {
        HttpError::Config(detail) | HttpError::Transport(detail) => ModelError::Transport(detail),
        HttpError::Timeout(timeout) => ModelError::Timeout(timeout),
        HttpError::Status { status, body } => ModelError::Http { status, body },
        // "response larger than 1 MiB".
        too_large @ HttpError::TooLarge { .. } => ModelError::Malformed(too_large.to_string()),
    }
}

#[derive(Serialize)]
struct RequestBody<'a> {
    model: &'a str,
    messages: Vec<WireMessage<'a>>,
    temperature: f32,
    max_tokens: u32,
    stream: bool,
}

/// The API's message shape, kept apart from `ChatMessage`'s own serde (the wire type).
#[derive(Serialize)]
struct WireMessage<'a> {
    role: &'static str,
    content: &'a str,
}

fn request_body(config: &OpenAiConfig, messages: &[ChatMessage]) -> Result<Vec<u8>, ModelError> {
    let body = RequestBody {
        model: &config.model,
        messages: messages
            .iter()
            .map(|m| WireMessage {
                role: m.role.as_str(),
                content: &m.content,
            })
            .collect(),
        temperature: config.temperature,
        max_tokens: config.max_tokens,
        stream: false,
    };
    // Fails only for a non-finite temperature.
    serde_json::to_vec(&body)
        .map_err(|e| ModelError::Engine(format!("cannot encode the request: {e}")))
}

/// The text, token counts and nothing else of a chat-completions answer. Lenient where
/// the API is optional (`usage`), strict where the answer is (`choices[0].message.content`).
fn parse_completion(bytes: &[u8]) -> Result<Completion, ModelError> {
    let value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| ModelError::Malformed(format!("not JSON ({e}): {:?}", excerpt(bytes))))?;
    let Some(text) = value
        .pointer("/choices/0/message/content")
        .and_then(serde_json::Value::as_str)
    else {
        // Some servers answer 200 with an `error` object; say what it said.
        let detail = match value.get("error") {
            Some(error) => format!(": error {:?}", excerpt(error.to_string().as_bytes())),
            None => String::new(),
        };
        return Err(ModelError::Malformed(format!(
            "no choices[0].message.content{detail}"
        )));
    };
    let tokens = |pointer: &str| {
        value
            .pointer(pointer)
            .and_then(serde_json::Value::as_u64)
            .map_or(0, |n| u32::try_from(n).unwrap_or(u32::MAX))
    };
    Ok(Completion {
        text: text.to_owned(),
        prompt_tokens: tokens("/usage/prompt_tokens"),
        // OpenAI's name for the prompt prefix its cache served.
        cached_tokens: tokens("/usage/prompt_tokens_details/cached_tokens"),
        completion_tokens: tokens("/usage/completion_tokens"),
        scores: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::Role;

    #[test]
    fn api_key_prefers_convoy_and_skips_empty() {
        fn vars<'a>(pairs: &'a [(&str, &str)]) -> impl Fn(&str) -> Option<String> + 'a {
            move |name: &str| {
                pairs
                    .iter()
                    .find(|(k, _)| *k == name)
                    .map(|(_, v)| (*v).to_owned())
            }
        }
        let both = [("CONVOY_LLM_API_KEY", "c"), ("OPENAI_API_KEY", "o")];
        assert_eq!(
            http::api_key_from(&API_KEY_VARS, vars(&both)),
            Some("c".to_owned())
        );
        assert_eq!(
            http::api_key_from(&API_KEY_VARS, vars(&[("OPENAI_API_KEY", "o")])),
            Some("o".to_owned())
        );
        let empty = [("CONVOY_LLM_API_KEY", ""), ("OPENAI_API_KEY", "o")];
        assert_eq!(
            http::api_key_from(&API_KEY_VARS, vars(&empty)),
            Some("o".to_owned())
        );
        assert_eq!(http::api_key_from(&API_KEY_VARS, vars(&[])), None);
    }

    #[test]
    fn worst_case_of_the_defaults() {
        let config = OpenAiConfig::new("http://localhost:11434/v1", "m");
        assert_eq!(config.worst_case(), Duration::from_millis(40_500));
        let huge = OpenAiConfig {
            retries: 40,
            ..config
        };
        // Saturates instead of overflowing.
        assert!(huge.worst_case() > Duration::from_secs(1_000_000));
    }

    #[test]
    fn request_body_has_the_api_shape() {
        let config = OpenAiConfig::new("http://x/v1", "llama3.3");
        let messages = [
            ChatMessage::new(Role::System, "be safe"),
            ChatMessage::new(Role::User, "lane?"),
        ];
        let body: serde_json::Value =
            serde_json::from_slice(&request_body(&config, &messages).unwrap()).unwrap();
        assert_eq!(
            body,
            serde_json::json!({
                "model": "llama3.3",
                "messages": [
                    {"role": "system", "content": "be safe"},
                    {"role": "user", "content": "lane?"},
                ],
                "temperature": 0.0,
                "max_tokens": 256,
                "stream": false,
            })
        );
    }

    #[test]
    fn parses_text_and_optional_usage() {
        let answer = br##"{"choices":[{"message":{"role":"assistant","content":"ok #### 2"}}],
            "usage":{"prompt_tokens":12,"completion_tokens":3}}"##;
        let c = parse_completion(answer).unwrap();
        assert_eq!(
            (c.text.as_str(), c.prompt_tokens, c.completion_tokens),
            ("ok #### 2", 12, 3)
        );
        assert!(c.scores.is_empty());
        let no_usage = br#"{"choices":[{"message":{"content":"x"}}],"usage":{"prompt_tokens":-1}}"#;
        let c = parse_completion(no_usage).unwrap();
        assert_eq!((c.prompt_tokens, c.completion_tokens), (0, 0));
    }

    #[test]
    fn a_200_error_object_is_quoted() {
        let err = parse_completion(br#"{"error":{"message":"model not found"}}"#).unwrap_err();
        let ModelError::Malformed(text) = err else {
            panic!("{err:?}")
        };
        assert!(text.contains("model not found"), "{text}");
    }

    #[test]
    fn construction_checks_the_url_and_key_but_sends_nothing() {
        assert!(OpenAi::new(OpenAiConfig::new("not a url", "m")).is_err());
        assert!(OpenAi::new(OpenAiConfig::new("ftp://host/v1", "m")).is_err());
        let bad_key = OpenAiConfig {
            api_key: Some("line\nbreak".to_owned()),
            ..OpenAiConfig::new("http://localhost:1/v1", "m")
        };
        assert!(OpenAi::new(bad_key).is_err());
        let ok = OpenAi::new(OpenAiConfig::new("http://localhost:11434/v1/", "m")).unwrap();
        assert_eq!(
            ok.endpoint.url(),
            "http://localhost:11434/v1/chat/completions"
        );
        assert_eq!(ok.model(), "m");
        assert_eq!(ok.last_requests(), 0);
    }

    #[test]
    fn debug_hides_the_key() {
        let config = OpenAiConfig {
            api_key: Some("sk-secret".to_owned()),
            ..OpenAiConfig::new("http://localhost:11434/v1", "m")
        };
        assert!(!format!("{config:?}").contains("sk-secret"));
        let client = OpenAi::new(config).unwrap();
        assert!(!format!("{client:?}").contains("sk-secret"));
    }
}
