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

/// Every vehicle on the road.
#[derive(Debug, Default, Clone)]
pub struct World {
    cav_ids: BTreeSet<VehicleId>,
    /// CAVs on the road, by id.
    pub cavs: BTreeMap<VehicleId, VehicleState>,
    /// Environment vehicles on the road, by id.
    pub env: BTreeMap<VehicleId, VehicleState>,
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
        if !finite || !(0..=255).contains(&lane) {
            return Err(bad(format!(
                "values out of range: x {x}, y {y}, speed {speed}, angle {angle}, lane {lane}"
            )));
        }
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
        self.cavs.remove(id);
        self.env.remove(id);
    }

    /// The environment vehicles `ego` perceives: within `range` longitudinally, the
    /// `max` nearest, nearest first (ties by id).
    pub fn perceived(&self, ego: &VehicleState, range: f64, max: usize) -> Vec<VehicleState> {
        let mut near: Vec<(f64, &VehicleState)> = self
            .env
            .values()
            .map(|v| ((v.x - ego.x).abs(), v))
            .filter(|(d, _)| *d <= range)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.id.cmp(&b.1.id)));
        near.into_iter().take(max).map(|(_, v)| v.clone()).collect()
    }
}

impl World {
    /// The other CAVs `ego`'s sensors see: within `range` longitudinally, the `max`
    /// nearest, nearest first (ties by id).
    pub fn sensed_cavs(&self, ego: &VehicleState, range: f64, max: usize) -> Vec<VehicleState> {
        let mut near: Vec<(f64, &VehicleState)> = self
            .cavs
            .values()
            .filter(|v| v.id != ego.id)
            .map(|v| ((v.x - ego.x).abs(), v))
            .filter(|(d, _)| *d <= range)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.id.cmp(&b.1.id)));
        near.into_iter().take(max).map(|(_, v)| v.clone()).collect()
    }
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
    }
}
