//! Which agents the bridge waits for at a step.
//!
//! An agent's liveliness token is the quick signal: it appears when the agent's session
//! does and goes when the session ends, so a killed agent is not waited for from the
//! moment its token goes. But a token can go while its agent lives on: a router that
//! loses its tokens (Zenoh's `Unknown token id` after a link comes back) takes every
//! agent's at once, and none comes back until the agents reconnect. So an answer counts
//! as well: an agent that answered one of the last [`Liveness::ANSWERED_WITHIN`] steps
//! is waited for with or without its token. A token that goes forgets the answers before
//! it (the agent that sent them may be dead); an answer after it, to a step no earlier
//! than the one the token went at, re-admits the agent (a dead agent's last command,
//! late, answers an earlier step).
//! Every CAV on the road is sent its perception, waited for or not, so that an agent
//! without a token can answer and be waited for again.
//!
//! A token that goes ends a *generation* of its vehicle's agent: a step waits only for
//! the generations it sent its perception to. An agent killed during a step's wait and
//! started again before the step ends has a token again, but the new process never got
//! that step's perception (it subscribed after it was sent): waiting for it would hold
//! the step to its deadline (2 minutes on a decision step).

use convoy_proto::VehicleId;
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone, Default)]
pub struct Liveness {
    tokens: BTreeSet<VehicleId>,
    /// The latest step each agent answered since its token last went.
    answered: BTreeMap<VehicleId, u64>,
    /// How many times each agent's token went.
    generation: BTreeMap<VehicleId, u64>,
    /// The step each agent's token last went at (this episode).
    gone_at: BTreeMap<VehicleId, u64>,
}

/// What a change did, for the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    None,
    /// The agent was waited for and is no longer.
    Gone,
    /// The agent was not waited for and is again, by an answer without its token.
    Back,
}

impl Liveness {
    /// How many steps after its last answer an agent without a token is waited for.
    pub const ANSWERED_WITHIN: u64 = 2;

    /// The agent's token appeared (`true`) or went (`false`).
    pub fn token(&mut self, id: &VehicleId, present: bool, step: u64) -> Change {
        let before = self.waited_for(id, step);
        if present {
            self.tokens.insert(id.clone());
        } else {
            self.tokens.remove(id);
            self.answered.remove(id);
            *self.generation.entry(id.clone()).or_default() += 1;
            self.gone_at.insert(id.clone(), step);
        }
        match (before, self.waited_for(id, step)) {
            (true, false) => Change::Gone,
            _ => Change::None,
        }
    }

    /// The agent answered `answered` (its command for that step came) while the bridge
    /// is at `step`.
    pub fn answered(&mut self, id: &VehicleId, answered: u64, step: u64) -> Change {
        if self.gone_at.get(id).is_some_and(|&g| answered < g) {
            return Change::None;
        }
        let before = self.waited_for(id, step);
        let latest = self.answered.entry(id.clone()).or_insert(answered);
        *latest = (*latest).max(answered);
        match (before, self.waited_for(id, step)) {
            (false, true) => Change::Back,
            _ => Change::None,
        }
    }

    /// Steps count from 0 again: the answers of the episode before are forgotten.
    pub fn new_episode(&mut self) {
        self.answered.clear();
        self.gone_at.clear();
    }

    /// The agent's generation: a step waits for the ones it sent perceptions to.
    pub fn generation(&self, id: &VehicleId) -> u64 {
        self.generation.get(id).copied().unwrap_or(0)
    }

    pub fn has_token(&self, id: &VehicleId) -> bool {
        self.tokens.contains(id)
    }

    /// Whether the bridge waits for the agent's command at `step`.
    pub fn waited_for(&self, id: &VehicleId, step: u64) -> bool {
        self.tokens.contains(id)
            || self
                .answered
                .get(id)
                .is_some_and(|&a| a.saturating_add(Self::ANSWERED_WITHIN) >= step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn veh(n: u32) -> VehicleId {
        format!("veh{n}").parse().unwrap()
    }

    #[test]
    fn an_agent_is_waited_for_from_its_token_to_its_token_going() {
        let mut l = Liveness::default();
        assert!(!l.waited_for(&veh(1), 0));
        assert_eq!(l.token(&veh(1), true, 0), Change::None);
        assert!(l.waited_for(&veh(1), 0) && l.has_token(&veh(1)));
        l.answered(&veh(1), 0, 0);
        l.answered(&veh(1), 1, 1);
        // A killed agent: its token goes, and its answers before do not keep it.
        assert_eq!(l.token(&veh(1), false, 2), Change::Gone);
        assert!(!l.waited_for(&veh(1), 2) && !l.has_token(&veh(1)));
        assert!(!l.waited_for(&veh(2), 2));
    }

    #[test]
    fn an_agent_killed_and_started_again_is_another_generation() {
        let mut l = Liveness::default();
        l.token(&veh(3), true, 0);
        let asked = l.generation(&veh(3));
        // Killed during step 410's wait, started again before it ends.
        l.token(&veh(3), false, 410);
        l.token(&veh(3), true, 410);
        assert!(l.waited_for(&veh(3), 410));
        assert_ne!(
            l.generation(&veh(3)),
            asked,
            "the new process never got perception(410)"
        );
        // Answers do not make a generation: the agent that lost its token lives on.
        let now = l.generation(&veh(3));
        l.token(&veh(3), false, 411);
        l.answered(&veh(3), 411, 411);
        assert_eq!(l.generation(&veh(3)), now + 1);
        assert_eq!(l.generation(&veh(4)), 0);
    }

    #[test]
    fn an_agent_whose_token_went_but_answers_is_waited_for_again_until_it_stops() {
        let mut l = Liveness::default();
        for n in 1..=8 {
            l.token(&veh(n), true, 0);
        }
        // The router loses every token at step 619; the agents live on.
        for n in 1..=8 {
            assert_eq!(l.token(&veh(n), false, 619), Change::Gone);
        }
        // Nobody was waited for at 619; their answers to it land during 620's wait.
        for n in 1..=8 {
            assert_eq!(l.answered(&veh(n), 619, 620), Change::Back);
            assert!(l.waited_for(&veh(n), 620));
        }
        // Answering every step keeps it waited for; a second answer changes nothing.
        assert_eq!(l.answered(&veh(1), 620, 620), Change::None);
        for step in 621..700 {
            l.answered(&veh(1), step, step);
            assert!(l.waited_for(&veh(1), step));
        }
        // It stops answering (killed without a token to lose): waited for two more steps.
        assert!(l.waited_for(&veh(1), 701));
        assert!(!l.waited_for(&veh(1), 702));
        // An old answer landing late does not move the latest back.
        l.answered(&veh(1), 650, 702);
        assert!(!l.waited_for(&veh(1), 702));
        // A dead agent's last command, late, answers a step before its token went.
        l.token(&veh(2), false, 703);
        assert_eq!(l.answered(&veh(2), 702, 703), Change::None);
        assert!(!l.waited_for(&veh(2), 703));
        assert_eq!(l.answered(&veh(2), 703, 704), Change::Back);
        // Its token comes back: waited for whatever it answered.
        l.token(&veh(1), true, 703);
        assert!(l.waited_for(&veh(1), 10_000));
        // The next episode starts at step 0: step 699's answer is not one of its own.
        assert!(l.waited_for(&veh(2), 0));
        l.new_episode();
        assert!(!l.waited_for(&veh(2), 0) && l.waited_for(&veh(1), 0));
    }
}
