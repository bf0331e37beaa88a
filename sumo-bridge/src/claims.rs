//! Which agent holds which CAV id. Identical agent replicas (the compose fleet's `agent`
//! service, scaled to N) do not know their id: each asks the bridge ([`proto::Claim`]),
//! which grants a free one. Agents started with `--id` hold theirs by their liveliness
//! token alone.
//!
//! An id is held while its agent's liveliness token exists, or, between the grant and
//! the token, for [`ClaimBook::GRACE`]; a grant whose token never came is free again.
//! After its token went, while its agent still answers (its commands reach the bridge,
//! [`ClaimBook::answered`]) for [`ClaimBook::ANSWER_HOLD`] after each answer: a router
//! that loses tokens must not hand a living agent's id to a spare replica (see
//! `liveness`).
//! A claimant that held an id before gets it back once its predecessor's token is gone
//! (a container restarted in place asks with the same name), and is told to wait while
//! that token still exists. Time is passed in.

use convoy_proto::{ClaimReply, Held, VehicleId};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
struct Holder {
    /// `None`: an agent started with `--id`, known by its token only.
    claimant: Option<String>,
    granted: Instant,
    alive: bool,
    /// Its token went (the grant's grace is over).
    token_gone: bool,
    /// Its last answer since its token last went.
    answered: Option<Instant>,
}

/// The claims of one run.
#[derive(Debug, Clone)]
pub struct ClaimBook {
    cavs: Vec<VehicleId>,
    held: BTreeMap<VehicleId, Holder>,
    /// The id each claimant was last granted.
    last: BTreeMap<String, VehicleId>,
}

impl ClaimBook {
    /// How long a grant holds its id before the agent's token appears.
    pub const GRACE: Duration = Duration::from_secs(15);

    /// How long an answer holds an id whose token went.
    pub const ANSWER_HOLD: Duration = Duration::from_secs(5);

    pub fn new(cavs: Vec<VehicleId>) -> Self {
        Self {
            cavs,
            held: BTreeMap::new(),
            last: BTreeMap::new(),
        }
    }

    fn is_held(&self, id: &VehicleId, now: Instant) -> bool {
        self.held.get(id).is_some_and(|h| {
            h.alive
                || h.answered
                    .is_some_and(|a| now.duration_since(a) < Self::ANSWER_HOLD)
                || (!h.token_gone && now.duration_since(h.granted) < Self::GRACE)
        })
    }

    /// Answers `claimant`'s claim at `now`.
    pub fn claim(&mut self, claimant: &str, now: Instant) -> ClaimReply {
        if let Some(id) = self.last.get(claimant).cloned() {
            match self.held.get(&id) {
                // Its own grant, asked again before its token appeared.
                Some(h) if !h.alive && h.claimant.as_deref() == Some(claimant) => {
                    return self.grant(id, claimant, now);
                }
                Some(h) if h.alive && h.claimant.as_deref() == Some(claimant) => {
                    return ClaimReply::Wait(format!(
                        "{id}, which {claimant} held, is still live: waiting for its predecessor to go"
                    ));
                }
                _ if !self.is_held(&id, now) => return self.grant(id, claimant, now),
                _ => {}
            }
        }
        match self.cavs.iter().find(|c| !self.is_held(c, now)).cloned() {
            Some(id) => self.grant(id, claimant, now),
            None => ClaimReply::NoneLeft {
                cavs: self.cavs.clone(),
            },
        }
    }

    fn grant(&mut self, id: VehicleId, claimant: &str, now: Instant) -> ClaimReply {
        self.held.insert(
            id.clone(),
            Holder {
                claimant: Some(claimant.to_owned()),
                granted: now,
                alive: false,
                token_gone: false,
                answered: None,
            },
        );
        self.last.insert(claimant.to_owned(), id.clone());
        ClaimReply::Granted(id)
    }

    /// `id`'s liveliness token appeared (`true`) or went away.
    pub fn alive(&mut self, id: &VehicleId, alive: bool, now: Instant) {
        if alive {
            self.held
                .entry(id.clone())
                .and_modify(|h| h.alive = true)
                .or_insert(Holder {
                    claimant: None,
                    granted: now,
                    alive: true,
                    token_gone: false,
                    answered: None,
                });
        } else if let Some(h) = self.held.get_mut(id) {
            // Its answers before do not hold it (the agent that sent them may be dead).
            h.alive = false;
            h.token_gone = true;
            h.answered = None;
        }
    }

    /// `id`'s agent answered at `now` (a command on its key reached the bridge).
    pub fn answered(&mut self, id: &VehicleId, now: Instant) {
        if !self.cavs.contains(id) {
            return;
        }
        self.held
            .entry(id.clone())
            .and_modify(|h| h.answered = Some(now))
            .or_insert(Holder {
                claimant: None,
                granted: now,
                alive: false,
                token_gone: true,
                answered: Some(now),
            });
    }

    /// The ids held by a claimant, in CAV order.
    pub fn held(&self, now: Instant) -> Vec<Held> {
        self.cavs
            .iter()
            .filter(|id| self.is_held(id, now))
            .filter_map(|id| {
                let h = self.held.get(id)?;
                Some(Held {
                    vehicle: id.clone(),
                    claimant: h.claimant.clone()?,
                    alive: h.alive,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn book() -> (ClaimBook, Instant) {
        (
            ClaimBook::new((1..=3).map(VehicleId::cav).collect()),
            Instant::now(),
        )
    }

    #[test]
    fn replicas_get_distinct_ids_until_none_is_left() {
        let (mut b, t) = book();
        let ids: Vec<ClaimReply> = ["a", "b", "c", "d"].iter().map(|c| b.claim(c, t)).collect();
        assert_eq!(ids[0], ClaimReply::Granted(VehicleId::cav(1)));
        assert_eq!(ids[1], ClaimReply::Granted(VehicleId::cav(2)));
        assert_eq!(ids[2], ClaimReply::Granted(VehicleId::cav(3)));
        assert!(matches!(&ids[3], ClaimReply::NoneLeft { cavs } if cavs.len() == 3));
        // Asking again before the token appears is the same grant.
        assert_eq!(b.claim("b", t), ClaimReply::Granted(VehicleId::cav(2)));
    }

    #[test]
    fn an_agent_started_with_its_id_holds_it() {
        let (mut b, t) = book();
        b.alive(&VehicleId::cav(1), true, t);
        assert_eq!(b.claim("a", t), ClaimReply::Granted(VehicleId::cav(2)));
        assert_eq!(b.held(t).len(), 1, "only claimants are listed");
    }

    #[test]
    fn a_grant_without_a_token_expires() {
        let (mut b, t) = book();
        for c in ["a", "b", "c"] {
            b.claim(c, t);
        }
        let later = t + ClaimBook::GRACE;
        assert_eq!(b.claim("d", later), ClaimReply::Granted(VehicleId::cav(1)));
    }

    #[test]
    fn a_restarted_replica_gets_its_id_back_once_its_predecessor_is_gone() {
        let (mut b, t) = book();
        for c in ["a", "b", "c"] {
            b.claim(c, t);
        }
        for i in 1..=3 {
            b.alive(&VehicleId::cav(i), true, t);
        }
        // b restarts while its old token still exists: wait.
        assert!(matches!(b.claim("b", t), ClaimReply::Wait(_)));
        // Someone else cannot take veh2 either.
        assert!(matches!(b.claim("e", t), ClaimReply::NoneLeft { .. }));
        b.alive(&VehicleId::cav(2), false, t);
        let later = t + Duration::from_secs(60);
        assert_eq!(b.claim("b", later), ClaimReply::Granted(VehicleId::cav(2)));
        assert_eq!(
            b.held(later)
                .iter()
                .map(|h| h.claimant.as_str())
                .collect::<Vec<_>>(),
            ["a", "b", "c"]
        );
    }

    #[test]
    fn a_holder_whose_token_went_keeps_its_id_while_it_answers() {
        let (mut b, t) = book();
        b.claim("a", t);
        b.alive(&VehicleId::cav(1), true, t);
        // The router loses a's token; a answers on.
        b.alive(&VehicleId::cav(1), false, t);
        b.answered(&VehicleId::cav(1), t);
        let soon = t + ClaimBook::ANSWER_HOLD / 2;
        b.answered(&VehicleId::cav(1), soon);
        let later = soon + ClaimBook::ANSWER_HOLD / 2;
        assert_eq!(b.claim("z", later), ClaimReply::Granted(VehicleId::cav(2)));
        assert_eq!(b.held(later)[0].claimant, "a");
        // It stops answering: its id is free once the hold is over.
        let gone = soon + ClaimBook::ANSWER_HOLD;
        assert_eq!(b.claim("y", gone), ClaimReply::Granted(VehicleId::cav(1)));
        // Answers before a token went do not hold the id after it.
        b.alive(&VehicleId::cav(1), true, gone);
        b.answered(&VehicleId::cav(1), gone);
        b.alive(&VehicleId::cav(1), false, gone);
        assert_eq!(b.claim("x", gone), ClaimReply::Granted(VehicleId::cav(1)));
        // An id nobody claimed, answered on without a token (an agent started with
        // --id), is held as well; an unknown id is ignored.
        b.answered(&VehicleId::cav(3), gone);
        b.answered(&VehicleId::cav(9), gone);
        assert!(matches!(b.claim("w", gone), ClaimReply::NoneLeft { .. }));
    }

    #[test]
    fn a_newcomer_takes_the_id_of_a_replica_that_did_not_come_back() {
        let (mut b, t) = book();
        b.claim("a", t);
        b.alive(&VehicleId::cav(1), true, t);
        b.alive(&VehicleId::cav(1), false, t);
        assert_eq!(b.claim("z", t), ClaimReply::Granted(VehicleId::cav(1)));
        // a comes back later: its id is taken and live, so it gets the next free one.
        b.alive(&VehicleId::cav(1), true, t);
        assert_eq!(b.claim("a", t), ClaimReply::Granted(VehicleId::cav(2)));
    }
}
