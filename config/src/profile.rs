//! Profiles (`--profile`): our measured choices, or the authors' code
//! (github.com/chuduanfeng/ConvoyLLM) where it behaves otherwise. A profile is a named
//! set of switches; `summary.json` records the profile and its switches, and
//! `docs/ARCHITECTURE.md` gives each switch's source line in their code.

use clap::ValueEnum;

/// Which behaviour a run takes where ours and the authors' code differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum Profile {
    /// Ours: every difference from the authors' code is a documented choice.
    #[default]
    Default,
    /// The authors' code, switch by switch ([`Switches`]), for the paper's experiment.
    Reference,
}

impl Profile {
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Default => "default",
            Profile::Reference => "reference",
        }
    }

    /// The agents' planner switches of this profile.
    pub fn switches(self) -> Switches {
        self.switches_with(&[])
    }

    /// The planner switches of this profile with `ours` kept as in the default profile
    /// (`--ours`, for ablations of the reference profile one switch at a time).
    pub fn switches_with(self, ours: &[PlannerSwitch]) -> Switches {
        let reference = self == Profile::Reference;
        let theirs = |s: PlannerSwitch| reference && !ours.contains(&s);
        Switches {
            hold_counts_env: !theirs(PlannerSwitch::HoldConvoyOnly),
            coordinate_any_front: !theirs(PlannerSwitch::CoordinateAvoidingFrontOnly),
            exact_position_error: !theirs(PlannerSwitch::PositionErrorCentimetres),
        }
    }

    /// `--ours` checked against the profile: only the reference profile has switches
    /// to keep as ours.
    pub fn check_ours(self, ours: &[PlannerSwitch]) -> Result<(), crate::FlagError> {
        if self == Profile::Default && !ours.is_empty() {
            return Err(crate::FlagError(
                "--ours keeps our behaviour for switches of --profile reference; the default profile is ours already".into(),
            ));
        }
        Ok(())
    }
}

/// A planner switch of the reference profile by name (`--ours NAME`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerSwitch {
    /// [`Switches::hold_counts_env`] off.
    #[value(name = "hold_convoy_only")]
    HoldConvoyOnly,
    /// [`Switches::coordinate_any_front`] off.
    #[value(name = "coordinate_avoiding_front_only")]
    CoordinateAvoidingFrontOnly,
    /// [`Switches::exact_position_error`] off; the referee's position error with it
    /// (the scenario's `referee.position_error`).
    #[value(name = "position_error_centimetres")]
    PositionErrorCentimetres,
}

impl PlannerSwitch {
    pub fn as_str(self) -> &'static str {
        match self {
            PlannerSwitch::HoldConvoyOnly => "hold_convoy_only",
            PlannerSwitch::CoordinateAvoidingFrontOnly => "coordinate_avoiding_front_only",
            PlannerSwitch::PositionErrorCentimetres => "position_error_centimetres",
        }
    }

    /// `--ours a,b` again, for an agent's command line (nothing for none).
    pub fn to_args(ours: &[PlannerSwitch]) -> Vec<String> {
        if ours.is_empty() {
            return Vec::new();
        }
        let names: Vec<&str> = ours.iter().map(|s| s.as_str()).collect();
        vec!["--ours".to_owned(), names.join(",")]
    }
}

/// How the planner differs between the profiles. The scenario's switches (the
/// environment traffic, the CAVs' SUMO type) are in the scenario preset
/// (`convoy_scenario::Scenario::reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Switches {
    /// The lane-change hold waits for environment vehicles in the next lane as well as
    /// for convoy vehicles (ours: an environment vehicle alongside is as solid as a CAV).
    /// Theirs passes only the convoy vehicles to the hold (`sumo/mutilEnv.py`
    /// `cv.planning(self.convoy_vehicles)`; `sumo/convoyVehicle.py` `collision_avoid`).
    pub hold_counts_env: bool,
    /// Speed coordination blends the target speed towards any same-lane front (ours).
    /// Theirs tests `self.neighborhoods[2].state == 0 or self.neighborhoods[2] == 3`
    /// (`sumo/convoyVehicle.py`, `planning`): the second term compares a vehicle with 3
    /// and is never true, so only a front whose task is avoid passes; in escort every
    /// CAV's state is 3 and the blend never acts, nor towards a joining or leaving front.
    pub coordinate_any_front: bool,
    /// The position error each CAV logs (`steps.csv`) sums its terms as measured (ours).
    /// Theirs rounds each term to the centimetre first (`sumo/mutilEnv.py:199-201`) and
    /// logs that; the referee's criterion follows the same switch.
    pub exact_position_error: bool,
}

impl Switches {
    /// The switches that differ from the default profile, by name, for `summary.json`.
    pub fn names(self) -> Vec<&'static str> {
        let ours = Profile::Default.switches();
        let mut out = Vec::new();
        if self.hold_counts_env != ours.hold_counts_env {
            out.push(PlannerSwitch::HoldConvoyOnly.as_str());
        }
        if self.coordinate_any_front != ours.coordinate_any_front {
            out.push(PlannerSwitch::CoordinateAvoidingFrontOnly.as_str());
        }
        if self.exact_position_error != ours.exact_position_error {
            out.push(PlannerSwitch::PositionErrorCentimetres.as_str());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_profile_lists_no_switch_and_the_reference_every_one() {
        assert!(Profile::Default.switches().names().is_empty());
        assert_eq!(
            Profile::Reference.switches().names(),
            [
                "hold_convoy_only",
                "coordinate_avoiding_front_only",
                "position_error_centimetres"
            ]
        );
        // One switch kept as ours: the others stay theirs.
        let one = Profile::Reference.switches_with(&[PlannerSwitch::HoldConvoyOnly]);
        assert_eq!(
            one.names(),
            [
                "coordinate_avoiding_front_only",
                "position_error_centimetres"
            ]
        );
        assert!(one.hold_counts_env && !one.coordinate_any_front);
        assert!(Profile::Reference
            .check_ours(&[PlannerSwitch::HoldConvoyOnly])
            .is_ok());
        let e = Profile::Default
            .check_ours(&[PlannerSwitch::HoldConvoyOnly])
            .unwrap_err();
        assert!(e.0.contains("--profile reference"), "{e}");
        assert_eq!(
            PlannerSwitch::to_args(&[
                PlannerSwitch::HoldConvoyOnly,
                PlannerSwitch::CoordinateAvoidingFrontOnly
            ]),
            ["--ours", "hold_convoy_only,coordinate_avoiding_front_only"]
        );
        assert!(PlannerSwitch::to_args(&[]).is_empty());
    }
}
