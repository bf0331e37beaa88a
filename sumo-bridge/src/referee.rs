//! The one referee: judges every step on the positions SUMO reports.

use convoy_proto::{VehicleId, VehicleState};

/// Centre of a vehicle's box from its front bumper and heading.
fn centre(v: &VehicleState) -> (f64, f64) {
    let half = v.length / 2.0;
    (v.x - half * v.heading.cos(), v.y - half * v.heading.sin())
}

/// The reference's box test: boxes overlap when |Δx| ≤ (l1 + l2)/2 and
/// |Δy| ≤ (w1 + w2)/2, on the boxes' centres.
pub fn overlaps(a: &VehicleState, b: &VehicleState) -> bool {
    let (ax, ay) = centre(a);
    let (bx, by) = centre(b);
    (ax - bx).abs() <= (a.length + b.length) / 2.0 && (ay - by).abs() <= (a.width + b.width) / 2.0
}

/// Every vehicle whose box overlaps a CAV's, the CAVs included, sorted; empty when no
/// CAV collides. Environment vehicles bumping each other are SUMO's business.
pub fn collisions<'a>(
    cavs: impl IntoIterator<Item = &'a VehicleState> + Clone,
    env: impl IntoIterator<Item = &'a VehicleState> + Clone,
) -> Vec<VehicleId> {
    let mut hit = Vec::new();
    let cav_list: Vec<&VehicleState> = cavs.into_iter().collect();
    let env_list: Vec<&VehicleState> = env.into_iter().collect();
    for (i, a) in cav_list.iter().enumerate() {
        let others = cav_list[i + 1..].iter().chain(env_list.iter());
        for b in others {
            if (a.x - b.x).abs() <= a.length + b.length && overlaps(a, b) {
                hit.push(a.id.clone());
                hit.push(b.id.clone());
            }
        }
    }
    hit.sort();
    hit.dedup();
    hit
}

/// The speed of a CAV whose command is missing (its agent is dead, stopped or cut
/// off): it keeps its lane at `speed`, its last planned speed, but brakes for the
/// vehicle ahead in its lane as its own emergency braking would: at most the speed from
/// which it can still stop at 3 m/s² 2 m plus 0.5 s behind that vehicle (the agents'
/// longitudinal guard), and below the leader's speed when closer, so the gap opens.
pub fn fallback_speed<'a>(
    ego: &VehicleState,
    speed: f64,
    others: impl Iterator<Item = &'a VehicleState>,
) -> f64 {
    const BRAKE: f64 = 3.0;
    const MIN_GAP: f64 = 2.0;
    const HEADWAY: f64 = 0.5;
    let cap = others
        .filter(|v| v.id != ego.id && v.lane == ego.lane && v.x > ego.x)
        .map(|v| {
            let gap = v.x - v.length - ego.x;
            let v_lead = v.speed.max(0.0);
            let spare = gap - MIN_GAP - HEADWAY * v_lead;
            if spare >= 0.0 {
                v_lead + (2.0 * BRAKE * spare).sqrt()
            } else {
                v_lead + spare
            }
        })
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    speed.min(cap).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::tests::vehicle;

    #[test]
    fn a_silent_cav_keeps_its_speed_unless_something_is_ahead_in_its_lane() {
        let ego = vehicle("veh3", 100.0, 0.0);
        let mut far = vehicle("env1", 200.0, 0.0);
        far.speed = 20.0;
        assert_eq!(fallback_speed(&ego, 25.0, [&far].into_iter()), 25.0);
        let mut slow = vehicle("env2", 120.0, 0.0);
        slow.speed = 10.0;
        // Gap 16 m, spare 16 − 2 − 5 = 9 m: 10 + √54 ≈ 17.35 m/s.
        let v = fallback_speed(&ego, 25.0, [&far, &slow].into_iter());
        assert!((v - (10.0 + 54f64.sqrt())).abs() < 1e-9, "{v}");
        let mut other_lane = slow.clone();
        other_lane.lane = 0;
        assert_eq!(fallback_speed(&ego, 25.0, [&other_lane].into_iter()), 25.0);
        let mut stopped = vehicle("env3", 105.0, 0.0);
        stopped.speed = 0.0;
        assert_eq!(fallback_speed(&ego, 25.0, [&stopped].into_iter()), 0.0);
    }

    #[test]
    fn box_test() {
        let a = vehicle("veh1", 100.0, 0.0);
        assert!(overlaps(&a, &vehicle("env1", 104.0, 0.0)));
        assert!(!overlaps(&a, &vehicle("env1", 104.01, 0.0)));
        assert!(overlaps(&a, &vehicle("env1", 102.0, 1.8)));
        assert!(!overlaps(&a, &vehicle("env1", 102.0, 3.6)));
    }

    #[test]
    fn collisions_name_every_vehicle_involved() {
        let cavs = [vehicle("veh2", 100.0, 0.0), vehicle("veh10", 200.0, 0.0)];
        let env = [vehicle("env3", 103.0, 0.5), vehicle("env4", 150.0, 0.0)];
        let ids: Vec<String> = collisions(&cavs, &env)
            .iter()
            .map(|v| v.to_string())
            .collect();
        assert_eq!(ids, ["env3", "veh2"]);
        let env = [vehicle("env4", 150.0, 0.0)];
        assert!(collisions(&cavs, &env).is_empty());
    }
}
