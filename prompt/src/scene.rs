//! The scene description as the model reads it ([`text`]), and when a scene has changed
//! materially ([`Fingerprint`]). Every digit the model reads is a token of prompt time on
//! a small CPU model, so the text is terse: whole metres, whole m/s for other vehicles,
//! an acceleration only when it is at least 0.5 m/s², no ids for environment vehicles
//! (the value, built by the agent, keeps all of it, exactly).

use convoy_proto::{Lane, SceneDescription, Sighting, TaskKind, TaskState, WayOut};
use std::fmt::Write as _;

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
    if let Some(ts) = &d.task_state {
        task_text(&mut t, d, ts);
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
            // A peer not heard in the last round is where its last beacon puts it.
            let stale = if n.stale {
                " (not heard: estimated)"
            } else {
                ""
            };
            let _ = writeln!(
                t,
                "- {}: {}, lane {}, {:.0} m {dir}, {:.0} m/s{stale}.",
                n.slot, n.id, n.lane, n.distance, n.speed
            );
        }
    }
    t
}

/// The task's state, one line (scene format `ours/2`): for join and escort the desired
/// lane and whether the lane beside towards it is free; for leave the convoy vehicles in
/// range per lane, the lane to head for and the way out. Like the reference's cue for a
/// CAV with nobody near, it says what the state calls for.
fn task_text(t: &mut String, d: &SceneDescription, ts: &TaskState) {
    let e = &d.ego;
    let side = |lane: Lane| if lane > e.lane { "left" } else { "right" };
    let room = |lane: Lane| {
        ts.beside
            .iter()
            .find(|b| b.lane == lane)
            .is_some_and(|b| b.free)
    };
    let step_to = |lane: Lane, t: &mut String| {
        let s = side(lane);
        if room(lane) {
            let _ = writeln!(t, " Lane {lane} on your {s} is free: change {s}.");
        } else {
            let _ = writeln!(t, " Lane {lane} on your {s} has no room yet: wait.");
        }
    };
    match d.task {
        TaskKind::Join | TaskKind::Escort => {
            let Some(want) = e.desired_lane else {
                return;
            };
            if e.changing_lanes {
                let _ = writeln!(
                    t,
                    "Task: reach lane {want}, your desired lane; you are changing to lane {}.",
                    e.target_lane
                );
            } else if e.lane == want {
                let _ = writeln!(t, "Task: you are in your desired lane {want}: keep it.");
            } else {
                let n = want.abs_diff(e.lane);
                let lanes = if n == 1 { "lane" } else { "lanes" };
                let _ = write!(
                    t,
                    "Task: reach lane {want}, your desired lane, {n} {lanes} to your {}.",
                    side(want)
                );
                let next = if want > e.lane {
                    e.lane + 1
                } else {
                    e.lane - 1
                };
                step_to(next, t);
            }
        }
        TaskKind::Leave => {
            t.push_str("Task: leave. Convoy vehicles in range by lane:");
            for (lane, n) in ts.convoy_per_lane.iter().enumerate() {
                let sep = if lane + 1 == ts.convoy_per_lane.len() {
                    '.'
                } else {
                    ','
                };
                let _ = write!(t, " lane {lane}: {n}{sep}");
            }
            let here = if e.changing_lanes {
                e.target_lane
            } else {
                e.lane
            };
            let in_here = ts
                .convoy_per_lane
                .get(usize::from(here))
                .copied()
                .unwrap_or(0);
            if ts.convoy_per_lane.iter().all(|n| *n == 0) {
                t.push_str(" None is in range.\n");
            } else if let Some(goal) = ts.leave_goal {
                if e.changing_lanes {
                    let _ = writeln!(
                        t,
                        " Head for lane {goal}, which has fewer; you are changing to lane {}.",
                        e.target_lane
                    );
                } else {
                    let next = if goal > e.lane {
                        e.lane + 1
                    } else {
                        e.lane - 1
                    };
                    let _ = write!(t, " Head for lane {goal}, which has fewer.");
                    step_to(next, t);
                }
            } else {
                let lane = if in_here == 0 {
                    "None in your lane"
                } else {
                    "No lane has fewer"
                };
                match ts.way_out {
                    Some(WayOut::Ahead) => {
                        let _ = writeln!(t, " {lane}: speed up to get ahead of the convoy.");
                    }
                    Some(WayOut::Behind) => {
                        let _ = writeln!(t, " {lane}: slow down to fall behind the convoy.");
                    }
                    None => {
                        let _ = writeln!(t, " {lane}.");
                    }
                }
            }
        }
        TaskKind::Avoid | TaskKind::Left => {}
    }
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
/// the filled neighbour slots by id; the task's state (which lane beside is free, the
/// leaver's convoy vehicles per lane and way out).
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
        if let Some(ts) = &d.task_state {
            v.extend(
                ts.beside
                    .iter()
                    .map(|b| i64::from(b.lane) * 2 + i64::from(b.free)),
            );
            v.extend(ts.convoy_per_lane.iter().map(|n| i64::from(*n)));
            v.push(ts.leave_goal.map_or(-1, i64::from));
            v.push(ts.way_out.map_or(-1, |w| w as i64));
        }
        Self(v)
    }
}
