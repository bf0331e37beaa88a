//! The seam between the decision logic and a language model: [`ChatModel`] (one request,
//! one answer), and [`ModelBackend`], which turns any chat model into a decision
//! [`Backend`]: scene description, prompt, answer parsing, one checker re-prompt, and
//! the `rules` fallback when the model gives nothing usable (SPEC §5).

use super::answer;
use super::prompt::{self, Example, Mission};
use super::scene::{self, Fingerprint};
use crate::policy::{Backend, Decision, Rules, Scene, Trace};
use convoy_config::calibration::{self, Calibration};
#[cfg(test)]
use convoy_proto::Assignment;
use convoy_proto::{Action, ChatMessage, DecisionSource, MemoryLookup, TaskKind};
use std::time::Duration;

/// One answer of a chat model.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Completion {
    /// The answer text as the model gave it.
    pub text: String,
    pub prompt_tokens: u32,
    /// Of those, the ones the model kept from its last prompt (not read again).
    pub cached_tokens: u32,
    pub completion_tokens: u32,
    /// When the model scored the five actions instead of writing: the scores by action
    /// id (log-probabilities). Empty otherwise.
    pub scores: Vec<f32>,
}

/// Why a chat model gave no answer. Every one of them makes the decision fall back.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    #[error("cannot reach the model: {0}")]
    Transport(String),
    #[error("HTTP {status}: {body}")]
    Http { status: u16, body: String },
    #[error("malformed response: {0}")]
    Malformed(String),
    #[error("model failed: {0}")]
    Engine(String),
}

impl ModelError {
    /// A short reason for the decision log's `fallback_reason`.
    pub fn reason(&self) -> String {
        match self {
            ModelError::Timeout(d) => format!("timeout after {:.1} s", d.as_secs_f64()),
            ModelError::Transport(_) => "transport error".to_owned(),
            ModelError::Http { status, .. } => format!("HTTP {status}"),
            ModelError::Malformed(_) => "malformed response".to_owned(),
            ModelError::Engine(_) => "model error".to_owned(),
        }
    }
}

/// A chat model: an in-process LLM, or a client of a remote endpoint.
pub trait ChatModel {
    /// The model's name, for the decision log (`SmolLM2-135M-Instruct`, `llama3.3`).
    fn model(&self) -> &str;
    /// One request. Bounded in time: a model that cannot answer returns an error.
    fn complete(&mut self, messages: &[ChatMessage]) -> Result<Completion, ModelError>;
    /// Requests the last [`ChatModel::complete`] made (retries included).
    fn last_requests(&self) -> u32 {
        1
    }
}

/// Longest model response the decision log keeps, bytes.
const RESPONSE_LOG_CAP: usize = 16 * 1024;
/// Longest part of a bad answer the checker re-prompt quotes back, bytes.
const CHECKER_ECHO_CAP: usize = 2 * 1024;

/// When a model is not asked again (`source: skipped`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SkipPolicy {
    /// Skip when the scene's [`Fingerprint`] is the one the model last answered.
    pub unchanged: bool,
    /// Ask again anyway once this many steps have passed since the last answer.
    pub reask_after: u64,
}

impl SkipPolicy {
    pub const NEVER: SkipPolicy = SkipPolicy {
        unchanged: false,
        reask_after: 0,
    };
}

/// Where few-shot examples come from (the shared memory); none means zero-shot.
pub trait ExampleSource: Send {
    /// The examples for a scene of `task` described by `description`, in the order the
    /// prompt shows them; or why
    /// there are none this time (the memory is down, slow or failed), and the decision
    /// goes zero-shot. Bounded in time.
    fn examples(&mut self, task: TaskKind, description: &str) -> Result<Vec<Example>, String>;
}

/// Any [`ChatModel`] as a decision [`Backend`]: describe the scene, build the prompt,
/// ask, parse; one checker re-prompt when the answer names no action; the `rules`
/// policy when there is still nothing usable, or the model failed (SPEC §5).
pub struct ModelBackend<M> {
    name: String,
    model: M,
    mission: Mission,
    fallback: Rules,
    skip: SkipPolicy,
    examples: Option<Box<dyn ExampleSource>>,
    /// The fingerprint and step of the model's last usable answer.
    last: Option<(Fingerprint, u64)>,
    /// A bias per task on the model's action scores (`--calibration`).
    calibration: Option<Calibration>,
}

impl<M> std::fmt::Debug for ModelBackend<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelBackend")
            .field("name", &self.name)
            .field("skip", &self.skip)
            .finish_non_exhaustive()
    }
}

impl<M: ChatModel> ModelBackend<M> {
    /// `name` is the backend's (`local`, `openai`).
    pub fn new(name: &str, model: M, mission: Mission, skip: SkipPolicy) -> Self {
        Self {
            name: name.to_owned(),
            model,
            mission,
            fallback: Rules::new(),
            skip,
            examples: None,
            last: None,
            calibration: None,
        }
    }

    /// The model's scores get `calibration`'s bias for the scene's task before the best
    /// is taken.
    pub fn with_calibration(mut self, calibration: Calibration) -> Self {
        self.calibration = Some(calibration);
        self
    }

    pub fn with_examples(mut self, source: Box<dyn ExampleSource>) -> Self {
        self.examples = Some(source);
        self
    }

    pub fn model(&self) -> &M {
        &self.model
    }

    /// One request; its token counts go to the trace.
    fn ask(
        &mut self,
        messages: &[ChatMessage],
        trace: &mut Trace,
    ) -> Result<Completion, ModelError> {
        let r = self.model.complete(messages);
        trace.llm_calls += self.model.last_requests();
        if let Ok(c) = &r {
            trace.prompt_tokens += c.prompt_tokens;
            trace.cached_tokens += c.cached_tokens;
            trace.completion_tokens += c.completion_tokens;
            if !c.scores.is_empty() {
                trace.scores.clone_from(&c.scores);
            }
            let logged = capped(&c.text);
            trace.response = Some(match trace.response.take() {
                None => logged,
                Some(first) => format!("{first}\n--- checker ---\n{logged}"),
            });
        }
        r
    }

    fn fall_back(&mut self, s: &Scene<'_>, mut trace: Trace, reason: String) -> Decision {
        tracing::warn!(vehicle = %s.ego.id, step = s.step, %reason, "decision falls back to rules");
        let d = self.fallback.decide(s);
        trace.source = DecisionSource::Fallback;
        trace.fallback_reason = Some(reason);
        Decision { trace, ..d }
    }
}

impl<M: ChatModel> Backend for ModelBackend<M> {
    fn name(&self) -> &str {
        &self.name
    }

    fn on_fleet(&mut self, cavs: usize) {
        self.mission.cavs = u32::try_from(cavs).unwrap_or(u32::MAX);
    }

    fn use_examples(&mut self, source: Box<dyn ExampleSource>) {
        self.examples = Some(source);
    }

    fn decide(&mut self, s: &Scene<'_>) -> Decision {
        let desc = scene::describe(s);
        let fingerprint = Fingerprint::of(&desc);
        let mut trace = Trace::new(DecisionSource::Model, self.model.model());
        if self.skip.unchanged {
            if let Some((last, at)) = &self.last {
                // Steps restart with an episode: a step before `at` is a new episode.
                if *last == fingerprint && s.step >= *at && s.step - *at < self.skip.reask_after {
                    let at = *at;
                    trace.source = DecisionSource::Skipped;
                    trace.scene = Some(desc);
                    return Decision {
                        action: Action::Idle,
                        reasoning: format!(
                            "The scene has not changed materially since step {at}: targets kept.\n#### 1"
                        ),
                        trace,
                    };
                }
            }
        }
        let theirs = s.params.switches.reference_scene_text;
        let text = if theirs {
            convoy_prompt::reference::scene_text(&desc)
        } else {
            scene::text(&desc)
        };
        let mission = Mission {
            task: s.task(),
            desired_lane: s.assignment.desired_lane,
            slot: s.assignment.slot.clone(),
            protected: s.assignment.protected.clone(),
            comm_range: s.params.comm_range,
            ..self.mission.clone()
        };
        let examples = match self.examples.as_mut().map(|e| e.examples(s.task(), &text)) {
            None => Vec::new(),
            Some(Ok(examples)) => {
                trace.memory = MemoryLookup::Hit {
                    ids: examples.iter().map(|e| e.id).collect(),
                    similarity: examples.iter().map(|e| e.similarity).collect(),
                };
                examples
            }
            Some(Err(reason)) => {
                tracing::debug!(vehicle = %s.ego.id, step = s.step, %reason, "zero-shot: no examples");
                trace.memory = MemoryLookup::Miss { reason };
                Vec::new()
            }
        };
        let messages = if theirs {
            convoy_prompt::reference::build(&mission, &text, s.road.lanes, &examples)
        } else {
            prompt::build(&mission, &text, &examples)
        };
        trace.scene = Some(desc);
        trace.prompt = Some(messages.clone());
        // The label a calibration is fitted against (the rules decide in microseconds).
        trace.rules_action = Some(self.fallback.decide(s).action);

        let mut first = match self.ask(&messages, &mut trace) {
            Ok(c) => c,
            Err(e) => return self.fall_back(s, trace, e.reason()),
        };
        if let Some(bias) = self.calibration.as_ref().and_then(|c| c.bias(s.task())) {
            if let Some((calibrated, best)) = calibration::apply(&first.scores, &bias) {
                // The model's own best stays `raw_action`; the text ends with the
                // calibrated one, which is the answer read.
                trace.raw_action = answer::raw_of(&answer::parse(&first.text));
                let mut line = format!("Calibrated for {}:", s.task().as_str());
                for (id, v) in calibrated.iter().enumerate() {
                    line.push_str(&format!(" {id}: {v:.3}"));
                    line.push(if id + 1 == calibrated.len() { '.' } else { ',' });
                }
                first.text = format!("{}\n{line}\n#### {}", first.text, best.id());
                trace.response = Some(capped(&first.text));
                trace.calibrated = calibrated;
            }
        }
        let strict = s.params.switches.strict_answer;
        let read = if strict {
            answer::parse_theirs(&first.text)
        } else {
            answer::parse(&first.text)
        };
        if trace.calibrated.is_empty() {
            trace.raw_action = answer::raw_of(&read);
        }
        let (action, reasoning) = match read {
            Ok(a) => (a, first.text),
            Err(why) => {
                let echo = tail(&first.text, CHECKER_ECHO_CAP);
                let again = if theirs {
                    convoy_prompt::reference::checker(echo)
                } else {
                    prompt::checker(&messages, echo)
                };
                let c = match self.ask(&again, &mut trace) {
                    Ok(c) => c,
                    Err(e) => {
                        return self.fall_back(s, trace, format!("{why}; checker: {}", e.reason()))
                    }
                };
                let checked = if strict {
                    answer::checker_theirs(&c.text).map(|(a, id)| (a, u8::try_from(id).ok()))
                } else {
                    answer::parse(&c.text).map(|a| (a, Some(a.id())))
                };
                match checked {
                    Ok((a, raw)) => {
                        trace.source = DecisionSource::Checker;
                        trace.raw_action = raw;
                        (a, c.text)
                    }
                    Err(why2) => {
                        if trace.raw_action.is_none() {
                            trace.raw_action = answer::raw_id(&c.text);
                        }
                        return self.fall_back(s, trace, format!("{why}; checker: {why2}"));
                    }
                }
            }
        };
        self.last = Some((fingerprint, s.step));
        Decision {
            action,
            reasoning: capped(&reasoning),
            trace,
        }
    }
}

/// `text` within [`RESPONSE_LOG_CAP`] bytes: its first quarter and its end (where the
/// `#### id` is), the middle cut at character boundaries.
fn capped(text: &str) -> String {
    if text.len() <= RESPONSE_LOG_CAP {
        return text.to_owned();
    }
    let mut head = RESPONSE_LOG_CAP / 4;
    while !text.is_char_boundary(head) {
        head -= 1;
    }
    let end = tail(text, RESPONSE_LOG_CAP - head);
    let cut = text.len() - head - end.len();
    format!("{}… [{cut} bytes cut] …{end}", &text[..head])
}

/// The last `max` bytes of `text` or fewer, starting at a character boundary.
fn tail(text: &str, max: usize) -> &str {
    if text.len() <= max {
        return text;
    }
    let mut start = text.len() - max;
    while !text.is_char_boundary(start) {
        start += 1;
    }
    &text[start..]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbours::Neighbours;
    use crate::params::Params;
    use crate::peers::fixtures::{road, vehicle};
    use std::collections::VecDeque;

    /// Answers from a script, one per request; records what it was asked.
    struct Scripted {
        answers: VecDeque<Result<&'static str, ModelError>>,
        asked: Vec<Vec<ChatMessage>>,
        /// The scores every completion carries (a scoring model's), none by default.
        scores: Vec<f32>,
    }

    impl Scripted {
        fn new(answers: Vec<Result<&'static str, ModelError>>) -> Self {
            Self {
                answers: answers.into(),
                asked: Vec::new(),
                scores: Vec::new(),
            }
        }
    }

    impl ChatModel for Scripted {
        fn model(&self) -> &str {
            "scripted"
        }
        fn complete(&mut self, messages: &[ChatMessage]) -> Result<Completion, ModelError> {
            self.asked.push(messages.to_vec());
            let a = self
                .answers
                .pop_front()
                .unwrap_or(Err(ModelError::Engine("script ran out".into())))?;
            Ok(Completion {
                text: a.to_owned(),
                prompt_tokens: 100,
                cached_tokens: 40,
                completion_tokens: 10,
                scores: self.scores.clone(),
            })
        }
    }

    /// `backend`'s decision for veh3 at x = 100 in lane 1, one vehicle at `env_x` ahead.
    fn decide_at(backend: &mut dyn Backend, step: u64, env_x: f64) -> Decision {
        decide_with(backend, step, env_x, &Params::default())
    }

    fn decide_with(backend: &mut dyn Backend, step: u64, env_x: f64, p: &Params) -> Decision {
        let ego = vehicle("veh3", 100.0, 1, 25.0);
        let env = [vehicle("env1", env_x, 1, 20.0)];
        let r = road();
        let nb = Neighbours::default();
        let s = Scene {
            step,
            ego: &ego,
            speed: 25.0,
            lane: 1,
            target_lane: 1,
            target_speed: 25.0,
            changing_lanes: false,
            road: &r,
            env: &env,
            neighbours: &nb,
            peers: &[],
            assignment: &Assignment::AVOID,
            params: p,
        };
        backend.decide(&s)
    }

    fn backend(answers: Vec<Result<&'static str, ModelError>>) -> ModelBackend<Scripted> {
        ModelBackend::new(
            "test",
            Scripted::new(answers),
            Mission::avoid(8),
            SkipPolicy::NEVER,
        )
    }

    #[test]
    fn a_good_answer_is_the_decision() {
        let mut b = backend(vec![Ok("The lane ahead is free.\n#### 3")]);
        let d = decide_at(&mut b, 10, 300.0);
        assert_eq!(d.action, Action::Accelerate);
        let t = &d.trace;
        assert_eq!(
            (t.source, t.raw_action, t.llm_calls),
            (DecisionSource::Model, Some(3), 1)
        );
        assert_eq!((t.prompt_tokens, t.completion_tokens), (100, 10));
        assert_eq!(t.model, "scripted");
        assert!(t.scene.is_some() && t.prompt.is_some() && t.fallback_reason.is_none());
        assert_eq!(
            t.response.as_deref(),
            Some("The lane ahead is free.\n#### 3")
        );
    }

    fn calibration(task: TaskKind, bias: [f32; 5]) -> Calibration {
        use convoy_config::calibration::{FitReport, TaskBias, FORMAT};
        Calibration {
            format: FORMAT.into(),
            model: "scripted".into(),
            local_mode: "score".into(),
            scene_format: "ours/2".into(),
            tasks: vec![TaskBias {
                task,
                bias,
                fit: FitReport::default(),
            }],
        }
    }

    /// A scoring model that leans to IDLE: the calibration of the scene's task orders
    /// its scores again, the model's own best stays `raw_action`, and the rules' action
    /// in the same scene is logged beside.
    #[test]
    fn a_calibration_of_the_task_reorders_the_models_scores() {
        const SCORED: &str =
            "Scores (log-probability of each action id): 0: -3.000, 1: -0.500, 2: -0.700, 3: -3.000, 4: -3.000.\n#### 1";
        let scores = vec![-3.0, -0.5, -0.7, -3.0, -3.0];
        let mut model = Scripted::new(vec![Ok(SCORED)]);
        model.scores.clone_from(&scores);
        let mut b = ModelBackend::new("test", model, Mission::avoid(8), SkipPolicy::NEVER)
            .with_calibration(calibration(TaskKind::Avoid, [0.0, 0.0, 0.4, -1.0, -1.0]));
        let d = decide_at(&mut b, 10, 300.0);
        assert_eq!(d.action, Action::Right);
        let t = &d.trace;
        assert_eq!((t.source, t.raw_action), (DecisionSource::Model, Some(1)));
        assert_eq!(t.scores, scores);
        assert_eq!(t.calibrated.len(), 5);
        assert!((t.calibrated[2] - -0.3).abs() < 1e-6, "{:?}", t.calibrated);
        let response = t.response.as_deref().unwrap();
        assert!(response.ends_with("Calibrated for avoid: 0: -3.000, 1: -0.500, 2: -0.300, 3: -4.000, 4: -4.000.\n#### 2"), "{response}");
        // The free road ahead: the rules would accelerate to the convoy's speed or keep.
        assert!(t.rules_action.is_some());

        // Calibrated for another task: the model's own order stands.
        let mut model = Scripted::new(vec![Ok(SCORED)]);
        model.scores = scores;
        let mut b = ModelBackend::new("test", model, Mission::avoid(8), SkipPolicy::NEVER)
            .with_calibration(calibration(TaskKind::Join, [0.0, 0.0, 0.4, -1.0, -1.0]));
        let d = decide_at(&mut b, 10, 300.0);
        assert_eq!(d.action, Action::Idle);
        assert!(d.trace.calibrated.is_empty());
        assert_eq!(d.trace.raw_action, Some(1));
    }

    #[test]
    fn no_marker_gets_one_checker_prompt() {
        let mut b = backend(vec![Ok("I would slow down."), Ok("#### 4")]);
        let d = decide_at(&mut b, 10, 130.0);
        assert_eq!(d.action, Action::Decelerate);
        assert_eq!(d.trace.source, DecisionSource::Checker);
        assert_eq!(d.trace.llm_calls, 2);
        let asked = &b.model().asked;
        assert_eq!(asked.len(), 2);
        assert_eq!(
            asked[1].len(),
            asked[0].len() + 2,
            "answer and checker appended"
        );
        assert!(d.trace.response.unwrap().contains("--- checker ---"));
    }

    #[test]
    fn nothing_usable_falls_back_to_rules_with_the_reason() {
        // Out of range, then still out of range.
        let mut b = backend(vec![Ok("#### 7"), Ok("#### 9")]);
        let d = decide_at(&mut b, 10, 130.0);
        assert_eq!(d.trace.source, DecisionSource::Fallback);
        assert_eq!(d.trace.raw_action, Some(7));
        let reason = d.trace.fallback_reason.clone().unwrap();
        assert!(reason.contains("7 is not one of 0-4"), "{reason}");
        assert_eq!(d.action, decide_at(&mut Rules::new(), 10, 130.0).action);
        // A transport error: no checker, straight to the rules.
        let mut b = backend(vec![Err(ModelError::Transport("refused".into()))]);
        let d = decide_at(&mut b, 10, 130.0);
        assert_eq!(d.trace.source, DecisionSource::Fallback);
        assert_eq!(d.trace.fallback_reason.as_deref(), Some("transport error"));
        assert_eq!(d.trace.llm_calls, 1);
        // A timeout on the checker.
        let mut b = backend(vec![
            Ok("hmm"),
            Err(ModelError::Timeout(Duration::from_secs(30))),
        ]);
        let d = decide_at(&mut b, 10, 130.0);
        assert_eq!(
            d.trace.fallback_reason.as_deref(),
            Some("the answer has no `####`; checker: timeout after 30.0 s")
        );
    }

    #[test]
    fn their_parse_sends_markup_to_the_checker_and_keeps_an_id_it_cannot_use() {
        let mut theirs = Params::default();
        theirs.switches.strict_answer = true;
        // Ours reads the id in its markup; theirs asks the checker, whose 7 keeps the
        // targets (IDLE), as none of their decoder's branches matches it.
        let d = decide_at(&mut backend(vec![Ok("#### **3**")]), 10, 300.0);
        assert_eq!((d.action, d.trace.llm_calls), (Action::Accelerate, 1));
        let d = decide_with(
            &mut backend(vec![Ok("#### **3**"), Ok("#### 7")]),
            10,
            300.0,
            &theirs,
        );
        assert_eq!(
            (
                d.action,
                d.trace.source,
                d.trace.raw_action,
                d.trace.llm_calls
            ),
            (Action::Idle, DecisionSource::Checker, Some(7), 2)
        );
        // A bare id is an answer to theirs; ours wants the marker.
        let d = decide_with(&mut backend(vec![Ok("3")]), 10, 300.0, &theirs);
        assert_eq!((d.action, d.trace.llm_calls), (Action::Accelerate, 1));
        let d = decide_at(&mut backend(vec![Ok("3"), Ok("#### 4")]), 10, 300.0);
        assert_eq!(
            (d.action, d.trace.source),
            (Action::Decelerate, DecisionSource::Checker)
        );
        // Where their int() raises on the checker's answer (their episode ends), ours
        // falls back to the rules and says why.
        let d = decide_with(
            &mut backend(vec![Ok("#### 1 (IDLE)"), Ok("#### four")]),
            10,
            130.0,
            &theirs,
        );
        assert_eq!(d.trace.source, DecisionSource::Fallback);
        let reason = d.trace.fallback_reason.unwrap_or_default();
        assert!(
            reason.starts_with("`1 (IDLE)` is not an integer (their parse")
                && reason.contains("checker: `four`"),
            "{reason}"
        );
    }

    #[test]
    fn an_unchanged_scene_is_not_asked_again_until_reask_after() {
        let mut b = ModelBackend::new(
            "test",
            Scripted::new(vec![Ok("#### 1"), Ok("#### 3"), Ok("#### 4")]),
            Mission::avoid(8),
            SkipPolicy {
                unchanged: true,
                reask_after: 40,
            },
        );
        assert_eq!(
            decide_at(&mut b, 10, 300.0).trace.source,
            DecisionSource::Model
        );
        let skipped = decide_at(&mut b, 20, 300.5);
        assert_eq!(
            (skipped.action, skipped.trace.source),
            (Action::Idle, DecisionSource::Skipped)
        );
        assert_eq!(skipped.trace.llm_calls, 0);
        // A material change is asked about at once; so is the same scene 40 steps on.
        assert_eq!(decide_at(&mut b, 30, 130.0).action, Action::Accelerate);
        assert_eq!(decide_at(&mut b, 70, 130.0).action, Action::Decelerate);
        assert_eq!(b.model().asked.len(), 3);
        // A new episode (steps start again) asks at once.
        let mut b = ModelBackend::new(
            "test",
            Scripted::new(vec![Ok("#### 1"), Ok("#### 1")]),
            Mission::avoid(8),
            SkipPolicy {
                unchanged: true,
                reask_after: 40,
            },
        );
        decide_at(&mut b, 500, 300.0);
        assert_eq!(
            decide_at(&mut b, 0, 300.0).trace.source,
            DecisionSource::Model
        );
    }

    #[test]
    fn huge_answers_are_cut_in_the_log() {
        let big: &'static str =
            Box::leak(format!("{}\n#### 1", "x".repeat(100_000)).into_boxed_str());
        let mut b = backend(vec![Ok(big)]);
        let d = decide_at(&mut b, 10, 300.0);
        assert_eq!(d.action, Action::Idle);
        assert!(d.reasoning.len() < 20_000 && d.reasoning.contains("bytes cut"));
        assert!(d.reasoning.ends_with("#### 1"), "the id survives the cut");
        assert!(d.trace.response.unwrap().len() < 20_000);
        // A multi-byte character at the cut does not panic.
        let wide = "é".repeat(20_000);
        assert!(capped(&wide).len() <= RESPONSE_LOG_CAP + 64);
        assert_eq!(tail("añb", 2), "b");
    }
}
