//! The numbers the agent's pure core runs on, with the paper's values as the default.
//!
//! Sources: the paper's Table I (weights, D_safe, desired speed), SPEC section 4 (ranges,
//! speed bounds) and `docs/REFERENCE.md` (what the authors' code does where the paper
//! says something else: per-decision speed steps, G's rate limits and range, the lateral
//! rules, the lane-change hold window).

/// Every tunable of neighbours, planner and decoder. Plain data; config parsing lives in
/// the binary.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// SUMO step length, s (SPEC §3). The bridge's `StepTiming::dt` overrides it per episode.
    pub dt: f64,
    /// D_safe: desired same-lane spacing, m; adjacent lanes use `d_safe / 2` (paper, Table I).
    pub d_safe: f64,
    /// Desired convoy speed, m/s (paper, Table I); also the target speed a CAV starts with.
    pub desired_speed: f64,
    /// V2V communication range, m, measured as |Δx| along the road (REFERENCE, Neighbours).
    pub comm_range: f64,
    /// Perception range, m, |Δx| along the road (REFERENCE); the bridge applies it.
    pub perception_range: f64,
    /// w_f: weight of the same-lane front neighbour in G, 1/s (paper, Table I).
    pub w_f: f64,
    /// w_b: weight of the same-lane back neighbour, 1/s (paper, Table I).
    pub w_b: f64,
    /// w_fl: weight of the front-left neighbour, 1/s (paper, Table I).
    pub w_fl: f64,
    /// w_fr: weight of the front-right neighbour, 1/s (paper, Table I).
    pub w_fr: f64,
    /// w_bl: weight of the back-left neighbour, 1/s (paper, Table I).
    pub w_bl: f64,
    /// w_br: weight of the back-right neighbour, 1/s (paper, Table I).
    pub w_br: f64,
    /// w_y: lateral gain, 1/s, of both lateral rules (paper, Table I; REFERENCE, Planner).
    pub w_y: f64,
    /// w_v: speed-coordination blend per step, dimensionless (REFERENCE: 0.5 each step,
    /// not scaled by dt).
    pub w_v: f64,
    /// Fastest rise of G, m/s per s: G grows at most `g_rise * dt` per step (REFERENCE).
    pub g_rise: f64,
    /// Fastest fall of G, m/s per s: G falls at most `g_fall * dt` per step (REFERENCE).
    pub g_fall: f64,
    /// Upper bound of G, m/s (REFERENCE); the lower bound is `-desired_speed`.
    pub g_max: f64,
    /// How G combines the weighted slot errors: the authors' code takes the mean (the
    /// default, it produced the paper's numbers), the paper's equation the sum; ours
    /// shapes it ([`GraphTerm::Shaped`]).
    pub graph_term: GraphTerm,
    /// [`GraphTerm::Shaped`]: the gain near the formation, times the sum of the used
    /// slots' weights, 1/s per 1/s of weight (dimensionless).
    pub shaped_gain: f64,
    /// [`GraphTerm::Shaped`]: the deceleration, m/s², the speed offset is planned to come
    /// back to zero with; below `g_fall` and `g_rise`, so the rate limits never make G
    /// overshoot.
    pub shaped_brake: f64,
    /// Target-speed step of the accelerate action, m/s per decision (REFERENCE).
    pub accel_step: f64,
    /// Target-speed step of the decelerate action, m/s per decision (REFERENCE).
    pub decel_step: f64,
    /// Lowest target speed, m/s (SPEC §4).
    pub min_speed: f64,
    /// Highest target speed, m/s: the CAVs' max speed (SPEC §4).
    pub max_speed: f64,
    /// A lane change is held while any vehicle in the next lane is within this |Δx|, m
    /// (REFERENCE, Planner).
    pub hold_window: f64,
    /// Where the planner, the decoder and the logged position error behave as the
    /// authors' code does (the reference profile) or as ours; each switch's reason and
    /// their source line are in [`convoy_config::Switches`].
    pub switches: Switches,
    /// Lane-change lateral speed is `w_y * (lane_change_reach - d_line)`, m (REFERENCE:
    /// 2.0, so a vehicle at its lane centre starts at 1.8 · 0.2 m/s on a 3.6 m lane).
    pub lane_change_reach: f64,
    /// Not in the reference (`false` reproduces it): a CAV whose same-lane front
    /// neighbour is heading for another lane, or which is changing lanes itself, decides
    /// like a lane leader, and speed coordination skips a front that is heading for
    /// another lane. Without it such a follower drives on blind into whatever its leader
    /// uncovers, the commonest collision in our SUMO runs.
    pub guard_followers: bool,
    /// Not in the reference (`false` reproduces it; SPEC §9): the action shield checks
    /// every backend's action against the gaps and times to collision it leads into and
    /// replaces an unsafe one ([`crate::policy::shield`]).
    pub shield: bool,
    /// Not in the reference (`false` reproduces it; SPEC §9): the per-step longitudinal
    /// guard. The planned speed is capped so that the ego can always brake at
    /// `guard_brake` to the speed of the vehicle ahead in its path before the gap falls
    /// below `guard_min_gap` plus `guard_headway` seconds of that vehicle's speed
    /// (convoy peers: `guard_min_gap` only, they are coordinated by G).
    pub longitudinal_guard: bool,
    /// Smallest bumper-to-bumper gap the guard keeps, m.
    pub guard_min_gap: f64,
    /// Time headway the guard adds to the gap behind an environment vehicle, s.
    pub guard_headway: f64,
    /// Braking the guard plans with, m/s².
    pub guard_brake: f64,
    /// Inside the kept gap the ego drives `(gap − kept) / guard_relax` slower than the
    /// vehicle ahead, s.
    pub guard_relax: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            dt: 0.025,
            d_safe: 10.0,
            desired_speed: 25.0,
            comm_range: 60.0,
            perception_range: 150.0,
            w_f: 2.0,
            w_b: 1.0,
            w_fl: 1.0,
            w_fr: 1.0,
            w_bl: 0.1,
            w_br: 0.1,
            w_y: 1.8,
            w_v: 0.5,
            g_rise: 2.0,
            g_fall: 4.0,
            g_max: 5.0,
            graph_term: GraphTerm::Mean,
            shaped_gain: 4.0,
            shaped_brake: 1.5,
            accel_step: 1.0,
            decel_step: 2.0,
            min_speed: 1.0,
            max_speed: 30.0,
            hold_window: 5.0,
            switches: Switches::default(),
            lane_change_reach: 2.0,
            guard_followers: true,
            shield: true,
            longitudinal_guard: true,
            guard_min_gap: 2.0,
            guard_headway: 0.5,
            guard_brake: 3.0,
            guard_relax: 1.0,
        }
    }
}

pub use convoy_config::{GraphTerm, Switches};

impl Params {
    /// The range a target speed is kept in ([`Switches::gate_on_sumo_speed`]).
    pub fn target_speed_range(&self, road: &convoy_proto::RoadInfo) -> (f64, f64) {
        if self.switches.gate_on_sumo_speed {
            (0.0, road.speed_limit)
        } else {
            (self.min_speed, self.max_speed)
        }
    }

    /// Lower bound of G, m/s: `-desired_speed` (REFERENCE).
    pub fn g_min(&self) -> f64 {
        -self.desired_speed
    }
}

/// `x` kept in `[lo, hi]` without `f64::clamp`'s panic on `lo > hi` (then `hi` wins) and
/// with NaN mapped to `lo`.
pub(crate) fn bound(x: f64, lo: f64, hi: f64) -> f64 {
    if x.is_nan() {
        return lo.min(hi);
    }
    x.max(lo).min(hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let p = Params::default();
        assert_eq!((p.dt, p.d_safe, p.desired_speed), (0.025, 10.0, 25.0));
        assert_eq!((p.comm_range, p.perception_range), (60.0, 150.0));
        assert_eq!((p.w_f, p.w_b, p.w_fl, p.w_fr), (2.0, 1.0, 1.0, 1.0));
        assert_eq!((p.w_bl, p.w_br, p.w_y, p.w_v), (0.1, 0.1, 1.8, 0.5));
        assert_eq!((p.accel_step, p.decel_step), (1.0, 2.0));
        assert_eq!(
            (p.min_speed, p.max_speed, p.g_min(), p.g_max),
            (1.0, 30.0, -25.0, 5.0)
        );
    }

    #[test]
    fn the_planner_stays_within_the_reach_the_bridge_allows() {
        // The bridge refuses commands beyond `proto::Reach`: the planner's limits must
        // be inside it, or an honest CAV would be refused.
        let p = Params::default();
        assert!(p.max_speed <= convoy_proto::Reach::PLANNER_TOP_SPEED);
        assert!(p.g_max <= convoy_proto::Reach::GRAPH_TERM_MAX);
        assert!(p.w_y <= convoy_proto::Reach::LATERAL_GAIN);
        // Lateral speeds: a lane change's w_y·reach, keeping a lane w_y·offset.
        assert!(p.lane_change_reach <= 3.6);
    }

    #[test]
    fn bound_never_panics() {
        assert_eq!(bound(7.0, 0.0, 5.0), 5.0);
        assert_eq!(bound(-1.0, 0.0, 5.0), 0.0);
        assert_eq!(bound(f64::NAN, 0.0, 5.0), 0.0);
        assert_eq!(bound(3.0, 5.0, 1.0), 1.0);
    }
}
