//! Few-shot examples from the shared memory (SPEC §6): every model decision asks the
//! run's memory service for the `k` past successes nearest to its scene. The memory is
//! a help, never a dependency: when it is down, slow or refuses, the decision goes
//! zero-shot with the reason recorded, and the next decision asks again, so the
//! examples return as soon as the service does.
//!
//! The examples go into the prompt in the order of their ids, not of their similarity:
//! consecutive decisions of a vehicle often retrieve the same few experiences in a
//! different order, and a stable order lets a local model keep them in its KV cache
//! (in a measured `local` run, the same set came back for 51 % of consecutive model
//! decisions, the same order for only 30 %).

use crate::reasoning::model::ExampleSource;
use crate::reasoning::prompt::Example;
use convoy_memory_client::MemoryClient;
use convoy_proto::{RetrieveRequest, TaskKind};

/// An [`ExampleSource`] over a [`MemoryClient`].
#[derive(Debug)]
pub struct MemoryExamples {
    client: MemoryClient,
    k: u32,
}

impl MemoryExamples {
    pub fn new(client: MemoryClient, k: u32) -> Self {
        Self { client, k }
    }
}

impl ExampleSource for MemoryExamples {
    fn examples(&mut self, task: TaskKind, description: &str) -> Result<Vec<Example>, String> {
        let request = RetrieveRequest {
            task,
            description: description.to_owned(),
            k: self.k,
            embedding: None,
            wait_ms: 0,
        };
        let got = self.client.retrieve(&request).map_err(|e| e.reason())?;
        let mut examples: Vec<Example> = got
            .examples
            .into_iter()
            .take(self.k as usize)
            .map(|e| Example {
                id: e.id,
                human: e.human,
                response: e.response,
            })
            .collect();
        examples.sort_by_key(|e| e.id);
        Ok(examples)
    }
}
