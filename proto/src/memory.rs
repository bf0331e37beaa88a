//! The shared memory's records (SPEC §6): an experience, where it came from, and how
//! its episode ended. They cross the wire between agents, the coordinator and the
//! memory service, and are what the store keeps.

use crate::ids::VehicleId;
use crate::msg::{Action, TaskKind};
use serde::{Deserialize, Serialize};

/// How the episode of an experience ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Success,
    Collision,
    Timeout,
    Aborted,
}

/// The scene text a store's experiences are written in: a prompt shows an example's
/// human message beside the present scene, so a store holds one format, and every
/// retrieval and add names the one it means (the service refuses another).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneFormat {
    /// Our scene text and prompt (`convoy_prompt::scene`, `convoy_prompt::prompt`).
    #[default]
    Ours,
    /// The authors' scene content and prompt layout (`convoy_prompt::reference`), what
    /// `--profile reference` writes.
    Reference,
}

impl SceneFormat {
    pub const ALL: [SceneFormat; 2] = [SceneFormat::Ours, SceneFormat::Reference];

    /// The name a store's meta table and an export header record (versioned: a change
    /// of the text's layout is a new format).
    pub fn as_str(self) -> &'static str {
        match self {
            SceneFormat::Ours => "ours/2",
            SceneFormat::Reference => "reference/1",
        }
    }

    /// What a store or an export from before the format's key holds: our first scene
    /// text, which this build no longer writes (`ours/2` states the task's state).
    pub const UNKEYED: &'static str = "ours/1";

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.as_str() == s)
    }

    /// Every format's name, for messages: `ours/2 and reference/1`.
    pub fn names() -> String {
        let names: Vec<&str> = Self::ALL.iter().map(|f| f.as_str()).collect();
        names.join(" and ")
    }
}

impl std::fmt::Display for SceneFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The first line of a memory file, an export or a run's `writeback.jsonl`: what the
/// lines after it are (an import checks them against its store).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryFileHeader {
    pub convoy_memory: MemoryFileInfo,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryFileInfo {
    /// The schema of the store an export was made from; 0 in a write-back file.
    #[serde(default)]
    pub schema: u32,
    /// The embedder of the lines' embeddings; empty when they carry none (a write-back
    /// file: its lines are embedded on import).
    #[serde(default)]
    pub embedder: String,
    #[serde(default)]
    pub dim: u32,
    /// The scene format of the texts (absent in an export from before the key:
    /// [`SceneFormat::UNKEYED`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_format: Option<String>,
}

impl MemoryFileHeader {
    /// The header of a run's write-back file in `format`: no embeddings, no schema.
    pub fn writeback(format: SceneFormat) -> Self {
        Self {
            convoy_memory: MemoryFileInfo {
                schema: 0,
                embedder: String::new(),
                dim: 0,
                scene_format: Some(format.as_str().to_owned()),
            },
        }
    }
}

/// The exit status of `convoy-memory` when the store it was given is of another version
/// (a schema or a scene format this build does not read): `convoy run` moves its
/// default store aside then and seeds a new one.
pub const OTHER_VERSION_EXIT: u8 = 3;

/// Where an experience came from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    pub run: String,
    pub episode: u32,
    pub vehicle: VehicleId,
    pub step: u64,
    pub backend: String,
}

/// One past decision worth learning from: the few-shot pair it becomes (the human
/// message and the response) and what it is found by (the scene description and its
/// embedding).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Experience {
    pub task: TaskKind,
    /// The scene description text; an experience with the same one replaces it.
    pub description: String,
    /// The description's embedding (the store's embedder and dimension). Empty in a
    /// hand-written import line: the importer embeds the description.
    #[serde(default)]
    pub embedding: Vec<f32>,
    /// The human message of the decision.
    pub human: String,
    /// The model's (or rules') response.
    pub response: String,
    pub action: Action,
    pub outcome: Outcome,
    pub provenance: Provenance,
}

/// An experience as it is offered to the memory: everything but the embedding, which
/// the service computes with its own embedder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NewExperience {
    pub task: TaskKind,
    pub description: String,
    pub human: String,
    pub response: String,
    pub action: Action,
    pub outcome: Outcome,
    pub provenance: Provenance,
}

impl NewExperience {
    /// The experience with its embedding.
    pub fn with_embedding(self, embedding: Vec<f32>) -> Experience {
        Experience {
            task: self.task,
            description: self.description,
            embedding,
            human: self.human,
            response: self.response,
            action: self.action,
            outcome: self.outcome,
            provenance: self.provenance,
        }
    }
}

/// agent → memory (query on [`crate::keys::memory_retrieve`]): the `k` experiences of
/// `task`'s pool most similar to `description`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrieveRequest {
    /// The scene text `description` is written in: the store's, or the query is refused.
    pub format: SceneFormat,
    pub task: TaskKind,
    pub description: String,
    pub k: u32,
    /// The description's embedding, when the asker has one from the store's embedder:
    /// the service then searches with it and does not embed (benchmarks, tools).
    pub embedding: Option<Vec<f32>>,
    /// How long the asker waits, ms (0: no limit). A query still queued past it is
    /// refused unanswered, so that a backlog of abandoned queries never delays the
    /// next ones.
    pub wait_ms: u32,
}

impl RetrieveRequest {
    /// Most experiences one retrieval returns (a larger `k` is refused).
    pub const MAX_K: u32 = 32;
}

/// One retrieved experience, as a few-shot pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrievedExample {
    /// The experience's id in its pool.
    pub id: u64,
    /// Cosine similarity to the query's description.
    pub score: f32,
    pub human: String,
    pub response: String,
    pub action: Action,
}

/// memory → agent: the hits, best first, and what the search cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Retrieved {
    pub examples: Vec<RetrievedExample>,
    /// Time to embed the description, µs.
    pub embed_us: u64,
    /// Time to search the pool, µs.
    pub search_us: u64,
}

/// coordinator → memory (query on [`crate::keys::memory_add`]): experiences to add, in
/// one durable transaction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AddRequest {
    /// The scene text the experiences are written in: the store's, or the batch is
    /// refused.
    pub format: SceneFormat,
    pub experiences: Vec<NewExperience>,
}

/// memory → coordinator: the batch is on disk (those not rejected).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AddReply {
    /// New experiences.
    pub added: u32,
    /// Experiences that replaced one with the same description.
    pub replaced: u32,
    /// `(index in the request, why)` of each refused experience.
    pub rejected: Vec<(u32, String)>,
}

/// memory → anyone (query on [`crate::keys::memory_count`]): experiences per pool and
/// the store's embedder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryCounts {
    pub avoid: u64,
    pub join: u64,
    pub leave: u64,
    pub escort: u64,
    pub embedder: String,
    pub dim: u32,
    /// The scene text the store's experiences are written in.
    pub format: SceneFormat,
}

impl MemoryCounts {
    pub fn total(&self) -> u64 {
        self.avoid + self.join + self.leave + self.escort
    }
}

/// The memory's answer to any query: the reply, or why there is none.
pub type MemoryReply<T> = Result<T, String>;

/// How one decision used the memory.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryLookup {
    /// Zero-shot by configuration (`--few-shot 0`), or not a model decision.
    #[default]
    NotAsked,
    /// The memory answered with these experiences (possibly none, from an empty pool),
    /// shown in this order, and each one's cosine similarity to the scene.
    Hit {
        ids: Vec<u64>,
        #[serde(default)]
        similarity: Vec<f32>,
    },
    /// The memory was down, slow or failed: the decision went zero-shot.
    Miss { reason: String },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{decode, encode};

    #[test]
    fn memory_messages_round_trip_and_lookup_variants_are_pinned() {
        let r = RetrieveRequest {
            format: SceneFormat::Reference,
            task: TaskKind::Escort,
            description: "scene".into(),
            k: 3,
            embedding: Some(vec![0.5, -0.5]),
            wait_ms: 2000,
        };
        assert_eq!(decode::<RetrieveRequest>(&encode(&r)), Ok(r));
        let reply: MemoryReply<AddReply> = Ok(AddReply {
            added: 2,
            replaced: 1,
            rejected: vec![(3, "no pool".into())],
        });
        assert_eq!(decode::<MemoryReply<AddReply>>(&encode(&reply)), Ok(reply));
        let refused: MemoryReply<MemoryCounts> = Err("malformed query".into());
        assert_eq!(
            decode::<MemoryReply<MemoryCounts>>(&encode(&refused)),
            Ok(refused)
        );
        assert_eq!(encode(&MemoryLookup::NotAsked), vec![0x0e, 0x00]);
        assert_eq!(
            serde_json::to_string(&MemoryLookup::Miss {
                reason: "memory down".into()
            })
            .ok(),
            Some("{\"miss\":{\"reason\":\"memory down\"}}".to_owned())
        );
    }
}
