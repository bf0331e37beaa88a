//! Few-shot examples from the shared memory (SPEC §6): every model decision asks the
//! run's memory service for past successes near its scene. The memory is a help, never
//! a dependency: when it is down, slow or refuses, the decision goes zero-shot with the
//! reason recorded, and the next decision asks again, so the examples return as soon as
//! the service does.
//!
//! The prompt keeps its examples from one decision to the next while they stay near: the
//! service is asked for the `3k` nearest, and the `k` the prompt shows are the last
//! prompt's examples still among them (in the last prompt's order), then the nearest new
//! ones. A local model reads a prompt only from its first token that differs from the
//! last one (its KV cache), so an example that stays is not read again. In the default
//! episode (avoid, 20 vehicles, seed 1), the plain `k` nearest sorted by id gave the same
//! set to 12 of 55 consecutive decisions of a vehicle; kept this way, 45 of 65.

use crate::reasoning::model::ExampleSource;
use crate::reasoning::prompt::Example;
use convoy_memory_client::MemoryClient;
use convoy_proto::{RetrieveRequest, SceneFormat, TaskKind};

/// How many candidates per shown example the service is asked for.
pub const CANDIDATES_PER_EXAMPLE: u32 = 3;

/// An [`ExampleSource`] over a [`MemoryClient`].
#[derive(Debug)]
pub struct MemoryExamples {
    client: MemoryClient,
    k: u32,
    /// The scene text the prompts are written in: the service answers only from a
    /// store of the same.
    format: SceneFormat,
    /// The task and examples of the last prompt, in its order.
    last: Option<(TaskKind, Vec<Example>)>,
}

impl MemoryExamples {
    pub fn new(client: MemoryClient, k: u32, format: SceneFormat) -> Self {
        Self {
            client,
            k,
            format,
            last: None,
        }
    }
}

impl ExampleSource for MemoryExamples {
    fn examples(&mut self, task: TaskKind, description: &str) -> Result<Vec<Example>, String> {
        let wanted = self
            .k
            .saturating_mul(CANDIDATES_PER_EXAMPLE)
            .clamp(self.k, RetrieveRequest::MAX_K);
        let request = RetrieveRequest {
            format: self.format,
            task,
            description: description.to_owned(),
            k: wanted,
            embedding: None,
            wait_ms: 0,
        };
        let got = self.client.retrieve(&request).map_err(|e| e.reason())?;
        let candidates: Vec<Example> = got
            .examples
            .into_iter()
            .take(wanted as usize)
            .map(|e| Example {
                id: e.id,
                human: e.human,
                response: e.response,
            })
            .collect();
        let last = match &self.last {
            Some((t, last)) if *t == task => last.as_slice(),
            _ => &[],
        };
        let chosen = keep_stable(last, candidates, self.k as usize);
        self.last = Some((task, chosen.clone()));
        Ok(chosen)
    }
}

/// `k` of `candidates` (nearest first): those of `last` still among them, in `last`'s
/// order, then the nearest others.
pub fn keep_stable(last: &[Example], candidates: Vec<Example>, k: usize) -> Vec<Example> {
    let mut chosen: Vec<Example> = last
        .iter()
        .filter_map(|l| candidates.iter().find(|c| c.id == l.id).cloned())
        .take(k)
        .collect();
    for c in candidates {
        if chosen.len() >= k {
            break;
        }
        if !chosen.iter().any(|e| e.id == c.id) {
            chosen.push(c);
        }
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ex(id: u64) -> Example {
        Example {
            id,
            human: format!("scene {id}"),
            response: "#### 1".to_owned(),
        }
    }

    fn ids(e: &[Example]) -> Vec<u64> {
        e.iter().map(|e| e.id).collect()
    }

    #[test]
    fn the_first_prompt_shows_the_nearest() {
        let got = keep_stable(&[], [5, 2, 9, 1, 7, 3].map(ex).to_vec(), 3);
        assert_eq!(ids(&got), [5, 2, 9]);
    }

    #[test]
    fn examples_still_near_keep_their_place_and_a_gone_one_is_replaced_at_the_end() {
        let last = [4, 8, 6].map(ex);
        // 8 is now the nearest and 6 still a candidate, 4 is gone: 8 and 6 stay where
        // they were (the prompt's prefix up to them unchanged), 1 joins last.
        let got = keep_stable(&last, [8, 1, 6, 2, 3, 7].map(ex).to_vec(), 3);
        assert_eq!(ids(&got), [8, 6, 1]);
        // All three still near, in any rank: the same prompt prefix.
        let got = keep_stable(&last, [2, 6, 3, 8, 4, 1].map(ex).to_vec(), 3);
        assert_eq!(ids(&got), [4, 8, 6]);
    }

    #[test]
    fn fewer_candidates_than_k_show_what_there_is() {
        let got = keep_stable(&[ex(3)], [7, 3].map(ex).to_vec(), 3);
        assert_eq!(ids(&got), [3, 7]);
        assert!(keep_stable(&[ex(3)], Vec::new(), 3).is_empty());
    }
}
