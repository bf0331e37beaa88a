//! `local`: SmolLM2-135M-Instruct inside the agent, through llama.cpp (`llama-cpp-2`),
//! on the CPU, no server (SPEC §5; docs/MODELS.md).
//!
//! The prompt is rendered in ChatML. The KV cache keeps the last prompt: a new prompt
//! is decoded only from the first token where it differs, so the system message (fixed
//! per task) is read once per process. Two modes:
//!
//! - [`LocalMode::Score`] (the default): the assistant turn is opened with `####` and the
//!   model's log-probabilities of the five action ids are read off one forward pass. No
//!   generation, no unparseable answer; the five scores are the model's own output and
//!   go to the decision log.
//! - [`LocalMode::Names`]: as `Score`, but what is scored after `####` is each action's
//!   name (`Turn-right`, `IDLE`, …): the sum of its tokens' log-probabilities, read off
//!   the prompt's cache and one small decode per name. The name carries the words the
//!   scene and the action list use (`right`, `left`), which a digit does not.
//! - [`LocalMode::Generate`]: greedy generation of a reasoning text and `#### <id>`, up
//!   to `max_tokens`.
//!
//! The model and the llama.cpp backend live for the whole process (they are leaked
//! once, so that the context may borrow them for `'static`).

use super::model::{ChatModel, Completion, ModelError};
use convoy_proto::{Action, ChatMessage, Role};
use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::token::LlamaToken;
use std::num::NonZeroU32;
use std::path::PathBuf;
use std::sync::OnceLock;

pub use convoy_config::model::{
    check_model_file, ModelFileError, MODEL_BYTES, MODEL_FILE, MODEL_NAME, MODEL_SHA256,
};
pub use convoy_config::reasoning::LocalMode;

/// The local backend's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalConfig {
    pub model_path: PathBuf,
    /// CPU threads for llama.cpp. Agents decide in parallel, one process each, so 1.
    pub threads: u32,
    pub mode: LocalMode,
    /// Longest generated answer (generate mode), tokens.
    pub max_tokens: u32,
    /// Context length, tokens: the longest prompt plus answer.
    pub n_ctx: u32,
}

impl LocalConfig {
    pub fn new(model_path: PathBuf) -> Self {
        Self {
            model_path,
            threads: 1,
            mode: LocalMode::Score,
            max_tokens: 96,
            n_ctx: 4096,
        }
    }
}

/// Why the local model cannot start.
#[derive(Debug, thiserror::Error)]
pub enum LocalError {
    #[error(transparent)]
    File(#[from] ModelFileError),
    #[error("llama.cpp cannot load {path}: {why}")]
    Load { path: PathBuf, why: String },
}

fn backend() -> Result<&'static LlamaBackend, String> {
    static BACKEND: OnceLock<Result<LlamaBackend, String>> = OnceLock::new();
    BACKEND
        .get_or_init(|| {
            let mut b = LlamaBackend::init().map_err(|e| e.to_string())?;
            b.void_logs();
            Ok(b)
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// SmolLM2 in-process.
pub struct LocalModel {
    model: &'static LlamaModel,
    ctx: LlamaContext<'static>,
    mode: LocalMode,
    max_tokens: u32,
    n_ctx: u32,
    /// The tokens whose keys and values are in the cache, in order.
    cached: Vec<LlamaToken>,
    /// `####` as the assistant's opening, and the one token each action id adds to it.
    answer_prefix: Vec<LlamaToken>,
    answer_tokens: Vec<LlamaToken>,
    /// The opening the five `#### <name>` share, and the tokens each name adds to it
    /// (names mode only).
    name_prefix: Vec<LlamaToken>,
    name_tokens: Vec<Vec<LlamaToken>>,
}

impl std::fmt::Debug for LocalModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalModel")
            .field("mode", &self.mode)
            .field("cached_tokens", &self.cached.len())
            .finish_non_exhaustive()
    }
}

impl LocalModel {
    /// Loads the model (checked for size and header first).
    pub fn load(cfg: &LocalConfig) -> Result<Self, LocalError> {
        check_model_file(&cfg.model_path, false)?;
        let load_err = |why: String| LocalError::Load {
            path: cfg.model_path.clone(),
            why,
        };
        let backend = backend().map_err(load_err)?;
        let model =
            LlamaModel::load_from_file(backend, &cfg.model_path, &LlamaModelParams::default())
                .map_err(|e| load_err(e.to_string()))?;
        let model: &'static LlamaModel = Box::leak(Box::new(model));
        let threads = i32::try_from(cfg.threads.max(1)).unwrap_or(1);
        let params = LlamaContextParams::default()
            .with_n_ctx(NonZeroU32::new(cfg.n_ctx.max(512)))
            .with_n_batch(512)
            .with_n_threads(threads)
            .with_n_threads_batch(threads);
        let ctx = model
            .new_context(backend, params)
            .map_err(|e| load_err(e.to_string()))?;
        let (answer_prefix, answer_tokens) = answer_tokens(model).map_err(load_err)?;
        let (name_prefix, name_tokens) = match cfg.mode {
            LocalMode::Names => name_tokens(model).map_err(load_err)?,
            LocalMode::Score | LocalMode::Generate => (Vec::new(), Vec::new()),
        };
        Ok(Self {
            model,
            ctx,
            mode: cfg.mode,
            max_tokens: cfg.max_tokens,
            n_ctx: cfg.n_ctx.max(512),
            cached: Vec::new(),
            answer_prefix,
            answer_tokens,
            name_prefix,
            name_tokens,
        })
    }

    /// The ChatML tokens of `messages`, ending with an open assistant turn. Message
    /// text is tokenized without special tokens, so no content can forge a turn.
    fn render(&self, messages: &[ChatMessage]) -> Vec<LlamaToken> {
        let vocab = self.model.vocab();
        let special = |s: &str| vocab.tokenize(s.as_bytes(), false, true);
        let plain = |s: &str| vocab.tokenize(s.as_bytes(), false, false);
        let start = special("<|im_start|>");
        let end = special("<|im_end|>");
        let mut t = Vec::new();
        for m in messages {
            t.extend_from_slice(&start);
            t.extend(plain(&format!("{}\n{}", m.role.as_str(), m.content)));
            t.extend_from_slice(&end);
            t.extend(plain("\n"));
        }
        t.extend_from_slice(&start);
        t.extend(plain(&format!("{}\n", Role::Assistant.as_str())));
        t
    }

    /// Brings the cache to `tokens` (decoding from the first difference) and returns the
    /// logits after the last token and how many leading tokens the cache already held.
    fn feed(&mut self, tokens: &[LlamaToken]) -> Result<(Vec<f32>, usize), ModelError> {
        if tokens.is_empty() {
            return Err(ModelError::Engine("empty prompt".into()));
        }
        if tokens.len() + self.max_tokens as usize + 8 > self.n_ctx as usize {
            return Err(ModelError::Engine(format!(
                "prompt of {} tokens does not fit the context of {}",
                tokens.len(),
                self.n_ctx
            )));
        }
        let mut common = self
            .cached
            .iter()
            .zip(tokens)
            .take_while(|(a, b)| a == b)
            .count();
        // At least the last token is decoded again, for its logits.
        common = common.min(tokens.len() - 1);
        let engine = |e: String| ModelError::Engine(e);
        self.ctx
            .clear_kv_cache_seq(Some(0), u32::try_from(common).ok(), None)
            .map_err(|e| engine(e.to_string()))?;
        self.cached.truncate(common);
        let rest = &tokens[common..];
        let mut batch = LlamaBatch::new(512, 1);
        for (chunk_no, chunk) in rest.chunks(512).enumerate() {
            batch.clear();
            let base = common + chunk_no * 512;
            for (i, tok) in chunk.iter().enumerate() {
                let pos = i32::try_from(base + i).map_err(|e| engine(e.to_string()))?;
                let last = base + i + 1 == tokens.len();
                batch
                    .add(*tok, pos, &[0], last)
                    .map_err(|e| engine(e.to_string()))?;
            }
            self.ctx
                .decode(&mut batch)
                .map_err(|e| engine(e.to_string()))?;
            self.cached.extend_from_slice(chunk);
        }
        let logits = self.ctx.get_logits_ith(batch.n_tokens() - 1).to_vec();
        Ok((logits, common))
    }

    fn score(&mut self, prompt: Vec<LlamaToken>) -> Result<Completion, ModelError> {
        let mut tokens = prompt;
        let prompt_tokens = tokens.len();
        tokens.extend_from_slice(&self.answer_prefix);
        let (logits, kept) = self.feed(&tokens)?;
        let scores = log_softmax_at(&logits, &self.answer_tokens);
        scored(scores, prompt_tokens, kept, "action id")
    }

    /// Each action name's log-probability after `####`: the first token's from the
    /// prompt's logits, the rest from one decode of the name past the cached prompt,
    /// which is then cut off the cache again.
    fn score_names(&mut self, prompt: Vec<LlamaToken>) -> Result<Completion, ModelError> {
        let mut tokens = prompt;
        let prompt_tokens = tokens.len();
        tokens.extend_from_slice(&self.name_prefix);
        let (logits, kept) = self.feed(&tokens)?;
        let engine = |e: String| ModelError::Engine(e);
        let base = self.cached.len();
        let mut scores = Vec::with_capacity(self.name_tokens.len());
        let mut batch = LlamaBatch::new(16, 1);
        for name in &self.name_tokens {
            let mut s = log_softmax_at(&logits, &name[..1])[0];
            if name.len() > 1 {
                batch.clear();
                for (i, tok) in name[..name.len() - 1].iter().enumerate() {
                    let pos = i32::try_from(base + i).map_err(|e| engine(e.to_string()))?;
                    batch
                        .add(*tok, pos, &[0], true)
                        .map_err(|e| engine(e.to_string()))?;
                }
                self.ctx
                    .decode(&mut batch)
                    .map_err(|e| engine(e.to_string()))?;
                for (i, next) in name[1..].iter().enumerate() {
                    let at = i32::try_from(i).map_err(|e| engine(e.to_string()))?;
                    s += log_softmax_at(self.ctx.get_logits_ith(at), &[*next])[0];
                }
                self.ctx
                    .clear_kv_cache_seq(Some(0), u32::try_from(base).ok(), None)
                    .map_err(|e| engine(e.to_string()))?;
            }
            scores.push(s);
        }
        scored(scores, prompt_tokens, kept, "action's name, by id")
    }

    fn generate(&mut self, prompt: Vec<LlamaToken>) -> Result<Completion, ModelError> {
        let prompt_tokens = prompt.len();
        let (mut logits, kept) = self.feed(&prompt)?;
        let vocab = self.model.vocab();
        let mut bytes = Vec::new();
        let mut produced = 0u32;
        let mut batch = LlamaBatch::new(1, 1);
        while produced < self.max_tokens {
            let next = argmax(&logits);
            produced += 1;
            if vocab.is_eog(next) {
                break;
            }
            bytes.extend(vocab.token_to_piece(next, false, None));
            let pos =
                i32::try_from(self.cached.len()).map_err(|e| ModelError::Engine(e.to_string()))?;
            batch.clear();
            batch
                .add(next, pos, &[0], true)
                .map_err(|e| ModelError::Engine(e.to_string()))?;
            self.ctx
                .decode(&mut batch)
                .map_err(|e| ModelError::Engine(e.to_string()))?;
            self.cached.push(next);
            logits = self.ctx.get_logits_ith(0).to_vec();
        }
        Ok(Completion {
            text: String::from_utf8_lossy(&bytes).into_owned(),
            prompt_tokens: u32::try_from(prompt_tokens).unwrap_or(u32::MAX),
            cached_tokens: u32::try_from(kept.min(prompt_tokens)).unwrap_or(u32::MAX),
            completion_tokens: produced,
            scores: Vec::new(),
        })
    }
}

impl ChatModel for LocalModel {
    fn model(&self) -> &str {
        MODEL_NAME
    }

    fn complete(&mut self, messages: &[ChatMessage]) -> Result<Completion, ModelError> {
        let prompt = self.render(messages);
        match self.mode {
            LocalMode::Score => self.score(prompt),
            LocalMode::Names => self.score_names(prompt),
            LocalMode::Generate => self.generate(prompt),
        }
    }
}

/// `####` and, for each action id, the one token that follows it in `#### <id>`.
fn answer_tokens(model: &LlamaModel) -> Result<(Vec<LlamaToken>, Vec<LlamaToken>), String> {
    let vocab = model.vocab();
    let each: Vec<Vec<LlamaToken>> = (0..5)
        .map(|id| vocab.tokenize(format!("#### {id}").as_bytes(), false, false))
        .collect();
    let first = &each[0];
    let common = (0..first.len())
        .take_while(|&i| each.iter().all(|t| t.get(i) == first.get(i)))
        .count();
    if each.iter().any(|t| t.len() != common + 1) {
        return Err("the tokenizer does not give each action id one token after `####`".into());
    }
    Ok((
        first[..common].to_vec(),
        each.iter().map(|t| t[common]).collect(),
    ))
}

/// The tokens that `#### <name>` has in common for the five action names, and the
/// tokens each name adds to them, by action id.
fn name_tokens(model: &LlamaModel) -> Result<(Vec<LlamaToken>, Vec<Vec<LlamaToken>>), String> {
    let vocab = model.vocab();
    let each: Vec<Vec<LlamaToken>> = Action::ALL
        .iter()
        .map(|a| vocab.tokenize(format!("#### {}", a.name()).as_bytes(), false, false))
        .collect();
    let first = &each[0];
    let common = (0..first.len())
        .take_while(|&i| each.iter().all(|t| t.get(i) == first.get(i)))
        .count();
    if common == 0
        || each
            .iter()
            .any(|t| t.len() == common || t.len() > common + 15)
    {
        return Err("the tokenizer gives the action names no common `####` opening".into());
    }
    Ok((
        first[..common].to_vec(),
        each.iter().map(|t| t[common..].to_vec()).collect(),
    ))
}

/// The completion of a scoring: the scores by action id, and a text that gives them
/// (`label` says what was scored) and names the best.
fn scored(
    scores: Vec<f32>,
    prompt_tokens: usize,
    kept: usize,
    label: &str,
) -> Result<Completion, ModelError> {
    if let Some(bad) = scores.iter().find(|s| !s.is_finite()) {
        return Err(ModelError::Engine(format!(
            "the model scored an action {bad}"
        )));
    }
    let best = scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(1, |(i, _)| i);
    let mut text = format!("Scores (log-probability of each {label}):");
    for (id, s) in scores.iter().enumerate() {
        text.push_str(&format!(" {id}: {s:.3}"));
        text.push(if id + 1 == scores.len() { '.' } else { ',' });
    }
    text.push_str(&format!("\n#### {best}"));
    Ok(Completion {
        text,
        prompt_tokens: u32::try_from(prompt_tokens).unwrap_or(u32::MAX),
        cached_tokens: u32::try_from(kept.min(prompt_tokens)).unwrap_or(u32::MAX),
        completion_tokens: 1,
        scores,
    })
}

fn argmax(logits: &[f32]) -> LlamaToken {
    let i = logits
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    LlamaToken(i32::try_from(i).unwrap_or(0))
}

/// Log-probabilities of `tokens` under the softmax of `logits`.
fn log_softmax_at(logits: &[f32], tokens: &[LlamaToken]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|l| (l - max).exp()).sum();
    let log_z = max + sum.ln();
    tokens
        .iter()
        .map(|t| {
            usize::try_from(t.0)
                .ok()
                .and_then(|i| logits.get(i))
                .map_or(f32::NEG_INFINITY, |l| l - log_z)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_softmax_picks_the_named_tokens() {
        let logits = [0.0f32, 1.0, 2.0, 3.0];
        let s = log_softmax_at(&logits, &[LlamaToken(3), LlamaToken(0), LlamaToken(9)]);
        let z = (0..4).map(|i| (i as f32).exp()).sum::<f32>().ln();
        assert!((s[0] - (3.0 - z)).abs() < 1e-6);
        assert!((s[1] - (0.0 - z)).abs() < 1e-6);
        assert_eq!(s[2], f32::NEG_INFINITY);
        assert_eq!(argmax(&logits), LlamaToken(3));
    }
}
