//! The agent's backend, built from the reasoning flags (`convoy_config::ReasoningArgs`,
//! which `convoy run` parses too and hands on to every agent it starts).

use crate::policy::{Adversary, Backend, Rules};
use crate::reasoning::local::{LocalConfig, LocalModel};
use crate::reasoning::model::{ModelBackend, SkipPolicy};
use crate::reasoning::openai::{OpenAi, OpenAiConfig};
use crate::reasoning::prompt::Mission;
use crate::reasoning::replay::Replay;
use convoy_config::{FlagError, Llm, Profile, ReasoningArgs};
use convoy_proto::{SceneFormat, VehicleId};

pub use convoy_config::model::default_model_path;

/// The skipping policy the flags ask for under `profile`.
fn skip(args: &ReasoningArgs, profile: Profile) -> SkipPolicy {
    SkipPolicy {
        unchanged: args.skips_unchanged(profile),
        reask_after: args.reask_after,
    }
}

/// The endpoint settings of `--llm openai`.
pub fn openai_config(args: &ReasoningArgs) -> Result<OpenAiConfig, FlagError> {
    let s = args.openai()?;
    Ok(OpenAiConfig {
        api_key: OpenAiConfig::api_key_from_env(),
        temperature: s.temperature,
        max_tokens: s.max_tokens,
        timeout: s.timeout,
        retries: s.retries,
        ..OpenAiConfig::new(s.url, s.model)
    })
}

/// The backend of vehicle `id` under `profile`, its prompts in `scene_format`.
pub fn backend(
    args: &ReasoningArgs,
    profile: Profile,
    scene_format: SceneFormat,
    id: &VehicleId,
) -> Result<Box<dyn Backend>, CliError> {
    Ok(match args.llm {
        Llm::Rules => Box::new(Rules::new()),
        Llm::Adversary => Box::new(Adversary::new()),
        Llm::Replay => {
            let path = args.replay.as_ref().ok_or_else(|| {
                CliError::Flag(FlagError(
                    "--llm replay needs --replay FILE (a decisions.jsonl)".into(),
                ))
            })?;
            Box::new(Replay::load(path, id)?)
        }
        Llm::Openai => {
            let model = OpenAi::new(openai_config(args)?).map_err(CliError::Endpoint)?;
            Box::new(ModelBackend::new(
                "openai",
                model,
                Mission::avoid(8),
                skip(args, profile),
            ))
        }
        Llm::Local => {
            if args.llm_max_tokens == Some(0) {
                return Err(CliError::Flag(FlagError(
                    "--llm-max-tokens 0: the model could not answer".into(),
                )));
            }
            let cfg = LocalConfig {
                threads: args.llm_threads,
                mode: args.local_mode,
                max_tokens: args.llm_max_tokens.unwrap_or(96),
                ..LocalConfig::new(args.model_path())
            };
            let calibration = args.calibration(scene_format)?;
            let model = LocalModel::load(&cfg)?;
            let backend = ModelBackend::new("local", model, Mission::avoid(8), skip(args, profile));
            Box::new(match calibration {
                Some(c) => backend.with_calibration(c),
                None => backend,
            })
        }
    })
}

/// Why a backend cannot be built from the flags.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Flag(#[from] FlagError),
    #[error(transparent)]
    Local(#[from] crate::reasoning::local::LocalError),
    #[error(transparent)]
    Replay(#[from] crate::reasoning::replay::ReplayError),
    #[error("--llm openai: {0}")]
    Endpoint(crate::reasoning::model::ModelError),
}
