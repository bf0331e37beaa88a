//! The scene description (REFERENCE, Prompts: scenario description): what the agent
//! knows, as a value for the decision log ([`describe`]) and as compact text for the
//! model ([`text`]; the text and [`Fingerprint`], which says when a scene has changed
//! materially, live in `convoy-prompt`, which the coordinator's write-back shares).

use crate::policy::{
    convoy_count, convoy_in_range, leave_goal, nearest_ahead, nearest_behind, Rules, Scene,
};
pub use convoy_prompt::scene::{text, Fingerprint};
use convoy_proto::{
    EgoDescription, Lane, LaneRoom, LaneTraffic, NeighbourSighting, SceneDescription, Sighting,
    TaskKind, TaskState, VehicleState,
};

/// Environment vehicles the reference's scene looks at: the nearest ten its perception
/// holds (`sumo/convoyVehicle.py`, `find_surround_evs`).
const REFERENCE_SURROUND: usize = 10;

/// The description of `s`. Traffic is described for the avoid task (as in the
/// reference), and for the other tasks whenever an environment vehicle is perceived;
/// under [`crate::params::Switches::reference_scene_text`] as the reference finds it.
pub fn describe(s: &Scene<'_>) -> SceneDescription {
    let ego = s.ego;
    let sighting = |v: &VehicleState| Sighting {
        id: v.id.clone(),
        x: round(v.x, 2),
        distance: round((v.x - ego.x).abs(), 2),
        speed: round(v.speed, 2),
        accel: round(v.accel, 2),
    };
    let traffic = if s.params.switches.reference_scene_text {
        reference_traffic(s)
            .into_iter()
            .map(|(lane, ahead, behind)| LaneTraffic {
                lane,
                ahead: ahead.map(sighting),
                behind: behind.map(sighting),
            })
            .collect()
    } else if s.task() == TaskKind::Avoid || !s.env.is_empty() {
        (0..s.road.lanes)
            .map(|lane| LaneTraffic {
                lane,
                ahead: nearest_ahead(ego, s.speed, lane, s.road, s.env)
                    .map(|g| sighting(g.vehicle)),
                behind: nearest_behind(ego, s.speed, lane, s.road, s.env)
                    .map(|g| sighting(g.vehicle)),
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
            target_speed: round(p.target_speed, 2),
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
            y: round(ego.y - (s.road.lane0_y - s.road.lane_width / 2.0), 2),
            speed: round(s.speed, 2),
            target_speed: round(s.target_speed, 2),
            target_lane: s.target_lane,
            changing_lanes: s.changing_lanes,
            desired_lane: s.assignment.desired_lane,
        },
        traffic,
        neighbours,
        task_state: (!s.params.switches.reference_scene_text)
            .then(|| task_state(s))
            .flatten(),
    }
}

/// The task's state for join, escort and leave (avoid's scene is its traffic): the lanes
/// beside and whether the traffic leaves room in each, as the `rules` backend judges it;
/// for leave, the convoy vehicles in range per lane, the lane to head for and the
/// sooner way out.
fn task_state(s: &Scene<'_>) -> Option<TaskState> {
    if !matches!(
        s.task(),
        TaskKind::Join | TaskKind::Escort | TaskKind::Leave
    ) {
        return None;
    }
    let rules = Rules::default();
    let beside = [s.lane.checked_sub(1), s.lane.checked_add(1)]
        .into_iter()
        .flatten()
        .filter(|l| *l < s.road.lanes)
        .map(|lane| LaneRoom {
            lane,
            free: rules.room_in(s, lane),
        })
        .collect();
    let (convoy_per_lane, leave_goal, way_out) = if s.task() == TaskKind::Leave {
        let convoy = convoy_in_range(s);
        let per_lane = (0..s.road.lanes)
            .map(|l| u32::try_from(convoy_count(&convoy, l)).unwrap_or(u32::MAX))
            .collect();
        let goal = leave_goal(s, &convoy);
        let way = (goal.is_none() && !convoy.is_empty()).then(|| rules.way_out(s, &convoy));
        (per_lane, goal, way)
    } else {
        (Vec::new(), None, None)
    };
    Some(TaskState {
        beside,
        convoy_per_lane,
        leave_goal,
        way_out,
    })
}

/// The reference's traffic slots (`reasoning/scenarioDescription.py`,
/// `processSurroundEVs`): per lane the nearest of the ten nearest perceived environment
/// vehicles ahead (Δx ≥ 0) and behind by SUMO's lane, for the tasks whose scene the
/// reference describes traffic in; none for the others.
fn reference_traffic<'a>(
    s: &Scene<'a>,
) -> Vec<(Lane, Option<&'a VehicleState>, Option<&'a VehicleState>)> {
    if !convoy_prompt::reference::describes_traffic(s.task()) {
        return Vec::new();
    }
    let ego = s.ego;
    // The perception lists the nearest first, but the CAVs the last round should have
    // brought and did not (obstacles the brain adds) come after it.
    let mut near: Vec<&VehicleState> = s.env.iter().filter(|v| v.id != ego.id).collect();
    near.sort_by(|a, b| (a.x - ego.x).abs().total_cmp(&(b.x - ego.x).abs()));
    near.truncate(REFERENCE_SURROUND);
    (0..s.road.lanes)
        .map(|lane| {
            let in_lane = || near.iter().copied().filter(move |v| v.lane == lane);
            let ahead = in_lane()
                .filter(|v| v.x - ego.x >= 0.0)
                .min_by(|a, b| a.x.total_cmp(&b.x));
            let behind = in_lane()
                .filter(|v| v.x - ego.x < 0.0)
                .max_by(|a, b| a.x.total_cmp(&b.x));
            (lane, ahead, behind)
        })
        .collect()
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
    use convoy_proto::WayOut;

    fn scene_text(
        env: &[convoy_proto::VehicleState],
        nb: &Neighbours,
        task: TaskKind,
    ) -> (SceneDescription, String) {
        let d = describe_with(env, nb, task, &Params::default());
        let t = text(&d);
        (d, t)
    }

    fn describe_with(
        env: &[convoy_proto::VehicleState],
        nb: &Neighbours,
        task: TaskKind,
        p: &Params,
    ) -> SceneDescription {
        describe_among(env, nb, &[], task, p)
    }

    fn describe_among(
        env: &[convoy_proto::VehicleState],
        nb: &Neighbours,
        peers: &[crate::peers::Peer],
        task: TaskKind,
        p: &Params,
    ) -> SceneDescription {
        let ego = vehicle("veh3", 120.0, 1, 24.8);
        let r = road();
        let assignment = convoy_proto::Assignment {
            desired_lane: Some(0),
            ..convoy_proto::Assignment::plain(task)
        };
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
            peers,
            assignment: &assignment,
            params: p,
        };
        describe(&s)
    }

    #[test]
    fn the_reference_scene_takes_the_ten_nearest_by_sumo_lane_and_only_when_avoiding() {
        let mut p = Params::default();
        p.switches.reference_scene_text = true;
        // Ten vehicles just ahead in lane 0, an eleventh-nearest one in lane 2.
        let mut env: Vec<_> = (0..10)
            .map(|i| vehicle(&format!("env{i}"), 121.0 + f64::from(i), 0, 20.0))
            .collect();
        env.push(vehicle("env10", 140.0, 2, 22.0));
        let nb = Neighbours {
            back: Some(crate::peers::Peer {
                target_speed: 27.0,
                ..peer(1, 110.0, 1)
            }),
            ..Neighbours::default()
        };
        let d = describe_with(&env, &nb, TaskKind::Avoid, &p);
        let slot = |lane: usize| d.traffic[lane].ahead.as_ref().map(|s| s.id.to_string());
        assert_eq!(slot(0).as_deref(), Some("env0"));
        assert_eq!(slot(2), None, "the eleventh-nearest is not among their ten");
        let ours = describe_with(&env, &nb, TaskKind::Avoid, &Params::default());
        assert_eq!(
            ours.traffic[2]
                .ahead
                .as_ref()
                .map(|s| s.id.to_string())
                .as_deref(),
            Some("env10")
        );
        // What their text needs beyond ours: y, the desired lane, neighbours' targets.
        // y from the road's right edge: lane 1's centre is a lane and a half from it.
        assert_eq!(d.ego.y, round(1.5 * road().lane_width, 2));
        assert_eq!(d.ego.desired_lane, Some(0));
        assert_eq!(d.neighbours[0].target_speed, 27.0);
        // No traffic outside the avoid task, however much is perceived.
        assert!(describe_with(&env, &nb, TaskKind::Join, &p)
            .traffic
            .is_empty());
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
    #[test]
    fn a_join_scene_states_the_desired_lane_and_whether_the_lane_towards_it_is_free() {
        let nb = Neighbours::default();
        let (d, t) = scene_text(&[], &nb, TaskKind::Join);
        assert!(
            t.contains(
                "keeping your lane.\nTask: reach lane 0, your desired lane, 1 lane to your right. \
                 Lane 0 on your right is free: change right.\nConvoy neighbours: none.\n"
            ),
            "{t}"
        );
        // A vehicle 3 m ahead in lane 0: no room, and the fingerprint sees it (the model
        // is asked again once the room is there).
        let close = [vehicle("env1", 123.0, 0, 24.0)];
        let (d_close, t) = scene_text(&close, &nb, TaskKind::Join);
        assert!(
            t.contains("Lane 0 on your right has no room yet: wait.\n"),
            "{t}"
        );
        assert_ne!(Fingerprint::of(&d), Fingerprint::of(&d_close));
        // Escort states it the same way; avoid has no task line.
        assert!(scene_text(&[], &nb, TaskKind::Escort)
            .1
            .contains("Task: reach lane 0"));
        let (avoid, t) = scene_text(&[], &nb, TaskKind::Avoid);
        assert!(avoid.task_state.is_none() && !t.contains("Task:"), "{t}");
        // Under the reference's scene text there is none either.
        let mut p = Params::default();
        p.switches.reference_scene_text = true;
        assert!(describe_with(&[], &nb, TaskKind::Join, &p)
            .task_state
            .is_none());
    }

    #[test]
    fn a_join_scene_in_the_desired_lane_says_keep_it() {
        let p = Params::default();
        let ego = vehicle("veh3", 120.0, 0, 24.8);
        let r = road();
        let assignment = convoy_proto::Assignment {
            desired_lane: Some(0),
            ..convoy_proto::Assignment::plain(TaskKind::Join)
        };
        let nb = Neighbours::default();
        let s = Scene {
            step: 40,
            ego: &ego,
            speed: 24.8,
            lane: 0,
            target_lane: 0,
            target_speed: 25.0,
            changing_lanes: false,
            road: &r,
            env: &[],
            neighbours: &nb,
            peers: &[],
            assignment: &assignment,
            params: &p,
        };
        let t = text(&describe(&s));
        assert!(
            t.contains("Task: you are in your desired lane 0: keep it.\n"),
            "{t}"
        );
        let s = Scene {
            lane: 1,
            target_lane: 0,
            changing_lanes: true,
            ..s
        };
        let t = text(&describe(&s));
        assert!(
            t.contains("Task: reach lane 0, your desired lane; you are changing to lane 0.\n"),
            "{t}"
        );
    }

    #[test]
    fn a_leave_scene_counts_the_convoy_per_lane_and_names_the_way_out() {
        let p = Params::default();
        let nb = Neighbours::default();
        // veh3 in lane 1 with two convoy vehicles in its lane behind it, one in lane 2,
        // one out of range.
        let peers = [
            peer(1, 100.0, 1),
            peer(2, 90.0, 1),
            peer(4, 110.0, 2),
            peer(5, 300.0, 1),
        ];
        let d = describe_among(&[], &nb, &peers, TaskKind::Leave, &p);
        let ts = d.task_state.as_ref().unwrap();
        assert_eq!(ts.convoy_per_lane, [0, 2, 1]);
        assert_eq!(ts.leave_goal, Some(0), "the fewest");
        assert_eq!(ts.way_out, None, "a lane to head for comes first");
        let t = text(&d);
        assert!(
            t.contains(
                "Task: leave. Convoy vehicles in range by lane: lane 0: 0, lane 1: 2, lane 2: 1. \
                 Head for lane 0, which has fewer. Lane 0 on your right is free: change right.\n"
            ),
            "{t}"
        );
        // The lane with none, not the one with more.
        let left = [peer(1, 100.0, 1), peer(2, 90.0, 0), peer(4, 110.0, 0)];
        let d = describe_among(&[], &nb, &left, TaskKind::Leave, &p);
        assert_eq!(d.task_state.as_ref().unwrap().leave_goal, Some(2));
        assert!(
            text(&d).contains(
                "Head for lane 2, which has fewer. Lane 2 on your left is free: change left.\n"
            ),
            "{}",
            text(&d)
        );
        // Alone in its lane, with the convoy behind: speed up to get ahead of it (60 m
        // beyond the front at +5 m/s, against 60 m behind the rear at -10 m/s).
        let alone = [peer(1, 100.0, 2), peer(2, 90.0, 2)];
        let d = describe_among(&[], &nb, &alone, TaskKind::Leave, &p);
        assert_eq!(d.task_state.as_ref().unwrap().way_out, Some(WayOut::Ahead));
        assert!(
            text(&d).contains("None in your lane: speed up to get ahead of the convoy.\n"),
            "{}",
            text(&d)
        );
        let behind_it = [peer(1, 200.0, 2), peer(2, 170.0, 2)];
        let d = describe_among(&[], &nb, &behind_it, TaskKind::Leave, &p);
        assert_eq!(d.task_state.as_ref().unwrap().way_out, Some(WayOut::Behind));
        assert!(text(&d).contains("slow down to fall behind the convoy"));
        let gone = describe_among(&[], &nb, &[peer(5, 300.0, 1)], TaskKind::Leave, &p);
        assert!(text(&gone).contains("lane 2: 0. None is in range.\n"));
    }
}
