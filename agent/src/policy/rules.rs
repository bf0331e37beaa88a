//! The `rules` backend: each task's driving intentions (REFERENCE, Prompts) applied as
//! rules that check gaps and closing speeds themselves, writing their reasoning in the
//! answer format a model would use.
//!
//! - avoid (and a CAV that has left): keep the convoy's lane behind a convoy front,
//!   otherwise keep the desired speed, follow, overtake or slow down by the gaps.
//! - join, escort: get to the desired lane, one lane at a time, when the environment
//!   traffic leaves room (convoy vehicles alongside are the planner's business: it holds
//!   the change and the graph makes room); then hold the desired speed and let the graph
//!   place the CAV in its slot.
//! - leave: get to a lane without convoy vehicles, then speed up or slow down, whichever
//!   gets out of communication range of every convoy vehicle sooner.
//!
//! Danger from environment traffic ahead always comes first, whatever the task.

use super::gaps::*;
use super::{Backend, Decision, Scene};
use crate::peers::Peer;
use convoy_proto::{Action, Lane, TaskKind, WayOut};
use std::fmt::Write as _;

/// How the way ahead looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ahead {
    /// Nothing to react to.
    Free,
    /// A vehicle within the following distance, not closing dangerously.
    Following,
    /// React now; `critical` when below the minimum gap or about to be.
    Danger { critical: bool },
}

/// The rules' thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct Margins {
    /// Gap kept to the vehicle ahead and needed ahead and behind for a lane change, m
    /// (intentions: 15 m).
    pub min_gap: f64,
    /// Closing on a vehicle nearer than this is a danger, m.
    pub caution_gap: f64,
    /// Closing so that the gap reaches `min_gap` within this is a danger, s. Decisions
    /// come every 0.25 s and take 2 m/s off per decision, so react early.
    pub reaction_time: f64,
    /// Within this of `min_gap` the danger is critical, s.
    pub critical_time: f64,
    /// Behind a lane change: a gap of `min_gap` + closing × this, s.
    pub behind_time: f64,
    /// A vehicle ahead nearer than this is followed, m.
    pub follow_gap: f64,
    /// Speeds the intentions keep to, m/s (15-30).
    pub min_speed: f64,
    pub max_speed: f64,
    /// Accelerate below desired − this, m/s.
    pub below: f64,
    /// Decelerate above desired + this (lane free), m/s.
    pub above: f64,
    /// Another CAV moving into a lane within this |Δx| rules that lane out, m.
    pub merge_window: f64,
    /// Escaping a danger by a lane change needs at least this time to collision, s
    /// (the lane line is reached ≈ 1.3 s after the change starts).
    pub lane_change_time: f64,
    /// How far ahead a braking leader's (or accelerating follower's) acceleration is
    /// counted into the closing speed, s.
    pub lookahead: f64,
    /// A convoy vehicle in the lane changed into needs no gap (the graph spaces it), but
    /// the two must not close faster than the gap over this, s (G brakes at 4 m/s² at
    /// most).
    pub convoy_behind_time: f64,
}

impl Default for Margins {
    fn default() -> Self {
        Self {
            min_gap: 15.0,
            caution_gap: 30.0,
            reaction_time: 4.0,
            critical_time: 1.5,
            behind_time: 4.0,
            follow_gap: 60.0,
            min_speed: 15.0,
            max_speed: 30.0,
            below: 0.5,
            above: 1.0,
            merge_window: 15.0,
            lane_change_time: 2.5,
            lookahead: 1.0,
            convoy_behind_time: 2.0,
        }
    }
}

impl Margins {
    /// Judges the nearest vehicle ahead, with its braking over `lookahead` counted in the
    /// closing speed.
    pub fn assess(&self, lead: Option<&Gap<'_>>) -> Ahead {
        let Some(g) = lead else {
            return Ahead::Free;
        };
        let closing = g.closing_in(self.lookahead);
        if g.gap < self.min_gap {
            return Ahead::Danger {
                critical: closing > -1.0,
            };
        }
        if closing > 0.1 {
            let to_min = time_to_gap(g.gap, closing, self.min_gap);
            if to_min < self.critical_time {
                return Ahead::Danger { critical: true };
            }
            if g.gap < self.caution_gap || to_min < self.reaction_time {
                return Ahead::Danger { critical: false };
            }
        }
        if g.gap < self.follow_gap {
            Ahead::Following
        } else {
            Ahead::Free
        }
    }

    /// Whether a vehicle behind leaves room to move in front of it.
    pub fn behind_ok(&self, behind: Option<&Gap<'_>>) -> bool {
        behind.is_none_or(|b| {
            b.gap >= self.min_gap + b.closing_in(self.lookahead).max(0.0) * self.behind_time
        })
    }
}

/// The rules backend (`--llm rules`).
#[derive(Debug, Clone, Default)]
pub struct Rules {
    pub margins: Margins,
}

/// Why a lane is a good place to go.
#[derive(Debug, Clone, Copy)]
struct LaneOption<'a> {
    lane: Lane,
    action: Action,
    ahead: Option<Gap<'a>>,
    behind: Option<Gap<'a>>,
    /// The speed the ego will drive at while changing: speed coordination makes it take
    /// the target speed of a convoy vehicle ahead in that lane at once.
    speed: f64,
}

impl Rules {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_margins(margins: Margins) -> Self {
        Self { margins }
    }

    /// The adjacent lanes one can change into now, most room ahead first: gaps of
    /// `min_gap` ahead and behind, room for the closing speed behind, no danger ahead,
    /// more room ahead than `than` (the present lead's gap). Convoy vehicles need no gap
    /// (the graph spaces them), but one alongside would hold the change, one moving in
    /// at the same time could meet us there, and none there may be closing on us (or
    /// we on it) too fast.
    fn lane_options<'a>(&self, s: &Scene<'a>, than: f64) -> Vec<LaneOption<'a>> {
        let m = &self.margins;
        let mut out = Vec::new();
        let candidates = [
            (s.lane.checked_add(1), Action::Left),
            (s.lane.checked_sub(1), Action::Right),
        ];
        for (lane, action) in candidates {
            let Some(lane) = lane.filter(|l| *l < s.road.lanes) else {
                continue;
            };
            let cavs = s
                .peers
                .iter()
                .filter(|p| p.id != s.ego.id && p.task != TaskKind::Left);
            let coordinated = matches!(s.task(), TaskKind::Avoid | TaskKind::Escort);
            let front_cav = cavs
                .clone()
                .filter(|p| p.target_lane == lane && p.x >= s.ego.x)
                .filter(|p| p.x - s.ego.x <= s.params.comm_range)
                .min_by(|a, b| a.x.total_cmp(&b.x));
            let speed = match front_cav {
                Some(f) if coordinated => s.speed.max(f.target_speed),
                _ => s.speed,
            };
            let ahead = nearest_ahead(s.ego, speed, lane, s.road, s.env);
            let behind = nearest_behind(s.ego, speed, lane, s.road, s.env);
            let room = ahead.map_or(f64::INFINITY, |a| a.gap);
            let convoy_blocks = cavs.clone().any(|p| {
                let dx = p.x - s.ego.x;
                let gap = dx.abs() - s.ego.length;
                let alongside = p.lane == lane && dx.abs() <= s.params.hold_window + 1.0;
                let merging = p.target_lane == lane && p.lane != lane && dx.abs() < m.merge_window;
                // Closing on each other, ahead or behind, faster than the graph brakes.
                let closing = if dx < 0.0 {
                    p.speed - speed
                } else {
                    speed - p.speed
                };
                let rushing = (p.lane == lane || p.target_lane == lane)
                    && closing > 0.0
                    && gap < closing * m.convoy_behind_time;
                alongside || merging || rushing
            });
            if room >= m.min_gap
                && room > than
                && !matches!(m.assess(ahead.as_ref()), Ahead::Danger { .. })
                && m.behind_ok(behind.as_ref())
                && !convoy_blocks
            {
                out.push(LaneOption {
                    lane,
                    action,
                    ahead,
                    behind,
                    speed,
                });
            }
        }
        out.sort_by(|a, b| {
            let room = |o: &LaneOption<'_>| o.ahead.map_or(f64::INFINITY, |g| g.gap);
            room(b).total_cmp(&room(a))
        });
        out
    }

    /// Whether the ego, driving at `speed` from now on, stays clear of `lead` in its
    /// present lane while it crosses into the next one.
    fn crossing_safe(&self, s: &Scene<'_>, lead: &Gap<'_>, speed: f64) -> bool {
        let m = &self.margins;
        let closing = lead.closing_in(m.lookahead) + (speed - s.speed);
        time_to_collision(lead.gap, closing) > m.lane_change_time
    }

    fn speed_keeping(&self, s: &Scene<'_>, why: &mut String) -> Action {
        let m = &self.margins;
        let desired = s.params.desired_speed;
        if s.target_speed < desired - m.below && s.target_speed < m.max_speed {
            let _ = write!(why, " I speed up towards {desired:.0} m/s.");
            Action::Accelerate
        } else if s.target_speed > desired + m.above {
            let _ = write!(why, " I slow down towards {desired:.0} m/s.");
            Action::Decelerate
        } else {
            let _ = write!(why, " I hold {desired:.0} m/s.");
            Action::Idle
        }
    }
}

/// Leave: convoy vehicles in `lane` or changing to it.
pub(crate) fn convoy_count(convoy: &[&Peer], lane: Lane) -> usize {
    convoy
        .iter()
        .filter(|p| p.lane == lane || p.target_lane == lane)
        .count()
}

/// Leave: the lane to head for — the one with the fewest convoy vehicles among those
/// with fewer than the ego's lane (the lane it changes to, while changing), the nearest,
/// then the left one, on a tie; `None` when none has fewer, and speed alone must do.
pub(crate) fn leave_goal(s: &Scene<'_>, convoy: &[&Peer]) -> Option<Lane> {
    let here = if s.changing_lanes {
        s.target_lane
    } else {
        s.lane
    };
    let count = |l: Lane| convoy_count(convoy, l);
    (0..s.road.lanes)
        .filter(|&l| l != here && count(l) < count(here))
        .min_by_key(|&l| (count(l), l.abs_diff(here), std::cmp::Reverse(l)))
}

/// The convoy vehicles (not the ego, none that has left) within communication range.
pub(crate) fn convoy_in_range<'a>(s: &Scene<'a>) -> Vec<&'a Peer> {
    s.peers
        .iter()
        .filter(|p| p.id != s.ego.id && p.task != TaskKind::Left)
        .filter(|p| (p.x - s.ego.x).abs() <= s.params.comm_range)
        .collect()
}

fn describe(g: &Gap<'_>, lane: Lane) -> String {
    format!(
        "{} is {:.1} m ahead in lane {lane} at {:.1} m/s (closing at {:.1} m/s)",
        g.vehicle.id, g.gap, g.vehicle.speed, g.closing
    )
}

impl Backend for Rules {
    fn name(&self) -> &str {
        "rules"
    }

    fn decide(&mut self, s: &Scene<'_>) -> Decision {
        match s.task() {
            TaskKind::Join | TaskKind::Escort => self.reach_lane(s),
            TaskKind::Leave => self.leave(s),
            TaskKind::Avoid | TaskKind::Left => self.avoid(s),
        }
    }
}

impl Rules {
    /// Whether environment traffic ahead in the ego's lane (or the lane it is changing
    /// to) calls for the avoid rules.
    fn env_danger(&self, s: &Scene<'_>) -> bool {
        let mut lanes = vec![s.lane];
        if s.changing_lanes {
            lanes.push(s.target_lane);
        }
        lanes.iter().any(|&l| {
            let lead = nearest_ahead(s.ego, s.speed, l, s.road, s.env);
            matches!(self.margins.assess(lead.as_ref()), Ahead::Danger { .. })
        })
    }

    /// Whether the environment traffic leaves room to change into `lane` now: gaps of
    /// `min_gap` ahead and behind, no danger ahead, room for the closing speed behind.
    /// Convoy vehicles do not count: the planner holds the change while one is
    /// alongside, and the graph spaces them.
    pub(crate) fn room_in(&self, s: &Scene<'_>, lane: Lane) -> bool {
        let m = &self.margins;
        let ahead = nearest_ahead(s.ego, s.speed, lane, s.road, s.env);
        let behind = nearest_behind(s.ego, s.speed, lane, s.road, s.env);
        ahead.is_none_or(|a| a.gap >= m.min_gap)
            && !matches!(m.assess(ahead.as_ref()), Ahead::Danger { .. })
            && m.behind_ok(behind.as_ref())
    }

    /// The action that moves one lane towards `lane`, and the lane it moves into.
    fn towards(s: &Scene<'_>, lane: Lane) -> Option<(Lane, Action)> {
        match lane.cmp(&s.lane) {
            std::cmp::Ordering::Greater => Some((s.lane + 1, Action::Left)),
            std::cmp::Ordering::Less => Some((s.lane - 1, Action::Right)),
            std::cmp::Ordering::Equal => None,
        }
    }

    /// Join and escort: to the desired lane, then the desired speed.
    fn reach_lane(&self, s: &Scene<'_>) -> Decision {
        let Some(desired) = s.assignment.desired_lane.filter(|l| *l < s.road.lanes) else {
            return self.avoid(s);
        };
        if self.env_danger(s) {
            return self.avoid(s);
        }
        let mut why = format!(
            "My task is to {}; my desired lane is {desired} and I am in lane {}",
            s.task().as_str(),
            s.lane
        );
        if s.changing_lanes {
            let _ = write!(why, ", changing to lane {}", s.target_lane);
        }
        why.push('.');
        if !s.changing_lanes {
            if let Some((lane, action)) = Self::towards(s, desired) {
                if self.room_in(s, lane) {
                    let _ = write!(
                        why,
                        " Traffic leaves room in lane {lane}, so I change to it; the convoy makes room for me."
                    );
                    return Decision::answer(action, &why);
                }
                let _ = write!(why, " Lane {lane} has no room yet, so I wait.");
            }
        }
        let _ = write!(why, " The formation spaces me.");
        let action = possible(self.speed_keeping(s, &mut why), s);
        Decision::answer(action, &why)
    }

    /// Leave: a lane without convoy vehicles, then away from the convoy.
    fn leave(&self, s: &Scene<'_>) -> Decision {
        let m = &self.margins;
        let range = s.params.comm_range;
        let convoy = convoy_in_range(s);
        if self.env_danger(s) {
            return self.avoid(s);
        }
        let mut why = format!(
            "I must leave the convoy: {} convoy vehicles are within {range:.0} m of me.",
            convoy.len()
        );
        if convoy.is_empty() {
            let action = possible(self.speed_keeping(s, &mut why), s);
            return Decision::answer(action, &why);
        }
        let goal = leave_goal(s, &convoy);
        if goal.is_some() {
            let step = goal
                .filter(|_| !s.changing_lanes)
                .and_then(|g| Self::towards(s, g));
            match step {
                Some((lane, action)) if self.room_in(s, lane) => {
                    let _ = write!(
                        why,
                        " Convoy vehicles share my lane, so I move towards lane {} (now lane {lane}).",
                        goal.unwrap_or(lane)
                    );
                    return Decision::answer(action, &why);
                }
                _ => {
                    let _ = write!(why, " Convoy vehicles share my lane; I wait for room.");
                    return Decision::answer(Action::Idle, &why);
                }
            }
        }
        let action = if self.way_out(s, &convoy) == WayOut::Ahead {
            let _ = write!(
                why,
                " I speed up to get {range:.0} m ahead of the front convoy vehicle."
            );
            if s.target_speed < m.max_speed {
                Action::Accelerate
            } else {
                Action::Idle
            }
        } else {
            let _ = write!(
                why,
                " I slow down to fall {range:.0} m behind the rear convoy vehicle."
            );
            if s.target_speed > m.min_speed {
                Action::Decelerate
            } else {
                Action::Idle
            }
        };
        Decision::answer(possible(action, s), &why)
    }

    /// Leave: ahead of the front convoy vehicle in range or behind the rear one,
    /// whichever is sooner at the speeds the intentions allow.
    pub(crate) fn way_out(&self, s: &Scene<'_>, convoy: &[&Peer]) -> WayOut {
        let m = &self.margins;
        let range = s.params.comm_range;
        let front = convoy.iter().map(|p| p.x).fold(f64::MIN, f64::max);
        let rear = convoy.iter().map(|p| p.x).fold(f64::MAX, f64::min);
        let desired = s.params.desired_speed;
        let t_ahead = (front + range - s.ego.x).max(0.0) / (m.max_speed - desired).max(0.5);
        let t_behind = (s.ego.x - rear + range).max(0.0) / (desired - m.min_speed).max(0.5);
        if t_ahead <= t_behind {
            WayOut::Ahead
        } else {
            WayOut::Behind
        }
    }

    /// Avoid obstacles (REFERENCE's avoid intentions).
    fn avoid(&self, s: &Scene<'_>) -> Decision {
        let m = &self.margins;
        let staying = |f: &&Peer| f.target_lane == s.target_lane;
        if let Some(front) = s
            .neighbours
            .front
            .as_ref()
            .filter(staying)
            .filter(|_| !s.changing_lanes)
        {
            let why = format!(
                "Convoy vehicle {} is {:.1} m ahead in my lane, so I follow it.",
                front.id,
                front.x - s.ego.x
            );
            return Decision::answer(Action::Idle, &why);
        }
        let mut lanes = vec![s.lane];
        if s.changing_lanes {
            lanes.push(s.target_lane);
        }
        // What is ahead: environment vehicles, and a convoy front that is leaving our
        // lane but still in it (nobody else spaces us from it any more).
        let mut ahead_of_us = s.env.to_vec();
        ahead_of_us.extend(
            s.neighbours
                .front
                .iter()
                .filter(|f| f.target_lane != s.target_lane && lanes.contains(&f.lane))
                .map(|f| peer_as_vehicle(f, s.ego)),
        );
        let lead = lanes
            .iter()
            .filter_map(|&l| nearest_ahead(s.ego, s.speed, l, s.road, &ahead_of_us).map(|g| (l, g)))
            .min_by(|a, b| a.1.gap.total_cmp(&b.1.gap));
        let mut why = format!("I drive at {:.1} m/s in lane {}", s.speed, s.lane);
        if s.changing_lanes {
            let _ = write!(why, ", changing to lane {}", s.target_lane);
        }
        why.push('.');
        let Some((lead_lane, lead)) = lead else {
            let _ = write!(why, " No vehicle ahead within perception range.");
            let action = self.speed_keeping(s, &mut why);
            return Decision::answer(action, &why);
        };
        let _ = write!(why, " {}.", describe(&lead, lead_lane));
        let assessment = m.assess(Some(&lead));
        let options = if s.changing_lanes {
            Vec::new()
        } else {
            self.lane_options(s, lead.gap)
        };
        let action = match assessment {
            Ahead::Danger { critical } => {
                let escape = options
                    .iter()
                    .find(|o| self.crossing_safe(s, &lead, o.speed));
                if lead.gap < m.min_gap && lead.closing_in(m.lookahead) < -1.0 {
                    let _ = write!(why, " It is pulling away, so I keep my speed.");
                    Action::Idle
                } else if let Some(o) = escape {
                    lane_change_text(&mut why, o, "to get away from it");
                    o.action
                } else if !critical && s.target_speed <= m.min_speed {
                    let _ = write!(why, " I am at my lowest cruising speed; I keep it.");
                    Action::Idle
                } else {
                    let _ = write!(why, " No lane change is safe, so I slow down.");
                    Action::Decelerate
                }
            }
            Ahead::Following => {
                let slow = lead.vehicle.speed < s.params.desired_speed - m.below;
                let better = options.iter().find(|o| {
                    self.crossing_safe(s, &lead, o.speed)
                        && o.ahead.is_none_or(|a| {
                            m.assess(Some(&a)) == Ahead::Free
                                || a.vehicle.speed > lead.vehicle.speed + 1.0
                        })
                });
                match better {
                    Some(o) if slow => {
                        lane_change_text(&mut why, o, "to overtake it");
                        o.action
                    }
                    _ => self.follow(s, &lead, &mut why),
                }
            }
            Ahead::Free => {
                let _ = write!(why, " That is far enough.");
                self.speed_keeping(s, &mut why)
            }
        };
        let applied = possible(action, s);
        if applied != action {
            let _ = write!(why, " I cannot do that now, so I keep my action.");
        }
        Decision::answer(applied, &why)
    }
}

impl Rules {
    /// Behind a vehicle that is not closing dangerously: match its speed, or close in
    /// slowly while the gap is large.
    fn follow(&self, s: &Scene<'_>, lead: &Gap<'_>, why: &mut String) -> Action {
        let m = &self.margins;
        let after = lead.closing + s.params.accel_step;
        let roomy = lead.gap >= m.caution_gap + 10.0 && lead.time_to(m.min_gap) > 0.0;
        let stays_safe =
            after <= 0.0 || (roomy && (lead.gap - m.min_gap) / after > 3.0 * m.reaction_time);
        if s.target_speed < s.params.desired_speed - m.below && stays_safe {
            let _ = write!(why, " There is room, so I speed up a little.");
            Action::Accelerate
        } else if s.target_speed > s.params.desired_speed + m.above {
            let _ = write!(why, " I slow down towards the desired speed.");
            Action::Decelerate
        } else {
            let _ = write!(why, " No lane is better, so I follow at a safe distance.");
            Action::Idle
        }
    }
}

fn lane_change_text(why: &mut String, o: &LaneOption<'_>, purpose: &str) {
    let gap = |g: Option<Gap<'_>>| g.map_or("clear".to_owned(), |g| format!("{:.1} m", g.gap));
    let side = if o.action == Action::Left {
        "left"
    } else {
        "right"
    };
    let _ = write!(
        why,
        " Lane {} is safe: ahead {}, behind {}. I change lanes to the {side} {purpose}.",
        o.lane,
        gap(o.ahead),
        gap(o.behind)
    );
}

/// The action, or IDLE where the decoder would make it IDLE anyway.
fn possible(action: Action, s: &Scene<'_>) -> Action {
    let p = s.params;
    match action {
        Action::Accelerate if s.target_speed >= p.max_speed => Action::Idle,
        Action::Decelerate if s.target_speed <= p.min_speed => Action::Idle,
        a => a,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbours::Neighbours;
    use crate::params::Params;
    use crate::peers::fixtures::{peer, road, vehicle};
    use convoy_proto::{Assignment, RoadInfo, VehicleState};

    /// The ego `veh5` in lane 1 at x = 100, driving and targeting `speed`.
    struct Setup {
        ego: VehicleState,
        speed: f64,
        target_speed: f64,
        target_lane: Lane,
        env: Vec<VehicleState>,
        nb: Neighbours,
        peers: Vec<Peer>,
        road: RoadInfo,
        params: Params,
        assignment: Assignment,
    }

    impl Setup {
        fn new(speed: f64, env: Vec<VehicleState>) -> Self {
            Self {
                ego: vehicle("veh5", 100.0, 1, speed),
                speed,
                target_speed: speed,
                target_lane: 1,
                env,
                nb: Neighbours::default(),
                peers: Vec::new(),
                road: road(),
                params: Params::default(),
                assignment: Assignment::AVOID,
            }
        }

        fn decide(&self) -> Decision {
            let scene = Scene {
                step: 0,
                ego: &self.ego,
                speed: self.speed,
                lane: self.ego.lane,
                target_lane: self.target_lane,
                target_speed: self.target_speed,
                changing_lanes: self.target_lane != self.ego.lane,
                road: &self.road,
                env: &self.env,
                neighbours: &self.nb,
                peers: &self.peers,
                assignment: &self.assignment,
                params: &self.params,
            };
            let d = Rules::new().decide(&scene);
            let last = d.reasoning.lines().last().unwrap_or_default();
            assert_eq!(last, format!("#### {}", d.action.id()), "{}", d.reasoning);
            d
        }
    }

    #[test]
    fn closing_fast_on_a_slow_vehicle_changes_lane_or_slows_down() {
        let mut s = Setup::new(25.0, vec![vehicle("slow", 130.0, 1, 15.0)]);
        assert_eq!(
            s.decide().action,
            Action::Left,
            "both adjacent lanes are free"
        );
        s.env.push(vehicle("left", 100.0, 2, 25.0));
        assert_eq!(s.decide().action, Action::Right);
        s.env.push(vehicle("right", 102.0, 0, 25.0));
        let d = s.decide();
        assert_eq!(d.action, Action::Decelerate, "{}", d.reasoning);
        assert!(d.reasoning.contains("slow"), "{}", d.reasoning);
    }

    #[test]
    fn reacts_early_to_a_closing_vehicle() {
        // 45 m ahead, closing at 8 m/s: 15 m reached in under 4 s.
        let mut s = Setup::new(25.0, vec![vehicle("slow", 149.0, 1, 17.0)]);
        s.env.push(vehicle("left", 101.0, 2, 25.0));
        s.env.push(vehicle("right", 99.0, 0, 25.0));
        assert_eq!(s.decide().action, Action::Decelerate);
        // The same gap at the same speed is no danger.
        s.env[0].speed = 25.0;
        assert_ne!(s.decide().action, Action::Decelerate);
    }

    #[test]
    fn does_not_change_into_a_lane_with_a_vehicle_closing_from_behind() {
        let mut s = Setup::new(20.0, vec![vehicle("slow", 125.0, 1, 12.0)]);
        s.env.push(vehicle("right", 100.0, 0, 20.0)); // alongside: lane 0 is out
        s.env.push(vehicle("fast", 78.0, 2, 26.0)); // 18 m behind, closing at 6 m/s
        assert_eq!(s.decide().action, Action::Decelerate);
        s.env[2].speed = 19.0; // falling behind: lane 2 is fine
        assert_eq!(s.decide().action, Action::Left);
        s.env[2].x = 90.0; // but 6 m behind is too close anyway
        assert_eq!(s.decide().action, Action::Decelerate);
    }

    #[test]
    fn holds_the_desired_speed_when_free() {
        let mut s = Setup::new(20.0, Vec::new());
        assert_eq!(s.decide().action, Action::Accelerate);
        s.target_speed = 24.0;
        assert_eq!(s.decide().action, Action::Accelerate);
        s.target_speed = 25.0;
        assert_eq!(s.decide().action, Action::Idle);
        s.target_speed = 27.0;
        assert_eq!(s.decide().action, Action::Decelerate);
        s.target_speed = 20.0;
        s.env.push(vehicle("far", 260.0, 1, 20.0)); // 156 m ahead
        assert_eq!(s.decide().action, Action::Accelerate);
    }

    #[test]
    fn idle_behind_a_convoy_vehicle() {
        let mut s = Setup::new(25.0, vec![vehicle("slow", 135.0, 1, 15.0)]);
        s.nb.front = Some(peer(7, 110.0, 1));
        let d = s.decide();
        assert_eq!(d.action, Action::Idle);
        assert!(d.reasoning.contains("veh7"), "{}", d.reasoning);
        // Once that convoy vehicle heads for another lane, the ego looks for itself.
        let mut leaving = peer(7, 110.0, 1);
        leaving.target_lane = 2;
        s.nb.front = Some(leaving);
        assert_ne!(s.decide().action, Action::Idle);
    }

    #[test]
    fn a_leaving_convoy_front_still_in_the_lane_is_an_obstacle() {
        // Our front veh7 heads for lane 2 but is still in lane 1, slow and close.
        let mut s = Setup::new(25.0, Vec::new());
        s.env.push(vehicle("left", 100.0, 2, 25.0));
        s.env.push(vehicle("right", 100.0, 0, 25.0));
        let mut leaving = peer(7, 120.0, 1);
        leaving.speed = 12.0;
        leaving.target_lane = 2;
        s.nb.front = Some(leaving);
        let d = s.decide();
        assert_eq!(d.action, Action::Decelerate, "{}", d.reasoning);
        assert!(d.reasoning.contains("veh7"), "{}", d.reasoning);
        // Staying in our lane, the graph spaces us from it: IDLE.
        if let Some(f) = s.nb.front.as_mut() {
            f.target_lane = 1;
        }
        assert_eq!(s.decide().action, Action::Idle);
    }

    #[test]
    fn convoy_vehicles_need_no_gap_but_block_when_alongside_or_rushing() {
        let mut s = Setup::new(25.0, vec![vehicle("slow", 130.0, 1, 15.0)]);
        s.env.push(vehicle("right", 100.0, 0, 25.0));
        s.peers = vec![peer(7, 112.0, 2)]; // 12 m ahead in lane 2: ignored
        assert_eq!(s.decide().action, Action::Left);
        s.peers = vec![peer(7, 103.0, 2)]; // alongside: the planner would hold
        assert_eq!(s.decide().action, Action::Decelerate);
        let mut rushing = peer(7, 90.0, 2); // 6 m gap, closing at 5 m/s
        rushing.speed = 30.0;
        s.peers = vec![rushing];
        assert_eq!(s.decide().action, Action::Decelerate);
    }

    #[test]
    fn a_close_vehicle_pulling_away_needs_no_reaction() {
        let mut s = Setup::new(20.0, vec![vehicle("near", 114.0, 1, 25.0)]); // 10 m
        assert_eq!(s.decide().action, Action::Idle);
        s.env[0].speed = 20.0; // not pulling away: restore 15 m, here by a lane change
        assert_eq!(s.decide().action, Action::Left);
    }

    #[test]
    fn impossible_actions_are_not_returned() {
        let mut s = Setup::new(30.0, Vec::new());
        s.params.desired_speed = 32.0;
        s.target_speed = 30.0;
        assert_eq!(s.decide().action, Action::Idle);
    }

    fn task(task: TaskKind, desired_lane: Option<Lane>) -> Assignment {
        Assignment {
            desired_lane,
            ..Assignment::plain(task)
        }
    }

    #[test]
    fn join_and_escort_head_for_the_desired_lane_when_traffic_leaves_room() {
        let mut s = Setup::new(25.0, vec![]);
        s.assignment = task(TaskKind::Join, Some(0));
        // A convoy vehicle alongside does not stop it: the planner holds the change.
        s.peers.push(peer(3, 103.0, 0));
        assert_eq!(s.decide().action, Action::Right);
        s.assignment = task(TaskKind::Escort, Some(2));
        assert_eq!(s.decide().action, Action::Left);
        // Environment traffic alongside in that lane does.
        s.env.push(vehicle("env1", 98.0, 2, 25.0));
        let d = s.decide();
        assert_eq!(d.action, Action::Idle, "{}", d.reasoning);
        // In the desired lane, it keeps the desired speed.
        s.env.clear();
        s.assignment = task(TaskKind::Escort, Some(1));
        s.target_speed = 23.0;
        assert_eq!(s.decide().action, Action::Accelerate);
        // A slow vehicle close ahead comes first.
        s.target_speed = 25.0;
        s.assignment = task(TaskKind::Escort, Some(2));
        s.env.push(vehicle("slow", 118.0, 1, 15.0));
        s.env.push(vehicle("left", 100.0, 2, 25.0));
        s.env.push(vehicle("right", 101.0, 0, 25.0));
        assert_eq!(s.decide().action, Action::Decelerate);
    }

    #[test]
    fn a_leaving_cav_finds_a_lane_of_its_own_then_gets_away() {
        let mut s = Setup::new(25.0, vec![]);
        s.assignment = task(TaskKind::Leave, None);
        s.peers = vec![
            peer(3, 90.0, 1),
            peer(7, 110.0, 1),
            peer(4, 95.0, 0),
            peer(6, 105.0, 0),
        ];
        assert_eq!(
            s.decide().action,
            Action::Left,
            "lane 2 has no convoy vehicle"
        );
        // In lane 2, with the convoy mostly ahead: slowing down is sooner.
        s.ego = vehicle("veh5", 95.0, 2, 25.0);
        s.target_lane = 2;
        assert_eq!(s.decide().action, Action::Decelerate);
        // At the front of the convoy: speeding up is.
        s.ego = vehicle("veh5", 112.0, 2, 25.0);
        s.peers = vec![peer(3, 60.0, 1), peer(7, 100.0, 1), peer(4, 70.0, 0)];
        assert_eq!(s.decide().action, Action::Accelerate);
        // From lane 0, through lane 1 (the convoy makes room there).
        s.ego = vehicle("veh5", 100.0, 0, 25.0);
        s.target_lane = 0;
        s.peers = vec![peer(3, 90.0, 1), peer(4, 90.0, 0), peer(6, 110.0, 0)];
        assert_eq!(s.decide().action, Action::Left);
    }
}
