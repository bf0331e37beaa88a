//! The agent's benchmarks, run by `convoy-agent bench-llm` (and `convoy bench llm`, which
//! hands on to it, so that the `convoy` command links no model).

pub mod llm;
