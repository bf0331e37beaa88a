//! [`OpenAiEmbedder`]: an [`Embedder`] that is a client of any OpenAI-compatible
//! `/v1/embeddings` endpoint (Ollama's `/v1`, vLLM, OpenAI), over the fleet's one HTTP
//! transport ([`convoy_http::JsonEndpoint`]: size cap, deadline, retries).
//!
//! The endpoint is untrusted input: whatever it sends becomes an [`EmbedError`], never a
//! panic, and a vector is only handed on when there is exactly one per input, each of the
//! dimension probed at [`OpenAiEmbedder::connect`], every value a finite `f32`.

use super::{EmbedError, Embedder};
use crate::store::EmbedderInfo;
use convoy_http::{self as http, excerpt, HttpError, JsonEndpoint};
use serde::Serialize;
use serde_json::Value;
use std::time::Duration;
use tracing::{debug, info, warn};

/// The largest answer body read. A request asks for at most as many vectors as fit in
/// it (see [`batch_size`]), so only a misbehaving endpoint reaches it.
pub const MAX_RESPONSE_BYTES: usize = 1024 * 1024;

/// The environment variables read by [`OpenAiEmbedConfig::api_key_from_env`], first set
/// wins: the agent's, as the chat and embedding models are usually at one endpoint.
pub const API_KEY_VARS: [&str; 2] = ["CONVOY_LLM_API_KEY", "OPENAI_API_KEY"];

/// The text [`OpenAiEmbedder::connect`] embeds to learn the dimension.
pub const PROBE_TEXT: &str = "convoy";

/// Bytes one vector value may take in an answer (`-0.012345678901234567, `), with room.
const BYTES_PER_VALUE: usize = 24;

/// Bytes one vector's envelope may take (`{"object":"embedding","index":12,…}`).
const BYTES_PER_VECTOR: usize = 128;

/// The most inputs sent in one request, however small the vectors.
const MAX_BATCH: usize = 256;

/// Where and how to embed. [`OpenAiEmbedConfig::new`] gives the defaults.
#[derive(Clone, PartialEq)]
pub struct OpenAiEmbedConfig {
    /// The API root, e.g. `http://localhost:11434/v1`; requests go to
    /// `{base_url}/embeddings` (a trailing slash is tolerated).
    pub base_url: String,
    /// The model name sent in every request; the embedder's name is `openai:{model}`.
    pub model: String,
    /// Sent as `Authorization: Bearer …` when set; never printed by `Debug`.
    pub api_key: Option<String>,
    /// Deadline of one HTTP request: connect, send, and the whole answer (default 10 s).
    pub timeout: Duration,
    /// Further requests after a retryable failure (default 1).
    pub retries: u32,
    /// Wait before the first retry, doubled for each next one (default 0.5 s).
    pub backoff: Duration,
}

impl OpenAiEmbedConfig {
    /// The defaults for `model` at `base_url`, with no API key.
    pub fn new(base_url: impl Into<String>, model: impl Into<String>) -> Self {
        Self {
            base_url: base_url.into(),
            model: model.into(),
            api_key: None,
            timeout: Duration::from_secs(10),
            retries: 1,
            backoff: Duration::from_millis(500),
        }
    }

    /// The API key from `CONVOY_LLM_API_KEY`, else `OPENAI_API_KEY`; an empty variable
    /// counts as unset.
    pub fn api_key_from_env() -> Option<String> {
        http::api_key_from_env(&API_KEY_VARS)
    }

    /// The worst-case duration of one request:
    /// `(retries + 1) × timeout + backoff × (2^retries − 1)`. An [`Embedder::embed`] of
    /// more texts than fit in one answer makes one request per [`batch_size`] texts.
    pub fn worst_case(&self) -> Duration {
        http::worst_case(self.timeout, self.retries, self.backoff)
    }
}

impl std::fmt::Debug for OpenAiEmbedConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiEmbedConfig")
            .field("base_url", &self.base_url)
            .field("model", &self.model)
            .field("api_key", &self.api_key.as_ref().map(|_| "<redacted>"))
            .field("timeout", &self.timeout)
            .field("retries", &self.retries)
            .field("backoff", &self.backoff)
            .finish()
    }
}

/// A client of an OpenAI-compatible embeddings endpoint, of one model and one dimension.
///
/// Retries as [`JsonEndpoint`] does: on transport errors and HTTP 429 and 5xx, not on
/// timeouts, other statuses or malformed answers. Blocking: do not create, use or drop it
/// inside an async runtime (run it on a blocking thread).
pub struct OpenAiEmbedder {
    config: OpenAiEmbedConfig,
    /// `POST {base_url}/embeddings`.
    endpoint: JsonEndpoint,
    /// Probed at [`OpenAiEmbedder::connect`]; every later vector has it.
    dim: u32,
    last_requests: u32,
}

impl std::fmt::Debug for OpenAiEmbedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiEmbedder")
            .field("config", &self.config)
            .field("endpoint", &self.endpoint.url())
            .field("dim", &self.dim)
            .field("last_requests", &self.last_requests)
            .finish_non_exhaustive()
    }
}

impl OpenAiEmbedder {
    /// A client for `config`, its dimension learnt by embedding [`PROBE_TEXT`] (one
    /// request, retries aside). [`EmbedError::Load`] when the base URL or the key is
    /// unusable; [`EmbedError::Endpoint`] when the probe gets no usable answer.
    pub fn connect(config: OpenAiEmbedConfig) -> Result<Self, EmbedError> {
        let url = format!("{}/embeddings", config.base_url.trim_end_matches('/'));
        let endpoint = JsonEndpoint::new(
            &url,
            config.api_key.as_deref(),
            config.timeout,
            config.retries,
            config.backoff,
            MAX_RESPONSE_BYTES,
            concat!("convoy-memory/", env!("CARGO_PKG_VERSION")),
        )
        .map_err(embed_error)?;
        let mut embedder = Self {
            config,
            endpoint,
            dim: 0,
            last_requests: 0,
        };
        let probe = embedder.request(&[PROBE_TEXT], None).map_err(|e| match e {
            EmbedError::Endpoint(why) => {
                EmbedError::Endpoint(format!("probing the dimension: {why}"))
            }
            other => other,
        })?;
        // One vector, non-empty: `parse_embeddings` checked.
        let dim = probe.first().map_or(0, Vec::len);
        embedder.dim = u32::try_from(dim).map_err(|_| {
            EmbedError::Endpoint(format!("a dimension of {dim} is past any model's"))
        })?;
        info!(
            endpoint = %embedder.endpoint.url(),
            model = %embedder.config.model,
            dim,
            "embedding endpoint connected"
        );
        Ok(embedder)
    }

    pub fn config(&self) -> &OpenAiEmbedConfig {
        &self.config
    }

    /// HTTP requests of the last [`Embedder::embed`] (or of the probe), retries
    /// included; 0 for an empty `texts`.
    pub fn last_requests(&self) -> u32 {
        self.last_requests
    }

    /// One request for `texts`, its answer checked: one vector per text, of dimension
    /// `dim` when given, else of one dimension.
    fn request(&mut self, texts: &[&str], dim: Option<usize>) -> Result<Vec<Vec<f32>>, EmbedError> {
        let body = serde_json::to_vec(&RequestBody {
            model: &self.config.model,
            input: texts,
        })
        .map_err(|e| EmbedError::Engine(format!("cannot encode the request: {e}")))?;
        let answer = self.endpoint.post(&body);
        self.last_requests += self.endpoint.last_requests();
        let result = answer
            .map_err(embed_error)
            .and_then(|bytes| parse_embeddings(&bytes, texts.len(), dim));
        if let Err(error) = &result {
            warn!(
                model = %self.config.model,
                %error,
                texts = texts.len(),
                requests = self.endpoint.last_requests(),
                "embedding failed"
            );
        }
        result
    }
}

impl Embedder for OpenAiEmbedder {
    fn info(&self) -> EmbedderInfo {
        EmbedderInfo {
            name: format!("openai:{}", self.config.model),
            dim: self.dim,
        }
    }

    fn embed(&mut self, texts: &[&str]) -> Result<Vec<Vec<f32>>, EmbedError> {
        self.last_requests = 0;
        let dim = self.dim as usize;
        let mut vectors = Vec::with_capacity(texts.len());
        for batch in texts.chunks(batch_size(dim)) {
            vectors.extend(self.request(batch, Some(dim))?);
        }
        debug!(
            model = %self.config.model,
            texts = texts.len(),
            requests = self.last_requests,
            "embedded"
        );
        Ok(vectors)
    }
}

/// How many vectors of `dim` values one request asks for: as many as surely fit in
/// [`MAX_RESPONSE_BYTES`], at least 1, at most 256.
fn batch_size(dim: usize) -> usize {
    let per_vector = dim
        .saturating_mul(BYTES_PER_VALUE)
        .saturating_add(BYTES_PER_VECTOR);
    (MAX_RESPONSE_BYTES / per_vector).clamp(1, MAX_BATCH)
}

/// The transport's error as the memory service knows it: a bad URL or key means the
/// embedder cannot be set up; anything else is the endpoint's failure.
fn embed_error(error: HttpError) -> EmbedError {
    match error {
        HttpError::Config(detail) => EmbedError::Load(detail),
        other => EmbedError::Endpoint(other.to_string()),
    }
}

#[derive(Serialize)]
struct RequestBody<'a> {
    model: &'a str,
    input: &'a [&'a str],
}

/// The `count` vectors of an embeddings answer, in input order: `data[i].embedding`,
/// placed by `data[i].index` where given (else by position). Refused unless there is
/// exactly one per input, all non-empty, of one dimension (`dim` when given), every value
/// a finite `f32`.
fn parse_embeddings(
    bytes: &[u8],
    count: usize,
    dim: Option<usize>,
) -> Result<Vec<Vec<f32>>, EmbedError> {
    let bad = |what: String| EmbedError::Endpoint(format!("{what}: {:?}", excerpt(bytes)));
    let value: Value = serde_json::from_slice(bytes).map_err(|e| bad(format!("not JSON ({e})")))?;
    let Some(data) = value.get("data").and_then(Value::as_array) else {
        // Some servers answer 200 with an `error` object; say what it said.
        return Err(match value.get("error") {
            Some(error) => EmbedError::Endpoint(format!(
                "no data array: error {:?}",
                excerpt(error.to_string().as_bytes())
            )),
            None => bad("no data array".to_owned()),
        });
    };
    if data.len() != count {
        return Err(bad(format!("{} embeddings for {count} inputs", data.len())));
    }
    let mut slots: Vec<Option<Vec<f32>>> = vec![None; count];
    for (position, item) in data.iter().enumerate() {
        let slot = match item.get("index") {
            None | Some(Value::Null) => position,
            Some(index) => index
                .as_u64()
                .and_then(|i| usize::try_from(i).ok())
                .filter(|&i| i < count)
                .ok_or_else(|| {
                    bad(format!(
                        "data[{position}].index {index} is not an input of 0..{count}"
                    ))
                })?,
        };
        let vector = vector(item, position, dim).map_err(bad)?;
        let taken = &mut slots[slot];
        if taken.is_some() {
            return Err(bad(format!("two embeddings for input {slot}")));
        }
        *taken = Some(vector);
    }
    // `count` items in `count` distinct slots: every slot is filled.
    let vectors: Vec<Vec<f32>> = slots.into_iter().flatten().collect();
    if let Some(first) = vectors.first() {
        let want = dim.unwrap_or(first.len());
        if let Some(i) = vectors.iter().position(|v| v.len() != want) {
            return Err(bad(format!(
                "the embedding of input {i} has {} values, not {want}",
                vectors[i].len()
            )));
        }
    }
    Ok(vectors)
}

/// `data[position].embedding` as `f32`s, or what is wrong with it.
fn vector(item: &Value, position: usize, dim: Option<usize>) -> Result<Vec<f32>, String> {
    let Some(values) = item.get("embedding").and_then(Value::as_array) else {
        return Err(format!("data[{position}].embedding is not an array"));
    };
    if values.is_empty() {
        return Err(format!("data[{position}].embedding is empty"));
    }
    if let Some(dim) = dim.filter(|&d| d != values.len()) {
        return Err(format!(
            "data[{position}].embedding has {} values, not {dim}",
            values.len()
        ));
    }
    values
        .iter()
        .enumerate()
        .map(|(j, v)| {
            v.as_f64()
                // A finite f64 past f32's range becomes infinite here, and is refused.
                .map(|x| x as f32)
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("data[{position}].embedding[{j}] = {v} is not a finite f32"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn endpoint_error(r: Result<Vec<Vec<f32>>, EmbedError>) -> String {
        match r {
            Err(EmbedError::Endpoint(why)) => why,
            other => panic!("expected an endpoint error, got {other:?}"),
        }
    }

    #[test]
    fn vectors_come_in_input_order() {
        let answer = br#"{"object":"list","data":[
            {"object":"embedding","index":2,"embedding":[3.0,3.5]},
            {"object":"embedding","index":0,"embedding":[1.0,1.5]},
            {"object":"embedding","index":1,"embedding":[2.0,-2.5]}],
            "model":"m","usage":{"prompt_tokens":3,"total_tokens":3}}"#;
        let v = parse_embeddings(answer, 3, None).unwrap();
        assert_eq!(v, vec![vec![1.0, 1.5], vec![2.0, -2.5], vec![3.0, 3.5]]);
        assert_eq!(parse_embeddings(answer, 3, Some(2)).unwrap(), v);
        // Without an index, the position is the order.
        let plain = br#"{"data":[{"embedding":[1]},{"embedding":[2e-3]}]}"#;
        assert_eq!(
            parse_embeddings(plain, 2, Some(1)).unwrap(),
            vec![vec![1.0], vec![0.002]]
        );
        assert_eq!(
            parse_embeddings(br#"{"data":[]}"#, 0, None).unwrap(),
            Vec::<Vec<f32>>::new()
        );
    }

    #[test]
    fn one_vector_per_input_exactly() {
        let two = br#"{"data":[{"embedding":[1]},{"embedding":[2]}]}"#;
        let why = endpoint_error(parse_embeddings(two, 3, None));
        assert!(why.starts_with("2 embeddings for 3 inputs: "), "{why}");
        assert!(why.contains(r#"{\"data\""#), "an excerpt: {why}");
        let twice = br#"{"data":[{"index":1,"embedding":[1]},{"index":1,"embedding":[2]}]}"#;
        let why = endpoint_error(parse_embeddings(twice, 2, None));
        assert!(why.contains("two embeddings for input 1"), "{why}");
        let past = br#"{"data":[{"index":0,"embedding":[1]},{"index":2,"embedding":[2]}]}"#;
        let why = endpoint_error(parse_embeddings(past, 2, None));
        assert!(
            why.contains("data[1].index 2 is not an input of 0..2"),
            "{why}"
        );
        let negative = br#"{"data":[{"index":-1,"embedding":[1]}]}"#;
        assert!(endpoint_error(parse_embeddings(negative, 1, None)).contains("index -1"));
    }

    #[test]
    fn one_dimension_of_finite_values() {
        let mixed = br#"{"data":[{"embedding":[1,2,3]},{"embedding":[1,2]}]}"#;
        let why = endpoint_error(parse_embeddings(mixed, 2, None));
        assert!(why.contains("input 1 has 2 values, not 3"), "{why}");
        let why = endpoint_error(parse_embeddings(mixed, 2, Some(3)));
        assert!(
            why.contains("data[1].embedding has 2 values, not 3"),
            "{why}"
        );
        let other = br#"{"data":[{"embedding":[1,2]}]}"#;
        let why = endpoint_error(parse_embeddings(other, 1, Some(384)));
        assert!(why.contains("has 2 values, not 384"), "{why}");
        for (body, what) in [
            (
                &br#"{"data":[{"embedding":[1,1e39]}]}"#[..],
                "embedding[1] = 1e+39",
            ),
            (br#"{"data":[{"embedding":[null]}]}"#, "embedding[0] = null"),
            (
                br#"{"data":[{"embedding":["NaN"]}]}"#,
                r#"embedding[0] = "NaN""#,
            ),
            (
                br#"{"data":[{"embedding":[]}]}"#,
                "data[0].embedding is empty",
            ),
            (br#"{"data":[{"embedding":"AAAA"}]}"#, "not an array"),
            (br#"{"data":[{"index":0}]}"#, "not an array"),
        ] {
            let why = endpoint_error(parse_embeddings(body, 1, None));
            assert!(why.contains(what), "{what}: {why}");
        }
    }

    #[test]
    fn not_an_embeddings_answer() {
        let why = endpoint_error(parse_embeddings(b"<html>It works!</html>", 1, None));
        assert!(why.starts_with("not JSON"), "{why}");
        assert!(why.contains("<html>It works!</html>"), "{why}");
        // JSON cannot spell NaN, nor a number past f64.
        assert!(endpoint_error(parse_embeddings(
            br#"{"data":[{"embedding":[NaN]}]}"#,
            1,
            None
        ))
        .starts_with("not JSON"));
        assert!(endpoint_error(parse_embeddings(
            br#"{"data":[{"embedding":[1e400]}]}"#,
            1,
            None
        ))
        .starts_with("not JSON"));
        let why = endpoint_error(parse_embeddings(
            br#"{"error":{"message":"model \"nope\" not found"}}"#,
            1,
            None,
        ));
        assert!(why.contains("no data array: error"), "{why}");
        assert!(why.contains("not found"), "{why}");
        let why = endpoint_error(parse_embeddings(br#"[1,2]"#, 1, None));
        assert!(why.starts_with("no data array: "), "{why}");
        // A long body is quoted, not copied.
        let long = format!(r#"{{"data":[{{"embedding":[{}]}}]}}"#, "1,".repeat(5000));
        let why = endpoint_error(parse_embeddings(long.as_bytes(), 1, None));
        assert!(why.len() < 600, "{} bytes", why.len());
    }

    #[test]
    fn a_batch_fits_in_the_cap() {
        assert_eq!(batch_size(0), MAX_BATCH);
        assert_eq!(batch_size(384), 112);
        assert_eq!(batch_size(3072), 14);
        assert_eq!(batch_size(1 << 20), 1);
        assert_eq!(batch_size(usize::MAX), 1);
        for dim in [384, 768, 1536, 3072] {
            assert!(
                batch_size(dim) * (dim * BYTES_PER_VALUE + BYTES_PER_VECTOR) <= MAX_RESPONSE_BYTES
            );
        }
    }

    #[test]
    fn the_request_has_the_api_shape() {
        let body = serde_json::to_value(RequestBody {
            model: "nomic-embed-text",
            input: &["a scene", "another"],
        })
        .unwrap();
        assert_eq!(
            body,
            serde_json::json!({"model": "nomic-embed-text", "input": ["a scene", "another"]})
        );
    }

    #[test]
    fn config_defaults_and_a_hidden_key() {
        let config = OpenAiEmbedConfig {
            api_key: Some("sk-secret".to_owned()),
            ..OpenAiEmbedConfig::new("http://localhost:11434/v1", "m")
        };
        assert_eq!(config.timeout, Duration::from_secs(10));
        assert_eq!(config.retries, 1);
        assert_eq!(config.worst_case(), Duration::from_millis(20_500));
        assert!(!format!("{config:?}").contains("sk-secret"));
    }

    #[test]
    fn a_bad_url_or_key_cannot_load_and_sends_nothing() {
        for config in [
            OpenAiEmbedConfig::new("not a url", "m"),
            OpenAiEmbedConfig::new("ftp://localhost/v1", "m"),
            OpenAiEmbedConfig {
                api_key: Some("line\nbreak".to_owned()),
                ..OpenAiEmbedConfig::new("http://127.0.0.1:1/v1", "m")
            },
        ] {
            let r = OpenAiEmbedder::connect(config);
            assert!(matches!(r, Err(EmbedError::Load(_))), "{r:?}");
        }
    }

    #[test]
    fn the_embedder_can_move_to_a_worker_thread() {
        fn send<T: Send>() {}
        send::<OpenAiEmbedder>();
    }
}
