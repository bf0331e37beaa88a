//! Calibration of a scoring model (`--calibration FILE`): per task, a bias added to the
//! model's five action scores before the best one is taken, fitted by `convoy calibrate`
//! on the decision logs of episodes other than the ones it is then used in.
//!
//! A small model's scores lean towards some actions whatever the scene says (SmolLM2
//! scores IDLE above a lane change in nearly every state). Contextual calibration (Zhao
//! et al., 2021) divides that lean out; here it is fitted against what the `rules`
//! backend judged in the same scenes (every model decision's log line keeps it as
//! `rules_action`): the bias that maximises the class-balanced likelihood of the rules'
//! actions under `softmax(scores + bias)`. It is one vector per task, so it can only
//! move the line between actions; where the model's scores do not tell two states
//! apart, no bias does. The decision is still the model's: its scores ordered again.
//!
//! The file names the model, the scoring mode and the scene format it was fitted
//! under, and the episodes (task, seed) of its decisions; a run with another model, mode
//! or scene format refuses it, and `convoy eval` refuses to evaluate a seed that it was
//! fitted on.

use convoy_proto::{Action, TaskKind};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The file's format key.
pub const FORMAT: &str = "convoy-calibration/1";

/// The largest bias a file may hold (log-probability units): anything larger decides
/// by the bias alone.
pub const MAX_BIAS: f32 = 20.0;

/// A calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub format: String,
    /// The model whose scores it was fitted on (a decision record's `model`).
    pub model: String,
    /// The local model's scoring mode (`score` or `names`).
    pub local_mode: String,
    /// The scene format of the prompts (`ours/2`, …).
    pub scene_format: String,
    pub tasks: Vec<TaskBias>,
}

/// One task's bias and how it was fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskBias {
    #[serde(with = "convoy_proto::msg::task_name")]
    pub task: TaskKind,
    /// Added to the scores, by action id (IDLE's is 0).
    pub bias: [f32; 5],
    pub fit: FitReport,
}

/// What a fit saw and what it changed, on the decisions it was fitted on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    /// The model's decisions with five scores and a rules action.
    pub decisions: usize,
    /// The power of the label weighting whose likelihood fit the refinement that won
    /// started from (each label's samples weigh `1 / count^power`: 0 plain
    /// likelihood, 1 class-balanced; the start from no bias counts as the chosen one's).
    pub weighting: f64,
    /// The episodes they came from, as `<episode's task>/s<seed>`.
    pub episodes: Vec<String>,
    /// How often the rules chose each action, by id.
    pub rules_actions: [usize; 5],
    /// Share of decisions where the model's best action is the rules' one, before and
    /// after the bias.
    pub agreement_before: f64,
    pub agreement_after: f64,
    /// The same, averaged over the rules' actions (each action the rules chose weighs
    /// the same, however rare).
    pub balanced_before: f64,
    pub balanced_after: f64,
    /// Stretches of lane-change labels ([`Sample::stretch`]), and those whose first
    /// lane change picked is the rules' one, before and after the bias (a file of
    /// session 24's build has none of these: 0).
    #[serde(default)]
    pub lane_change_stretches: usize,
    #[serde(default)]
    pub stretches_caught_before: usize,
    #[serde(default)]
    pub stretches_caught_after: usize,
    /// Lane changes picked where the rules keep the lane, or stretches begun the other
    /// way ([`LaneChanges::false_changes`]), before and after.
    #[serde(default)]
    pub false_lane_changes_before: usize,
    #[serde(default)]
    pub false_lane_changes_after: usize,
}

/// Why a calibration cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("calibration {path}: {why}")]
    Read { path: PathBuf, why: String },
    #[error("calibration {path}: {why}")]
    Invalid { path: PathBuf, why: String },
    #[error("calibration: {0}")]
    Fit(String),
}

impl Calibration {
    /// Reads and checks a calibration file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|e| CalibrationError::Read {
            path: path.to_owned(),
            why: e.to_string(),
        })?;
        let c: Calibration =
            serde_json::from_str(&text).map_err(|e| CalibrationError::Invalid {
                path: path.to_owned(),
                why: e.to_string(),
            })?;
        c.check().map_err(|why| CalibrationError::Invalid {
            path: path.to_owned(),
            why,
        })?;
        Ok(c)
    }

    fn check(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!(
                "format {:?}, this build reads {FORMAT:?}",
                self.format
            ));
        }
        let mut seen = Vec::new();
        for t in &self.tasks {
            if seen.contains(&t.task) {
                return Err(format!("task {} is calibrated twice", t.task.as_str()));
            }
            seen.push(t.task);
            if let Some(b) = t.bias.iter().find(|b| !b.is_finite() || b.abs() > MAX_BIAS) {
                return Err(format!(
                    "task {}: bias {b} is not a number within ±{MAX_BIAS}",
                    t.task.as_str()
                ));
            }
        }
        Ok(())
    }

    /// Whether it was fitted for this model, scoring mode and scene format.
    pub fn check_use(&self, model: &str, mode: &str, scene_format: &str) -> Result<(), String> {
        let ours = (model, mode, scene_format);
        let its = (
            self.model.as_str(),
            self.local_mode.as_str(),
            self.scene_format.as_str(),
        );
        if ours != its {
            return Err(format!(
                "it was fitted for model {}, mode {}, scene format {}; this run has {}, {}, {}: \
                 fit one for it with `convoy calibrate`",
                its.0, its.1, its.2, ours.0, ours.1, ours.2
            ));
        }
        Ok(())
    }

    /// The bias of `task`, if it is calibrated.
    pub fn bias(&self, task: TaskKind) -> Option<[f32; 5]> {
        self.tasks.iter().find(|t| t.task == task).map(|t| t.bias)
    }

    /// Whether the episode of `task` and `seed` gave any of the decisions it was
    /// fitted on.
    pub fn fitted_on(&self, task: TaskKind, seed: u64) -> bool {
        let name = episode_name(task, seed);
        self.tasks.iter().any(|t| t.fit.episodes.contains(&name))
    }
}

/// How a fit report names an episode.
pub fn episode_name(task: TaskKind, seed: u64) -> String {
    format!("{}/s{seed}", task.as_str())
}

/// `scores + bias`, and the best action of it (an exact tie goes to the lower id).
pub fn apply(scores: &[f32], bias: &[f32; 5]) -> Option<(Vec<f32>, Action)> {
    if scores.len() != 5 || scores.iter().any(|s| !s.is_finite()) {
        return None;
    }
    let calibrated: Vec<f32> = scores.iter().zip(bias).map(|(s, b)| s + b).collect();
    let best = best_of(&calibrated);
    Some((calibrated, Action::from_id(u8::try_from(best).ok()?)?))
}

fn best_of(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

/// One fitting sample: the model's raw scores and the rules' action in that scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub scores: [f32; 5],
    pub label: Action,
    /// The stretch of lane-change decisions this one belongs to, if its label is a lane
    /// change: one CAV's consecutive decisions, in one episode, that the rules answered
    /// with the same lane change (`convoy calibrate` numbers them). A CAV in such a
    /// state stays in it until it changes lane, so the stretch is one choice: the first
    /// lane change its decisions pick is the one the CAV makes.
    pub stretch: Option<u32>,
    /// Whether a LEFT (RIGHT) here keeps the lane the CAV is headed for: it is in the
    /// leftmost (rightmost) lane, or already changing into that lane. The decoder then
    /// carries it out as IDLE would (`agent::decoder`), so a fit counts it as IDLE.
    pub left_keeps_lane: bool,
    pub right_keeps_lane: bool,
    /// In the logged run, the action the shield refused here and the one carried out
    /// instead: a pick of the refused action is carried out as that one (the scene is
    /// the same, and so is the shield's judgement).
    pub vetoed: Option<(Action, Action)>,
}

impl Sample {
    /// The sample a line of `decisions.jsonl` gives: a model decision (source `model`)
    /// with five finite scores and the rules' action.
    pub fn of(d: &LoggedDecision) -> Option<Sample> {
        if d.source != "model" {
            return None;
        }
        let scores: [f32; 5] = d.scores.as_slice().try_into().ok()?;
        if scores.iter().any(|s| !s.is_finite()) {
            return None;
        }
        let (left_keeps_lane, right_keeps_lane) = d
            .scene
            .as_ref()
            .and_then(LoggedScene::lane_changes_kept)
            .unwrap_or((false, false));
        let vetoed = d
            .shield
            .as_ref()
            .zip(d.action.and_then(Action::from_id))
            .map(|(v, applied)| (v.asked, applied));
        Some(Sample {
            scores,
            label: Action::from_id(d.rules_action?)?,
            stretch: None,
            left_keeps_lane,
            right_keeps_lane,
            vetoed,
        })
    }

    /// The action `bias` makes the model pick here, as the shield and the decoder carry
    /// it out: the logged run's replacement of an action its shield refused, and IDLE
    /// for a lane change that keeps the lane the CAV is headed for.
    pub fn picked(&self, bias: &[f32; 5]) -> Option<Action> {
        let (_, a) = apply(&self.scores, bias)?;
        if let Some((asked, applied)) = self.vetoed {
            if a == asked {
                return Some(applied);
            }
        }
        Some(match a {
            Action::Left if self.left_keeps_lane => Action::Idle,
            Action::Right if self.right_keeps_lane => Action::Idle,
            a => a,
        })
    }
}

/// What a fit reads of a `decisions.jsonl` line (`coordinator::results` writes it);
/// the rest of the line is ignored.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LoggedDecision {
    /// The deciding CAV.
    #[serde(default)]
    pub vehicle: String,
    pub source: String,
    #[serde(default)]
    pub model: String,
    #[serde(default)]
    pub response: Option<String>,
    #[serde(default)]
    pub scores: Vec<f32>,
    /// The rules' action id in the same scene.
    #[serde(default)]
    pub rules_action: Option<u8>,
    #[serde(default)]
    pub scene: Option<LoggedScene>,
    /// The action id carried out.
    #[serde(default)]
    pub action: Option<u8>,
    /// The shield's veto, if it refused the action asked.
    #[serde(default)]
    pub shield: Option<LoggedVeto>,
}

/// What a fit reads of a logged veto.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct LoggedVeto {
    pub asked: Action,
}

/// The deciding CAV's task and lanes, from a logged scene.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct LoggedScene {
    pub task: TaskKind,
    #[serde(default)]
    pub lanes: Option<u8>,
    #[serde(default)]
    pub ego: Option<LoggedEgo>,
}

/// The deciding CAV's lane and the lane it is headed for.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct LoggedEgo {
    pub lane: u8,
    pub target_lane: u8,
}

impl LoggedScene {
    /// Whether LEFT and RIGHT keep the lane the CAV is headed for (see
    /// [`Sample::left_keeps_lane`]); `None` without the lanes.
    pub fn lane_changes_kept(&self) -> Option<(bool, bool)> {
        let (lanes, ego) = (self.lanes?, self.ego?);
        let left = ego.lane + 1 >= lanes || ego.lane + 1 == ego.target_lane;
        let right = ego.lane == 0 || ego.lane - 1 == ego.target_lane;
        Some((left, right))
    }
}

/// The weightings [`fit_task`] tries: each label's samples weigh `1 / count^power`, from
/// plain likelihood (0) to every label weighing the same (1, class-balanced).
pub const WEIGHTINGS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

/// How much plain agreement with the rules a calibration may give up for balanced
/// agreement: a rare label (4 decelerations among 134 decisions) must not buy its
/// recall with a third of the common one's.
pub const AGREEMENT_GIVEN_UP: f64 = 0.02;

/// The bias maximising the weighted log-likelihood of the labels under
/// `softmax(scores + bias)` (each label's samples weigh `1 / count^power`), with IDLE's
/// bias held at 0 and a small pull towards 0 (actions no label names are pushed down
/// until the pull holds them). Convex: plain gradient descent from 0 converges.
pub fn fit(samples: &[Sample], power: f64) -> Result<[f32; 5], CalibrationError> {
    if samples.is_empty() {
        return Err(CalibrationError::Fit("no decisions to fit on".into()));
    }
    let mut count = [0usize; 5];
    for s in samples {
        count[usize::from(s.label.id())] += 1;
    }
    let raw: Vec<f64> = count
        .iter()
        .map(|c| {
            if *c == 0 {
                0.0
            } else {
                (*c as f64).powf(-power)
            }
        })
        .collect();
    let total: f64 = count.iter().zip(&raw).map(|(c, w)| *c as f64 * w).sum();
    let weight: Vec<f64> = raw.iter().map(|w| w / total).collect();
    const L2: f64 = 1e-3;
    const RATE: f64 = 1.0;
    let idle = usize::from(Action::Idle.id());
    let mut b = [0f64; 5];
    for _ in 0..3000 {
        let mut grad = [0f64; 5];
        for s in samples {
            let z: Vec<f64> = s
                .scores
                .iter()
                .zip(&b)
                .map(|(x, b)| f64::from(*x) + b)
                .collect();
            let max = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = z.iter().map(|v| (v - max).exp()).collect();
            let sum: f64 = e.iter().sum();
            let y = usize::from(s.label.id());
            let w = weight[y];
            for a in 0..5 {
                let p = e[a] / sum;
                grad[a] += w * (p - if a == y { 1.0 } else { 0.0 });
            }
        }
        for a in 0..5 {
            if a == idle {
                continue;
            }
            b[a] = (b[a] - RATE * (grad[a] + L2 * b[a]))
                .clamp(-f64::from(MAX_BIAS), f64::from(MAX_BIAS));
        }
    }
    Ok(b.map(|v| v as f32))
}

/// Share of samples whose best action (after `bias`, as the decoder carries it out:
/// [`Sample::picked`]) is the label, plain and balanced over the labels.
pub fn agreement(samples: &[Sample], bias: &[f32; 5]) -> (f64, f64) {
    let mut right = [0usize; 5];
    let mut all = [0usize; 5];
    for s in samples {
        let y = usize::from(s.label.id());
        all[y] += 1;
        if s.picked(bias) == Some(s.label) {
            right[y] += 1;
        }
    }
    let n: usize = all.iter().sum();
    let plain = if n == 0 {
        0.0
    } else {
        right.iter().sum::<usize>() as f64 / n as f64
    };
    let present: Vec<f64> = (0..5)
        .filter(|a| all[*a] > 0)
        .map(|a| right[a] as f64 / all[a] as f64)
        .collect();
    let balanced = if present.is_empty() {
        0.0
    } else {
        present.iter().sum::<f64>() / present.len() as f64
    };
    (plain, balanced)
}

/// What a CAV left in the wrong lane costs in [`choice_agreement`], in wrong
/// decisions: a lane change where the rules keep the lane (the way back is another
/// choice the model must get right), or a stretch in which the rules' lane change is
/// never picked. A lane change picked late costs nothing but time; a wrong speed
/// action costs 1.
pub const LANE_ERROR_COST: f64 = 3.0;

fn is_lane_change(a: Action) -> bool {
    matches!(a, Action::Left | Action::Right)
}

/// Lane changes under a bias, on the samples fitted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LaneChanges {
    /// Stretches of lane-change labels (see [`Sample::stretch`]).
    pub stretches: usize,
    /// Stretches whose first lane change picked is the rules' one.
    pub caught: usize,
    /// Lane changes picked where the rules keep the lane, or stretches whose first lane
    /// change picked is the other way.
    pub false_changes: usize,
}

/// Agreement with the rules counted by choice, plain and balanced over the labels (a
/// choice scores 1 − its cost), and the lane changes it counts. Picks are as the
/// decoder carries them out ([`Sample::picked`]). A choice is a decision whose label is
/// not a lane change (right: the label picked; a lane change picked costs
/// [`LANE_ERROR_COST`]; any other action 1), or a stretch of lane-change labels
/// (right: its first lane change picked is the label, late or not; the other way, or
/// none picked, costs [`LANE_ERROR_COST`]). A lane-change label without a stretch is a
/// stretch of its own.
pub fn choice_agreement(samples: &[Sample], bias: &[f32; 5]) -> (f64, f64, LaneChanges) {
    let mut units = [0usize; 5];
    let mut loss = [0f64; 5];
    let mut changes = LaneChanges::default();
    // A stretch's label and its first lane change picked (None while none).
    let mut stretches: std::collections::BTreeMap<u32, (Action, Option<Action>)> =
        std::collections::BTreeMap::new();
    let mut lone = Vec::new();
    for s in samples {
        let picked = s.picked(bias);
        if is_lane_change(s.label) {
            let change = picked.filter(|a| is_lane_change(*a));
            match s.stretch {
                Some(id) => {
                    let e = stretches.entry(id).or_insert((s.label, None));
                    if e.1.is_none() {
                        e.1 = change;
                    }
                }
                None => lone.push((s.label, change)),
            }
            continue;
        }
        let y = usize::from(s.label.id());
        units[y] += 1;
        if picked == Some(s.label) {
            continue;
        }
        if picked.is_some_and(is_lane_change) {
            changes.false_changes += 1;
            loss[y] += LANE_ERROR_COST;
        } else {
            loss[y] += 1.0;
        }
    }
    for (label, first) in stretches.into_values().chain(lone) {
        let y = usize::from(label.id());
        units[y] += 1;
        changes.stretches += 1;
        match first {
            Some(a) if a == label => changes.caught += 1,
            Some(_) => {
                changes.false_changes += 1;
                loss[y] += LANE_ERROR_COST;
            }
            None => loss[y] += LANE_ERROR_COST,
        }
    }
    let n: usize = units.iter().sum();
    let plain = if n == 0 {
        0.0
    } else {
        1.0 - loss.iter().sum::<f64>() / n as f64
    };
    let present: Vec<f64> = (0..5)
        .filter(|a| units[*a] > 0)
        .map(|a| 1.0 - loss[a] / units[a] as f64)
        .collect();
    let balanced = if present.is_empty() {
        0.0
    } else {
        present.iter().sum::<f64>() / present.len() as f64
    };
    (plain, balanced, changes)
}

/// What a refinement maximises: the mean of plain and balanced agreement by choice
/// ([`choice_agreement`]: a late lane change is right, a false or a missed one costs
/// three), while
/// the plain one stays within [`AGREEMENT_GIVEN_UP`] of the uncalibrated model's.
fn objective(samples: &[Sample], bias: &[f32; 5], before: f64) -> f64 {
    let (plain, balanced, _) = choice_agreement(samples, bias);
    if plain + AGREEMENT_GIVEN_UP < before {
        plain - 10.0
    } else {
        (plain + balanced) / 2.0
    }
}

/// Coordinate ascent on [`objective`] from `bias`: for each action but IDLE in turn, the
/// objective is a step function of its bias, changing only where that action's
/// calibrated score ties the best other one in some sample; the bias moves to the
/// middle of the widest interval of the best value (the largest margin on both
/// sides), until a round changes nothing. The likelihood fit it starts from can be
/// pulled off by states whose label no bias can reach (a joiner whose scores rank
/// LEFT lowest exactly where the rules turn left): counting agreements is not.
fn refine(samples: &[Sample], mut bias: [f32; 5], before: f64) -> [f32; 5] {
    let idle = usize::from(Action::Idle.id());
    let limit = f64::from(MAX_BIAS);
    let mut best = objective(samples, &bias, before);
    for _ in 0..10 {
        let mut moved = false;
        for a in (0..5).filter(|a| *a != idle) {
            // Where action a's calibrated score ties the best of the others.
            let mut ties: Vec<f64> = samples
                .iter()
                .map(|s| {
                    let others = (0..5)
                        .filter(|j| *j != a)
                        .map(|j| f64::from(s.scores[j]) + f64::from(bias[j]))
                        .fold(f64::NEG_INFINITY, f64::max);
                    (others - f64::from(s.scores[a])).clamp(-limit, limit)
                })
                .collect();
            ties.sort_by(f64::total_cmp);
            ties.dedup_by(|x, y| (*x - *y).abs() < 1e-6);
            // The intervals between ties, the outer ones 1 wide, as (low, high).
            let mut intervals = Vec::with_capacity(ties.len() + 1);
            if let (Some(first), Some(last)) = (ties.first(), ties.last()) {
                intervals.push(((first - 2.0).max(-limit), *first));
                intervals.extend(ties.windows(2).map(|w| (w[0], w[1])));
                intervals.push((*last, (last + 2.0).min(limit)));
            }
            let mut chosen: Option<(f64, f64, f64)> = None; // (objective, width, middle)
            for (low, high) in intervals {
                if high - low < 1e-6 {
                    continue;
                }
                let middle = (low + high) / 2.0;
                let mut trial = bias;
                trial[a] = middle as f32;
                let value = objective(samples, &trial, before);
                let better = chosen.as_ref().is_none_or(|(v, w, _)| {
                    value > v + 1e-9 || ((value - v).abs() <= 1e-9 && high - low > *w)
                });
                if better {
                    chosen = Some((value, high - low, middle));
                }
            }
            if let Some((value, _, middle)) = chosen {
                if value > best + 1e-9 {
                    best = value;
                    bias[a] = middle as f32;
                    moved = true;
                }
            }
        }
        if !moved {
            break;
        }
    }
    bias
}

/// Fits one task's bias on `samples` and reports it: of the [`WEIGHTINGS`], the
/// likelihood fit with the best balanced agreement among those whose plain agreement
/// is within [`AGREEMENT_GIVEN_UP`] of the uncalibrated model's (the lower power on a
/// tie; plain likelihood when none is), then [`refine`]d on the agreement by choice.
pub fn fit_task(
    task: TaskKind,
    samples: &[Sample],
    episodes: Vec<String>,
) -> Result<TaskBias, CalibrationError> {
    let zero = [0f32; 5];
    let (agreement_before, balanced_before) = agreement(samples, &zero);
    let (choice_before, _, changes_before) = choice_agreement(samples, &zero);
    let mut best: Option<(f64, [f32; 5], f64, f64)> = None;
    let mut fits = Vec::new();
    for power in WEIGHTINGS {
        let bias = fit(samples, power)?;
        let (plain, balanced) = agreement(samples, &bias);
        let allowed = plain + AGREEMENT_GIVEN_UP >= agreement_before || power == 0.0;
        let better = best.as_ref().is_none_or(|b| balanced > b.3 + 1e-9);
        if allowed && better {
            best = Some((power, bias, plain, balanced));
        }
        fits.push((power, bias));
    }
    let (weighting, chosen, _, _) =
        best.ok_or_else(|| CalibrationError::Fit("no weighting fitted".into()))?;
    // Coordinate ascent finds a local best: it starts from the chosen fit, from no
    // bias, and from every other weighting's fit, and the best end wins (the earlier
    // start on a tie).
    let mut starts = vec![(weighting, chosen), (weighting, zero)];
    starts.extend(fits.into_iter().filter(|(p, _)| *p != weighting));
    let mut end: Option<(f64, f64, [f32; 5])> = None;
    for (power, start) in starts {
        let bias = refine(samples, start, choice_before);
        let value = objective(samples, &bias, choice_before);
        if end.as_ref().is_none_or(|(v, _, _)| value > v + 1e-9) {
            end = Some((value, power, bias));
        }
    }
    let (_, weighting, bias) = end.ok_or_else(|| CalibrationError::Fit("nothing fitted".into()))?;
    let (agreement_after, balanced_after) = agreement(samples, &bias);
    let (_, _, changes_after) = choice_agreement(samples, &bias);
    let mut rules_actions = [0usize; 5];
    for s in samples {
        rules_actions[usize::from(s.label.id())] += 1;
    }
    Ok(TaskBias {
        task,
        bias,
        fit: FitReport {
            decisions: samples.len(),
            weighting,
            episodes,
            rules_actions,
            agreement_before,
            agreement_after,
            balanced_before,
            balanced_after,
            lane_change_stretches: changes_before.stretches,
            stretches_caught_before: changes_before.caught,
            stretches_caught_after: changes_after.caught,
            false_lane_changes_before: changes_before.false_changes,
            false_lane_changes_after: changes_after.false_changes,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(scores: [f32; 5], label: Action) -> Sample {
        Sample {
            scores,
            label,
            stretch: None,
            left_keeps_lane: false,
            right_keeps_lane: false,
            vetoed: None,
        }
    }

    /// A model that always leans to IDLE by 0.5, but scores RIGHT 0.3 higher where the
    /// rules turn right: uncalibrated it never turns, calibrated it turns where it should.
    #[test]
    fn a_bias_towards_idle_is_fitted_out_where_the_scores_separate_the_states() {
        let mut samples = Vec::new();
        for i in 0..40 {
            let jitter = (i % 5) as f32 * 0.01;
            samples.push(sample(
                [-3.0, -0.5, -1.0 + jitter, -3.0, -3.0],
                Action::Idle,
            ));
        }
        for i in 0..5 {
            let jitter = (i % 5) as f32 * 0.01;
            samples.push(sample(
                [-3.0, -0.5, -0.7 + jitter, -3.0, -3.0],
                Action::Right,
            ));
        }
        let (plain, balanced) = agreement(&samples, &[0.0; 5]);
        assert!((balanced - 0.5).abs() < 1e-9, "{balanced}");
        assert!(plain < 0.9);
        let bias = fit(&samples, 1.0).unwrap();
        assert_eq!(bias[1], 0.0);
        assert!(bias[2] > 0.2 && bias[2] < 0.5, "{bias:?}");
        let (plain, balanced) = agreement(&samples, &bias);
        assert_eq!((plain, balanced), (1.0, 1.0), "{bias:?}");
        let (_, a) = apply(&[-3.0, -0.5, -0.7, -3.0, -3.0], &bias).unwrap();
        assert_eq!(a, Action::Right);
        let (_, a) = apply(&[-3.0, -0.5, -1.0, -3.0, -3.0], &bias).unwrap();
        assert_eq!(a, Action::Idle);
    }

    /// Four rare labels the scores cannot tell apart from 130 common ones: the balanced
    /// fit would decelerate in a third of the states; the fit chosen gives up no more
    /// than AGREEMENT_GIVEN_UP of the plain agreement.
    #[test]
    fn a_rare_label_does_not_buy_its_recall_with_the_common_ones() {
        let mut samples = Vec::new();
        for i in 0..134 {
            let jitter = (i % 7) as f32 * 0.05;
            let label = if i % 33 == 0 {
                Action::Decelerate
            } else {
                Action::Idle
            };
            samples.push(sample([-5.0, -0.3, -2.0, -3.0, -5.0 + jitter], label));
        }
        let balanced = fit(&samples, 1.0).unwrap();
        let (plain, _) = agreement(&samples, &balanced);
        assert!(plain < 0.9, "{plain} {balanced:?}");
        let t = fit_task(TaskKind::Avoid, &samples, vec!["join/s11".into()]).unwrap();
        assert!(
            t.fit.agreement_after + AGREEMENT_GIVEN_UP >= t.fit.agreement_before,
            "{:?}",
            t.fit
        );
        assert!(t.fit.weighting < 1.0, "{:?}", t.fit);
    }

    /// The joiner of session 24's fits: RIGHT states (the lane towards the goal free),
    /// IDLE states (in the goal lane) and LEFT states (one lane too far) whose LEFT
    /// score is the lowest of all. The likelihood fit lifts LEFT until the joiner turns
    /// left from the goal lane; the refined bias puts RIGHT's line between the RIGHT
    /// and IDLE states and leaves the unreachable LEFT states wrong.
    #[test]
    fn states_no_bias_can_reach_do_not_pull_the_others_off() {
        let mut samples = Vec::new();
        for i in 0..50 {
            let j = (i % 5) as f32 * 0.02;
            samples.push(sample([-3.8 + j, 0.0, -0.5 + j, -1.8, -3.5], Action::Right));
        }
        for i in 0..10 {
            let j = (i % 5) as f32 * 0.02;
            samples.push(sample([-4.8 + j, 0.0, -1.35 + j, -2.9, -4.8], Action::Idle));
        }
        for i in 0..8 {
            let j = (i % 5) as f32 * 0.02;
            samples.push(sample([-5.6 + j, 0.0, -1.85 + j, -3.9, -6.0], Action::Left));
        }
        let t = fit_task(TaskKind::Join, &samples, Vec::new()).unwrap();
        let b = t.bias;
        let pick = |s: [f32; 5]| apply(&s, &b).unwrap().1;
        assert_eq!(pick([-3.8, 0.0, -0.5, -1.8, -3.5]), Action::Right, "{b:?}");
        assert_eq!(pick([-4.8, 0.0, -1.35, -2.9, -4.8]), Action::Idle, "{b:?}");
        assert!(b[2] > 0.6 && b[2] < 1.3, "{b:?}");
        assert!(
            (t.fit.agreement_after - 60.0 / 68.0).abs() < 1e-9,
            "{:?}",
            t.fit
        );
    }

    /// Session 24's escort: in a few states where the rules keep the lane the model
    /// leans left (margin 0.5), and in each state where the rules turn left it scores
    /// LEFT further below IDLE (0.6-0.9) at every decision but one (0.3). Agreement by
    /// decision lifts LEFT above 0.9: every LEFT decision right, three false lane
    /// changes. By choice each stretch is caught at its one decision and none is false.
    #[test]
    fn a_false_lane_change_weighs_more_than_a_late_one() {
        let mut samples = Vec::new();
        for i in 0..97 {
            let margin = 1.0 + (i % 10) as f32 * 0.1;
            samples.push(sample([-margin, 0.0, -3.0, -3.0, -3.0], Action::Idle));
        }
        for _ in 0..3 {
            samples.push(sample([-0.5, 0.0, -3.0, -3.0, -3.0], Action::Idle));
        }
        for stretch in 0..3 {
            for i in 0..10 {
                let margin = if i == 7 {
                    0.3
                } else {
                    0.6 + (i % 4) as f32 * 0.1
                };
                samples.push(Sample {
                    stretch: Some(stretch),
                    ..sample([-margin, 0.0, -3.0, -3.0, -3.0], Action::Left)
                });
            }
        }
        let lifted = [0.95, 0.0, 0.0, 0.0, 0.0];
        let low = [0.4, 0.0, 0.0, 0.0, 0.0];
        let by_decision = |b| {
            let (p, q) = agreement(&samples, b);
            p + q
        };
        assert!(by_decision(&lifted) > by_decision(&low) + 0.5);
        let (_, _, c) = choice_agreement(&samples, &lifted);
        assert_eq!((c.stretches, c.caught, c.false_changes), (3, 3, 3));

        let t = fit_task(TaskKind::Escort, &samples, Vec::new()).unwrap();
        assert!(t.bias[0] > 0.3 && t.bias[0] < 0.5, "{:?}", t.bias);
        let f = &t.fit;
        assert_eq!(f.lane_change_stretches, 3, "{f:?}");
        assert_eq!(
            (f.stretches_caught_before, f.stretches_caught_after),
            (0, 3)
        );
        assert_eq!(
            (f.false_lane_changes_before, f.false_lane_changes_after),
            (0, 0)
        );

        // Without stretches every LEFT decision is a choice of its own, and the one
        // decision in ten no longer catches them.
        let lone: Vec<Sample> = samples
            .iter()
            .map(|s| Sample {
                stretch: None,
                ..*s
            })
            .collect();
        let (_, _, c) = choice_agreement(&lone, &low);
        assert_eq!((c.stretches, c.caught, c.false_changes), (30, 3, 0));
    }

    /// A LEFT in the leftmost lane, or while already changing into the lane on the
    /// left, is carried out as IDLE: it is no false lane change, and where the rules keep
    /// the lane it is right.
    #[test]
    fn a_lane_change_that_keeps_the_lane_counts_as_idle() {
        let kept = |lanes, lane, target_lane| {
            LoggedScene {
                task: TaskKind::Escort,
                lanes: Some(lanes),
                ego: Some(LoggedEgo { lane, target_lane }),
            }
            .lane_changes_kept()
        };
        assert_eq!(kept(3, 2, 2), Some((true, false)));
        assert_eq!(kept(3, 0, 1), Some((true, true)));
        assert_eq!(kept(3, 1, 1), Some((false, false)));
        assert_eq!(kept(3, 1, 0), Some((false, true)));
        assert_eq!(
            LoggedScene {
                task: TaskKind::Escort,
                lanes: None,
                ego: None
            }
            .lane_changes_kept(),
            None
        );
        let leaning_left = [-0.2, -0.5, -3.0, -3.0, -3.0];
        let leftmost = Sample {
            left_keeps_lane: true,
            ..sample(leaning_left, Action::Idle)
        };
        let middle = sample(leaning_left, Action::Idle);
        assert_eq!(leftmost.picked(&[0.0; 5]), Some(Action::Idle));
        assert_eq!(middle.picked(&[0.0; 5]), Some(Action::Left));
        let (plain, _, c) = choice_agreement(&[leftmost, middle], &[0.0; 5]);
        assert_eq!(c.false_changes, 1);
        assert!(
            (plain - (1.0 - LANE_ERROR_COST / 2.0)).abs() < 1e-9,
            "{plain}"
        );
        assert_eq!(agreement(&[leftmost, middle], &[0.0; 5]).0, 0.5);
        // Where the shield refused LEFT, a LEFT is what it put instead.
        let refused = Sample {
            vetoed: Some((Action::Left, Action::Decelerate)),
            ..middle
        };
        assert_eq!(refused.picked(&[0.0; 5]), Some(Action::Decelerate));
        assert_eq!(
            refused.picked(&[-1.0, 0.0, 0.0, 0.0, 0.0]),
            Some(Action::Idle)
        );
    }

    /// The calibration the project ships (`calibrations/`, fitted by the README's
    /// commands on seeds 11-15) is one this build uses as it is: the default local
    /// backend's model, score mode and scene format, every task calibrated, and fitted
    /// on none of seeds 1-10, which the README evaluates. A change of the model or the
    /// scene text fails here until the file is fitted again.
    #[test]
    fn the_shipped_calibration_is_this_builds() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../calibrations/smollm2-135m-score-ours2.json");
        let c = Calibration::load(&path).unwrap();
        c.check_use(
            crate::model::MODEL_NAME,
            crate::LocalMode::Score.as_str(),
            crate::Profile::Default
                .switches_with(&[])
                .scene_format()
                .as_str(),
        )
        .unwrap();
        for task in TaskKind::TASKS {
            assert!(
                c.bias(task).is_some(),
                "{} is not calibrated",
                task.as_str()
            );
            for seed in 1..=10 {
                assert!(
                    !c.fitted_on(task, seed),
                    "fitted on {}/s{seed}",
                    task.as_str()
                );
            }
        }
    }

    #[test]
    fn a_file_of_another_format_or_a_wild_bias_is_refused() {
        let dir = std::env::temp_dir().join(format!("convoy-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = Calibration {
            format: FORMAT.into(),
            model: "m".into(),
            local_mode: "score".into(),
            scene_format: "ours/2".into(),
            tasks: vec![TaskBias {
                task: TaskKind::Join,
                bias: [0.0, 0.0, 0.4, -1.0, -1.0],
                fit: FitReport {
                    decisions: 3,
                    weighting: 0.5,
                    episodes: vec!["join/s11".into(), "join/s12".into()],
                    rules_actions: [0, 2, 1, 0, 0],
                    agreement_before: 0.5,
                    agreement_after: 1.0,
                    balanced_before: 0.5,
                    balanced_after: 1.0,
                    lane_change_stretches: 1,
                    stretches_caught_before: 0,
                    stretches_caught_after: 1,
                    false_lane_changes_before: 0,
                    false_lane_changes_after: 0,
                },
            }],
        };
        let path = dir.join("c.json");
        std::fs::write(&path, serde_json::to_string(&good).unwrap()).unwrap();
        let back = Calibration::load(&path).unwrap();
        assert_eq!(back, good);
        assert_eq!(back.bias(TaskKind::Join).unwrap()[2], 0.4);
        assert!(back.bias(TaskKind::Avoid).is_none());
        assert!(back.fitted_on(TaskKind::Join, 11));
        assert!(!back.fitted_on(TaskKind::Join, 1));
        assert!(!back.fitted_on(TaskKind::Leave, 11));
        assert!(back.check_use("m", "score", "ours/2").is_ok());
        let e = back.check_use("m", "names", "ours/2").unwrap_err();
        assert!(e.contains("convoy calibrate"), "{e}");

        let mut wild = good.clone();
        wild.tasks[0].bias[3] = 50.0;
        std::fs::write(&path, serde_json::to_string(&wild).unwrap()).unwrap();
        let e = Calibration::load(&path).unwrap_err().to_string();
        assert!(e.contains("bias 50"), "{e}");

        let mut old = good.clone();
        old.format = "convoy-calibration/0".into();
        std::fs::write(&path, serde_json::to_string(&old).unwrap()).unwrap();
        let e = Calibration::load(&path).unwrap_err().to_string();
        assert!(e.contains("format"), "{e}");

        std::fs::write(&path, "{\"format\": 3").unwrap();
        assert!(Calibration::load(&path).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn only_model_decisions_with_five_scores_and_a_rules_action_are_samples() {
        let r: LoggedDecision = serde_json::from_str(SAMPLE_LINE).unwrap();
        assert_eq!(r.scene.unwrap().task, TaskKind::Join);
        let s = Sample::of(&r).unwrap();
        assert_eq!(s.label, Action::Right);
        // In lane 2 of 3: a LEFT keeps the lane, a RIGHT changes it.
        assert_eq!((s.left_keeps_lane, s.right_keeps_lane), (true, false));
        assert_eq!(s.vetoed, Some((Action::Right, Action::Idle)));
        let mut skipped = r.clone();
        skipped.source = "skipped".into();
        assert!(Sample::of(&skipped).is_none());
        let mut unlabelled = r.clone();
        unlabelled.rules_action = None;
        assert!(Sample::of(&unlabelled).is_none());
        let mut wild = r.clone();
        wild.rules_action = Some(7);
        assert!(Sample::of(&wild).is_none());
        let mut short = r;
        short.scores.pop();
        assert!(Sample::of(&short).is_none());
    }

    const SAMPLE_LINE: &str = r#"{"step":0,"vehicle":"veh3","backend":"local",
        "action":1,"action_name":"IDLE","latency_ms":1.0,"model":"m","raw_action":1,
        "source":"model","response":null,"scores":[-3.0,-0.5,-1.0,-3.0,-3.0],
        "scene":{"task":"Join","lanes":3,"ego":{"id":"veh3","lane":2,"target_lane":2,
        "x":50.0}},"rules_action":2,"shield":{"asked":"Right","reason":"unsafe"}}"#;
}
