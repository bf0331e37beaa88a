//! The prompt builder (REFERENCE, Prompts): per task a system message, the driving
//! intentions, the available actions and the answer format; the few-shot pairs (a past
//! human message as a user turn, its response as an assistant turn); then the present
//! scene. Pure text, pinned by golden tests.
//!
//! Layout: the reference puts the intentions and the actions in the human message; here
//! they close the system message instead, so that everything that never changes within
//! a task comes first and a local model can keep it in its KV cache (what the model
//! must read per decision is what costs). What they say is the reference's (REFERENCE,
//! Prompts); the words are ours. The reference's own layout and scene content are
//! [`crate::reference`].

use convoy_proto::{Action, ChatMessage, Lane, Role, TaskKind, VehicleId};
use std::fmt::Write as _;

/// What the prompt says about the task beyond its kind.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    pub task: TaskKind,
    /// CAVs in the convoy.
    pub cavs: u32,
    /// Communication range, m (the leave task's distance to gain).
    pub comm_range: f64,
    /// The lane the ego should end in (join, escort).
    pub desired_lane: Option<Lane>,
    /// The ego's escort slot relative to the protected vehicle, in words.
    pub slot: Option<String>,
    /// The vehicle the escort protects.
    pub protected: Option<VehicleId>,
}

impl Mission {
    /// The avoid task for a convoy of `cavs`.
    pub fn avoid(cavs: u32) -> Self {
        Self {
            task: TaskKind::Avoid,
            cavs,
            comm_range: 60.0,
            desired_lane: None,
            slot: None,
            protected: None,
        }
    }
}

/// A past success, as the memory returns it.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    /// The experience's id in its memory pool.
    pub id: u64,
    /// Cosine similarity of its description to the present scene's (logged, not shown).
    pub similarity: f32,
    /// The human message of that decision.
    pub human: String,
    /// The model's response to it.
    pub response: String,
}

const FORMAT: &str = "Answer with your reasoning in one or two short sentences, then a last line `#### <action id>`: one integer, nothing else.";

/// The system message of `m`: role, intentions, actions, answer format. Fixed per task
/// and vehicle.
pub fn system(m: &Mission) -> String {
    let mut s = String::new();
    match m.task {
        TaskKind::Avoid | TaskKind::Left => {
            let _ = write!(
                s,
                "You are a driving assistant for one vehicle of a convoy of {} automated vehicles on a highway with other traffic.",
                m.cavs
            );
        }
        TaskKind::Join => {
            let _ = write!(
                s,
                "You drive one vehicle that must join a convoy of {} automated vehicles on a highway.",
                m.cavs
            );
        }
        TaskKind::Leave => {
            let _ = write!(
                s,
                "You drive one vehicle of a convoy of {} automated vehicles on a highway, and you must leave the convoy: get at least {:.0} m away from every convoy vehicle.",
                m.cavs, m.comm_range
            );
        }
        TaskKind::Escort => {
            let protected = m.protected.as_ref().map_or("veh4", VehicleId::as_str);
            let _ = write!(
                s,
                "You drive one vehicle of a convoy of {} automated vehicles on a highway, and the convoy escorts {protected}.",
                m.cavs
            );
        }
    }
    s.push_str("\nDriving intentions:\n");
    s.push_str(&intentions(m, &|l| format!("lane {l}")));
    s.push_str("Available actions:\n");
    s.push_str(&actions());
    s.push_str(FORMAT);
    s
}

/// The five actions, one line each: name, meaning, id.
pub(crate) fn actions() -> String {
    let mut s = String::new();
    for a in Action::ALL {
        let _ = writeln!(s, "- {} - {} Action_id: {}", a.name(), meaning(a), a.id());
    }
    s
}

/// The task's driving intentions, one line each; `lane_name` names the desired lane.
pub(crate) fn intentions(m: &Mission, lane_name: &dyn Fn(Lane) -> String) -> String {
    let lane = m
        .desired_lane
        .map_or_else(|| "your desired lane".to_owned(), lane_name);
    match m.task {
        TaskKind::Avoid | TaskKind::Left => "\
- If a convoy vehicle is ahead of you in your lane, keep IDLE.
- Drive carefully and avoid collisions.
- Change lanes only with at least 15 m free ahead and behind in the new lane.
- Keep at least 15 m to the vehicle ahead.
- Hold 25 m/s when your lane ahead is free.
- Ignore convoy vehicles when changing lanes.
- Keep your speed between 15 and 30 m/s.
"
        .to_owned(),
        TaskKind::Join => format!(
            "- Change to {lane}.\n- If you are behind the convoy, speed up.\n- Keep your speed between 15 and 30 m/s.\n"
        ),
        TaskKind::Leave => "\
- With no convoy vehicle ahead or behind you in your lane, speed up or slow down to get away from the convoy.
- Keep your speed between 15 and 30 m/s.
"
        .to_owned(),
        TaskKind::Escort => {
            let protected = m.protected.as_ref().map_or("veh4", VehicleId::as_str);
            let slot = m.slot.as_deref().unwrap_or("your place in the formation");
            format!(
                "- {protected} is protected.\n- Your desired lane: {lane}.\n- Your slot: {slot}.\n- Desired speed 25 m/s.\n"
            )
        }
    }
}

fn meaning(a: Action) -> &'static str {
    match a {
        Action::Left => "change to the lane on your left.",
        Action::Idle => "keep your lane and speed.",
        Action::Right => "change to the lane on your right.",
        Action::Accelerate => "raise your target speed by 1 m/s.",
        Action::Decelerate => "lower your target speed by 2 m/s.",
    }
}

/// The human message about a scene: the preface when examples precede it, the scene
/// text, the question.
pub fn human(scene_text: &str, with_examples: bool) -> String {
    let mut h = String::new();
    if with_examples {
        h.push_str("The examples above are similar past successes.\n");
    }
    h.push_str(scene_text);
    h.push_str("Which action do you take?");
    h
}

/// The whole prompt: system message, the examples as user / assistant pairs, the human
/// message about the present scene.
pub fn build(m: &Mission, scene_text: &str, examples: &[Example]) -> Vec<ChatMessage> {
    conversation(system(m), examples, human(scene_text, !examples.is_empty()))
}

/// A system message, the examples as user / assistant pairs, a human message.
pub(crate) fn conversation(
    system: String,
    examples: &[Example],
    human: String,
) -> Vec<ChatMessage> {
    let mut msgs = Vec::with_capacity(2 + 2 * examples.len());
    msgs.push(ChatMessage::new(Role::System, system));
    for e in examples {
        msgs.push(ChatMessage::new(Role::User, e.human.clone()));
        msgs.push(ChatMessage::new(Role::Assistant, e.response.clone()));
    }
    msgs.push(ChatMessage::new(Role::User, human));
    msgs
}

/// The checker re-prompt after an answer that named no action: the conversation so far,
/// the answer, and a request for just `#### <id>`.
pub fn checker(prompt: &[ChatMessage], answer: &str) -> Vec<ChatMessage> {
    let mut msgs = prompt.to_vec();
    msgs.push(ChatMessage::new(Role::Assistant, answer.to_owned()));
    msgs.push(ChatMessage::new(
        Role::User,
        "Your answer must end with a line `#### <action id>` with one integer from 0 to 4. Reply with just that line.",
    ));
    msgs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_avoid_system_message() {
        assert_eq!(
            system(&Mission::avoid(8)),
            "You are a driving assistant for one vehicle of a convoy of 8 automated vehicles on a highway with other traffic.
Driving intentions:
- If a convoy vehicle is ahead of you in your lane, keep IDLE.
- Drive carefully and avoid collisions.
- Change lanes only with at least 15 m free ahead and behind in the new lane.
- Keep at least 15 m to the vehicle ahead.
- Hold 25 m/s when your lane ahead is free.
- Ignore convoy vehicles when changing lanes.
- Keep your speed between 15 and 30 m/s.
Available actions:
- Turn-left - change to the lane on your left. Action_id: 0
- IDLE - keep your lane and speed. Action_id: 1
- Turn-right - change to the lane on your right. Action_id: 2
- Acceleration - raise your target speed by 1 m/s. Action_id: 3
- Deceleration - lower your target speed by 2 m/s. Action_id: 4
Answer with your reasoning in one or two short sentences, then a last line `#### <action id>`: one integer, nothing else."
        );
    }

    #[test]
    fn golden_task_intentions() {
        let join = Mission {
            task: TaskKind::Join,
            desired_lane: Some(1),
            ..Mission::avoid(8)
        };
        let s = system(&join);
        assert!(s.starts_with("You drive one vehicle that must join a convoy of 8 automated vehicles on a highway.\nDriving intentions:\n- Change to lane 1.\n- If you are behind the convoy, speed up.\n"), "{s}");
        let leave = Mission {
            task: TaskKind::Leave,
            ..Mission::avoid(8)
        };
        assert!(system(&leave).contains("get at least 60 m away from every convoy vehicle."));
        let escort = Mission {
            task: TaskKind::Escort,
            desired_lane: Some(0),
            slot: Some("5 m behind veh4, right lane".into()),
            protected: Some(VehicleId::cav(4)),
            ..Mission::avoid(8)
        };
        assert!(system(&escort).contains(
            "- veh4 is protected.\n- Your desired lane: lane 0.\n- Your slot: 5 m behind veh4, right lane.\n- Desired speed 25 m/s.\n"
        ));
    }

    #[test]
    fn examples_come_before_the_question_as_turns() {
        let ex = [Example {
            id: 7,
            similarity: 0.9,
            human: "old scene".into(),
            response: "It was free.\n#### 3".into(),
        }];
        let msgs = build(&Mission::avoid(8), "Road: 3 lanes.\n", &ex);
        let roles: Vec<Role> = msgs.iter().map(|m| m.role).collect();
        assert_eq!(
            roles,
            [Role::System, Role::User, Role::Assistant, Role::User]
        );
        assert_eq!(msgs[1].content, "old scene");
        assert_eq!(msgs[2].content, "It was free.\n#### 3");
        assert_eq!(
            msgs[3].content,
            "The examples above are similar past successes.\nRoad: 3 lanes.\nWhich action do you take?"
        );
        let zero_shot = build(&Mission::avoid(8), "Road: 3 lanes.\n", &[]);
        assert_eq!(zero_shot.len(), 2);
        assert_eq!(
            zero_shot[1].content,
            "Road: 3 lanes.\nWhich action do you take?"
        );
    }

    #[test]
    fn checker_appends_the_answer_and_asks_for_the_id() {
        let p = build(&Mission::avoid(8), "s\n", &[]);
        let c = checker(&p, "I would go left");
        assert_eq!(c.len(), 4);
        assert_eq!(c[2], ChatMessage::new(Role::Assistant, "I would go left"));
        assert!(c[3].content.contains("#### <action id>"));
    }
}
