//! The table of an evaluation: one row per task, density and channel, as `eval.json`
//! holds it and `eval.md` writes it.

use super::{EpisodeResult, EvalReport, Row};
use crate::grid::ChannelVariant;
use crate::results::round;
use convoy_proto::TaskKind;

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = xs.fold((0.0, 0u32), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / f64::from(n))
}

/// The rows of the table: one per task, density and channel, in the order given.
pub fn rows(
    tasks: &[TaskKind],
    densities: &[u32],
    channels: &[ChannelVariant],
    results: &[EpisodeResult],
) -> Vec<Row> {
    let mut out = Vec::new();
    for t in tasks {
        for &n in densities {
            for ch in channels {
                let mine: Vec<&EpisodeResult> = results
                    .iter()
                    .filter(|r| {
                        r.task == t.as_str() && r.env_vehicles == n && r.channel == ch.label
                    })
                    .collect();
                let count = |o: &str| mine.iter().filter(|r| r.outcome == o).count() as u32;
                let episodes = mine.len() as u32;
                let successes = count("success");
                let completions: Vec<u64> = mine
                    .iter()
                    .filter(|r| r.outcome == "success")
                    .filter_map(|r| r.completion_step)
                    .collect();
                out.push(Row {
                    task: t.as_str().to_owned(),
                    env_vehicles: n,
                    channel: (!ch.label.is_empty()).then(|| ch.clone()),
                    episodes,
                    success_rate: if episodes == 0 {
                        0.0
                    } else {
                        round(f64::from(successes) / f64::from(episodes), 4)
                    },
                    successes,
                    collisions: count("collision"),
                    timeouts: count("timeout"),
                    crashed: count("crashed"),
                    mean_speed_mps: mean(mine.iter().filter_map(|r| r.mean_speed_mps))
                        .map(|x| round(x, 3)),
                    mean_reference_average_speed_mps: mean(
                        mine.iter().filter_map(|r| r.reference_average_speed_mps),
                    )
                    .map(|x| round(x, 3)),
                    mean_position_error_m: mean(
                        mine.iter().filter_map(|r| r.mean_position_error_m),
                    )
                    .map(|x| round(x, 3)),
                    mean_completion_steps: mean(completions.iter().map(|&c| c as f64))
                        .map(|x| round(x, 1)),
                    max_completion_steps: completions.iter().copied().max(),
                    fallbacks: mine.iter().map(|r| r.fallbacks).sum(),
                    shield_vetoes: mine.iter().map(|r| r.shield_vetoes).sum(),
                    lane_changes: mine
                        .iter()
                        .flat_map(|r| r.lane_change_actions.values())
                        .sum(),
                    model_lane_changes: mine
                        .iter()
                        .filter_map(|r| r.lane_change_actions.get("model"))
                        .sum(),
                    missed_commands: mine.iter().map(|r| r.missed_commands).sum(),
                });
            }
        }
    }
    out
}

/// `eval.md`: the table, then the crashed episodes.
pub fn markdown(r: &EvalReport) -> String {
    let opt = |x: Option<f64>, d: usize| x.map_or("–".to_owned(), |x| format!("{x:.d$}"));
    let seeds = match (r.seeds.first(), r.seeds.last()) {
        (Some(a), Some(b)) if Some(r.seeds.len() as u64) == (b - a).checked_add(1) => {
            format!("{a}-{b}")
        }
        _ => format!("{} seeds", r.seeds.len()),
    };
    let grid = r.rows.iter().any(|row| row.channel.is_some());
    let (channel_head, channel_rule) = if grid {
        (" channel |", "---|")
    } else {
        ("", "")
    };
    let mut s = format!(
        "# convoy eval: {}, seeds {seeds}\n\nEvery episode: `convoy run {}`.\n\n| task | env. vehicles |{channel_head} episodes | success | collisions | timeouts | crashed | mean speed (m/s) | their average speed (m/s) | mean position error (m) | mean completion steps | max completion steps | fallbacks | shield vetoes | lane changes (model / all) | missed commands |\n|---|---:|{channel_rule}---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        r.backend,
        r.run_args.join(" ")
    );
    for row in &r.rows {
        let channel = match (&row.channel, grid) {
            (Some(c), _) => format!(" {} |", c.describe()),
            (None, true) => " – |".to_owned(),
            (None, false) => String::new(),
        };
        s.push_str(&format!(
            "| {} | {} |{channel} {} | {:.1} % | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} |\n",
            row.task,
            row.env_vehicles,
            row.episodes,
            row.success_rate * 100.0,
            row.collisions,
            row.timeouts,
            row.crashed,
            opt(row.mean_speed_mps, 2),
            opt(row.mean_reference_average_speed_mps, 2),
            opt(row.mean_position_error_m, 3),
            opt(row.mean_completion_steps, 1),
            row.max_completion_steps
                .map_or("–".to_owned(), |m| m.to_string()),
            row.fallbacks,
            row.shield_vetoes,
            row.model_lane_changes,
            row.lane_changes,
            row.missed_commands
        ));
    }
    if !r.crashed.is_empty() {
        s.push_str("\n## Crashed episodes\n\n");
        for c in &r.crashed {
            let channel = if c.channel.is_empty() {
                String::new()
            } else {
                format!(", channel {}", c.channel)
            };
            s.push_str(&format!(
                "- {} at {} env. vehicles{channel}, seed {}: {}\n",
                c.task,
                c.env_vehicles,
                c.seed,
                c.detail.as_deref().unwrap_or("no detail")
            ));
        }
    }
    if !r.complete {
        s.push_str("\n**Incomplete**: interrupted before every episode ran; run the same command again to finish.\n");
    }
    if r.merged_parts > 0 {
        s.push_str(&format!(
            "\nWall time {:.0} s: the {} parts' wall times, summed.\n",
            r.wall_time_s, r.merged_parts
        ));
    } else {
        s.push_str(&format!("\nWall time {:.0} s.\n", r.wall_time_s));
    }
    s
}
