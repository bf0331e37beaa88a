//! The per-step trajectory planner: the graph term G over the six neighbours, speed
//! coordination, and the keep-lane / lane-change lateral rules (REFERENCE, Planner).

use crate::neighbours::{Neighbours, Slot};
use crate::params::{bound, GraphTerm, Params};
use crate::peers::Peer;
use convoy_proto::{Lane, RoadInfo, TaskKind, VehicleState};

/// Where the CAV goes this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    /// New front-bumper position, m.
    pub x: f64,
    pub y: f64,
    /// Radians, 0 = +x, counter-clockwise positive.
    pub heading: f64,
    /// The longitudinal speed driven this step, m/s: target speed + G, never below 0
    /// (the reference does not say; a CAV never backs up here).
    pub planned_speed: f64,
    /// The planner's lane (for `moveToXY`).
    pub lane: Lane,
}

/// One CAV's planner state, carried from step to step.
#[derive(Debug, Clone, PartialEq)]
pub struct Planner {
    /// The graph term, m/s.
    g: f64,
    /// Last step's lateral speed, m/s, + = left.
    lateral: f64,
    /// Last step's longitudinal speed, m/s.
    speed: f64,
    lane: Lane,
    target_lane: Lane,
    target_speed: f64,
    task: TaskKind,
}

impl Planner {
    /// A planner for a CAV where SUMO reports it: its lane as target lane, the desired
    /// speed as target speed, G = 0, no lateral motion.
    pub fn new(ego: &VehicleState, p: &Params) -> Self {
        Self {
            g: 0.0,
            lateral: 0.0,
            speed: ego.speed,
            lane: ego.lane,
            target_lane: ego.lane,
            target_speed: p.desired_speed,
            task: TaskKind::Avoid,
        }
    }

    /// New targets, as the decoder left them.
    pub fn set_targets(&mut self, target_lane: Lane, target_speed: f64) {
        self.target_lane = target_lane;
        self.target_speed = target_speed;
    }

    /// The task decides whether speed coordination runs (avoid and escort).
    pub fn set_task(&mut self, task: TaskKind) {
        self.task = task;
    }

    pub fn g(&self) -> f64 {
        self.g
    }
    pub fn lateral_speed(&self) -> f64 {
        self.lateral
    }
    /// Last step's planned longitudinal speed (SUMO's initial speed before any step).
    pub fn speed(&self) -> f64 {
        self.speed
    }
    pub fn lane(&self) -> Lane {
        self.lane
    }
    pub fn target_lane(&self) -> Lane {
        self.target_lane
    }
    pub fn target_speed(&self) -> f64 {
        self.target_speed
    }
    pub fn task(&self) -> TaskKind {
        self.task
    }
    /// Whether a lane change is under way (target lane ≠ the planner's lane).
    pub fn changing_lanes(&self) -> bool {
        self.target_lane != self.lane
    }

    /// Takes the target lane as the lane once SUMO reports the ego in it (idempotent;
    /// [`Planner::step`] does it first too).
    pub fn sync_lane(&mut self, ego: &VehicleState) {
        if ego.lane == self.target_lane {
            self.lane = self.target_lane;
        }
    }

    /// One step from `ego` as SUMO reports it.
    pub fn step(
        &mut self,
        ego: &VehicleState,
        road: &RoadInfo,
        nb: &Neighbours,
        env: &[VehicleState],
        peers: &[Peer],
        p: &Params,
    ) -> Plan {
        self.sync_lane(ego);
        if matches!(self.task, TaskKind::Avoid | TaskKind::Escort) {
            // With `guard_followers`, not with a front that is heading for another lane.
            let target_lane = self.target_lane;
            let leaving = |f: &&Peer| p.guard_followers && f.target_lane != target_lane;
            let passes = |f: &&Peer| p.switches.coordinate_any_front || f.task == TaskKind::Avoid;
            if let Some(front) = nb.front.as_ref().filter(|f| !leaving(f) && passes(f)) {
                let blended = self.target_speed + p.w_v * (front.target_speed - self.target_speed);
                let (lo, hi) = p.target_speed_range(road);
                self.target_speed = bound(blended, lo, hi);
            }
        }
        // A leaving CAV with no convoy vehicle ahead or behind in its lane drives on its
        // own (the others skip it already once it lacks either); one that has left has
        // no neighbours. The reference's leaver keeps its graph term.
        let raw = if p.switches.leaver_drives_alone && self.task == TaskKind::Leave && !nb.linked()
        {
            0.0
        } else {
            graph_term(ego.x, nb, p)
        };
        let limited = bound(raw, self.g - p.g_fall * p.dt, self.g + p.g_rise * p.dt);
        self.g = bound(limited, p.g_min(), p.g_max);

        let mut long = finite_or(self.target_speed + self.g, 0.0).max(0.0);
        if p.longitudinal_guard {
            if let Some(cap) = guard_speed(ego, self.lane, self.target_lane, env, peers, p) {
                // As hard as it takes: convoy leaders are moved kinematically and can
                // slow down at any rate, so a guard bounded to a physical deceleration
                // lets the gap collapse behind them (seen with a 9 m/s² bound: veh4
                // into veh6, local backend, seed 8).
                long = long.min(finite_or(cap, 0.0).max(0.0));
            }
        }
        let lat = finite_or(self.lateral_speed_for(ego, road, env, peers, p), 0.0);
        self.speed = long;
        self.lateral = lat;
        Plan {
            x: ego.x + p.dt * long,
            y: ego.y + p.dt * lat,
            heading: heading(lat, long, p),
            planned_speed: long,
            lane: self.lane,
        }
    }

    fn lateral_speed_for(
        &self,
        ego: &VehicleState,
        road: &RoadInfo,
        env: &[VehicleState],
        peers: &[Peer],
        p: &Params,
    ) -> f64 {
        let dir: i16 = match self.target_lane.cmp(&self.lane) {
            std::cmp::Ordering::Greater => 1,
            std::cmp::Ordering::Less => -1,
            std::cmp::Ordering::Equal => 0,
        };
        let next = i16::from(self.lane) + dir;
        let next = Lane::try_from(next).unwrap_or(self.lane);
        if dir == 0 {
            return self.keep_lane(ego.y, road, p);
        }
        let half = road.lane_width / 2.0;
        let line = (road.lane_center(self.lane) + road.lane_center(next)) / 2.0;
        let d_line = (ego.y - line).abs().min(half);
        let toward = p.w_y * (p.lane_change_reach - d_line);
        let change = f64::from(dir) * toward.max(f64::from(dir) * self.lateral);
        let held_by = if p.switches.hold_counts_env { env } else { &[] };
        if next_lane_occupied(ego, next, held_by, peers, p.hold_window) {
            // The reference's hold pulls back to the lane centre only from off it; at
            // the exact centre its lane-change speed of the step stands.
            if p.switches.held_change_moves_at_centre && road.lane_center(self.lane) == ego.y {
                return change;
            }
            return self.keep_lane(ego.y, road, p);
        }
        change
    }

    /// 1.8 · (1.8 − d) towards the centre of the planner's lane, d the distance to the
    /// nearer lane line: on a 3.6 m lane that is w_y times the offset from the centre
    /// (used outside the lane band too). At the exact centre the last lateral speed is
    /// kept, as in the reference.
    fn keep_lane(&self, y: f64, road: &RoadInfo, p: &Params) -> f64 {
        let offset = road.lane_center(self.lane) - y;
        if offset == 0.0 {
            self.lateral
        } else {
            p.w_y * offset
        }
    }
}

/// The heading of a step that moves `lat` m/s sideways and `long` m/s along the road:
/// the reference's atan2(lat, long), which turns a stopped CAV with any lateral motion
/// left (a lane change finishing, the lane-keeping rule's last millimetres) to ±90°, and
/// its box across the neighbouring lane (SUMO turns it; the referee then sees a
/// collision). With the safety additions (`Params::shield`), the longitudinal speed in
/// it is at least `HEADING_FLOOR`: a car at a standstill does not yaw across the road.
fn heading(lat: f64, long: f64, p: &Params) -> f64 {
    if p.shield {
        lat.atan2(long.max(HEADING_FLOOR))
    } else {
        lat.atan2(long)
    }
}

/// m/s; see [`heading`].
const HEADING_FLOOR: f64 = 1.0;

/// Whether a vehicle other than `ego` is in `lane` within ± `window` m along the road.
pub fn next_lane_occupied(
    ego: &VehicleState,
    lane: Lane,
    env: &[VehicleState],
    peers: &[Peer],
    window: f64,
) -> bool {
    let near = |x: f64| (x - ego.x).abs() <= window;
    env.iter()
        .any(|v| v.id != ego.id && v.lane == lane && near(v.x))
        || peers
            .iter()
            .any(|v| v.id != ego.id && v.lane == lane && near(v.x))
}

/// The per-step longitudinal guard (SPEC §9; `Params::longitudinal_guard`): the highest
/// speed at which the ego can still brake at `guard_brake` to the speed of the nearest
/// vehicle ahead in its path before the bumper gap falls below the kept gap, or `None`
/// with nobody ahead. In the path: in the ego's lane as SUMO reports it, in the
/// planner's lane or target lane, or laterally overlapping the ego (a vehicle half-way
/// through a lane change). Kept gap: `guard_min_gap`, plus `guard_headway` seconds of the
/// leader's speed behind an environment vehicle. Inside the kept gap the cap is below
/// the leader's speed, so the gap opens again.
pub fn guard_speed(
    ego: &VehicleState,
    lane: Lane,
    target_lane: Lane,
    env: &[VehicleState],
    peers: &[Peer],
    p: &Params,
) -> Option<f64> {
    // In the ego's own lane (or overlapping it), a vehicle is a leader as soon as its
    // front is ahead; in the lane it is heading for, only once it is wholly ahead (one
    // alongside is the lane-change hold's business, not a reason to brake).
    let in_path = |id: &convoy_proto::VehicleId, l: Lane, y: f64, width: f64, gap: f64| {
        let here = l == ego.lane || (y - ego.y).abs() < (width + ego.width) / 2.0 + 0.3;
        id != &ego.id && (here || ((l == lane || l == target_lane) && gap > 0.0))
    };
    let env_ahead = env
        .iter()
        .map(|v| (v, v.x - v.length - ego.x))
        .filter(|(v, gap)| v.x > ego.x && in_path(&v.id, v.lane, v.y, v.width, *gap))
        .map(|(v, gap)| (gap, v.speed, p.guard_headway));
    let peers_ahead = peers
        .iter()
        .map(|v| (v, v.x - ego.length - ego.x))
        .filter(|(v, gap)| v.x > ego.x && in_path(&v.id, v.lane, v.y, ego.width, *gap))
        .map(|(v, gap)| (gap, v.speed, 0.0));
    env_ahead
        .chain(peers_ahead)
        .map(|(gap, v_lead, headway)| {
            let v_lead = v_lead.max(0.0);
            let spare = gap - p.guard_min_gap - headway * v_lead;
            if spare >= 0.0 {
                v_lead + (2.0 * p.guard_brake * spare).sqrt()
            } else {
                v_lead + spare / p.guard_relax.max(1e-3)
            }
        })
        .filter(|v| v.is_finite())
        .reduce(f64::min)
}

/// G before rate limiting, from the used slots' errors: front w_f·(Δx − D), back
/// w_b·(Δx + D), adjacent fronts w·(Δx − D/2), adjacent backs w·(Δx + D/2), Δx = x_n −
/// x_ego; their mean, their sum, or shaped ([`GraphTerm`]). A joining or leaving
/// neighbour is skipped unless it has both a same-lane front and a same-lane back
/// (REFERENCE, and the authors' `graph_force`). 0 with none.
pub fn graph_term(ego_x: f64, nb: &Neighbours, p: &Params) -> f64 {
    let d = p.d_safe;
    let (sum, weights, used) = nb
        .iter()
        .filter(|(_, n)| n.enclosed || !matches!(n.task, TaskKind::Join | TaskKind::Leave))
        .map(|(slot, n)| {
            let dx = n.x - ego_x;
            match slot {
                Slot::Front => (p.w_f, dx - d),
                Slot::Back => (p.w_b, dx + d),
                Slot::FrontLeft => (p.w_fl, dx - d / 2.0),
                Slot::FrontRight => (p.w_fr, dx - d / 2.0),
                Slot::BackLeft => (p.w_bl, dx + d / 2.0),
                Slot::BackRight => (p.w_br, dx + d / 2.0),
            }
        })
        .fold((0.0, 0.0, 0u32), |(s, ws, n), (w, e)| {
            (s + w * e, ws + w, n + 1)
        });
    let g = match p.graph_term {
        _ if used == 0 => 0.0,
        GraphTerm::Mean => sum / f64::from(used),
        GraphTerm::Sum => sum,
        GraphTerm::Shaped if weights > 0.0 => {
            let e = sum / weights;
            let linear = p.shaped_gain * weights * e.abs();
            let brakeable = (2.0 * p.shaped_brake.max(0.0) * e.abs()).sqrt();
            e.signum() * linear.min(brakeable)
        }
        GraphTerm::Shaped => 0.0,
    };
    finite_or(g, 0.0)
}

fn finite_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        fallback
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Switches;
    use crate::peers::fixtures::{peer, road, vehicle, y_of};

    fn setup(lane: Lane) -> (VehicleState, Planner, Params) {
        let ego = vehicle("veh5", 100.0, lane, 25.0);
        let p = Params::default();
        let planner = Planner::new(&ego, &p);
        (ego, planner, p)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn graph_term_is_the_mean_of_the_slot_errors() {
        let p = Params::default();
        let nb = Neighbours {
            front: Some(peer(7, 112.0, 1)),       // 2 · (12 − 10) = 4
            back: Some(peer(3, 91.0, 1)),         // 1 · (−9 + 10) = 1
            front_right: Some(peer(6, 103.0, 0)), // 1 · (3 − 5) = −2
            back_left: Some(peer(9, 90.0, 2)),    // 0.1 · (−10 + 5) = −0.5
            ..Neighbours::default()
        };
        assert!(close(graph_term(100.0, &nb, &p), 2.5 / 4.0));
        assert_eq!(graph_term(100.0, &Neighbours::default(), &p), 0.0);
        let summed = Params {
            graph_term: GraphTerm::Sum,
            ..p.clone()
        };
        assert!(close(graph_term(100.0, &nb, &summed), 2.5));
        assert_eq!(graph_term(100.0, &Neighbours::default(), &summed), 0.0);
        // A joining neighbour is skipped unless its beacon says it has both a same-lane
        // front and a same-lane back ([`Neighbours::enclosed`]).
        let mut joiner = peer(9, 90.0, 2);
        joiner.task = TaskKind::Join;
        joiner.enclosed = false;
        let nb = Neighbours {
            back_left: Some(joiner.clone()),
            ..nb
        };
        assert!(close(graph_term(100.0, &nb, &p), 3.0 / 3.0));
        // Enclosed, it counts: −0.5 again.
        joiner.enclosed = true;
        let with = Neighbours {
            back_left: Some(joiner.clone()),
            ..nb.clone()
        };
        assert!(close(graph_term(100.0, &with, &p), 2.5 / 4.0));
        // A leaving one likewise; an avoiding one counts either way.
        for (task, used) in [(TaskKind::Leave, false), (TaskKind::Avoid, true)] {
            joiner.task = task;
            joiner.enclosed = false;
            let nb = Neighbours {
                back_left: Some(joiner.clone()),
                ..nb.clone()
            };
            let want = if used { 2.5 / 4.0 } else { 3.0 / 3.0 };
            assert!(close(graph_term(100.0, &nb, &p), want), "{task:?}");
        }
    }

    #[test]
    fn shaped_graph_term_is_linear_near_the_formation_and_brakeable_far_from_it() {
        let p = Params {
            graph_term: GraphTerm::Shaped,
            ..Params::default()
        };
        // The slots of the mean test: Σ w·e = 2.5 over Σ w = 4.1, ē = 0.61 m; linear
        // 4 · 4.1 · ē = 10 m/s, brakeable √(2 · 1.5 · ē) = 1.35 m/s.
        let nb = Neighbours {
            front: Some(peer(7, 112.0, 1)),
            back: Some(peer(3, 91.0, 1)),
            front_right: Some(peer(6, 103.0, 0)),
            back_left: Some(peer(9, 90.0, 2)),
            ..Neighbours::default()
        };
        let e: f64 = 2.5 / 4.1;
        assert!(close(graph_term(100.0, &nb, &p), (3.0 * e).sqrt()));
        // 1 mm behind its place: the linear branch, 4 · w_f · 0.001.
        let near = Neighbours {
            front: Some(peer(7, 110.001, 1)),
            ..Neighbours::default()
        };
        assert!((graph_term(100.0, &near, &p) - 0.008).abs() < 1e-9);
        // 20 m ahead of the one behind: slow down by √(2 · 1.5 · 10).
        let far = Neighbours {
            back: Some(peer(3, 80.0, 1)),
            ..Neighbours::default()
        };
        assert!(close(graph_term(100.0, &far, &p), -(30.0f64).sqrt()));
        assert_eq!(graph_term(100.0, &Neighbours::default(), &p), 0.0);
    }

    /// A follower starting `gap` m behind a leader that holds 25 m/s in its lane, moved
    /// as planned: the closest it gets (m) and the first step after which its spacing
    /// error stays below 0.01 m.
    fn follow(law: GraphTerm, gap: f64) -> (f64, Option<usize>) {
        let p = Params {
            graph_term: law,
            ..Params::default()
        };
        let (mut ego, mut pl, _) = setup(1);
        let mut leader = peer(7, ego.x + gap, 1);
        let (mut closest, mut settled) = (f64::INFINITY, None);
        for step in 0..2000 {
            let nb = Neighbours {
                front: Some(leader.clone()),
                ..Neighbours::default()
            };
            let plan = pl.step(&ego, &road(), &nb, &[], &[], &p);
            ego.x = plan.x;
            leader.x += 25.0 * p.dt;
            let spacing = leader.x - ego.x;
            closest = closest.min(spacing);
            if (spacing - p.d_safe).abs() >= 0.01 {
                settled = None;
            } else if settled.is_none() {
                settled = Some(step);
            }
        }
        (closest, settled)
    }

    #[test]
    fn the_shaped_law_closes_a_gap_without_overshoot_and_sooner() {
        // 10 m too far back. The paper's law, rate-limited, overshoots into the 10 m
        // spacing; the shaped one comes to it from behind and settles first.
        let (closest_mean, settled_mean) = follow(GraphTerm::Mean, 20.0);
        let (closest_shaped, settled_shaped) = follow(GraphTerm::Shaped, 20.0);
        assert!(
            closest_mean < 9.5,
            "mean overshoots: closest {closest_mean}"
        );
        assert!(
            closest_shaped > 10.0 - 0.01,
            "shaped: closest {closest_shaped}"
        );
        let (m, s) = (settled_mean.unwrap(), settled_shaped.unwrap());
        assert!(s < m, "shaped settles at step {s}, mean at {m}");
    }

    #[test]
    fn g_is_rate_limited_and_bounded() {
        let (ego, mut pl, p) = setup(1);
        let far_ahead = Neighbours {
            front: Some(peer(7, 160.0, 1)),
            ..Neighbours::default()
        };
        let plan = pl.step(&ego, &road(), &far_ahead, &[], &[], &p);
        assert!(close(pl.g(), 2.0 * 0.025), "rises by 2·dt");
        assert!(close(plan.planned_speed, 25.0 + 0.05));
        for _ in 0..1000 {
            pl.step(&ego, &road(), &far_ahead, &[], &[], &p);
        }
        assert!(close(pl.g(), 5.0), "capped at 5");
        let far_behind = Neighbours {
            back: Some(peer(3, 41.0, 1)),
            ..Neighbours::default()
        };
        pl.step(&ego, &road(), &far_behind, &[], &[], &p);
        assert!(close(pl.g(), 5.0 - 4.0 * 0.025), "falls by 4·dt");
        for _ in 0..2000 {
            pl.step(&ego, &road(), &far_behind, &[], &[], &p);
        }
        assert!(close(pl.g(), -25.0), "floored at −desired speed");
    }

    #[test]
    fn speed_coordination_blends_half_each_step() {
        let (ego, mut pl, p) = setup(1);
        pl.set_targets(1, 20.0);
        let mut front = peer(7, 110.0, 1); // at D: no G
        front.target_speed = 24.0;
        let nb = Neighbours {
            front: Some(front),
            ..Neighbours::default()
        };
        pl.step(&ego, &road(), &nb, &[], &[], &p);
        assert!(close(pl.target_speed(), 22.0));
        pl.step(&ego, &road(), &nb, &[], &[], &p);
        assert!(close(pl.target_speed(), 23.0));
        // Not with a front that is heading for another lane (unless reproducing the
        // reference), and not for the join task.
        let mut leaving = nb.front.clone().unwrap();
        leaving.target_lane = 2;
        leaving.target_speed = 30.0;
        let nb_leaving = Neighbours {
            front: Some(leaving),
            ..Neighbours::default()
        };
        pl.step(&ego, &road(), &nb_leaving, &[], &[], &p);
        assert!(close(pl.target_speed(), 23.0));
        let reference = Params {
            guard_followers: false,
            ..p.clone()
        };
        pl.step(&ego, &road(), &nb_leaving, &[], &[], &reference);
        assert!(close(pl.target_speed(), 26.5));
        pl.set_targets(1, 23.0);
        pl.set_task(TaskKind::Join);
        pl.step(&ego, &road(), &nb, &[], &[], &p);
        assert!(close(pl.target_speed(), 23.0));
    }

    #[test]
    fn keep_lane_steers_toward_the_centre_and_rests_there() {
        let (mut ego, mut pl, p) = setup(1);
        let plan = pl.step(&ego, &road(), &Neighbours::default(), &[], &[], &p);
        assert_eq!((plan.y, plan.heading), (ego.y, 0.0));
        assert!(close(plan.x, 100.0 + 25.0 * 0.025));
        ego.y = y_of(1) + 0.5; // left of centre: d = 1.3, speed 1.8 · 0.5 to the right
        let plan = pl.step(&ego, &road(), &Neighbours::default(), &[], &[], &p);
        assert!(close(pl.lateral_speed(), -0.9));
        assert!(close(plan.y, ego.y - 0.9 * 0.025));
        assert!(close(plan.heading, (-0.9f64).atan2(25.0)));
        ego.y = y_of(1) - 0.2;
        pl.step(&ego, &road(), &Neighbours::default(), &[], &[], &p);
        assert!(close(pl.lateral_speed(), 0.36));
    }

    /// Runs a left lane change from lane 1's centre, moving the ego as planned and
    /// letting "SUMO" report the lane the front bumper is in.
    fn run_lane_change(env: &[VehicleState], steps: usize) -> (Planner, Vec<f64>, VehicleState) {
        let (mut ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        let mut lats = Vec::new();
        for _ in 0..steps {
            let plan = pl.step(&ego, &road(), &Neighbours::default(), env, &[], &p);
            lats.push(pl.lateral_speed());
            ego.x = plan.x;
            ego.y = plan.y;
            ego.lane = road().lane_at(ego.y);
        }
        (pl, lats, ego)
    }

    #[test]
    fn a_lane_change_speeds_up_monotonically_and_switches_lane() {
        let (pl, lats, ego) = run_lane_change(&[], 400);
        assert!(close(lats[0], 1.8 * (2.0 - 1.8)), "starts at 0.36 m/s");
        let switched = (0..lats.len())
            .find(|&i| lats[i] < lats[i.saturating_sub(1)])
            .expect("the keep-lane rule takes over once in lane 2");
        assert!(lats[..switched].windows(2).all(|w| w[1] >= w[0]));
        assert!(
            lats[switched - 1] >= 1.8 * 2.0 - 0.1,
            "≈ 3.6 m/s at the line"
        );
        assert_eq!((pl.lane(), pl.target_lane()), (2, 2));
        assert!(
            (ego.y - y_of(2)).abs() < 0.01,
            "centred in lane 2: {}",
            ego.y
        );
    }

    #[test]
    fn the_lane_switches_when_sumo_reports_the_target_lane() {
        let (mut ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        ego.y = y_of(1) + 1.7;
        pl.step(&ego, &road(), &Neighbours::default(), &[], &[], &p);
        assert_eq!((pl.lane(), pl.changing_lanes()), (1, true));
        assert!(pl.lateral_speed() > 0.0);
        ego.lane = 2; // SUMO now puts it in lane 2, still below lane 2's centre
        let plan = pl.step(&ego, &road(), &Neighbours::default(), &[], &[], &p);
        assert_eq!((pl.lane(), plan.lane, pl.changing_lanes()), (2, 2, false));
        assert!(
            close(pl.lateral_speed(), 1.8 * (y_of(2) - ego.y)),
            "keep-lane centres it"
        );
    }

    #[test]
    fn a_lane_change_is_held_by_a_vehicle_within_5_m_in_the_next_lane() {
        // Same speed, 4 m behind in lane 2: held for good.
        let env = [vehicle("env1", 100.0 - 4.0, 2, 25.0)];
        let mut moving = env.clone();
        let (mut ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        for _ in 0..100 {
            let plan = pl.step(&ego, &road(), &Neighbours::default(), &moving, &[], &p);
            ego.x = plan.x;
            ego.y = plan.y;
            moving[0].x += 25.0 * 0.025;
        }
        assert_eq!(pl.lateral_speed(), 0.0);
        assert!(close(ego.y, y_of(1)));
        // 6 m behind: it proceeds.
        let env = [vehicle("env1", 100.0 - 6.0, 2, 0.0)];
        let (pl, _, _) = run_lane_change(&env, 2);
        assert!(pl.lateral_speed() > 0.0);
        // A CAV counts as well.
        let (ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        pl.step(
            &ego,
            &road(),
            &Neighbours::default(),
            &[],
            &[peer(7, 103.0, 2)],
            &p,
        );
        assert_eq!(pl.lateral_speed(), 0.0);
    }

    #[test]
    fn the_reference_held_change_moves_for_a_step_from_the_exact_centre() {
        let reference = Params {
            switches: Switches {
                held_change_moves_at_centre: true,
                ..Switches::default()
            },
            ..Params::default()
        };
        let cav = [peer(7, 96.0, 2)];
        // Ours: held at the centre, nothing moves.
        let (ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        pl.step(&ego, &road(), &Neighbours::default(), &[], &cav, &p);
        assert_eq!(pl.lateral_speed(), 0.0);
        // Theirs: the lane-change speed of the step, 1.8 · (2.0 − 1.8) = 0.36 m/s ...
        let (mut ego, mut pl, _) = setup(1);
        pl.set_targets(2, 25.0);
        let plan = pl.step(&ego, &road(), &Neighbours::default(), &[], &cav, &reference);
        assert!(close(pl.lateral_speed(), 0.36), "{}", pl.lateral_speed());
        // ... then, off the centre, the hold pulls it back.
        ego.y = plan.y;
        pl.step(&ego, &road(), &Neighbours::default(), &[], &cav, &reference);
        assert!(pl.lateral_speed() < 0.0, "{}", pl.lateral_speed());
    }

    #[test]
    fn the_reference_leaver_keeps_the_graph_term_of_its_side_neighbours() {
        let reference = Params {
            switches: Switches {
                leaver_drives_alone: false,
                ..Switches::default()
            },
            ..Params::default()
        };
        // A leaver in lane 2 with a front-right neighbour 15 m ahead: error 15 − 5.
        let nb = Neighbours {
            front_right: Some(peer(7, 115.0, 1)),
            ..Neighbours::default()
        };
        let (ego, mut pl, p) = setup(2);
        pl.set_task(TaskKind::Leave);
        pl.step(&ego, &road(), &nb, &[], &[], &p);
        assert_eq!(pl.g(), 0.0, "ours drives on its own");
        let (ego, mut pl, _) = setup(2);
        pl.set_task(TaskKind::Leave);
        pl.step(&ego, &road(), &nb, &[], &[], &reference);
        assert!(
            close(pl.g(), 2.0 * 0.025),
            "rate-limited towards +10: {}",
            pl.g()
        );
    }

    #[test]
    fn the_reference_hold_waits_for_convoy_vehicles_only() {
        let reference = Params {
            switches: Switches {
                hold_counts_env: false,
                ..Switches::default()
            },
            ..Params::default()
        };
        // An environment vehicle 4 m behind in lane 2 does not hold the reference's
        // lane change; a CAV there does.
        let (ego, mut pl, _) = setup(1);
        pl.set_targets(2, 25.0);
        let env = [vehicle("env1", 96.0, 2, 25.0)];
        pl.step(&ego, &road(), &Neighbours::default(), &env, &[], &reference);
        assert!(pl.lateral_speed() > 0.0);
        let (ego, mut pl, _) = setup(1);
        pl.set_targets(2, 25.0);
        let cav = [peer(7, 96.0, 2)];
        pl.step(&ego, &road(), &Neighbours::default(), &[], &cav, &reference);
        assert_eq!(pl.lateral_speed(), 0.0);
    }

    #[test]
    fn the_reference_coordinates_speed_only_towards_an_avoiding_front() {
        let reference = Params {
            switches: Switches {
                coordinate_any_front: false,
                ..Switches::default()
            },
            ..Params::default()
        };
        let front = |task| {
            let mut f = peer(7, 110.0, 1);
            f.target_speed = 24.0;
            f.task = task;
            Neighbours {
                front: Some(f),
                ..Neighbours::default()
            }
        };
        for (task, ego_task, want) in [
            (TaskKind::Avoid, TaskKind::Avoid, 22.0),
            (TaskKind::Escort, TaskKind::Escort, 20.0),
            (TaskKind::Join, TaskKind::Avoid, 20.0),
            (TaskKind::Leave, TaskKind::Avoid, 20.0),
        ] {
            let (ego, mut pl, p) = setup(1);
            pl.set_task(ego_task);
            pl.set_targets(1, 20.0);
            pl.step(&ego, &road(), &front(task), &[], &[], &reference);
            assert!(close(pl.target_speed(), want), "front {task:?}");
            // Ours blends towards each of them.
            let (ego, mut pl, _) = setup(1);
            pl.set_task(ego_task);
            pl.set_targets(1, 20.0);
            pl.step(&ego, &road(), &front(task), &[], &[], &p);
            assert!(close(pl.target_speed(), 22.0), "ours, front {task:?}");
        }
    }

    #[test]
    fn a_held_lane_change_is_pulled_back_to_the_lane_centre() {
        let (mut ego, mut pl, p) = setup(1);
        pl.set_targets(2, 25.0);
        ego.y = y_of(1) + 1.0;
        pl.step(
            &ego,
            &road(),
            &Neighbours::default(),
            &[vehicle("e", 102.0, 2, 25.0)],
            &[],
            &p,
        );
        assert!(close(pl.lateral_speed(), -1.8));
    }

    #[test]
    fn a_stopped_cav_does_not_yaw_across_the_road() {
        let p = Params::default();
        assert!(heading(-0.004, 0.0, &p).abs() < 0.01);
        assert_eq!(heading(0.0, 25.0, &p), 0.0);
        assert!(close(heading(-0.9, 25.0, &p), (-0.9f64).atan2(25.0)));
        let reference = Params {
            shield: false,
            ..Params::default()
        };
        assert!(close(
            heading(-0.004, 0.0, &reference),
            -std::f64::consts::FRAC_PI_2
        ));
    }

    #[test]
    fn stays_finite_on_degenerate_input() {
        let (ego, mut pl, p) = setup(1);
        let nb = Neighbours {
            front: Some(peer(7, f64::NAN, 1)),
            ..Neighbours::default()
        };
        let plan = pl.step(&ego, &road(), &nb, &[], &[], &p);
        assert!([plan.x, plan.y, plan.heading, plan.planned_speed]
            .iter()
            .all(|v| v.is_finite()));
        assert_eq!(pl.g(), 0.0);
    }

    #[test]
    fn guard_brakes_for_a_slow_vehicle_ahead_in_the_path() {
        let (ego, mut pl, p) = setup(1);
        // 20 m/s env vehicle 12 m ahead (8 m gap) in the ego's lane: kept gap 2 + 0.5·20
        // = 12 m, so the ego drives 4 m/s slower than it.
        let slow = vehicle("env3", 112.0, 1, 20.0);
        let plan = pl.step(
            &ego,
            &road(),
            &Neighbours::default(),
            std::slice::from_ref(&slow),
            &[],
            &p,
        );
        assert!(close(
            guard_speed(&ego, 1, 1, std::slice::from_ref(&slow), &[], &p).unwrap(),
            16.0
        ));
        assert!(close(plan.planned_speed, 16.0), "{}", plan.planned_speed);
        let (ego, mut pl, p) = setup(1);
        // Far ahead it caps nothing; in another lane it is not in the path.
        let far = vehicle("env3", 200.0, 1, 20.0);
        let other_lane = vehicle("env3", 112.0, 2, 20.0);
        for v in [far, other_lane] {
            let plan = pl.step(&ego, &road(), &Neighbours::default(), &[v], &[], &p);
            assert!(close(plan.planned_speed, 25.0), "{}", plan.planned_speed);
        }
        // Half-way into the ego's lane (lane index still 2, y overlapping): in the path.
        let mut merging = vehicle("env3", 112.0, 2, 20.0);
        merging.y = ego.y + 1.5;
        assert!(guard_speed(&ego, 1, 1, std::slice::from_ref(&merging), &[], &p).unwrap() < 20.0);
        // The target lane counts while changing lanes, once the vehicle is wholly ahead;
        // one alongside is no leader.
        let ahead_in_target = vehicle("env3", 112.0, 2, 20.0);
        assert!(
            guard_speed(&ego, 1, 2, std::slice::from_ref(&ahead_in_target), &[], &p).unwrap()
                < 20.0
        );
        let alongside = vehicle("env3", 102.0, 2, 20.0);
        assert_eq!(
            guard_speed(&ego, 1, 2, std::slice::from_ref(&alongside), &[], &p),
            None
        );
        pl.set_targets(2, 25.0);
        // Off reproduces the reference: nothing reacts to the vehicle ahead.
        let reference = Params {
            longitudinal_guard: false,
            ..p.clone()
        };
        let (ego, mut pl, _) = setup(1);
        let plan = pl.step(
            &ego,
            &road(),
            &Neighbours::default(),
            &[slow],
            &[],
            &reference,
        );
        assert!(close(plan.planned_speed, 25.0));
    }

    #[test]
    fn guard_braking_profile_and_peers() {
        let p = Params::default();
        let ego = vehicle("veh5", 100.0, 1, 25.0);
        // 40 m gap behind a 15 m/s vehicle: spare 40 − 2 − 7.5 = 30.5 m → 15 + √(6·30.5).
        let slow = vehicle("env3", 144.0, 1, 15.0);
        let cap = guard_speed(&ego, 1, 1, &[slow], &[], &p).unwrap();
        assert!(close(cap, 15.0 + (6.0f64 * 30.5).sqrt()));
        // A convoy peer at D_safe (6 m gap) keeps only the minimum gap: no cap below G's.
        let cap = guard_speed(&ego, 1, 1, &[], &[peer(7, 110.0, 1)], &p).unwrap();
        assert!(close(cap, 25.0 + (6.0f64 * 4.0).sqrt()));
        // Nobody ahead, or only behind: no cap; the ego itself is never its own leader.
        assert_eq!(guard_speed(&ego, 1, 1, &[], &[peer(3, 90.0, 1)], &p), None);
        assert_eq!(guard_speed(&ego, 1, 1, &[], &[peer(5, 120.0, 1)], &p), None);
        // Already too close: slower than the leader, so the gap opens.
        let tight = vehicle("env3", 108.0, 1, 20.0);
        assert!(guard_speed(&ego, 1, 1, &[tight], &[], &p).unwrap() < 20.0);
    }
}
