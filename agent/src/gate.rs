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

/// The steps a beacon may be of, at the perception of `step` in `episode`: from
/// `step − delay − every` (a round the channel still holds back) to `step + 1 + every`
/// (the next beacon of a peer that already has the next perception, sent with its
/// command), or the first beacon steps of the next episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub episode: u32,
    pub step: u64,
    pub delay: u64,
    pub every: u64,
}

impl Window {
    pub fn admits(&self, b: &Beacon) -> bool {
        if b.episode == self.episode {
            let oldest = self.step.saturating_sub(self.delay + self.every);
            b.step >= oldest && b.step <= self.step.saturating_add(self.every + 1)
        } else {
            Some(b.episode) == self.episode.checked_add(1) && b.step <= self.every + 1
        }
    }
}

/// Beacons between Zenoh and the peer table.
#[derive(Debug, Clone, Default)]
pub struct Gate {
    round: Option<Round>,
    held: Vec<Beacon>,
    discarded: u64,
    /// The protocol's window at the present perception (`None` before the first).
    window: Option<Window>,
    out_of_window: u64,
}

impl Gate {
    pub fn new() -> Self {
        Self::default()
    }

    /// Beacons discarded so far: on no roster, or too old for any.
    pub fn discarded(&self) -> u64 {
        self.discarded
    }

    /// Beacons ignored so far for a step outside the protocol's window.
    pub fn out_of_window(&self) -> u64 {
        self.out_of_window
    }

    /// The window of the perception being handled: beacons outside it are ignored, not
    /// held (a far-future one would otherwise sit in the hold, or push real ones out).
    pub fn set_window(&mut self, w: Window) {
        self.window = Some(w);
    }

    /// A beacon that just arrived: `Some` if the delivered round admits it, `None` if
    /// it is held for a later round or discarded.
    pub fn offer(&mut self, b: Beacon) -> Option<Beacon> {
        if self.window.is_some_and(|w| !w.admits(&b)) {
            self.out_of_window += 1;
            return None;
        }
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
            enclosed: false,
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

    #[test]
    fn beacons_outside_the_protocols_window_are_ignored_not_held() {
        let mut g = Gate::new();
        g.set_window(Window {
            episode: 0,
            step: 40,
            delay: 2,
            every: 4,
        });
        // In the window: a delayed round (34 = 40 − 2 − 4), the present one, the next
        // (up to 45: a peer a step ahead sends it with its command).
        for step in [34, 40, 44, 45] {
            assert!(g.offer(beacon(2, step)).is_none());
        }
        assert_eq!(g.out_of_window(), 0);
        // Too old, too far ahead, another episode, the next episode's later steps.
        let mut next_episode = beacon(2, 0);
        next_episode.episode = 1;
        let mut far_episode = beacon(2, 0);
        far_episode.episode = u32::MAX;
        let mut later_next = beacon(2, 8);
        later_next.episode = 1;
        for b in [
            beacon(2, 33),
            beacon(2, 46),
            beacon(2, u64::MAX),
            far_episode,
            later_next,
        ] {
            assert!(g.offer(b).is_none());
        }
        assert_eq!(g.out_of_window(), 5);
        assert!(g.offer(next_episode).is_none());
        assert_eq!(
            g.out_of_window(),
            5,
            "the next episode's first beacon is held"
        );
        // The held in-window beacon of step 44 is delivered with its round.
        assert_eq!(ids(&g.deliver(0, 44, &[VehicleId::cav(2)])), [2]);
    }
}
