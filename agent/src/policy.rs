//! The decision-backend seam ([`Backend`], [`Scene`], [`Decision`]), who decides
//! ([`decides`]), and the `rules` backend: the avoid task's driving intentions (REFERENCE,
//! Prompts) applied as rules that check gaps and closing speeds themselves.
//!
//! The gap and time-to-collision helpers are public so that the safety shield can judge
//! any backend's action by the same measures.

use crate::neighbours::Neighbours;
use crate::params::Params;
use crate::peers::Peer;
use convoy_proto::{Action, Lane, RoadInfo, TaskKind, VehicleState};
use std::fmt::Write as _;

/// Everything a backend may look at when it decides.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub step: u64,
    /// The ego as SUMO reports it (its `speed` is SUMO's, which can differ from the
    /// planned one).
    pub ego: &'a VehicleState,
    /// The speed the ego drives at: last step's planned longitudinal speed, m/s.
    pub speed: f64,
    /// The planner's lane.
    pub lane: Lane,
    pub target_lane: Lane,
    pub target_speed: f64,
    pub changing_lanes: bool,
    pub road: &'a RoadInfo,
    /// Perceived environment vehicles, nearest first.
    pub env: &'a [VehicleState],
    pub neighbours: &'a Neighbours,
    /// Every CAV heard this step (neighbours or not).
    pub peers: &'a [Peer],
    pub task: TaskKind,
    pub params: &'a Params,
}

/// A backend's answer: the action and the text that led to it, formatted as a model's
/// answer (reasoning, then a last line `#### <action id>`).
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: Action,
    pub reasoning: String,
}

impl Decision {
    /// `why`, then the line `#### <id>` of `action`.
    pub fn answer(action: Action, why: &str) -> Self {
        Self {
            action,
            reasoning: format!("{}\n#### {}", why.trim_end(), action.id()),
        }
    }
}

/// A decision backend. Object-safe: the agent holds a `&mut dyn Backend`.
pub trait Backend {
    fn name(&self) -> &str;
    fn decide(&mut self, scene: &Scene<'_>) -> Decision;
}

/// Whether a CAV decides this round: lane leaders (no same-lane front neighbour) and any
/// CAV whose task is join, leave or escort; all of them with `all_decide`. The others
/// take IDLE.
pub fn decides(task: TaskKind, nb: &Neighbours, all_decide: bool) -> bool {
    all_decide
        || nb.front.is_none()
        || matches!(task, TaskKind::Join | TaskKind::Leave | TaskKind::Escort)
}

// ---------------------------------------------------------------------------------------
// Gaps and time to collision, shared with the future shield.

/// Another vehicle seen from the ego in one lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gap<'a> {
    pub vehicle: &'a VehicleState,
    /// Free space along the road as the referee measures overlap: |Δx| − (l_ego + l)/2,
    /// m (negative when the boxes overlap longitudinally).
    pub gap: f64,
    /// Speed at which the gap shrinks, m/s (negative when it grows).
    pub closing: f64,
}

impl Gap<'_> {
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
        })
        .min_by(|a, b| a.gap.total_cmp(&b.gap))
}

/// Lateral slack in [`occupies`] for the rules, m.
const LATERAL_MARGIN: f64 = 0.3;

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
        }
    }
}

impl Margins {
    /// Judges the nearest vehicle ahead.
    pub fn assess(&self, lead: Option<&Gap<'_>>) -> Ahead {
        let Some(g) = lead else {
            return Ahead::Free;
        };
        if g.gap < self.min_gap {
            return Ahead::Danger {
                critical: g.closing > -1.0,
            };
        }
        if g.closing > 0.1 {
            let to_min = g.time_to(self.min_gap);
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
        behind.is_none_or(|b| b.gap >= self.min_gap + b.closing.max(0.0) * self.behind_time)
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
}

impl Rules {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with_margins(margins: Margins) -> Self {
        Self { margins }
    }

    /// The adjacent lanes one can change into now, best first: gaps of `min_gap` ahead
    /// and behind, room for the closing speed behind, no danger ahead, more room ahead
    /// than `than` (the present lead's gap), no other CAV moving in alongside.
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
            let ahead = nearest_ahead(s.ego, s.speed, lane, s.road, s.env);
            let behind = nearest_behind(s.ego, s.speed, lane, s.road, s.env);
            let room = ahead.map_or(f64::INFINITY, |a| a.gap);
            let merging = s.peers.iter().any(|p| {
                p.id != s.ego.id
                    && p.target_lane == lane
                    && p.lane != lane
                    && (p.x - s.ego.x).abs() < m.merge_window
            });
            if room >= m.min_gap
                && room > than
                && !matches!(m.assess(ahead.as_ref()), Ahead::Danger { .. })
                && m.behind_ok(behind.as_ref())
                && !merging
            {
                out.push(LaneOption {
                    lane,
                    action,
                    ahead,
                    behind,
                });
            }
        }
        out.sort_by(|a, b| {
            let room = |o: &LaneOption<'_>| o.ahead.map_or(f64::INFINITY, |g| g.gap);
            room(b).total_cmp(&room(a))
        });
        out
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
        let m = &self.margins;
        if let Some(front) = &s.neighbours.front {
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
        let lead = lanes
            .iter()
            .filter_map(|&l| nearest_ahead(s.ego, s.speed, l, s.road, s.env).map(|g| (l, g)))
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
                    .first()
                    .filter(|_| time_to_collision(lead.gap, lead.closing) > m.lane_change_time);
                if let Some(o) = escape {
                    lane_change_text(&mut why, o, "to get away from it");
                    o.action
                } else if lead.gap < m.min_gap && lead.closing < -1.0 {
                    let _ = write!(why, " It is pulling away, so I keep my speed.");
                    Action::Idle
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
                    o.ahead.is_none_or(|a| {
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
