//! Few-shot examples from the shared memory (SPEC §6): every model decision asks the
//! run's memory service for past successes near its scene. The memory is a help, never
//! a dependency: when it is down, slow or refuses, the decision goes zero-shot with the
//! reason recorded, and the next decision asks again, so the examples return as soon as
//! the service does.
//!
//! The prompt keeps its examples from one decision to the next while they stay near: the
//! service is asked for the [`CANDIDATES`] nearest, and the `k` the prompt shows are the
//! last prompt's examples whose similarity to the present scene is within
//! [`KEEP_MARGIN`] of the `k`-th nearest candidate's (in the last prompt's order), then
//! the nearest new ones. A local model reads a prompt only from its first token that
//! differs from the last one (its KV cache), so an example that stays is not read again,
//! and one that goes makes every token after it be read again. In the default episode
//! (avoid, 20 vehicles, seed 1), the plain `k` nearest sorted by id gave the same set to
//! 12 of 55 consecutive decisions of a vehicle; kept while among the `3k` nearest, 45 of
//! 65, with the set flipping between two groups of near-equals (ARCHITECTURE.md, Shared
//! memory, has the margin's figures).

use crate::reasoning::model::ExampleSource;
use crate::reasoning::prompt::Example;
use convoy_memory_client::MemoryClient;
use convoy_proto::{RetrieveRequest, SceneFormat, TaskKind};

/// How many candidates the service is asked for (at least `k`).
pub const CANDIDATES: u32 = RetrieveRequest::MAX_K;

/// How much less similar (cosine) than the `k`-th nearest candidate a shown example may
/// be and still be shown again.
pub const KEEP_MARGIN: f32 = 0.02;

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
        let wanted = CANDIDATES.max(self.k);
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
                // A cosine, from another process: kept finite and within [-1, 1], so
                // that the decision log (JSON has no NaN) stays readable.
                similarity: if e.score.is_finite() {
                    e.score.clamp(-1.0, 1.0)
                } else {
                    -1.0
                },
                human: e.human,
                response: e.response,
            })
            .collect();
        let last = match &self.last {
            Some((t, last)) if *t == task => last.as_slice(),
            _ => &[],
        };
        let chosen = keep_stable(last, candidates, self.k as usize, KEEP_MARGIN);
        self.last = Some((task, chosen.clone()));
        Ok(chosen)
    }
}

/// `k` of `candidates` (nearest first): those of `last` still among them and at most
/// `margin` less similar than the `k`-th nearest (with their present similarity), in
/// `last`'s order, then the nearest others.
pub fn keep_stable(
    last: &[Example],
    candidates: Vec<Example>,
    k: usize,
    margin: f32,
) -> Vec<Example> {
    let bar = candidates
        .get(k.saturating_sub(1))
        .or(candidates.last())
        .map_or(f32::NEG_INFINITY, |c| c.similarity - margin);
    let mut chosen: Vec<Example> = last
        .iter()
        .filter_map(|l| {
            candidates
                .iter()
                .find(|c| c.id == l.id && c.similarity >= bar)
                .cloned()
        })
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

    /// Example `id` at similarity `0.9 - rank / 100` when ranked `rank` (0 nearest).
    fn ranked(ids: &[u64]) -> Vec<Example> {
        ids.iter()
            .enumerate()
            .map(|(rank, &id)| Example {
                id,
                similarity: 0.9 - rank as f32 / 100.0,
                human: format!("scene {id}"),
                response: "#### 1".to_owned(),
            })
            .collect()
    }

    fn ids(e: &[Example]) -> Vec<u64> {
        e.iter().map(|e| e.id).collect()
    }

    #[test]
    fn the_first_prompt_shows_the_nearest() {
        let got = keep_stable(&[], ranked(&[5, 2, 9, 1, 7, 3]), 3, 0.02);
        assert_eq!(ids(&got), [5, 2, 9]);
        assert_eq!(got[0].similarity, 0.9);
    }

    #[test]
    fn examples_still_near_keep_their_place_and_a_gone_one_is_replaced_at_the_end() {
        let last = ranked(&[4, 8, 6]);
        // 8 is now the nearest and 6 still near, 4 is gone: 8 and 6 stay where they
        // were (the prompt's prefix up to them unchanged), 1 joins last.
        let got = keep_stable(&last, ranked(&[8, 1, 6, 2, 3, 7]), 3, 0.02);
        assert_eq!(ids(&got), [8, 6, 1]);
        // All three within the margin of the third nearest (4, at 0.88): the same
        // prefix, with today's similarities.
        let got = keep_stable(&last, ranked(&[2, 6, 4, 8, 3, 1]), 3, 0.02);
        assert_eq!(ids(&got), [4, 8, 6]);
        assert!((got[0].similarity - 0.88).abs() < 1e-6, "{got:?}");
    }

    #[test]
    fn an_example_fallen_beyond_the_margin_is_replaced_even_if_still_a_candidate() {
        let last = ranked(&[4, 8, 6]);
        // 4 is sixth (0.85), more than 0.02 below the third nearest (0.88); 6 is fourth
        // (0.87), within it; 8 first.
        let got = keep_stable(&last, ranked(&[8, 1, 2, 6, 3, 4]), 3, 0.02);
        assert_eq!(ids(&got), [8, 6, 1]);
        // With no margin only the k nearest are shown.
        let got = keep_stable(&last, ranked(&[8, 1, 2, 6, 3, 4]), 3, 0.0);
        assert_eq!(ids(&got), [8, 1, 2]);
    }

    #[test]
    fn fewer_candidates_than_k_show_what_there_is() {
        let got = keep_stable(&ranked(&[3]), ranked(&[7, 3]), 3, 0.02);
        assert_eq!(ids(&got), [3, 7]);
        assert!(keep_stable(&ranked(&[3]), Vec::new(), 3, 0.02).is_empty());
    }
}
