//! The reference's scene and prompt (`--profile reference`, the switch
//! `reference_scene_text`): what the authors' code tells the model, in our words (their
//! code's text stays theirs). Their scene text (`reasoning/scenarioDescription.py`) gives
//! absolute positions, the ego's speed as its last target speed, every one of the six
//! lane slots of environment traffic (the avoid task only), the cue that sends a CAV
//! with no environment vehicle near it to its desired lane, and each convoy neighbour's
//! side, direction, target speed and position; their human message
//! (`reasoning/multiTaskPropmts.py`) holds the intentions and the actions after the
//! scene and always opens with the examples' preface; their checker
//! (`reasoning/decisionMaker.py`) is a fresh message about the answer's last part.
//!
//! The scene is written from the same [`SceneDescription`] as ours; the agent fills its
//! traffic as their code finds it (`convoy_agent::reasoning::scene::describe`).

use crate::prompt::{actions, conversation, intentions, Example, Mission};
use convoy_proto::{ChatMessage, Lane, Role, SceneDescription, Sighting, TaskKind};
use std::fmt::Write as _;

/// A lane by name, as their text names it: on their three-lane road the rightmost, the
/// middle and the leftmost lane; on other roads the outer two by name, the others by
/// number.
pub fn lane_name(lane: Lane, lanes: u8) -> String {
    let top = lanes.saturating_sub(1);
    if lane == 0 {
        "the rightmost lane".to_owned()
    } else if lane == top {
        "the leftmost lane".to_owned()
    } else if lanes == 3 {
        "the middle lane".to_owned()
    } else {
        format!("lane {lane}")
    }
}

/// Whether the reference describes environment traffic for `task`: only while the CAV
/// avoids obstacles (their state 0; a CAV that has left is treated as avoiding here,
/// where their code has no prompt for it).
pub fn describes_traffic(task: TaskKind) -> bool {
    matches!(task, TaskKind::Avoid | TaskKind::Left)
}

/// The scene as the reference describes it.
pub fn scene_text(d: &SceneDescription) -> String {
    let e = &d.ego;
    let mut t = String::new();
    if d.lanes <= 1 {
        t.push_str("Road: one lane; you cannot change lanes. ");
    } else {
        let _ = write!(
            t,
            "Road: {} lanes; you drive in {}. ",
            d.lanes,
            lane_name(e.lane, d.lanes)
        );
    }
    let _ = write!(
        t,
        "You are at ({:.2}, {:.2}), lane position {:.2} m, speed {:.2} m/s",
        e.x, e.y, e.x, e.target_speed
    );
    match i32::from(e.target_lane) - i32::from(e.lane) {
        1 => t.push_str(", changing to the lane on your left.\n"),
        -1 => t.push_str(", changing to the lane on your right.\n"),
        _ => t.push_str(".\n"),
    }
    if describes_traffic(d.task) {
        traffic_text(&mut t, d);
    }
    if d.neighbours.is_empty() {
        t.push_str("No convoy vehicle is near you.\n");
    } else {
        t.push_str("Convoy vehicles near you:\n");
        for n in &d.neighbours {
            let side = if n.slot.ends_with("right") {
                "the lane to your right"
            } else if n.slot.ends_with("left") {
                "the lane to your left"
            } else {
                "your lane"
            };
            let dir = if n.x >= e.x { "ahead" } else { "behind" };
            let _ = writeln!(
                t,
                "- convoy vehicle {} in {side}, {dir}: speed {:.2} m/s, lane position {:.2} m.",
                n.id, n.target_speed, n.x
            );
        }
    }
    t
}

/// Their six slots of traffic (per lane, right to left: ahead, then behind), or the cue
/// when all six are empty.
fn traffic_text(t: &mut String, d: &SceneDescription) {
    let e = &d.ego;
    let slots: Vec<(Lane, &str, Option<&Sighting>)> = d
        .traffic
        .iter()
        .flat_map(|l| {
            [
                (l.lane, "ahead of you", l.ahead.as_ref()),
                (l.lane, "behind you", l.behind.as_ref()),
            ]
        })
        .collect();
    if slots.iter().all(|(_, _, s)| s.is_none()) {
        let desired = e.desired_lane.unwrap_or(e.lane);
        let _ = writeln!(
            t,
            "No environment vehicle is near you: change to your desired lane, {}.",
            lane_name(desired, d.lanes)
        );
        return;
    }
    t.push_str("Environment vehicles near you:\n");
    for (lane, dir, s) in slots {
        let lane = lane_name(lane, d.lanes);
        match s {
            None => {
                let _ = writeln!(t, "- in {lane}, {dir}: none.");
            }
            Some(s) => {
                let _ = writeln!(
                    t,
                    "- in {lane}, {dir}: {}, speed {:.2} m/s, acceleration {:.2} m/s^2, lane position {:.2} m.",
                    s.id, s.speed, s.accel, s.x
                );
            }
        }
    }
}

/// Their system message: the role by task, then what the human message holds and the
/// answer's form.
pub fn system(m: &Mission) -> String {
    let mut s = String::new();
    match m.task {
        TaskKind::Avoid | TaskKind::Left => s.push_str(
            "You are a language model acting as an experienced driving assistant who advises a driver accurately in busy highway traffic.\n",
        ),
        TaskKind::Join => {
            let _ = writeln!(
                s,
                "You are a language model acting as an experienced driving assistant, driving one vehicle of a convoy of {} vehicles. Your mission: join the convoy.",
                m.cavs
            );
        }
        TaskKind::Leave => {
            let _ = writeln!(
                s,
                "You are a language model acting as an experienced driving assistant, driving one vehicle of a convoy of {} vehicles. Your mission: leave the convoy, getting at least {:.0} m away from its vehicles.",
                m.cavs, m.comm_range
            );
        }
        TaskKind::Escort => {
            let _ = writeln!(
                s,
                "You are a language model acting as an experienced driving assistant, driving one vehicle of a convoy of {} vehicles. The convoy changes from its normal formation to an escort formation.",
                m.cavs
            );
        }
    }
    s.push_str(
        "\nYou get the present driving scene, the driving intentions and the actions you may take, each section opened by ####.\n\
         Answer with your reasoning, then `#### <action id>`: the one integer of your decision, with no action name or explanation after it (to keep the lane and speed, `#### 1`).\n",
    );
    s
}

/// Their human message: the examples' preface (there whether or not examples came),
/// the scene, the task's intentions, the actions.
pub fn human(m: &Mission, scene_text: &str, lanes: u8) -> String {
    let mut h = String::from(
        "The messages above are examples of decisions that succeeded in scenes like this one; refer to them for the present scene.\n\n",
    );
    h.push_str("#### Driving scene:\n");
    h.push_str(scene_text);
    h.push_str("\n#### Driving intentions:\n");
    h.push_str(&intentions(m, &|l| lane_name(l, lanes)));
    h.push_str("#### Available actions:\n");
    h.push_str(&actions());
    h.push_str("\nStop reasoning once you have a valid action.\n");
    h
}

/// The whole prompt: their system message, the examples as user / assistant pairs,
/// their human message about the present scene.
pub fn build(m: &Mission, scene_text: &str, lanes: u8, examples: &[Example]) -> Vec<ChatMessage> {
    conversation(system(m), examples, human(m, scene_text, lanes))
}

/// Their checker: a fresh conversation of one message about the answer's part after its
/// last `####` (the whole answer when it has none), asking for the action id alone.
pub fn checker(answer: &str) -> Vec<ChatMessage> {
    let tail = answer.rsplit_once("####").map_or(answer, |(_, t)| t);
    let mut c = String::from(
        "You check the output of another assistant, which should have been one action id.\n",
    );
    let _ = writeln!(c, "Its output: {}", tail.trim());
    c.push_str("Give the action id it means, an integer from 0 to 4:\n");
    c.push_str(&actions());
    c.push_str("Answer as `#### <action id>`.");
    vec![ChatMessage::new(Role::User, c)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use convoy_proto::{EgoDescription, LaneTraffic, NeighbourSighting, VehicleId};

    fn scene(task: TaskKind, traffic: Vec<LaneTraffic>) -> SceneDescription {
        SceneDescription {
            task,
            lanes: 3,
            ego: EgoDescription {
                id: VehicleId::cav(3),
                lane: 1,
                x: 120.0,
                y: 5.2,
                speed: 24.8,
                target_speed: 25.0,
                target_lane: 2,
                changing_lanes: true,
                desired_lane: Some(0),
            },
            traffic,
            neighbours: vec![NeighbourSighting {
                slot: "back-left".into(),
                id: VehicleId::cav(4),
                lane: 2,
                x: 110.5,
                distance: 9.5,
                speed: 24.0,
                target_speed: 26.0,
                stale: false,
            }],
            task_state: None,
        }
    }

    fn empty_lanes() -> Vec<LaneTraffic> {
        (0..3)
            .map(|lane| LaneTraffic {
                lane,
                ahead: None,
                behind: None,
            })
            .collect()
    }

    #[test]
    fn golden_avoid_scene_with_traffic() {
        let mut traffic = empty_lanes();
        traffic[1].ahead = Some(Sighting {
            id: "env5".parse().unwrap(),
            x: 155.3,
            distance: 35.3,
            speed: 20.14,
            accel: -0.52,
        });
        assert_eq!(
            scene_text(&scene(TaskKind::Avoid, traffic)),
            "Road: 3 lanes; you drive in the middle lane. You are at (120.00, 5.20), lane position 120.00 m, speed 25.00 m/s, changing to the lane on your left.\n\
             Environment vehicles near you:\n\
             - in the rightmost lane, ahead of you: none.\n\
             - in the rightmost lane, behind you: none.\n\
             - in the middle lane, ahead of you: env5, speed 20.14 m/s, acceleration -0.52 m/s^2, lane position 155.30 m.\n\
             - in the middle lane, behind you: none.\n\
             - in the leftmost lane, ahead of you: none.\n\
             - in the leftmost lane, behind you: none.\n\
             Convoy vehicles near you:\n\
             - convoy vehicle veh4 in the lane to your left, behind: speed 26.00 m/s, lane position 110.50 m.\n"
        );
    }

    #[test]
    fn a_cav_with_no_traffic_near_it_is_sent_to_its_desired_lane_and_only_when_avoiding() {
        let t = scene_text(&scene(TaskKind::Avoid, empty_lanes()));
        assert!(
            t.contains("No environment vehicle is near you: change to your desired lane, the rightmost lane.\n"),
            "{t}"
        );
        // Another task's scene has no traffic and no cue, however much traffic there is.
        let mut traffic = empty_lanes();
        traffic[0].behind = Some(Sighting {
            id: "env1".parse().unwrap(),
            x: 100.0,
            distance: 20.0,
            speed: 22.0,
            accel: 0.0,
        });
        let join = scene_text(&scene(TaskKind::Join, traffic));
        assert!(!join.contains("nvironment"), "{join}");
        let mut alone = scene(TaskKind::Escort, Vec::new());
        alone.neighbours.clear();
        alone.ego.target_lane = 1;
        assert_eq!(
            scene_text(&alone),
            "Road: 3 lanes; you drive in the middle lane. You are at (120.00, 5.20), lane position 120.00 m, speed 25.00 m/s.\nNo convoy vehicle is near you.\n"
        );
    }

    #[test]
    fn the_human_message_holds_the_preface_the_scene_the_intentions_and_the_actions() {
        let join = Mission {
            task: TaskKind::Join,
            desired_lane: Some(1),
            ..Mission::avoid(8)
        };
        let msgs = build(&join, "S.\n", 3, &[]);
        assert_eq!(msgs.len(), 2);
        assert!(msgs[0].content.contains("Your mission: join the convoy."));
        let h = &msgs[1].content;
        assert!(h.starts_with("The messages above are examples"), "{h}");
        assert!(h.contains("#### Driving scene:\nS.\n\n#### Driving intentions:\n- Change to the middle lane.\n"), "{h}");
        assert!(h.contains("#### Available actions:\n- Turn-left - change to the lane on your left. Action_id: 0\n"), "{h}");
        assert!(
            h.ends_with("Stop reasoning once you have a valid action.\n"),
            "{h}"
        );
        let ex = [Example {
            id: 1,
            similarity: 0.9,
            human: "old".into(),
            response: "#### 1".into(),
        }];
        let with = build(&join, "S.\n", 3, &ex);
        assert_eq!(with.len(), 4);
        assert_eq!(with[3].content, *h);
    }

    #[test]
    fn the_checker_asks_about_the_answers_last_part_alone() {
        let c = checker("I would change lanes #### left, surely");
        assert_eq!(c.len(), 1);
        assert!(
            c[0].content.contains("Its output: left, surely\n"),
            "{}",
            c[0].content
        );
        assert!(checker("no marker")[0]
            .content
            .contains("Its output: no marker\n"));
    }

    #[test]
    fn lanes_are_named_as_on_their_road() {
        assert_eq!(lane_name(0, 3), "the rightmost lane");
        assert_eq!(lane_name(1, 3), "the middle lane");
        assert_eq!(lane_name(2, 3), "the leftmost lane");
        assert_eq!(lane_name(2, 5), "lane 2");
        assert_eq!(lane_name(4, 5), "the leftmost lane");
    }
}
