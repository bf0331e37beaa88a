//! The reasoning flags: how a CAV decides. `convoy-agent` builds its backend from them;
//! `convoy run` and the compose fleet parse the same flags, check them once, and hand
//! them on to every agent ([`ReasoningArgs::to_args`]).

use crate::model::default_model_path;
use clap::ValueEnum;
use convoy_proto::RetrieveRequest;
use std::path::PathBuf;
use std::time::Duration;

/// Decision backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Llm {
    /// SmolLM2-135M-Instruct in-process (llama.cpp), no server.
    Local,
    /// Any OpenAI-compatible chat-completions endpoint (`--llm-url`, `--llm-model`).
    Openai,
    /// The avoid task's driving intentions applied as rules: instant, deterministic.
    Rules,
    /// Decisions read from a decision log (`--replay FILE`).
    Replay,
    /// The action most likely to cause a collision, at every decision: for tests and
    /// studies of the shield (`--shield off` lets it crash).
    Adversary,
}

impl Llm {
    /// A plain backend: no model, no memory, instant (run in parallel by `convoy eval`).
    pub fn is_plain(self) -> bool {
        matches!(self, Llm::Rules | Llm::Adversary)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Llm::Local => "local",
            Llm::Openai => "openai",
            Llm::Rules => "rules",
            Llm::Replay => "replay",
            Llm::Adversary => "adversary",
        }
    }
}

/// An on/off flag value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

impl Switch {
    pub fn of(on: bool) -> Self {
        if on {
            Switch::On
        } else {
            Switch::Off
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Switch::On => "on",
            Switch::Off => "off",
        }
    }
}

/// How the graph term G combines the weighted errors of the used neighbour slots
/// (REFERENCE, "Where the paper and the code differ").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum GraphTerm {
    /// The mean over the used slots, as the authors' code does (the paper's numbers).
    #[default]
    Mean,
    /// The plain sum, as the paper writes it: a CAV with more neighbours is pulled
    /// harder, so formations with several adjacent-lane links settle sooner.
    Sum,
    /// Not in the paper: the weighted mean error ē = Σ w·e / Σ w (in metres), driven at
    /// G = sign(ē)·min(k·Σw·|ē|, √(2·a·|ē|)) (the planner's `shaped_gain` and
    /// `shaped_brake`). Far from the formation the speed offset is one the CAV can still
    /// take back before the error closes, so the rate-limited G does not overshoot; near
    /// it the gain is k times the sum's. Formations settle in a third of the steps.
    Shaped,
}

impl GraphTerm {
    pub fn as_str(self) -> &'static str {
        match self {
            GraphTerm::Mean => "mean",
            GraphTerm::Sum => "sum",
            GraphTerm::Shaped => "shaped",
        }
    }
}

/// How the local model answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum LocalMode {
    /// Score the five action ids in one forward pass.
    #[default]
    Score,
    /// Score the five action names after `####` (each name's tokens, summed).
    Names,
    /// Generate a reasoning text and `#### <id>`.
    Generate,
}

impl LocalMode {
    pub fn as_str(self) -> &'static str {
        match self {
            LocalMode::Score => "score",
            LocalMode::Names => "names",
            LocalMode::Generate => "generate",
        }
    }
}

/// How decision records carry the prompt (`--log-prompts`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum PromptLogging {
    /// The messages as sent.
    #[default]
    Full,
    /// Their sha256 only.
    Hash,
}

impl PromptLogging {
    pub fn as_str(self) -> &'static str {
        match self {
            PromptLogging::Full => "full",
            PromptLogging::Hash => "hash",
        }
    }
}

/// How an agent asks the shared memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemorySettings {
    /// Examples per decision (k).
    pub few_shot: u32,
    /// Longest wait for the memory's answer; past it the decision goes zero-shot.
    pub timeout: Duration,
}

/// The checked settings of `--llm openai`.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenAiSettings {
    pub url: String,
    pub model: String,
    pub temperature: f32,
    pub max_tokens: u32,
    pub timeout: Duration,
    pub retries: u32,
}

/// Wait before an OpenAI-compatible client's first retry, doubled for each next one.
pub const OPENAI_BACKOFF: Duration = Duration::from_millis(500);

impl OpenAiSettings {
    /// The worst-case duration of one request with its retries (see
    /// `convoy_node::retry::worst_case`).
    pub fn worst_case(&self) -> Duration {
        convoy_node::retry::worst_case(self.timeout, self.retries, OPENAI_BACKOFF)
    }
}

/// A flag value that cannot work.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FlagError(pub String);

/// Everything about how a CAV decides.
#[derive(Debug, Clone, clap::Args)]
pub struct ReasoningArgs {
    /// Decision backend.
    #[arg(long, value_enum, default_value = "local")]
    pub llm: Llm,
    /// The local model file (default: $CONVOY_CACHE/models/SmolLM2-135M-Instruct.Q4_1.gguf,
    /// $CONVOY_CACHE defaulting to ~/.cache/convoy; scripts/setup fetches it there).
    #[arg(long, env = "CONVOY_LOCAL_MODEL")]
    pub model: Option<PathBuf>,
    /// CPU threads of each agent's local model.
    #[arg(long, default_value_t = 1)]
    pub llm_threads: u32,
    /// How the local model answers.
    #[arg(long, value_enum, default_value = "score")]
    pub local_mode: LocalMode,
    /// A calibration of the local model's scores (`convoy calibrate`'s file): per task,
    /// a bias added to the five action scores before the best is taken. Score and names
    /// modes only.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Longest generated answer, tokens (local: 96 when unset; openai: 256).
    #[arg(long)]
    pub llm_max_tokens: Option<u32>,
    /// The API root of an OpenAI-compatible endpoint (`--llm openai`), e.g. Ollama's
    /// `http://localhost:11434/v1`. The key comes from CONVOY_LLM_API_KEY or
    /// OPENAI_API_KEY.
    #[arg(long)]
    pub llm_url: Option<String>,
    /// The model to ask at `--llm-url` (e.g. `llama3.3`).
    #[arg(long)]
    pub llm_model: Option<String>,
    /// Sampling temperature of `--llm openai`.
    #[arg(long, default_value_t = 0.0)]
    pub llm_temperature: f32,
    /// Deadline of one request to the endpoint, seconds. With the retries and one
    /// checker re-prompt, a decision's worst case stays under the decision deadline.
    #[arg(long, default_value_t = 20.0)]
    pub llm_timeout: f64,
    /// Further requests after a transport error, HTTP 429 or 5xx (not after a timeout).
    #[arg(long, default_value_t = 1)]
    pub llm_retries: u32,
    /// Do not ask the model again while the scene has not changed materially (the
    /// decision keeps the targets and is logged as `skipped`). Default: on for `local`
    /// (off under `--profile reference`: their code asks at every decision), off
    /// otherwise.
    #[arg(long, value_enum)]
    pub skip_unchanged: Option<Switch>,
    /// With --skip-unchanged, ask again anyway after this many steps (120 = 3 s: a
    /// vehicle closing at more than 3.4 m/s crosses a 10 m band of the scene's
    /// fingerprint sooner, and a crossed band asks at once).
    #[arg(long, default_value_t = 120)]
    pub reask_after: u64,
    /// The decision log to replay (`--llm replay`).
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// Whether decision logs keep whole prompts or their sha256.
    #[arg(long, value_enum, default_value = "full")]
    pub log_prompts: PromptLogging,
    /// Few-shot examples per model decision, retrieved from the shared memory (the
    /// paper's k = 3); 0 decides zero-shot and does not use the memory.
    #[arg(long, default_value_t = 3)]
    pub few_shot: u32,
    /// Longest wait for the memory's examples, seconds; past it, or with the memory
    /// down, the decision goes zero-shot (counted as a memory miss). Default: 30 in
    /// lockstep, where the step waits for every decision anyway, so that a loaded
    /// machine's slow retrievals do not change the episode; 2 under `--realtime`, where
    /// a decision that waits lands late.
    #[arg(long)]
    pub memory_timeout: Option<f64>,
}

/// `--memory-timeout`'s default in lockstep, seconds: long enough for eight agents'
/// first queries at once on a loaded 2-core machine (seen past 2 s beside a CI build).
pub const LOCKSTEP_MEMORY_TIMEOUT: f64 = 30.0;
/// `--memory-timeout`'s default under `--realtime`, seconds.
pub const REALTIME_MEMORY_TIMEOUT: f64 = 2.0;

impl ReasoningArgs {
    /// The flags again, for an agent's command line: the backend and the flags it
    /// uses, no others (an evaluation's flag line lists these, so a `rules` evaluation
    /// does not name the local model's settings).
    pub fn to_args(&self) -> Vec<String> {
        let mut a = vec!["--llm".to_owned(), self.llm.as_str().to_owned()];
        let mut flag = |name: &str, value: String| a.extend([name.to_owned(), value]);
        match self.llm {
            Llm::Rules | Llm::Adversary => {}
            Llm::Replay => {
                if let Some(r) = &self.replay {
                    flag("--replay", r.display().to_string());
                }
            }
            Llm::Local => {
                flag("--llm-threads", self.llm_threads.to_string());
                flag("--local-mode", self.local_mode.as_str().to_owned());
                if let Some(c) = &self.calibration {
                    flag("--calibration", c.display().to_string());
                }
                if let Some(m) = &self.model {
                    flag("--model", m.display().to_string());
                }
            }
            Llm::Openai => {
                flag("--llm-temperature", self.llm_temperature.to_string());
                flag("--llm-timeout", self.llm_timeout.to_string());
                flag("--llm-retries", self.llm_retries.to_string());
                if let Some(u) = &self.llm_url {
                    flag("--llm-url", u.clone());
                }
                if let Some(m) = &self.llm_model {
                    flag("--llm-model", m.clone());
                }
            }
        }
        if self.uses_model() {
            flag("--reask-after", self.reask_after.to_string());
            flag("--few-shot", self.few_shot.to_string());
            if let Some(t) = self.memory_timeout {
                flag("--memory-timeout", t.to_string());
            }
            flag("--log-prompts", self.log_prompts.as_str().to_owned());
            if let Some(n) = self.llm_max_tokens {
                flag("--llm-max-tokens", n.to_string());
            }
            if let Some(s) = self.skip_unchanged {
                flag("--skip-unchanged", s.as_str().to_owned());
            }
        }
        a
    }

    /// `--calibration`'s file, read and checked against the backend, the scoring mode
    /// and the prompts' scene format; `None` without the flag.
    pub fn calibration(
        &self,
        scene_format: convoy_proto::SceneFormat,
    ) -> Result<Option<crate::calibration::Calibration>, FlagError> {
        let Some(path) = &self.calibration else {
            return Ok(None);
        };
        let flag = |why: String| FlagError(format!("--calibration {}: {why}", path.display()));
        if self.llm != Llm::Local {
            return Err(flag(format!(
                "it calibrates the local model's scores, and --llm {} has none",
                self.llm.as_str()
            )));
        }
        if self.local_mode == LocalMode::Generate {
            return Err(flag(
                "--local-mode generate writes an answer and scores nothing: use score or names"
                    .into(),
            ));
        }
        let c =
            crate::calibration::Calibration::load(path).map_err(|e| FlagError(e.to_string()))?;
        c.check_use(
            crate::model::MODEL_NAME,
            self.local_mode.as_str(),
            scene_format.as_str(),
        )
        .map_err(flag)?;
        Ok(Some(c))
    }

    /// The local model's path: `--model`, else the setup's cache folder.
    pub fn model_path(&self) -> PathBuf {
        self.model.clone().unwrap_or_else(default_model_path)
    }

    /// Whether the backend asks a language model (and so can use few-shot examples).
    pub fn uses_model(&self) -> bool {
        matches!(self.llm, Llm::Local | Llm::Openai)
    }

    /// Whether the model is skipped while the scene has not changed materially: by
    /// default the local model under our profile only. The authors' code asks every
    /// deciding CAV at every decision step (`run.py:84-118`), so the reference profile
    /// does too unless `--skip-unchanged on` says otherwise.
    pub fn skips_unchanged(&self, profile: crate::Profile) -> bool {
        self.skip_unchanged.map_or(
            self.llm == Llm::Local && profile == crate::Profile::Default,
            |s| s == Switch::On,
        )
    }

    /// How agents ask the memory (`realtime`: whether the run is paced to the wall
    /// clock, which sets the default timeout): `None` with `--few-shot 0` or a backend
    /// that asks no model.
    pub fn memory(&self, realtime: bool) -> Result<Option<MemorySettings>, FlagError> {
        if self.few_shot == 0 || !self.uses_model() {
            return Ok(None);
        }
        if self.few_shot > RetrieveRequest::MAX_K {
            return Err(FlagError(format!(
                "--few-shot {}: at most {}",
                self.few_shot,
                RetrieveRequest::MAX_K
            )));
        }
        let secs = self.memory_timeout.unwrap_or(if realtime {
            REALTIME_MEMORY_TIMEOUT
        } else {
            LOCKSTEP_MEMORY_TIMEOUT
        });
        let timeout = positive(secs).ok_or_else(|| {
            FlagError(format!("--memory-timeout {secs}: not a positive duration"))
        })?;
        Ok(Some(MemorySettings {
            few_shot: self.few_shot,
            timeout,
        }))
    }

    /// The checked settings of `--llm openai`.
    pub fn openai(&self) -> Result<OpenAiSettings, FlagError> {
        let bad = |s: &str| FlagError(s.to_owned());
        let url = self
            .llm_url
            .clone()
            .ok_or_else(|| bad("--llm openai needs --llm-url (e.g. http://localhost:11434/v1)"))?;
        let model = self
            .llm_model
            .clone()
            .ok_or_else(|| bad("--llm openai needs --llm-model (e.g. llama3.3)"))?;
        let timeout = positive(self.llm_timeout).ok_or_else(|| {
            FlagError(format!(
                "--llm-timeout {}: not a positive duration",
                self.llm_timeout
            ))
        })?;
        if !(self.llm_temperature.is_finite() && (0.0..=2.0).contains(&self.llm_temperature)) {
            return Err(FlagError(format!(
                "--llm-temperature {}: must be in 0-2",
                self.llm_temperature
            )));
        }
        if self.llm_max_tokens == Some(0) {
            return Err(bad("--llm-max-tokens 0: the model could not answer"));
        }
        Ok(OpenAiSettings {
            url,
            model,
            temperature: self.llm_temperature,
            max_tokens: self.llm_max_tokens.unwrap_or(256),
            timeout,
            retries: self.llm_retries,
        })
    }
}

/// `secs` as a positive duration.
fn positive(secs: f64) -> Option<Duration> {
    Duration::try_from_secs_f64(secs)
        .ok()
        .filter(|d| !d.is_zero())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        r: ReasoningArgs,
    }

    fn parse(args: &[&str]) -> ReasoningArgs {
        Cli::parse_from(std::iter::once("x").chain(args.iter().copied())).r
    }

    #[test]
    fn the_flags_survive_the_round_trip_to_an_agent() {
        let r = parse(&[
            "--llm",
            "openai",
            "--llm-url",
            "http://h:1/v1",
            "--llm-model",
            "m",
            "--skip-unchanged",
            "on",
            "--log-prompts",
            "hash",
            "--llm-timeout",
            "7",
        ]);
        let again = parse(&r.to_args().iter().map(String::as_str).collect::<Vec<_>>());
        assert_eq!(again.to_args(), r.to_args());
        assert_eq!(again.llm, Llm::Openai);
        assert_eq!(again.log_prompts, PromptLogging::Hash);
        assert_eq!(again.llm_timeout, 7.0);
        assert!(again.skips_unchanged(crate::Profile::Reference));
        let local = parse(&[
            "--llm",
            "local",
            "--local-mode",
            "generate",
            "--few-shot",
            "0",
        ]);
        let again = parse(
            &local
                .to_args()
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        );
        assert_eq!(again.local_mode, LocalMode::Generate);
        assert_eq!(again.few_shot, 0);
        // The local model skips unchanged scenes under our profile only, unless told.
        use crate::Profile::{Default, Reference};
        assert!(again.skips_unchanged(Default) && !again.skips_unchanged(Reference));
        let told = parse(&["--llm", "local", "--skip-unchanged", "on"]);
        assert!(told.skips_unchanged(Reference));
        let off = parse(&["--llm", "local", "--skip-unchanged", "off"]);
        assert!(!off.skips_unchanged(Default));
        assert!(!parse(&["--llm", "openai"]).skips_unchanged(Default));
    }

    #[test]
    fn an_agent_gets_only_the_flags_its_backend_uses() {
        let flags = |args: &[&str]| -> Vec<String> {
            parse(args)
                .to_args()
                .into_iter()
                .filter(|a| a.starts_with("--"))
                .collect()
        };
        assert_eq!(flags(&["--llm", "rules", "--llm-threads", "2"]), ["--llm"]);
        assert_eq!(flags(&["--llm", "adversary", "--few-shot", "5"]), ["--llm"]);
        let local = flags(&["--llm", "local"]);
        assert!(local.iter().any(|f| f == "--llm-threads"), "{local:?}");
        assert!(!local.iter().any(|f| f == "--llm-timeout"), "{local:?}");
        let openai = flags(&["--llm", "openai", "--llm-url", "u", "--llm-model", "m"]);
        assert!(openai.iter().any(|f| f == "--llm-retries"), "{openai:?}");
        assert!(!openai.iter().any(|f| f == "--llm-threads"), "{openai:?}");
    }

    #[test]
    fn openai_settings_are_checked_and_bound_a_decision() {
        let e = parse(&["--llm", "openai"]).openai().unwrap_err();
        assert!(e.0.contains("--llm-url"), "{e}");
        let s = parse(&[
            "--llm",
            "openai",
            "--llm-url",
            "u",
            "--llm-model",
            "m",
            "--llm-timeout",
            "20",
        ])
        .openai()
        .unwrap();
        assert_eq!(s.worst_case(), Duration::from_millis(40_500));
        let hot = parse(&[
            "--llm",
            "openai",
            "--llm-url",
            "u",
            "--llm-model",
            "m",
            "--llm-temperature",
            "3",
        ]);
        assert!(hot.openai().is_err());
    }

    #[test]
    fn memory_is_asked_only_by_model_backends_with_examples() {
        assert_eq!(parse(&["--llm", "rules"]).memory(false), Ok(None));
        assert_eq!(parse(&["--few-shot", "0"]).memory(false), Ok(None));
        assert!(parse(&["--few-shot", "33"]).memory(false).is_err());
        assert!(parse(&["--memory-timeout", "0"]).memory(false).is_err());
        assert!(parse(&["--memory-timeout=-1"]).memory(true).is_err());
        let timeout = |args: &[&str], realtime| {
            parse(args)
                .memory(realtime)
                .map(|m| m.map(|m| (m.few_shot, m.timeout)))
        };
        // Lockstep waits for the memory; real time does not; the flag wins in both.
        assert_eq!(timeout(&[], false), Ok(Some((3, Duration::from_secs(30)))));
        assert_eq!(timeout(&[], true), Ok(Some((3, Duration::from_secs(2)))));
        let given = ["--memory-timeout", "0.5"];
        assert_eq!(
            timeout(&given, false),
            Ok(Some((3, Duration::from_millis(500))))
        );
        assert_eq!(
            timeout(&given, true),
            Ok(Some((3, Duration::from_millis(500))))
        );
        // An agent's command line names the timeout only when it was given, so that
        // each agent takes the default of its own mode.
        let named = |args: &[&str]| {
            parse(args)
                .to_args()
                .iter()
                .any(|a| a == "--memory-timeout")
        };
        assert!(!named(&[]));
        assert!(named(&given));
    }
}
