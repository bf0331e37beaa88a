//! The action decoder: one of the five high-level actions into a target lane and a target
//! speed (REFERENCE, Action decoder).

use crate::params::{bound, Params};
use convoy_proto::{Action, Lane, RoadInfo};

/// What an action did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    /// The action applied: the one asked for, or IDLE when it was impossible.
    pub applied: Action,
    pub target_lane: Lane,
    pub target_speed: f64,
}

/// Decodes `action` for a CAV in `lane` (the planner's lane) whose targets are
/// `target_lane` and `target_speed`:
///
/// - left: target lane = lane + 1; right: lane − 1; accelerate: target speed +
///   `accel_step`; decelerate: − `decel_step`; IDLE changes nothing (a lane change under
///   way goes on);
/// - left from the leftmost lane, right from the rightmost, decelerate at a target speed
///   ≤ `min_speed` and accelerate at ≥ `max_speed` are impossible and become IDLE;
/// - the target speed is kept in `[min_speed, max_speed]`;
/// - with [`Switches::gate_on_sumo_speed`] (the reference, `sumo/mutilEnv.py:216-223`),
///   accelerate is impossible only at a SUMO speed `ego_speed` ≥ `max_speed` and
///   decelerate at ≤ `min_speed`, and the target speed is kept in `[0, speed limit]`
///   only: their target speed has no bound of its own.
pub fn decode(
    action: Action,
    lane: Lane,
    target_lane: Lane,
    target_speed: f64,
    ego_speed: f64,
    road: &RoadInfo,
    p: &Params,
) -> Decoded {
    let (lo, hi) = p.target_speed_range(road);
    let keep = |applied| Decoded {
        applied,
        target_lane,
        target_speed: bound(target_speed, lo, hi),
    };
    let leftmost = road.lanes.saturating_sub(1);
    // The speed a speed action is refused at: the target's, or SUMO's (the reference).
    let gate = if p.switches.gate_on_sumo_speed {
        ego_speed
    } else {
        target_speed
    };
    match action {
        Action::Left if lane < leftmost => Decoded {
            target_lane: lane + 1,
            ..keep(Action::Left)
        },
        Action::Right if lane > 0 => Decoded {
            target_lane: lane - 1,
            ..keep(Action::Right)
        },
        Action::Accelerate if gate < p.max_speed => Decoded {
            target_speed: bound(target_speed + p.accel_step, lo, hi),
            ..keep(Action::Accelerate)
        },
        Action::Decelerate if gate > p.min_speed => Decoded {
            target_speed: bound(target_speed - p.decel_step, lo, hi),
            ..keep(Action::Decelerate)
        },
        _ => keep(Action::Idle),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Switches;
    use crate::peers::fixtures::road;

    fn dec(action: Action, lane: Lane, target_lane: Lane, speed: f64) -> Decoded {
        decode(
            action,
            lane,
            target_lane,
            speed,
            speed,
            &road(),
            &Params::default(),
        )
    }

    #[test]
    fn lane_changes() {
        assert_eq!(dec(Action::Left, 1, 1, 25.0).target_lane, 2);
        assert_eq!(dec(Action::Right, 1, 1, 25.0).target_lane, 0);
        let d = dec(Action::Left, 2, 2, 25.0);
        assert_eq!(
            (d.applied, d.target_lane),
            (Action::Idle, 2),
            "left from leftmost"
        );
        let d = dec(Action::Right, 0, 0, 25.0);
        assert_eq!(
            (d.applied, d.target_lane),
            (Action::Idle, 0),
            "right from rightmost"
        );
    }

    #[test]
    fn idle_keeps_a_lane_change_going() {
        let d = dec(Action::Idle, 1, 2, 25.0);
        assert_eq!(
            (d.applied, d.target_lane, d.target_speed),
            (Action::Idle, 2, 25.0)
        );
        let d = dec(Action::Accelerate, 1, 2, 25.0);
        assert_eq!((d.target_lane, d.target_speed), (2, 26.0));
    }

    #[test]
    fn the_reference_gates_speed_actions_on_sumos_speed_and_bounds_no_target() {
        let theirs = Params {
            switches: Switches {
                gate_on_sumo_speed: true,
                ..Switches::default()
            },
            ..Params::default()
        };
        let d = |a, target: f64, sumo: f64| decode(a, 1, 1, target, sumo, &road(), &theirs);
        // A target of 30 at a SUMO speed of 28.6 m/s: accelerate goes to 31.
        let a = d(Action::Accelerate, 30.0, 28.6);
        assert_eq!((a.applied, a.target_speed), (Action::Accelerate, 31.0));
        // At a SUMO speed of 30 it is refused, whatever the target.
        assert_eq!(d(Action::Accelerate, 25.0, 30.0).applied, Action::Idle);
        // Decelerate at SUMO's 1 m/s is refused; above it a target may go below 1.
        assert_eq!(d(Action::Decelerate, 5.0, 1.0).applied, Action::Idle);
        assert_eq!(d(Action::Decelerate, 1.5, 2.0).target_speed, 0.0);
        // The road's speed limit (35) stays a bound.
        assert_eq!(d(Action::Accelerate, 34.5, 29.0).target_speed, 35.0);
    }

    #[test]
    fn speed_steps_and_bounds() {
        assert_eq!(dec(Action::Accelerate, 1, 1, 25.0).target_speed, 26.0);
        assert_eq!(dec(Action::Decelerate, 1, 1, 25.0).target_speed, 23.0);
        let d = dec(Action::Accelerate, 1, 1, 30.0);
        assert_eq!((d.applied, d.target_speed), (Action::Idle, 30.0));
        let d = dec(Action::Decelerate, 1, 1, 1.0);
        assert_eq!((d.applied, d.target_speed), (Action::Idle, 1.0));
        let d = dec(Action::Accelerate, 1, 1, 29.5);
        assert_eq!((d.applied, d.target_speed), (Action::Accelerate, 30.0));
        let d = dec(Action::Decelerate, 1, 1, 2.0);
        assert_eq!((d.applied, d.target_speed), (Action::Decelerate, 1.0));
    }
}
