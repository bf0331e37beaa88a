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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::tests::vehicle;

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
