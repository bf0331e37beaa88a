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
        match self {
            Profile::Default => Switches {
                hold_counts_env: true,
                coordinate_any_front: true,
            },
            Profile::Reference => Switches {
                hold_counts_env: false,
                coordinate_any_front: false,
            },
        }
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
}

impl Switches {
    /// The switches that differ from the default profile, by name, for `summary.json`.
    pub fn names(self) -> Vec<&'static str> {
        let ours = Profile::Default.switches();
        let mut out = Vec::new();
        if self.hold_counts_env != ours.hold_counts_env {
            out.push("hold_convoy_only");
        }
        if self.coordinate_any_front != ours.coordinate_any_front {
            out.push("coordinate_avoiding_front_only");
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
            ["hold_convoy_only", "coordinate_avoiding_front_only"]
        );
    }
}
