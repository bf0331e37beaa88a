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

    /// The formation law of this profile when `--graph-term` does not say: `shaped` for
    /// ours (escort settles in 274 steps instead of 810, join at 20 environment vehicles
    /// succeeds in 24 % of the seeds instead of 2 %), the authors' `mean` for theirs.
    pub fn graph_term(self) -> crate::GraphTerm {
        match self {
            Profile::Default => crate::GraphTerm::Shaped,
            Profile::Reference => crate::GraphTerm::Mean,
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
            stale_later_ids: theirs(PlannerSwitch::StaleLaterIds),
            search_again_on_decisions: theirs(PlannerSwitch::SearchAgainOnDecisions),
            join_heads_for_its_lane: theirs(PlannerSwitch::JoinHeadsForItsLane),
            leaver_drives_alone: !theirs(PlannerSwitch::LeaverKeepsGraphTerm),
            gate_on_sumo_speed: theirs(PlannerSwitch::SpeedActionsGatedBySumoSpeed),
            held_change_moves_at_centre: theirs(PlannerSwitch::HeldChangeMovesAtCentre),
            targets_in_planning_order: theirs(PlannerSwitch::TargetsInPlanningOrder),
            reference_scene_text: theirs(PlannerSwitch::ReferenceSceneText),
            search_to_traffic: theirs(PlannerSwitch::SearchToTraffic),
            strict_answer: theirs(PlannerSwitch::StrictAnswer),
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
    /// [`Switches::stale_later_ids`] on.
    #[value(name = "stale_later_ids")]
    StaleLaterIds,
    /// [`Switches::search_again_on_decisions`] on.
    #[value(name = "search_again_on_decisions")]
    SearchAgainOnDecisions,
    /// [`Switches::join_heads_for_its_lane`] on.
    #[value(name = "join_heads_for_its_lane")]
    JoinHeadsForItsLane,
    /// [`Switches::leaver_drives_alone`] off.
    #[value(name = "leaver_keeps_graph_term")]
    LeaverKeepsGraphTerm,
    /// [`Switches::gate_on_sumo_speed`] on.
    #[value(name = "speed_actions_gated_by_sumo_speed")]
    SpeedActionsGatedBySumoSpeed,
    /// [`Switches::held_change_moves_at_centre`] on.
    #[value(name = "held_change_moves_at_centre")]
    HeldChangeMovesAtCentre,
    /// [`Switches::targets_in_planning_order`] on.
    #[value(name = "targets_in_planning_order")]
    TargetsInPlanningOrder,
    /// [`Switches::reference_scene_text`] on.
    #[value(name = "reference_scene_text")]
    ReferenceSceneText,
    /// [`Switches::search_to_traffic`] on; the scenario's radio reach with it
    /// (`run.radio_range`).
    #[value(name = "search_to_traffic")]
    SearchToTraffic,
    /// [`Switches::strict_answer`] on.
    #[value(name = "strict_answer")]
    StrictAnswer,
}

impl PlannerSwitch {
    pub fn as_str(self) -> &'static str {
        match self {
            PlannerSwitch::HoldConvoyOnly => "hold_convoy_only",
            PlannerSwitch::CoordinateAvoidingFrontOnly => "coordinate_avoiding_front_only",
            PlannerSwitch::PositionErrorCentimetres => "position_error_centimetres",
            PlannerSwitch::StaleLaterIds => "stale_later_ids",
            PlannerSwitch::SearchAgainOnDecisions => "search_again_on_decisions",
            PlannerSwitch::JoinHeadsForItsLane => "join_heads_for_its_lane",
            PlannerSwitch::LeaverKeepsGraphTerm => "leaver_keeps_graph_term",
            PlannerSwitch::SpeedActionsGatedBySumoSpeed => "speed_actions_gated_by_sumo_speed",
            PlannerSwitch::HeldChangeMovesAtCentre => "held_change_moves_at_centre",
            PlannerSwitch::TargetsInPlanningOrder => "targets_in_planning_order",
            PlannerSwitch::ReferenceSceneText => "reference_scene_text",
            PlannerSwitch::SearchToTraffic => "search_to_traffic",
            PlannerSwitch::StrictAnswer => "strict_answer",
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
    /// The neighbour search sees every peer where its latest beacon puts it (ours).
    /// Theirs updates the CAVs one by one and searches each one's neighbours right after
    /// its own update (`sumo/mutilEnv.py:124-127`, `get_state`): a CAV later in the list
    /// is still where the step before left it (its x and lane; its target lane and task
    /// are current). Their controller then uses the fresh positions of the neighbours
    /// found.
    pub stale_later_ids: bool,
    /// Theirs, on every decision step: `run.py` calls `get_all_lead_cvs`
    /// (`sumo/mutilEnv.py:268-275`), which runs `find_neighborhoods` again on every CAV
    /// without clearing its slots, now on fresh positions: a nearer candidate replaces
    /// an occupant, none is removed. Ours searches once.
    pub search_again_on_decisions: bool,
    /// Ours: a CAV told to join keeps its lane until a decision changes it. Theirs
    /// builds every CAV with its target lane equal to its desired lane
    /// (`sumo/convoyVehicle.py:13`, from `sumo/mutilEnv.py:228`), so the joiner heads for
    /// the convoy's lane from the first step without any decision.
    pub join_heads_for_its_lane: bool,
    /// Ours: a leaving CAV with neither a same-lane front nor back drives on its own (no
    /// graph term), or its side neighbours would hold it in formation. Theirs computes
    /// the leaver's graph term like any CAV's (`sumo/convoyVehicle.py:136-168`, no
    /// exception for state 2), so a leaver beside the convoy is pulled back towards it.
    pub leaver_drives_alone: bool,
    /// Ours: accelerate and decelerate are refused at a target speed of 30 and 1 m/s,
    /// and the target speed stays within them. Theirs refuses them at SUMO's reported
    /// speed (`sumo/mutilEnv.py:219`, `cv.speed >= 30`, `<= 1`) and bounds no target
    /// speed (`:87-89`; `sumo/convoyVehicle.py:224-225`): a CAV whose SUMO speed lags
    /// its target accelerates past 30 (here kept within the road's speed limit).
    pub gate_on_sumo_speed: bool,
    /// Ours: a CAV whose lane change is held keeps to its lane centre (at the centre, its
    /// last lateral speed). Theirs sets the lane-change force first and lets the hold's
    /// `keep_lane_force` replace it only off the centre (`sumo/convoyVehicle.py:170-181`,
    /// `:197-208`: `left_distance < half_lane_width`), so a CAV exactly at the centre
    /// starts to move into the held lane (0.36 m/s) for a step.
    pub held_change_moves_at_centre: bool,
    /// Ours: a CAV's speed coordination blends towards its front's target speed as the
    /// front's beacon of this step carries it (the front's after the step before). Theirs
    /// applies every CAV's decision first and then plans the CAVs one by one in their
    /// order (`sumo/mutilEnv.py:77-89`, then `:101-106`; the blend is
    /// `sumo/convoyVehicle.py:223-225`): a CAV sees the target speed its front has
    /// at that moment: of this step after the front's plan when the front comes earlier
    /// in the order, after the front's decision of this step when it comes later. The
    /// agents pass it between the halves of the step ([`convoy_proto::TargetNote`]).
    pub targets_in_planning_order: bool,
    /// Ours: the scene text of `convoy_prompt::scene` (relative distances, nearest
    /// vehicles by lane occupancy, traffic for every task that perceives any) and our
    /// prompt layout (intentions and actions in the system message, for the KV cache).
    /// Theirs (`reasoning/scenarioDescription.py`, `reasoning/multiTaskPropmts.py`),
    /// in our words (`convoy_prompt::reference`): absolute positions, the ego's speed
    /// as its last target, all six traffic slots from the 10 nearest environment
    /// vehicles by SUMO lane for the avoid task only, the cue that sends a CAV with
    /// none of them to its desired lane, the neighbours' target speeds; the intentions
    /// and actions in the human message; a checker that sees only the answer's tail.
    pub reference_scene_text: bool,
    /// Ours: the neighbour search reaches `comm_range` (60 m), or less where an
    /// environment vehicle in the ego's lane or target lane is nearer in that direction.
    /// Theirs (`sumo/convoyVehicle.py:70-90`) reaches the nearest such environment
    /// vehicle ahead (behind) whatever its distance among the ten perceived within
    /// 150 m, and 60 m only when there is none: a CAV behind a truck 100 m ahead takes a
    /// convoy vehicle 80 m ahead as its front. Their CAVs know every CAV's state; here
    /// the beacons must carry that far, so the reference's radio reaches the
    /// perception range (`run.radio_range`).
    pub search_to_traffic: bool,
    /// Ours (`convoy_prompt::answer::parse`): the id after the last `####`, markup
    /// around it (`**1**`, `` `1` ``, `1.`) skipped; the checker re-prompt's answer read
    /// the same way, and the `rules` fallback when it names no id in 0-4. Theirs
    /// (`reasoning/decisionMaker.py:80-112`, `answer::parse_theirs`): Python's `int()`
    /// of the part after the last `####` (the whole answer without one), anything else
    /// to the checker; the checker's answer read by `int()` alone, an id out of range
    /// kept as IDLE (none of their decoder's branches). Where their `int()` raises on
    /// the checker's answer the exception ends their run (the episode logged as a
    /// failure, the rest not run); ours falls back to `rules` and counts it. The local model's score mode names an id
    /// every time, so the switch acts on generated answers only.
    pub strict_answer: bool,
}

impl Default for Switches {
    /// The default profile's.
    fn default() -> Self {
        Profile::Default.switches()
    }
}

impl Switches {
    /// Whether `s` is set the reference's way.
    pub fn is_theirs(self, s: PlannerSwitch) -> bool {
        match s {
            PlannerSwitch::HoldConvoyOnly => !self.hold_counts_env,
            PlannerSwitch::CoordinateAvoidingFrontOnly => !self.coordinate_any_front,
            PlannerSwitch::PositionErrorCentimetres => !self.exact_position_error,
            PlannerSwitch::StaleLaterIds => self.stale_later_ids,
            PlannerSwitch::SearchAgainOnDecisions => self.search_again_on_decisions,
            PlannerSwitch::JoinHeadsForItsLane => self.join_heads_for_its_lane,
            PlannerSwitch::LeaverKeepsGraphTerm => !self.leaver_drives_alone,
            PlannerSwitch::SpeedActionsGatedBySumoSpeed => self.gate_on_sumo_speed,
            PlannerSwitch::HeldChangeMovesAtCentre => self.held_change_moves_at_centre,
            PlannerSwitch::TargetsInPlanningOrder => self.targets_in_planning_order,
            PlannerSwitch::ReferenceSceneText => self.reference_scene_text,
            PlannerSwitch::SearchToTraffic => self.search_to_traffic,
            PlannerSwitch::StrictAnswer => self.strict_answer,
        }
    }

    /// The scene text the prompts are written in, and so the memory store their examples
    /// come from and go to (one store per format).
    pub fn scene_format(self) -> convoy_proto::SceneFormat {
        if self.reference_scene_text {
            convoy_proto::SceneFormat::Reference
        } else {
            convoy_proto::SceneFormat::Ours
        }
    }

    /// The switches set the reference's way, by name, for `summary.json`.
    pub fn names(self) -> Vec<&'static str> {
        PlannerSwitch::value_variants()
            .iter()
            .filter(|&&s| self.is_theirs(s))
            .map(|s| s.as_str())
            .collect()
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
                "position_error_centimetres",
                "stale_later_ids",
                "search_again_on_decisions",
                "join_heads_for_its_lane",
                "leaver_keeps_graph_term",
                "speed_actions_gated_by_sumo_speed",
                "held_change_moves_at_centre",
                "targets_in_planning_order",
                "reference_scene_text",
                "search_to_traffic",
                "strict_answer"
            ]
        );
        // One switch kept as ours: the others stay theirs.
        let one = Profile::Reference.switches_with(&[PlannerSwitch::HoldConvoyOnly]);
        assert_eq!(
            one.names(),
            [
                "coordinate_avoiding_front_only",
                "position_error_centimetres",
                "stale_later_ids",
                "search_again_on_decisions",
                "join_heads_for_its_lane",
                "leaver_keeps_graph_term",
                "speed_actions_gated_by_sumo_speed",
                "held_change_moves_at_centre",
                "targets_in_planning_order",
                "reference_scene_text",
                "search_to_traffic",
                "strict_answer"
            ]
        );
        assert!(one.hold_counts_env && !one.coordinate_any_front);
        // Every switch kept as ours alone is ours, and only it.
        for &s in PlannerSwitch::value_variants() {
            let kept = Profile::Reference.switches_with(&[s]);
            for &t in PlannerSwitch::value_variants() {
                assert_eq!(
                    kept.is_theirs(t),
                    t != s,
                    "{} kept, {}",
                    s.as_str(),
                    t.as_str()
                );
            }
        }
        assert_eq!(Switches::default(), Profile::Default.switches());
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
        // The reference's scene text has its own memory.
        use convoy_proto::SceneFormat;
        assert_eq!(
            Profile::Default.switches().scene_format(),
            SceneFormat::Ours
        );
        assert_eq!(
            Profile::Reference.switches().scene_format(),
            SceneFormat::Reference
        );
        assert_eq!(
            Profile::Reference
                .switches_with(&[PlannerSwitch::ReferenceSceneText])
                .scene_format(),
            SceneFormat::Ours
        );
    }
}
