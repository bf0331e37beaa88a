//! The bridge's picture of the road: every vehicle SUMO reports through subscriptions,
//! CAVs apart from environment vehicles, and what each CAV perceives.

use crate::traci::constants::vehicle_var;
use convoy_proto::{Lane, VehicleId, VehicleState};
use std::collections::{BTreeMap, BTreeSet};

/// The subscribed vehicle variables, in the order [`World::apply`] reads them.
pub const VEHICLE_VARS: [u8; 7] = [
    vehicle_var::POSITION,
    vehicle_var::SPEED,
    vehicle_var::ANGLE,
    vehicle_var::LANE_INDEX,
    vehicle_var::ACCELERATION,
    vehicle_var::LENGTH,
    vehicle_var::WIDTH,
];

/// A SUMO reply that does not describe a vehicle the way we subscribed it.
#[derive(Debug, thiserror::Error)]
#[error("unexpected subscription data for {vehicle}: {detail}")]
pub struct BadVehicleData {
    pub vehicle: String,
    pub detail: String,
}

/// Vehicles in order along the road, for the range queries of perception, rosters and
/// the referee: on a highway "within r metres" is a window of x, found by binary search,
/// so a query costs the log of the road's vehicles plus the ones it returns rather than
/// a pass over all of them.
#[derive(Debug, Default, Clone)]
pub struct ByX<T> {
    items: Vec<(f64, T)>,
}

impl<T> ByX<T> {
    /// `items` keyed by x, in any order.
    pub fn new(mut items: Vec<(f64, T)>) -> Self {
        items.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self { items }
    }

    /// Every item with `lo <= x <= hi` (a window a little wider than the exact test the
    /// caller then makes, so rounding never leaves one out).
    pub fn window(&self, lo: f64, hi: f64) -> &[(f64, T)] {
        let start = self.items.partition_point(|(x, _)| *x < lo);
        let end = self.items.partition_point(|(x, _)| *x <= hi);
        self.items.get(start..end.max(start)).unwrap_or(&[])
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Slack added to every window, metres: far above any rounding of `|a - b| <= r`.
pub const WINDOW_SLACK: f64 = 1.0;

/// Every vehicle on the road.
#[derive(Debug, Default, Clone)]
pub struct World {
    cav_ids: BTreeSet<VehicleId>,
    /// CAVs on the road, by id.
    pub cavs: BTreeMap<VehicleId, VehicleState>,
    /// Environment vehicles on the road, by id.
    pub env: BTreeMap<VehicleId, VehicleState>,
    /// The step just taken and the CAVs as they were at its start, kept for the
    /// reference's leave test (`LeaveTest::NoNeighbour`); `None` for ours.
    pub before: Option<(u64, BTreeMap<VehicleId, VehicleState>)>,
    /// `cavs` and `env` by x, rebuilt by [`World::reindex`]; `None` while stale (a
    /// query then scans the maps, so it is never wrong, only slower).
    index: Option<(ByX<VehicleState>, ByX<VehicleState>)>,
}

impl World {
    pub fn new(cav_ids: impl IntoIterator<Item = VehicleId>) -> Self {
        Self {
            cav_ids: cav_ids.into_iter().collect(),
            ..Self::default()
        }
    }

    pub fn is_cav(&self, id: &VehicleId) -> bool {
        self.cav_ids.contains(id)
    }

    pub fn cav_ids(&self) -> &BTreeSet<VehicleId> {
        &self.cav_ids
    }

    /// Forgets every vehicle (a new episode).
    pub fn clear(&mut self) {
        self.cavs.clear();
        self.env.clear();
        self.index = None;
    }

    /// Rebuilds the index by x (after a step's subscription results are applied).
    pub fn reindex(&mut self) {
        let by_x = |m: &BTreeMap<VehicleId, VehicleState>| {
            ByX::new(m.values().map(|v| (v.x, v.clone())).collect())
        };
        self.index = Some((by_x(&self.cavs), by_x(&self.env)));
    }

    /// Stores one vehicle's subscription values.
    pub fn apply(
        &mut self,
        object_id: &str,
        values: &[(u8, Result<crate::traci::Value, String>)],
    ) -> Result<(), BadVehicleData> {
        let bad = |detail: String| BadVehicleData {
            vehicle: object_id.chars().take(64).collect(),
            detail,
        };
        let id: VehicleId = object_id.parse().map_err(|e| bad(format!("{e}")))?;
        if values.len() != VEHICLE_VARS.len() {
            return Err(bad(format!(
                "{} variables, expected {}",
                values.len(),
                VEHICLE_VARS.len()
            )));
        }
        let get = |i: usize| -> Result<&crate::traci::Value, BadVehicleData> {
            let (var, value) = &values[i];
            if *var != VEHICLE_VARS[i] {
                return Err(bad(format!(
                    "variable 0x{var:02x} in place of 0x{:02x}",
                    VEHICLE_VARS[i]
                )));
            }
            value
                .as_ref()
                .map_err(|e| bad(format!("variable 0x{var:02x}: {e}")))
        };
        let (x, y) = get(0)?.as_position2d().map_err(|e| bad(e.to_string()))?;
        let speed = get(1)?.as_f64().map_err(|e| bad(e.to_string()))?;
        let angle = get(2)?.as_f64().map_err(|e| bad(e.to_string()))?;
        let lane = get(3)?.as_i32().map_err(|e| bad(e.to_string()))?;
        let accel = get(4)?.as_f64().map_err(|e| bad(e.to_string()))?;
        let length = get(5)?.as_f64().map_err(|e| bad(e.to_string()))?;
        let width = get(6)?.as_f64().map_err(|e| bad(e.to_string()))?;
        let finite = [x, y, speed, angle, accel, length, width]
            .iter()
            .all(|v| v.is_finite());
        if finite && lane < 0 {
            // SUMO's INVALID lane: a vehicle placed past the road's end (a convoy that
            // reached its goal drives on while the others still travel). It has left
            // the road.
            tracing::debug!(vehicle = %id, x, "off the road");
            self.remove(&id);
            return Ok(());
        }
        if !finite || !(0..=255).contains(&lane) {
            return Err(bad(format!(
                "values out of range: x {x}, y {y}, speed {speed}, angle {angle}, lane {lane}"
            )));
        }
        self.index = None;
        let state = VehicleState {
            id: id.clone(),
            x,
            y,
            speed,
            accel,
            lane: lane as Lane,
            heading: (90.0 - angle).to_radians(),
            length,
            width,
        };
        if self.cav_ids.contains(&id) {
            self.cavs.insert(id, state);
        } else {
            self.env.insert(id, state);
        }
        Ok(())
    }

    /// Removes a vehicle that has left the road.
    pub fn remove(&mut self, id: &VehicleId) {
        if self.cavs.remove(id).is_some() || self.env.remove(id).is_some() {
            self.index = None;
        }
    }

    /// The environment vehicles `ego` perceives: within `range` longitudinally, the
    /// `max` nearest, nearest first (ties by id).
    pub fn perceived(&self, ego: &VehicleState, range: f64, max: usize) -> Vec<VehicleState> {
        match &self.index {
            Some((_, env)) => nearest(ego, range, max, window(env, ego.x, range)),
            None => nearest(ego, range, max, self.env.values()),
        }
    }

    /// The other CAVs `ego`'s sensors see: within `range` longitudinally, the `max`
    /// nearest, nearest first (ties by id).
    pub fn sensed_cavs(&self, ego: &VehicleState, range: f64, max: usize) -> Vec<VehicleState> {
        match &self.index {
            Some((cavs, _)) => nearest(ego, range, max, window(cavs, ego.x, range)),
            None => nearest(ego, range, max, self.cavs.values()),
        }
    }

    /// Every vehicle on the road, CAVs first, by x (`None` while the index is stale).
    pub fn by_x(&self) -> Option<(&ByX<VehicleState>, &ByX<VehicleState>)> {
        self.index.as_ref().map(|(c, e)| (c, e))
    }
}

fn window(index: &ByX<VehicleState>, x: f64, range: f64) -> impl Iterator<Item = &VehicleState> {
    index
        .window(x - range - WINDOW_SLACK, x + range + WINDOW_SLACK)
        .iter()
        .map(|(_, v)| v)
}

/// The `max` vehicles of `candidates` other than `ego` within `range` of it along the
/// road, nearest first, ties by id.
fn nearest<'a>(
    ego: &VehicleState,
    range: f64,
    max: usize,
    candidates: impl Iterator<Item = &'a VehicleState>,
) -> Vec<VehicleState> {
    let mut near: Vec<(f64, &VehicleState)> = candidates
        .filter(|v| v.id != ego.id)
        .map(|v| ((v.x - ego.x).abs(), v))
        .filter(|(d, _)| *d <= range)
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.id.cmp(&b.1.id)));
    near.into_iter().take(max).map(|(_, v)| v.clone()).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn vehicle(id: &str, x: f64, y: f64) -> VehicleState {
        VehicleState {
            id: id.parse().unwrap(),
            x,
            y,
            speed: 25.0,
            accel: 0.0,
            lane: 1,
            heading: 0.0,
            length: 4.0,
            width: 1.8,
        }
    }

    #[test]
    fn perception_is_nearest_within_range() {
        let mut w = World::new([VehicleId::cav(1)]);
        for (i, x) in [10.0, 300.0, -140.0, 149.0, 20.0].iter().enumerate() {
            let v = vehicle(&format!("env{i}"), *x, 0.0);
            w.env.insert(v.id.clone(), v);
        }
        let ego = vehicle("veh1", 0.0, 0.0);
        let seen = w.perceived(&ego, 150.0, 3);
        let ids: Vec<&str> = seen.iter().map(|v| v.id.as_str()).collect();
        assert_eq!(ids, ["env0", "env4", "env2"]);
        assert_eq!(w.perceived(&ego, 150.0, 10).len(), 4);
        w.reindex();
        assert_eq!(w.perceived(&ego, 150.0, 3), seen);
        assert_eq!(w.perceived(&ego, 150.0, 10).len(), 4);
    }

    #[test]
    fn the_index_answers_as_the_full_scan_does() {
        // A seeded spread of vehicles, some at the range's edge: every query of the
        // index equals the scan's, and a change to the world invalidates the index.
        let mut w = World::new((1..=40).map(VehicleId::cav));
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut next = || rng.next_f64();
        for i in 1..=40 {
            let v = vehicle(&format!("veh{i}"), next() * 2000.0, 0.0);
            w.cavs.insert(v.id.clone(), v);
        }
        for i in 0..300 {
            let x = if i % 10 == 0 { 150.0 } else { next() * 2000.0 };
            let v = vehicle(&format!("env{i}"), x, 0.0);
            w.env.insert(v.id.clone(), v);
        }
        let egos: Vec<VehicleState> = w.cavs.values().cloned().collect();
        let edge = vehicle("veh99", 0.0, 0.0);
        let scans: Vec<_> = egos
            .iter()
            .chain([&edge])
            .map(|e| (w.perceived(e, 150.0, 10), w.sensed_cavs(e, 150.0, 16)))
            .collect();
        w.reindex();
        assert!(w.by_x().is_some());
        let indexed: Vec<_> = egos
            .iter()
            .chain([&edge])
            .map(|e| (w.perceived(e, 150.0, 10), w.sensed_cavs(e, 150.0, 16)))
            .collect();
        assert_eq!(scans, indexed);
        // A vehicle exactly at the range is in it, from the index as from the scan.
        let all = w.perceived(&edge, 150.0, 1000);
        assert!(all.iter().any(|v| v.x == 150.0) && all.iter().all(|v| v.x <= 150.0));
        w.remove(&"env1".parse().unwrap());
        assert!(w.by_x().is_none(), "a removal leaves the index stale");
    }

    #[test]
    fn windows_are_inclusive_and_empty_outside() {
        let idx = ByX::new(vec![(3.0, 'c'), (1.0, 'a'), (2.0, 'b'), (2.0, 'd')]);
        let got: Vec<char> = idx.window(2.0, 3.0).iter().map(|(_, c)| *c).collect();
        assert_eq!(got, ['b', 'd', 'c']);
        assert!(idx.window(5.0, 9.0).is_empty());
        assert!(idx.window(3.0, 1.0).is_empty());
        assert_eq!(idx.len(), 4);
    }
}
