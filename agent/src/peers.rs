//! What this CAV knows of the other CAVs: the latest beacon of each that the radio
//! delivered, and the peer list of a step (exact for the last delivered round,
//! dead-reckoned in between, and for a peer that was not heard since, dead-reckoned as
//! stale until its beacon is too old: SPEC §3, step 3).

use convoy_proto::{Beacon, Lane, TaskKind, VehicleId};
use std::collections::BTreeMap;

/// Another CAV as this CAV sees it at a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Peer {
    pub id: VehicleId,
    /// Front bumper, m along the road (dead-reckoned between beacon steps).
    pub x: f64,
    /// Lateral position, m.
    pub y: f64,
    /// Speed SUMO reported for it, m/s.
    pub speed: f64,
    pub lane: Lane,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub task: TaskKind,
    /// It has both a same-lane front and a same-lane back neighbour.
    pub enclosed: bool,
    /// Not heard in the last delivered beacon round: dead-reckoned from an older beacon.
    pub stale: bool,
    /// Where its beacon of the step before said it was (x, lane), when that beacon was
    /// heard: the reference's neighbour search sees a CAV later in the convoy's order
    /// there ([`crate::params::Switches::stale_later_ids`]).
    pub before: Option<(f64, Lane)>,
}

impl Peer {
    /// The peer as its beacon describes it, `ahead_s` seconds later (x moved by speed).
    pub fn from_beacon(b: &Beacon, ahead_s: f64) -> Self {
        Self {
            id: b.id.clone(),
            x: b.x + b.speed * ahead_s,
            y: b.y,
            speed: b.speed,
            lane: b.lane,
            target_lane: b.target_lane,
            target_speed: b.target_speed,
            task: b.task,
            enclosed: b.enclosed,
            before: None,
            stale: false,
        }
    }

    /// Whether it is changing lanes (its target lane is not its lane).
    pub fn changing_lanes(&self) -> bool {
        self.target_lane != self.lane
    }
}

/// The latest beacon of every other CAV, for one episode.
#[derive(Debug, Clone, Default)]
pub struct PeerTable {
    latest: BTreeMap<VehicleId, Beacon>,
    /// The beacon each latest one replaced.
    previous: BTreeMap<VehicleId, Beacon>,
    /// The episode the stored beacons belong to.
    episode: Option<u32>,
}

impl PeerTable {
    pub fn new() -> Self {
        Self::default()
    }

    /// Keeps `b` if it is the newest heard from its sender. A beacon of a later episode
    /// than the stored ones starts the table afresh; one of an earlier episode, or older
    /// than the stored one, is ignored. Returns whether it was kept.
    pub fn on_beacon(&mut self, b: &Beacon) -> bool {
        match self.episode {
            Some(e) if b.episode < e => return false,
            Some(e) if b.episode > e => {
                self.latest.clear();
                self.previous.clear();
            }
            _ => {}
        }
        self.episode = Some(b.episode);
        if let Some(old) = self.latest.get(&b.id) {
            if old.step > b.step {
                return false;
            }
        }
        if let Some(old) = self.latest.insert(b.id.clone(), b.clone()) {
            if old.step < b.step {
                self.previous.insert(b.id.clone(), old);
            }
        }
        true
    }

    /// Drops a CAV whose liveliness token is gone.
    pub fn forget(&mut self, id: &VehicleId) {
        self.latest.remove(id);
        self.previous.remove(id);
    }

    /// Forgets everything (a new episode).
    pub fn reset(&mut self) {
        self.latest.clear();
        self.previous.clear();
        self.episode = None;
    }

    /// The latest stored beacon of `id`.
    pub fn beacon(&self, id: &VehicleId) -> Option<&Beacon> {
        self.latest.get(id)
    }

    /// The peers at `step`, sorted by id: every CAV whose latest beacon is of the last
    /// delivered round `round` (fresh), or older but at most `max_age` steps old
    /// (stale: not heard since, its last beacon kept); each dead-reckoned by
    /// `x += speed · (step − beacon.step) · dt`. Only beacons the gate admitted are
    /// here, so a dropped beacon is absent, never replaced by a later or another one.
    pub fn peers_at(&self, step: u64, dt: f64, round: Option<u64>, max_age: u64) -> Vec<Peer> {
        let Some(round) = round else {
            return Vec::new();
        };
        self.latest
            .values()
            .filter(|b| b.step <= step)
            .filter(|b| b.step == round || (b.step < round && step - b.step <= max_age))
            .map(|b| Peer {
                stale: b.step < round,
                before: self
                    .previous
                    .get(&b.id)
                    .filter(|old| old.step + 1 == b.step)
                    .map(|old| (old.x, old.lane)),
                ..Peer::from_beacon(b, (step - b.step) as f64 * dt)
            })
            .collect()
    }
}

/// Hand-made situations shared by the unit tests of every module.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;
    use convoy_proto::{RoadInfo, VehicleState};

    /// Three 3.6 m lanes, lane 0's centre at y = 1.8.
    pub(crate) fn road() -> RoadInfo {
        RoadInfo {
            lanes: 3,
            lane_width: 3.6,
            lane0_y: 1.8,
            length: 1000.0,
            speed_limit: 35.0,
        }
    }

    pub(crate) fn y_of(lane: Lane) -> f64 {
        road().lane_center(lane)
    }

    /// A vehicle centred in `lane`, driving straight.
    pub(crate) fn vehicle(id: &str, x: f64, lane: Lane, speed: f64) -> VehicleState {
        VehicleState {
            id: id.parse().unwrap(),
            x,
            y: y_of(lane),
            speed,
            accel: 0.0,
            lane,
            heading: 0.0,
            length: 4.0,
            width: 1.8,
        }
    }

    /// A settled, enclosed CAV `veh{n}` doing the avoid task at 25 m/s.
    pub(crate) fn peer(n: u32, x: f64, lane: Lane) -> Peer {
        Peer {
            id: VehicleId::cav(n),
            x,
            y: y_of(lane),
            speed: 25.0,
            lane,
            target_lane: lane,
            target_speed: 25.0,
            task: TaskKind::Avoid,
            enclosed: true,
            stale: false,
            before: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn beacon(n: u32, step: u64, x: f64, lane: Lane) -> Beacon {
        Beacon {
            episode: 0,
            step,
            id: VehicleId::cav(n),
            x,
            y: fixtures::y_of(lane),
            speed: 20.0,
            lane,
            target_lane: lane,
            target_speed: 25.0,
            task: TaskKind::Avoid,
            enclosed: true,
        }
    }

    #[test]
    fn the_last_round_is_fresh_and_older_beacons_stale_until_their_age() {
        let mut t = PeerTable::new();
        t.on_beacon(&beacon(10, 4, 100.0, 1));
        t.on_beacon(&beacon(2, 4, 50.0, 0));
        t.on_beacon(&beacon(3, 0, 70.0, 0)); // not heard at step 4
        let peers = t.peers_at(4, 0.025, Some(4), 8);
        let got: Vec<(&str, f64, bool)> = peers
            .iter()
            .map(|p| (p.id.as_str(), p.x, p.stale))
            .collect();
        // 20 m/s × 4 steps × 0.025 s = 2 m of dead reckoning for veh3.
        assert_eq!(
            got,
            [
                ("veh2", 50.0, false),
                ("veh3", 72.0, true),
                ("veh10", 100.0, false)
            ]
        );
        // Past its age it is dropped; before the first round there is nobody.
        assert_eq!(t.peers_at(9, 0.025, Some(4), 8).len(), 2);
        assert!(t.peers_at(4, 0.025, None, 8).is_empty());
    }

    #[test]
    fn dead_reckons_between_beacon_steps() {
        let mut t = PeerTable::new();
        t.on_beacon(&beacon(2, 4, 50.0, 0));
        let peers = t.peers_at(7, 0.025, Some(4), 0);
        // 20 m/s × 3 steps × 0.025 s = 1.5 m.
        assert!((peers[0].x - 51.5).abs() < 1e-12);
        assert_eq!(peers[0].lane, 0);
        assert!(!peers[0].stale);
    }

    #[test]
    fn a_peer_remembers_where_the_beacon_of_the_step_before_put_it() {
        let mut t = PeerTable::new();
        t.on_beacon(&beacon(2, 4, 50.0, 0));
        assert_eq!(t.peers_at(4, 0.025, Some(4), 0)[0].before, None);
        t.on_beacon(&beacon(2, 5, 50.5, 1));
        assert_eq!(t.peers_at(5, 0.025, Some(5), 0)[0].before, Some((50.0, 0)));
        // An older beacon than the step before is no "before".
        t.on_beacon(&beacon(2, 7, 51.5, 1));
        assert_eq!(t.peers_at(7, 0.025, Some(7), 0)[0].before, None);
    }

    #[test]
    fn keeps_the_newest_and_forgets() {
        let mut t = PeerTable::new();
        assert!(t.on_beacon(&beacon(2, 8, 58.0, 0)));
        assert!(!t.on_beacon(&beacon(2, 4, 50.0, 0)));
        assert_eq!(t.peers_at(8, 0.025, Some(8), 0)[0].x, 58.0);
        t.forget(&VehicleId::cav(2));
        assert!(t.peers_at(8, 0.025, Some(8), 0).is_empty());
    }

    #[test]
    fn a_new_episode_starts_afresh() {
        let mut t = PeerTable::new();
        t.on_beacon(&beacon(2, 400, 58.0, 0));
        let mut b = beacon(3, 0, 10.0, 0);
        b.episode = 1;
        assert!(t.on_beacon(&b));
        assert!(t.beacon(&VehicleId::cav(2)).is_none());
        let mut late = beacon(2, 404, 60.0, 0);
        late.episode = 0;
        assert!(!t.on_beacon(&late));
        t.reset();
        assert!(t.peers_at(0, 0.025, Some(0), 0).is_empty());
    }
}
