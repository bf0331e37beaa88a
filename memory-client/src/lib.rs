//! The shared memory's contracts for the processes that use it but do not hold it: the
//! agents (retrieve), the coordinator (add, count, waiting for the service). Needs only
//! `proto` and Zenoh, so that no vehicle links the store or the embedder.
//!
//! # Layout
//!
//! - [`client`]: [`MemoryClient`], one blocking, time-bounded Zenoh query per call.
//! - [`embedder`]: the embedder flags, handed on to `convoy-memory`.

pub mod client;
pub mod embedder;

pub use client::{ClientError, MemoryClient};
pub use embedder::{EmbedderArgs, EmbedderKind};

use convoy_proto::SceneFormat;

/// A `--scene-format` value: `ours` or `reference` (or the versioned names a store
/// records, `ours/2`, `reference/1`).
pub fn scene_format_arg(s: &str) -> Result<SceneFormat, String> {
    SceneFormat::parse(s)
        .or_else(|| {
            SceneFormat::ALL
                .into_iter()
                .find(|f| f.as_str().split('/').next() == Some(s))
        })
        .ok_or_else(|| format!("{s:?} is no scene format: ours or reference"))
}

/// The `--scene-format` value of `f`, as [`scene_format_arg`] reads it.
pub fn scene_format_flag(f: SceneFormat) -> &'static str {
    match f {
        SceneFormat::Ours => "ours",
        SceneFormat::Reference => "reference",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_formats_parse_by_flag_and_by_stored_name() {
        for f in SceneFormat::ALL {
            assert_eq!(scene_format_arg(scene_format_flag(f)), Ok(f));
            assert_eq!(scene_format_arg(f.as_str()), Ok(f));
        }
        assert!(scene_format_arg("theirs")
            .unwrap_err()
            .contains("ours or reference"));
        assert!(scene_format_arg("ours/3").is_err());
    }
}
