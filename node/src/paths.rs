//! Where convoy keeps what the setup fetched and what outlives a run.

use std::path::PathBuf;

/// The setup's cache folder: `$CONVOY_CACHE`, else `~/.cache/convoy`.
pub fn cache_dir() -> PathBuf {
    if let Some(c) = std::env::var_os("CONVOY_CACHE") {
        return PathBuf::from(c);
    }
    let home = std::env::var_os("HOME").map_or_else(|| PathBuf::from("."), PathBuf::from);
    home.join(".cache").join("convoy")
}

/// A model file or folder the setup fetches: `$CONVOY_CACHE/models/<name>`.
pub fn model_path(name: &str) -> PathBuf {
    cache_dir().join("models").join(name)
}

/// The default shared memory store of a scene format: `$CONVOY_CACHE/memory.redb` for
/// ours, `$CONVOY_CACHE/memory-reference.redb` for the reference's (one file each, so
/// that switching profiles never mixes them nor seeds again).
pub fn memory_store(format: convoy_proto::SceneFormat) -> PathBuf {
    cache_dir().join(match format {
        convoy_proto::SceneFormat::Ours => "memory.redb",
        convoy_proto::SceneFormat::Reference => "memory-reference.redb",
    })
}
