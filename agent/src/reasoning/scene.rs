//! The scene description (REFERENCE, Prompts: scenario description): what the agent
//! knows, as a value for the decision log ([`describe`]) and as compact text for the
//! model ([`text`]; the text and [`Fingerprint`], which says when a scene has changed
//! materially, live in `convoy-prompt`, which the coordinator's write-back shares).

use crate::policy::{nearest_ahead, nearest_behind, Gap, Scene};
pub use convoy_prompt::scene::{text, Fingerprint};
use convoy_proto::{
    EgoDescription, LaneTraffic, NeighbourSighting, SceneDescription, Sighting, TaskKind,
};

/// The description of `s`. Traffic is described for the avoid task (as in the
/// reference), and for the other tasks whenever an environment vehicle is perceived.
pub fn describe(s: &Scene<'_>) -> SceneDescription {
    let ego = s.ego;
    let sighting = |g: Gap<'_>| Sighting {
        id: g.vehicle.id.clone(),
        x: round(g.vehicle.x, 2),
        distance: round((g.vehicle.x - ego.x).abs(), 2),
        speed: round(g.vehicle.speed, 2),
        accel: round(g.vehicle.accel, 2),
    };
    let traffic = if s.task() == TaskKind::Avoid || !s.env.is_empty() {
        (0..s.road.lanes)
            .map(|lane| LaneTraffic {
                lane,
                ahead: nearest_ahead(ego, s.speed, lane, s.road, s.env).map(sighting),
                behind: nearest_behind(ego, s.speed, lane, s.road, s.env).map(sighting),
            })
            .collect()
    } else {
        Vec::new()
    };
    let neighbours = s
        .neighbours
        .iter()
        .map(|(slot, p)| NeighbourSighting {
            slot: slot.name().to_owned(),
            id: p.id.clone(),
            lane: p.lane,
            x: round(p.x, 2),
            distance: round((p.x - ego.x).abs(), 2),
            speed: round(p.speed, 2),
            stale: p.stale,
        })
        .collect();
    SceneDescription {
        task: s.task(),
        lanes: s.road.lanes,
        ego: EgoDescription {
            id: ego.id.clone(),
            lane: s.lane,
            x: round(ego.x, 2),
            speed: round(s.speed, 2),
            target_speed: round(s.target_speed, 2),
            target_lane: s.target_lane,
            changing_lanes: s.changing_lanes,
        },
        traffic,
        neighbours,
    }
}

fn round(x: f64, digits: i32) -> f64 {
    let f = 10f64.powi(digits);
    let r = (x * f).round() / f;
    if r.is_finite() {
        r
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbours::Neighbours;
    use crate::params::Params;
    use crate::peers::fixtures::{peer, road, vehicle};

    fn scene_text(
        env: &[convoy_proto::VehicleState],
        nb: &Neighbours,
        task: TaskKind,
    ) -> (SceneDescription, String) {
        let ego = vehicle("veh3", 120.0, 1, 24.8);
        let p = Params::default();
        let r = road();
        let assignment = convoy_proto::Assignment::plain(task);
        let s = Scene {
            step: 40,
            ego: &ego,
            speed: 24.8,
            lane: 1,
            target_lane: 1,
            target_speed: 25.0,
            changing_lanes: false,
            road: &r,
            env,
            neighbours: nb,
            peers: &[],
            assignment: &assignment,
            params: &p,
        };
        let d = describe(&s);
        let t = text(&d);
        (d, t)
    }

    #[test]
    fn golden_avoid_scene() {
        let mut slow = vehicle("env5", 155.3, 1, 20.14);
        slow.accel = -0.52;
        let mut other = vehicle("env2", 80.0, 0, 22.0);
        other.accel = 0.3;
        let env = [slow, other];
        let nb = Neighbours {
            back: Some(peer(1, 110.0, 1)),
            front_left: Some(peer(4, 125.2, 2)),
            ..Neighbours::default()
        };
        let (d, t) = scene_text(&env, &nb, TaskKind::Avoid);
        assert_eq!(
            t,
            "Road: 3 lanes, lane 0 rightmost, lane 2 leftmost.\n\
             You: veh3, convoy vehicle in lane 1, at 120 m, 24.8 m/s (target 25.0 m/s), keeping your lane.\n\
             Other vehicles:\n\
             - lane 0: no vehicle ahead; behind 40 m at 22 m/s.\n\
             - lane 1: ahead 35 m at 20 m/s, braking 0.5 m/s²; no vehicle behind.\n\
             - lane 2: no vehicle ahead; no vehicle behind.\n\
             Convoy neighbours:\n\
             - back: veh1, lane 1, 10 m behind, 25 m/s.\n\
             - front-left: veh4, lane 2, 5 m ahead, 25 m/s.\n"
        );
        assert_eq!(d.traffic.len(), 3);
        assert_eq!(d.traffic[1].ahead.as_ref().map(|s| s.distance), Some(35.3));
        assert_eq!(d.neighbours[0].slot, "back");
    }

    #[test]
    fn other_tasks_describe_traffic_only_when_there_is_some() {
        let (d, t) = scene_text(&[], &Neighbours::default(), TaskKind::Join);
        assert!(d.traffic.is_empty());
        assert!(!t.contains("Other vehicles"), "{t}");
        assert!(t.ends_with("Convoy neighbours: none.\n"), "{t}");
        let (d, _) = scene_text(
            &[vehicle("env1", 150.0, 0, 20.0)],
            &Neighbours::default(),
            TaskKind::Join,
        );
        assert_eq!(d.traffic.len(), 3);
    }

    #[test]
    fn fingerprint_ignores_small_changes_and_sees_material_ones() {
        let nb = Neighbours::default();
        let base = Fingerprint::of(
            &scene_text(&[vehicle("env5", 155.0, 1, 20.0)], &nb, TaskKind::Avoid).0,
        );
        let nudged = Fingerprint::of(
            &scene_text(&[vehicle("env5", 156.0, 1, 20.5)], &nb, TaskKind::Avoid).0,
        );
        assert_eq!(base, nudged, "a metre and half a m/s are no news");
        let closer = Fingerprint::of(
            &scene_text(&[vehicle("env5", 148.0, 1, 20.0)], &nb, TaskKind::Avoid).0,
        );
        assert_ne!(base, closer, "10 m closer is");
        let other = Fingerprint::of(
            &scene_text(&[vehicle("env6", 155.0, 1, 20.0)], &nb, TaskKind::Avoid).0,
        );
        assert_ne!(base, other, "another vehicle is");
        let far_a = Fingerprint::of(
            &scene_text(&[vehicle("env5", 200.0, 1, 20.0)], &nb, TaskKind::Avoid).0,
        );
        let far_b = Fingerprint::of(
            &scene_text(&[vehicle("env5", 230.0, 1, 28.0)], &nb, TaskKind::Avoid).0,
        );
        assert_eq!(far_a, far_b, "beyond 60 m a vehicle is as good as none");
    }
}
