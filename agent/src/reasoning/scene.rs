//! The scene description (REFERENCE, Prompts: scenario description): what the agent
//! knows, as a value for the decision log ([`describe`]) and as compact text for the
//! model ([`text`]). Every digit the model reads is a token of prompt time on a small
//! CPU model, so the text is terse: whole metres, whole m/s for other vehicles, an
//! acceleration only when it is at least 0.5 m/s², no ids for environment vehicles
//! (the value keeps all of it, exactly).
//!
//! [`Fingerprint`] says when a scene has changed materially, so that a model need not
//! be asked again about the same situation.

use crate::policy::{nearest_ahead, nearest_behind, Gap, Scene};
use convoy_proto::{
    EgoDescription, LaneTraffic, NeighbourSighting, SceneDescription, Sighting, TaskKind,
};
use std::fmt::Write as _;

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

/// The description as the model reads it.
pub fn text(d: &SceneDescription) -> String {
    let e = &d.ego;
    let mut t = String::new();
    let top = d.lanes.saturating_sub(1);
    let _ = write!(
        t,
        "Road: {} lanes, lane 0 rightmost, lane {top} leftmost.\nYou: {}, convoy vehicle in lane {}, at {:.0} m, {:.1} m/s (target {:.1} m/s), ",
        d.lanes, e.id, e.lane, e.x, e.speed, e.target_speed
    );
    if e.changing_lanes {
        let _ = writeln!(t, "changing to lane {}.", e.target_lane);
    } else {
        t.push_str("keeping your lane.\n");
    }
    if !d.traffic.is_empty() {
        t.push_str("Other vehicles:\n");
        for l in &d.traffic {
            let _ = writeln!(
                t,
                "- lane {}: {}; {}.",
                l.lane,
                sighting_text(l.ahead.as_ref(), "ahead"),
                sighting_text(l.behind.as_ref(), "behind")
            );
        }
    }
    if d.neighbours.is_empty() {
        t.push_str("Convoy neighbours: none.\n");
    } else {
        t.push_str("Convoy neighbours:\n");
        for n in &d.neighbours {
            let dir = if n.slot.starts_with("front") {
                "ahead"
            } else {
                "behind"
            };
            let _ = writeln!(
                t,
                "- {}: {}, lane {}, {:.0} m {dir}, {:.0} m/s.",
                n.slot, n.id, n.lane, n.distance, n.speed
            );
        }
    }
    t
}

fn sighting_text(s: Option<&Sighting>, dir: &str) -> String {
    match s {
        None => format!("no vehicle {dir}"),
        Some(s) => {
            let accel = if s.accel <= -0.5 {
                format!(", braking {:.1} m/s²", -s.accel)
            } else if s.accel >= 0.5 {
                format!(", speeding up {:.1} m/s²", s.accel)
            } else {
                String::new()
            };
            format!("{dir} {:.0} m at {:.0} m/s{accel}", s.distance, s.speed)
        }
    }
}

/// A scene reduced to what would change a sensible answer: the ego's lane, target lane
/// and target speed (1 m/s), its speed (2 m/s bands); per lane the nearest vehicle ahead
/// and behind by id, distance band (10 m, nothing beyond 60 m) and speed band (2 m/s);
/// the filled neighbour slots by id.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Fingerprint(Vec<i64>);

impl Fingerprint {
    pub fn of(d: &SceneDescription) -> Self {
        let band = |x: f64, w: f64| (x / w).floor() as i64;
        let e = &d.ego;
        let mut v = vec![
            d.task as i64,
            i64::from(e.lane),
            i64::from(e.target_lane),
            i64::from(e.changing_lanes),
            e.target_speed.round() as i64,
            band(e.speed, 2.0),
        ];
        let id_num_str = |s: &str| {
            s.bytes()
                .fold(0i64, |h, b| h.wrapping_mul(131).wrapping_add(i64::from(b)))
        };
        let id_num = |id: &convoy_proto::VehicleId| id_num_str(id.as_str());
        for l in &d.traffic {
            for s in [&l.ahead, &l.behind] {
                match s {
                    Some(s) if s.distance <= 60.0 => {
                        v.extend([id_num(&s.id), band(s.distance, 10.0), band(s.speed, 2.0)]);
                    }
                    _ => v.push(-1),
                }
            }
        }
        for n in &d.neighbours {
            v.extend([id_num_str(&n.slot), id_num(&n.id), i64::from(n.lane)]);
        }
        Self(v)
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
