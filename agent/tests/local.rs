//! The `local` backend on a real scene with real inference: SmolLM2 through llama.cpp,
//! from the file the setup command fetched.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use convoy_agent::cli::default_model_path;
use convoy_agent::neighbours::Neighbours;
use convoy_agent::params::Params;
use convoy_agent::policy::{Backend, Scene};
use convoy_agent::reasoning::local::{LocalConfig, LocalMode, LocalModel};
use convoy_agent::reasoning::model::{ModelBackend, SkipPolicy};
use convoy_agent::reasoning::prompt::Mission;
use convoy_proto::{Assignment, DecisionSource, RoadInfo, VehicleId, VehicleState};

fn vehicle(id: &str, x: f64, lane: u8, speed: f64) -> VehicleState {
    VehicleState {
        id: id.parse().expect("id"),
        x,
        y: -3.6 + 3.6 * f64::from(lane),
        speed,
        accel: 0.0,
        lane,
        heading: 0.0,
        length: 4.0,
        width: 1.8,
    }
}

fn decide(mode: LocalMode) -> convoy_agent::policy::Decision {
    let cfg = LocalConfig {
        mode,
        max_tokens: 48,
        ..LocalConfig::new(default_model_path())
    };
    let model = LocalModel::load(&cfg).expect("the local model loads (run scripts/setup)");
    let mut backend = ModelBackend::new("local", model, Mission::avoid(8), SkipPolicy::NEVER);
    let ego = vehicle(VehicleId::cav(7).as_str(), 200.0, 1, 25.0);
    let env = [
        vehicle("env3", 225.0, 1, 18.0),
        vehicle("env4", 260.0, 2, 22.0),
    ];
    let road = RoadInfo {
        lanes: 3,
        lane_width: 3.6,
        lane0_y: -3.6,
        length: 1000.0,
        speed_limit: 35.0,
    };
    let p = Params::default();
    let nb = Neighbours::default();
    let scene = Scene {
        step: 100,
        ego: &ego,
        speed: 25.0,
        lane: 1,
        target_lane: 1,
        target_speed: 25.0,
        changing_lanes: false,
        road: &road,
        env: &env,
        neighbours: &nb,
        peers: &[],
        assignment: &Assignment::AVOID,
        params: &p,
    };
    backend.decide(&scene)
}

/// The index of the highest score.
fn best(scores: &[f32]) -> usize {
    scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
        .expect("scores")
}

#[test]
fn scoring_gives_a_legal_action_and_the_five_scores() {
    let d = decide(LocalMode::Score);
    assert_eq!(
        d.trace.source,
        DecisionSource::Model,
        "{:?}",
        d.trace.fallback_reason
    );
    assert_eq!(d.trace.scores.len(), 5);
    assert_eq!(usize::from(d.action.id()), best(&d.trace.scores));
    assert!(d.trace.scores.iter().all(|s| s.is_finite() && *s <= 0.0));
    assert!(d.trace.prompt_tokens > 100);
}

#[test]
fn generation_writes_the_models_own_text() {
    let d = decide(LocalMode::Generate);
    let response = d.trace.response.clone().expect("a response");
    assert!(!response.trim().is_empty());
    assert!(d.trace.completion_tokens > 0);
    // A 135M model may or may not follow the format: either it did, or the checker and
    // the fallback took over, and it says which.
    match d.trace.source {
        DecisionSource::Model | DecisionSource::Checker => assert!(d.trace.raw_action.is_some()),
        DecisionSource::Fallback => assert!(d.trace.fallback_reason.is_some()),
        other => panic!("unexpected source {other:?}"),
    }
}

#[test]
fn scoring_names_gives_a_legal_action_and_leaves_the_cache_as_it_found_it() {
    use convoy_agent::reasoning::model::ChatModel;
    use convoy_proto::{ChatMessage, Role};
    let cfg = LocalConfig {
        mode: LocalMode::Names,
        ..LocalConfig::new(default_model_path())
    };
    let mut model = LocalModel::load(&cfg).expect("the local model loads (run scripts/setup)");
    let ask = |scene: &str| {
        vec![
            ChatMessage::new(
                Role::System,
                "Available actions:\n- Turn-left - change to the lane on your left. Action_id: 0\n- IDLE - keep your lane and speed. Action_id: 1\n- Turn-right - change to the lane on your right. Action_id: 2\n".to_owned(),
            ),
            ChatMessage::new(Role::User, format!("{scene}\nWhich action do you take?")),
        ]
    };
    let first = model
        .complete(&ask("Lane 1 on your right is free: change right."))
        .expect("scores");
    assert_eq!(first.scores.len(), 5);
    assert!(
        first.scores.iter().all(|s| s.is_finite() && *s <= 0.0),
        "{:?}",
        first.scores
    );
    let best = best(&first.scores);
    assert!(
        first.text.ends_with(&format!("#### {best}")),
        "{}",
        first.text
    );
    // Another prompt, then the first again: the names decoded past each prompt were cut
    // off the cache, so the same prompt scores the same, up to llama.cpp's numerics: a
    // prompt decoded in other batches (here from where the two scenes differ) moves
    // each token's log-probability by a few hundredths.
    let other = model
        .complete(&ask("Your lane ahead is free."))
        .expect("scores");
    assert_ne!(other.scores, first.scores);
    let again = model
        .complete(&ask("Lane 1 on your right is free: change right."))
        .expect("scores");
    for (a, b) in first.scores.iter().zip(&again.scores) {
        assert!(
            (a - b).abs() < 0.3,
            "{:?} against {:?}",
            first.scores,
            again.scores
        );
    }
    assert!(again.cached_tokens > 0);
}
