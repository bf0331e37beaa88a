//! The action shield (SPEC §9; `--shield on`, the default): every backend's action is
//! checked before the decoder against the vehicles the CAV perceives and the CAVs it
//! hears, in its lane and in the lane the action takes it to, ahead and behind, by the
//! gaps and times to collision at the speeds the action implies ([`gaps`]). An unsafe
//! action is replaced by the safest legal one, and the decision record keeps both and
//! the reason ([`ShieldVeto`]).
//!
//! The shield is the last line, not a second driver: its margins are below the rules'
//! (which keep 15 m and react seconds early), so it vetoes what no careful driver would
//! do and lets the rules be. Convoy peers are spaced by the formation control, so in
//! their lane only time to collision counts; changing into a lane, a peer's gap counts
//! as well, except for the peers the planner's lane-change hold waits for (within its
//! window in that lane): the change waits for them, and the graph makes room.
//!
//! [`gaps`]: super::gaps

use super::gaps::*;
use super::Scene;
use crate::peers::Peer;
use crate::planner::next_lane_occupied;
use convoy_proto::{Action, Lane, ShieldVeto, VehicleState};

/// The shield's thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct ShieldMargins {
    /// Time to collision an action must leave with an environment vehicle, s.
    pub ttc: f64,
    /// ... and with a convoy peer (the formation control spaces them), s.
    pub peer_ttc: f64,
    /// Changing lanes, with the leader of the lane it leaves: the lane line is crossed
    /// about 1.3 s after the change starts, s.
    pub crossing_ttc: f64,
    /// Bumper gap an action must leave to an environment vehicle in the lane it enters,
    /// ahead and behind, m ...
    pub min_gap: f64,
    /// ... plus this time headway at the speed of the one behind, s.
    pub headway: f64,
    /// Bumper gap to a convoy peer in the lane entered (one alongside holds it), m.
    pub peer_gap: f64,
    /// How far ahead a leader's braking (a follower's acceleration) is counted into the
    /// closing speed, s.
    pub lookahead: f64,
}

impl Default for ShieldMargins {
    fn default() -> Self {
        Self {
            ttc: 3.0,
            peer_ttc: 1.5,
            crossing_ttc: 1.5,
            min_gap: 3.0,
            headway: 0.5,
            peer_gap: 1.0,
            lookahead: 1.0,
        }
    }
}

/// The tightest spot an action leads into.
#[derive(Debug, Clone, PartialEq)]
pub struct Hazard {
    /// Seconds of margin left: the smaller of the time to collision beyond the one
    /// required and the gap beyond the one required at the speed that closes it.
    /// Negative: unsafe.
    pub slack: f64,
    pub what: String,
}

/// The action shield.
#[derive(Debug, Clone, Default)]
pub struct Shield {
    pub margins: ShieldMargins,
}

/// The margin of a lane change onto a vehicle alongside, s (plus the overlap, m): below
/// any that braking can still mend.
const ALONGSIDE: f64 = -1000.0;

/// The actions in the order the shield prefers them among equally safe ones.
const PREFERENCE: [Action; 5] = [
    Action::Idle,
    Action::Decelerate,
    Action::Accelerate,
    Action::Right,
    Action::Left,
];

impl Shield {
    pub fn new() -> Self {
        Self::default()
    }

    /// The actions the decoder would carry out as asked in `s` (not turn into IDLE).
    pub fn legal(s: &Scene<'_>) -> Vec<Action> {
        PREFERENCE
            .into_iter()
            .filter(|&a| a == Action::Idle || s.decode(a).applied == a)
            .collect()
    }

    /// The tightest spot `action` leads into in `s`, `None` when nobody is near enough
    /// to matter.
    pub fn hazard(&self, s: &Scene<'_>, action: Action) -> Option<Hazard> {
        let m = &self.margins;
        let d = s.decode(action);
        // The speed the action implies: the target speed it leaves.
        let v = d.target_speed;
        // The lane it drives in, and the one it changes into (a change under way goes
        // on under IDLE and the speed actions).
        let entered = (d.target_lane != s.lane).then_some(d.target_lane);
        // In the lane entered, the peers the planner's lane-change hold waits for are
        // not met: the change waits until they are past, and the graph, which counts the
        // ego in its target lane from now on, makes room (as the rules assume). The
        // reference's hold moves off the exact lane centre anyway: with it, they count.
        let held = |p: &Peer| {
            entered.is_some_and(|lane| {
                !s.params.switches.held_change_moves_at_centre
                    && next_lane_occupied(
                        s.ego,
                        lane,
                        &[],
                        std::slice::from_ref(p),
                        s.params.hold_window,
                    )
            })
        };
        let others = |keep: &dyn Fn(&Peer) -> bool| -> Vec<VehicleState> {
            s.peers
                .iter()
                .filter(|p| p.id != s.ego.id && keep(p))
                .map(|p| peer_as_vehicle(p, s.ego))
                .collect()
        };
        let peers = others(&|_| true);
        let unheld = others(&|p| !held(p));
        // A held change stays in its lane for now: its leader there must be cleared in
        // full, not only until the lane line.
        let holding = unheld.len() < peers.len();
        let mut worst: Option<Hazard> = None;
        let mut consider = |h: Hazard| {
            if worst.as_ref().is_none_or(|w| h.slack < w.slack) {
                worst = Some(h);
            }
        };
        for lane in std::iter::once(s.lane).chain(entered) {
            let entering = Some(lane) == entered;
            let peers = if entering { &unheld } else { &peers };
            for (env, others) in [(true, s.env), (false, peers.as_slice())] {
                // Gaps needed in the lane entered (none in its own: the guard and G
                // keep those).
                let need = |speed: f64| match (entering, env) {
                    (true, true) => m.min_gap + m.headway * speed,
                    (true, false) => m.peer_gap,
                    (false, _) => f64::NEG_INFINITY,
                };
                let ttc = |leaving: bool| match (env, leaving) {
                    (false, _) => m.peer_ttc,
                    (true, true) => m.crossing_ttc,
                    (true, false) => m.ttc,
                };
                if let Some(g) = nearest_ahead(s.ego, v, lane, s.road, others) {
                    // Leaving the lane, its leader only has to be cleared until the
                    // lane line is crossed.
                    let leaving = entered.is_some() && !entering && !holding;
                    consider(self.judge(&g, lane, need(v), ttc(leaving), v, entering));
                }
                // Behind: what the action puts in front of a follower, in the lane it
                // enters or by braking in its own.
                let braking = action == Action::Decelerate && lane == s.lane;
                if entering || braking {
                    if let Some(g) = nearest_behind(s.ego, v, lane, s.road, others) {
                        let speed = g.vehicle.speed;
                        consider(self.judge(&g, lane, need(speed), ttc(false), speed, entering));
                    }
                }
            }
        }
        worst
    }

    /// One gap's margin: time to collision beyond `ttc`, and the gap beyond `need` over
    /// `speed` (the speed of the one behind). Changing lanes (`entering`) onto a vehicle
    /// alongside is worse than anything that can still be braked for.
    fn judge(
        &self,
        g: &Gap<'_>,
        lane: Lane,
        need: f64,
        ttc: f64,
        speed: f64,
        entering: bool,
    ) -> Hazard {
        if entering && g.gap <= 0.0 {
            return Hazard {
                slack: ALONGSIDE + g.gap,
                what: format!("{} alongside in lane {lane}", g.vehicle.id),
            };
        }
        let closing = g.closing_in(self.margins.lookahead);
        let t = time_to_collision(g.gap, closing);
        let by_time = t - ttc;
        let by_gap = (g.gap - need) / speed.max(1.0);
        let slack = by_time.min(by_gap);
        let side = if g.ahead { "ahead" } else { "behind" };
        let what = if by_time <= by_gap {
            format!(
                "{} {:.1} m {side} in lane {lane}, closing at {closing:.1} m/s: {:.1} s to collision, {ttc:.1} s needed",
                g.vehicle.id, g.gap, t
            )
        } else {
            format!(
                "{} {:.1} m {side} in lane {lane} at {:.1} m/s: {need:.1} m needed",
                g.vehicle.id, g.gap, g.vehicle.speed
            )
        };
        Hazard { slack, what }
    }

    /// Seconds of margin `action` leaves (∞ with nobody near).
    pub fn slack(&self, s: &Scene<'_>, action: Action) -> f64 {
        self.hazard(s, action).map_or(f64::INFINITY, |h| h.slack)
    }

    /// The action to apply for the asked `action`: itself when it is safe (or no legal
    /// action is safer), else the safest legal one, with the veto.
    pub fn check(&self, s: &Scene<'_>, action: Action) -> (Action, Option<ShieldVeto>) {
        let Some(h) = self.hazard(s, action).filter(|h| h.slack < 0.0) else {
            return (action, None);
        };
        let mut best = (action, h.slack);
        for a in Self::legal(s) {
            let slack = self.slack(s, a);
            if slack > best.1 {
                best = (a, slack);
            }
        }
        if best.0 == action {
            return (action, None);
        }
        let reason = format!(
            "{} is unsafe: {}; {} instead",
            action.name(),
            h.what,
            best.0.name()
        );
        (
            best.0,
            Some(ShieldVeto {
                asked: action,
                reason,
            }),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbours::Neighbours;
    use crate::params::Params;
    use crate::peers::fixtures::{peer, road, vehicle};
    use crate::peers::Peer;
    use convoy_proto::{Assignment, RoadInfo};

    struct Setup {
        ego: VehicleState,
        speed: f64,
        target_lane: Lane,
        env: Vec<VehicleState>,
        peers: Vec<Peer>,
        road: RoadInfo,
        params: Params,
    }

    impl Setup {
        /// `veh5` in lane 1 at x = 100, 25 m/s.
        fn new(env: Vec<VehicleState>) -> Self {
            Self {
                ego: vehicle("veh5", 100.0, 1, 25.0),
                speed: 25.0,
                target_lane: 1,
                env,
                peers: Vec::new(),
                road: road(),
                params: Params::default(),
            }
        }

        fn check(&self, action: Action) -> (Action, Option<ShieldVeto>) {
            let nb = Neighbours::default();
            let scene = Scene {
                step: 0,
                ego: &self.ego,
                speed: self.speed,
                lane: self.ego.lane,
                target_lane: self.target_lane,
                target_speed: self.speed,
                changing_lanes: self.target_lane != self.ego.lane,
                road: &self.road,
                env: &self.env,
                neighbours: &nb,
                peers: &self.peers,
                assignment: &Assignment::AVOID,
                params: &self.params,
            };
            Shield::new().check(&scene, action)
        }
    }

    #[test]
    fn a_free_road_vetoes_nothing() {
        let s = Setup::new(vec![]);
        for a in Action::ALL {
            assert_eq!(s.check(a), (a, None), "{a:?}");
        }
    }

    #[test]
    fn a_lane_change_in_front_of_a_fast_follower_is_vetoed() {
        // 8 m behind in lane 2, 8 m/s faster: 1 s to collision.
        let s = Setup::new(vec![vehicle("fast", 88.0, 2, 33.0)]);
        let (applied, veto) = s.check(Action::Left);
        assert_ne!(applied, Action::Left);
        let veto = veto.expect("vetoed");
        assert_eq!(veto.asked, Action::Left);
        assert!(veto.reason.contains("fast"), "{}", veto.reason);
        // Right is free.
        assert_eq!(s.check(Action::Right), (Action::Right, None));
    }

    #[test]
    fn a_lane_change_onto_a_vehicle_alongside_is_vetoed() {
        let s = Setup::new(vec![vehicle("side", 101.0, 0, 25.0)]);
        assert_ne!(s.check(Action::Right).0, Action::Right);
        // A convoy peer 12 m ahead at the same speed is fine.
        let mut s = Setup::new(vec![]);
        s.peers = vec![peer(3, 116.0, 2)];
        assert_eq!(s.check(Action::Left), (Action::Left, None));
    }

    #[test]
    fn a_lane_change_waits_for_a_peer_alongside_instead_of_being_vetoed() {
        // A convoy peer alongside: the planner holds the change while it is within the
        // hold window, so the change is asked, not vetoed (the graph makes room) ...
        let mut s = Setup::new(vec![]);
        s.peers = vec![peer(3, 102.0, 2)];
        assert_eq!(s.check(Action::Left), (Action::Left, None));
        // ... and so it does under IDLE while the change is under way.
        s.target_lane = 2;
        assert_eq!(s.check(Action::Idle), (Action::Idle, None));
        // Just outside the window and closing fast, it is met, and vetoed.
        let mut s = Setup::new(vec![]);
        let mut fast = peer(3, 94.5, 2);
        fast.speed = 32.0;
        s.peers = vec![fast];
        let (applied, veto) = s.check(Action::Left);
        assert_ne!(applied, Action::Left);
        assert!(veto.is_some_and(|v| v.reason.contains("veh3")));
        // A peer held for does not hide an environment vehicle alongside.
        let mut s = Setup::new(vec![vehicle("side", 100.0, 2, 25.0)]);
        s.peers = vec![peer(3, 102.0, 2)];
        assert_ne!(s.check(Action::Left).0, Action::Left);
        // Held, the change does not leave its lane yet: the environment vehicle it
        // closes on there must be cleared by the full 3 s, not the 1.5 s of a crossing
        // (2 s to collision: a change would cross in time, a held one does not).
        let mut s = Setup::new(vec![vehicle("slow", 134.0, 1, 10.0)]);
        let (applied, veto) = s.check(Action::Left);
        assert_eq!(
            (applied, veto),
            (Action::Left, None),
            "free lane 2: crossing"
        );
        s.peers = vec![peer(3, 102.0, 2)];
        let (applied, veto) = s.check(Action::Left);
        assert_ne!(applied, Action::Left);
        assert!(veto.is_some_and(|v| v.reason.contains("slow")));
        // The reference's hold moves off the exact lane centre anyway: there, the peer
        // alongside is met.
        let mut s = Setup::new(vec![]);
        s.peers = vec![peer(3, 102.0, 2)];
        s.params.switches.held_change_moves_at_centre = true;
        assert_ne!(s.check(Action::Left).0, Action::Left);
    }

    #[test]
    fn accelerating_into_a_slow_leader_is_vetoed_for_braking() {
        // 20 m ahead, 8 m/s slower: 2.5 s to collision already.
        let s = Setup::new(vec![vehicle("slow", 124.0, 1, 17.0)]);
        let (applied, veto) = s.check(Action::Accelerate);
        assert!(veto.is_some());
        // Left and right are free lanes here; braking or leaving the lane are safer.
        assert!(
            matches!(applied, Action::Decelerate | Action::Left | Action::Right),
            "{applied:?}"
        );
        // A leader far ahead at the same speed: accelerating is fine.
        let s = Setup::new(vec![vehicle("far", 200.0, 1, 25.0)]);
        assert_eq!(s.check(Action::Accelerate), (Action::Accelerate, None));
    }

    #[test]
    fn nothing_safer_keeps_the_asked_action() {
        // Boxed in: a slow leader close ahead, walls left and right. Braking is the
        // only way; asked for it, it is kept.
        let s = Setup::new(vec![
            vehicle("slow", 115.0, 1, 15.0),
            vehicle("l", 100.0, 2, 25.0),
            vehicle("r", 100.0, 0, 25.0),
        ]);
        assert_eq!(s.check(Action::Decelerate), (Action::Decelerate, None));
        let (applied, veto) = s.check(Action::Left);
        assert_eq!(applied, Action::Decelerate);
        assert!(veto.is_some_and(|v| v.reason.contains("Turn-left is unsafe")));
    }

    #[test]
    fn the_formation_spacing_behind_a_peer_is_not_a_hazard() {
        // The convoy's own spacing (10 m centre to centre) at the same speed.
        let mut s = Setup::new(vec![]);
        s.peers = vec![peer(3, 110.0, 1), peer(7, 90.0, 1)];
        for a in [Action::Idle, Action::Accelerate, Action::Decelerate] {
            assert_eq!(s.check(a), (a, None), "{a:?}");
        }
    }
}
