//! Gaps and time to collision: another vehicle seen from the ego in one lane. Public so
//! that the rules and the safety shield judge any action by the same measures.

use crate::peers::Peer;
use convoy_proto::{Lane, RoadInfo, VehicleState};

/// Another vehicle seen from the ego in one lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gap<'a> {
    pub vehicle: &'a VehicleState,
    /// Free space along the road as the referee measures overlap: |Δx| − (l_ego + l)/2,
    /// m (negative when the boxes overlap longitudinally).
    pub gap: f64,
    /// Speed at which the gap shrinks, m/s (negative when it grows).
    pub closing: f64,
    /// The other vehicle is ahead of the ego.
    pub ahead: bool,
}

impl Gap<'_> {
    /// The closing speed `t` seconds on if the other vehicle keeps its acceleration,
    /// counting only the part that makes things worse (a leader braking, a follower
    /// speeding up).
    pub fn closing_in(&self, t: f64) -> f64 {
        let worse = if self.ahead {
            -self.vehicle.accel
        } else {
            self.vehicle.accel
        };
        self.closing + t * worse.max(0.0)
    }

    /// Seconds until the gap reaches `keep` metres at the present closing speed.
    pub fn time_to(&self, keep: f64) -> f64 {
        time_to_gap(self.gap, self.closing, keep)
    }
}

/// Seconds until `gap` shrinks to `keep` at `closing` m/s: ∞ when not closing, 0 when
/// already there.
pub fn time_to_gap(gap: f64, closing: f64, keep: f64) -> f64 {
    if gap <= keep {
        0.0
    } else if closing > 0.0 {
        (gap - keep) / closing
    } else {
        f64::INFINITY
    }
}

/// Time to collision, s: [`time_to_gap`] to zero.
pub fn time_to_collision(gap: f64, closing: f64) -> f64 {
    time_to_gap(gap, closing, 0.0)
}

/// Whether `v` takes up room in `lane`: SUMO puts it there, or it is laterally close
/// enough to its centre to touch a vehicle of width `ego_width` centred there.
pub fn occupies(
    v: &VehicleState,
    lane: Lane,
    road: &RoadInfo,
    ego_width: f64,
    margin: f64,
) -> bool {
    v.lane == lane || (v.y - road.lane_center(lane)).abs() < (v.width + ego_width) / 2.0 + margin
}

/// The nearest vehicle of `env` in `lane` ahead of the ego (Δx ≥ 0), the ego driving at
/// `speed`.
pub fn nearest_ahead<'a>(
    ego: &VehicleState,
    speed: f64,
    lane: Lane,
    road: &RoadInfo,
    env: &'a [VehicleState],
) -> Option<Gap<'a>> {
    nearest(ego, speed, lane, road, env, true)
}

/// The nearest vehicle of `env` in `lane` behind the ego (Δx < 0).
pub fn nearest_behind<'a>(
    ego: &VehicleState,
    speed: f64,
    lane: Lane,
    road: &RoadInfo,
    env: &'a [VehicleState],
) -> Option<Gap<'a>> {
    nearest(ego, speed, lane, road, env, false)
}

fn nearest<'a>(
    ego: &VehicleState,
    speed: f64,
    lane: Lane,
    road: &RoadInfo,
    env: &'a [VehicleState],
    ahead: bool,
) -> Option<Gap<'a>> {
    env.iter()
        .filter(|v| v.id != ego.id && occupies(v, lane, road, ego.width, LATERAL_MARGIN))
        .filter(|v| (v.x - ego.x >= 0.0) == ahead)
        .map(|v| Gap {
            vehicle: v,
            gap: (v.x - ego.x).abs() - (v.length + ego.length) / 2.0,
            closing: if ahead {
                speed - v.speed
            } else {
                v.speed - speed
            },
            ahead,
        })
        .min_by(|a, b| a.gap.total_cmp(&b.gap))
}

/// A convoy vehicle as an obstacle, with the ego's size (beacons carry none).
pub fn peer_as_vehicle(p: &Peer, ego: &VehicleState) -> VehicleState {
    VehicleState {
        id: p.id.clone(),
        x: p.x,
        y: p.y,
        speed: p.speed,
        accel: 0.0,
        lane: p.lane,
        heading: 0.0,
        length: ego.length,
        width: ego.width,
    }
}

/// Lateral slack in [`occupies`] for the rules, m.
const LATERAL_MARGIN: f64 = 0.3;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::peers::fixtures::{road, vehicle};

    #[test]
    fn gap_helpers() {
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        let env = [vehicle("a", 130.0, 1, 20.0), vehicle("b", 70.0, 1, 27.0)];
        let ahead = nearest_ahead(&ego, 25.0, 1, &road(), &env).unwrap();
        assert_eq!(
            (ahead.vehicle.id.as_str(), ahead.gap, ahead.closing),
            ("a", 26.0, 5.0)
        );
        assert!((time_to_collision(ahead.gap, ahead.closing) - 5.2).abs() < 1e-12);
        assert!((ahead.time_to(16.0) - 2.0).abs() < 1e-12);
        let behind = nearest_behind(&ego, 25.0, 1, &road(), &env).unwrap();
        assert_eq!((behind.gap, behind.closing), (26.0, 2.0));
        assert_eq!(time_to_collision(10.0, -1.0), f64::INFINITY);
        assert!(nearest_ahead(&ego, 25.0, 2, &road(), &env).is_none());
        // A vehicle straddling lanes 1 and 2 takes up room in both.
        let mut straddling = vehicle("c", 120.0, 1, 20.0);
        straddling.y = road().lane_center(1) + 1.8;
        assert!(occupies(&straddling, 2, &road(), 1.8, 0.3));
        assert!(!occupies(&vehicle("d", 0.0, 0, 0.0), 2, &road(), 1.8, 0.3));
        // A braking leader closes faster soon.
        let mut braking = vehicle("e", 150.0, 1, 25.0);
        braking.accel = -4.0;
        let g = nearest_ahead(&ego, 25.0, 1, &road(), std::slice::from_ref(&braking)).unwrap();
        assert_eq!((g.closing, g.closing_in(1.0)), (0.0, 4.0));
    }
}
