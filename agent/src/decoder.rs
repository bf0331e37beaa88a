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
/// - the target speed is kept in `[min_speed, max_speed]`.
pub fn decode(
    action: Action,
    lane: Lane,
    target_lane: Lane,
    target_speed: f64,
    road: &RoadInfo,
    p: &Params,
) -> Decoded {
    let keep = |applied| Decoded {
        applied,
        target_lane,
        target_speed: bound(target_speed, p.min_speed, p.max_speed),
    };
    let leftmost = road.lanes.saturating_sub(1);
    match action {
        Action::Left if lane < leftmost => Decoded {
            target_lane: lane + 1,
            ..keep(Action::Left)
        },
        Action::Right if lane > 0 => Decoded {
            target_lane: lane - 1,
            ..keep(Action::Right)
        },
        Action::Accelerate if target_speed < p.max_speed => Decoded {
            target_speed: bound(target_speed + p.accel_step, p.min_speed, p.max_speed),
            ..keep(Action::Accelerate)
        },
        Action::Decelerate if target_speed > p.min_speed => Decoded {
            target_speed: bound(target_speed - p.decel_step, p.min_speed, p.max_speed),
            ..keep(Action::Decelerate)
        },
        _ => keep(Action::Idle),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::peers::fixtures::road;

    fn dec(action: Action, lane: Lane, target_lane: Lane, speed: f64) -> Decoded {
        decode(
            action,
            lane,
            target_lane,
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
