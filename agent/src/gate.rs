//! The V2V gate: a beacon reaches this CAV only if the radio channel delivered it. The
//! bridge plays the channel and tells each CAV, in its perception, whose beacon of which
//! step it receives (its roster); every other beacon that arrives over Zenoh — one the
//! channel dropped, one of an earlier round, one of another episode — is discarded
//! here, before the peer table or anything else sees it, and counted.
//!
//! Beacons can overtake the perception that admits them (another agent got its
//! perception sooner), and with a channel delay they arrive steps before their round is
//! delivered: those wait here, boundedly.

use convoy_proto::{Beacon, VehicleId};

/// Most beacons held for a round not yet delivered (a sender far ahead, a delay).
const MAX_HELD: usize = 4096;

/// The delivered round: its episode, the step its beacons were sent at, its roster.
#[derive(Debug, Clone)]
struct Round {
    episode: u32,
    sent: u64,
    roster: Vec<VehicleId>,
}

/// Beacons between Zenoh and the peer table.
#[derive(Debug, Clone, Default)]
pub struct Gate {
    round: Option<Round>,
    held: Vec<Beacon>,
    discarded: u64,
}

impl Gate {
    pub fn new() -> Self {
        Self::default()
    }

    /// Beacons discarded so far: on no roster, or too old for any.
    pub fn discarded(&self) -> u64 {
        self.discarded
    }

    /// A beacon that just arrived: `Some` if the delivered round admits it, `None` if
    /// it is held for a later round or discarded.
    pub fn offer(&mut self, b: Beacon) -> Option<Beacon> {
        match &self.round {
            Some(r) if (b.episode, b.step) == (r.episode, r.sent) => {
                if r.roster.contains(&b.id) {
                    return Some(b);
                }
                self.discarded += 1;
            }
            Some(r) if (b.episode, b.step) < (r.episode, r.sent) => self.discarded += 1,
            _ => {
                if self.held.len() >= MAX_HELD {
                    self.held.remove(0);
                    self.discarded += 1;
                }
                self.held.push(b);
            }
        }
        None
    }

    /// The round a perception delivers: `roster`'s beacons of step `sent` in episode
    /// `episode`. Returns the held beacons it admits; discards every held beacon of
    /// this round or an earlier one that it does not.
    pub fn deliver(&mut self, episode: u32, sent: u64, roster: &[VehicleId]) -> Vec<Beacon> {
        let key = (episode, sent);
        let mut admitted = Vec::new();
        let mut kept = Vec::with_capacity(self.held.len());
        for b in self.held.drain(..) {
            let at = (b.episode, b.step);
            if at == key && roster.contains(&b.id) {
                admitted.push(b);
            } else if at <= key {
                self.discarded += 1;
            } else {
                kept.push(b);
            }
        }
        self.held = kept;
        self.round = Some(Round {
            episode,
            sent,
            roster: roster.to_vec(),
        });
        admitted
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::TaskKind;

    fn beacon(n: u32, step: u64) -> Beacon {
        Beacon {
            episode: 0,
            step,
            id: VehicleId::cav(n),
            x: 0.0,
            y: 0.0,
            speed: 25.0,
            lane: 0,
            target_lane: 0,
            target_speed: 25.0,
            task: TaskKind::Avoid,
            linked: false,
        }
    }

    fn ids(v: &[Beacon]) -> Vec<u32> {
        v.iter()
            .map(|b| b.id.as_str()[3..].parse().unwrap_or(0))
            .collect()
    }

    #[test]
    fn only_the_rosters_beacons_pass_and_the_others_are_counted() {
        let mut g = Gate::new();
        // veh2 and veh3 overtake our perception of step 4; veh3 was dropped.
        assert!(g.offer(beacon(2, 4)).is_none());
        assert!(g.offer(beacon(3, 4)).is_none());
        let admitted = g.deliver(0, 4, &[VehicleId::cav(2), VehicleId::cav(5)]);
        assert_eq!(ids(&admitted), [2]);
        assert_eq!(g.discarded(), 1);
        // veh5 comes late but is on the roster; veh6 is not; an old one is discarded.
        assert_eq!(g.offer(beacon(5, 4)).map(|b| b.step), Some(4));
        assert!(g.offer(beacon(6, 4)).is_none());
        assert!(g.offer(beacon(2, 3)).is_none());
        assert_eq!(g.discarded(), 3);
    }

    #[test]
    fn a_delayed_round_waits_for_its_roster() {
        let mut g = Gate::new();
        g.deliver(0, 0, &[VehicleId::cav(2)]);
        // Sent at step 4, delivered (delay 2) at step 6.
        assert!(g.offer(beacon(2, 4)).is_none());
        assert!(g.offer(beacon(3, 4)).is_none());
        assert_eq!(ids(&g.deliver(0, 4, &[VehicleId::cav(3)])), [3]);
        assert_eq!(g.discarded(), 1);
    }

    #[test]
    fn a_new_episode_is_held_and_an_old_one_dropped() {
        let mut g = Gate::new();
        g.deliver(1, 40, &[]);
        let mut old = beacon(2, 400);
        old.episode = 0;
        assert!(g.offer(old).is_none());
        assert_eq!(g.discarded(), 1);
        let mut next = beacon(2, 0);
        next.episode = 2;
        assert!(g.offer(next).is_none());
        assert_eq!(ids(&g.deliver(2, 0, &[VehicleId::cav(2)])), [2]);
    }
}
