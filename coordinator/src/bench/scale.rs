//! `convoy bench scale`: how a run's cost grows with the number of CAVs. For each N, an
//! avoid episode of N/8 convoys of 8 (one convoy of N below 8) on a road and in traffic
//! grown with them, `rules`, beacons every 4 steps (10 Hz) by default, one process per
//! CAV, the router topology. Per N: steps per second, the step time's p50 and p99,
//! messages per CAV and step (every sample the agents' subscriber callbacks received),
//! CPU per step (every process of the run), resident memory per agent and in all; then
//! a least-squares line of the step time against N, with its residuals, and the plot
//! `scale.png`/`.svg`.

use crate::episode::{run_episode, EpisodeOptions, FleetMode, Topology};
use crate::plots::{Figure, Line};
use anyhow::{Context, Result};
use convoy_node::stats::round;
use convoy_node::Shutdown;
use convoy_scenario::Scenario;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// One N's figures.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleRun {
    pub cavs: u32,
    pub convoys: u32,
    pub beacon_every: u32,
    pub verdict: String,
    pub steps: u64,
    pub steps_per_s: f64,
    pub step_ms_p50: f64,
    pub step_ms_p99: f64,
    pub messages_per_cav_step: f64,
    pub cpu_ms_per_step: f64,
    pub rss_mb_per_agent: f64,
    pub rss_mb_total: f64,
}

/// A least-squares line `y = slope · N + intercept`.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    pub slope: f64,
    pub intercept: f64,
    pub r2: f64,
    /// y − fit, per N in the order of `runs` (those that stepped).
    pub residuals: Vec<f64>,
}

/// What `convoy bench scale --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleBench {
    pub security: String,
    pub topology: String,
    pub runs: Vec<ScaleRun>,
    /// `step_ms_p50` against N, and `messages_per_cav_step` against N.
    pub fit: ScaleFit,
    pub plots: Vec<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScaleFit {
    pub step_ms: Fit,
    pub messages_per_cav_step: Fit,
}

/// The least-squares line through `(x, y)`.
pub fn fit(points: &[(f64, f64)]) -> Fit {
    let n = points.len() as f64;
    let (sx, sy) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    let (mx, my) = (sx / n.max(1.0), sy / n.max(1.0));
    let sxx: f64 = points.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    let intercept = my - slope * mx;
    let residuals: Vec<f64> = points
        .iter()
        .map(|(x, y)| y - (slope * x + intercept))
        .collect();
    let ss_res: f64 = residuals.iter().map(|r| r * r).sum();
    let ss_tot: f64 = points.iter().map(|(_, y)| (y - my).powi(2)).sum();
    Fit {
        slope: round(slope, 5),
        intercept: round(intercept, 4),
        r2: if ss_tot > 0.0 {
            round(1.0 - ss_res / ss_tot, 5)
        } else {
            1.0
        },
        residuals: residuals.into_iter().map(|r| round(r, 4)).collect(),
    }
}

/// The scenario of `cavs` CAVs: convoys of 8 (one of `cavs` below 8).
pub fn scenario(cavs: u32, beacon_every: u32, max_steps: Option<u64>) -> Result<Scenario> {
    let mut sc = Scenario::default();
    let per = cavs.clamp(1, 8);
    anyhow::ensure!(
        cavs.is_multiple_of(per),
        "--cavs {cavs}: use multiples of 8 (convoys of 8), or fewer than 8"
    );
    sc.convoy.cavs = per;
    sc.convoy.convoys = cavs / per;
    sc.run.beacon_every = beacon_every;
    sc.run.seed = 1;
    if let Some(m) = max_steps {
        sc.run.max_steps = m;
    }
    sc.fit_road();
    sc.validate()?;
    Ok(sc)
}

/// Resident memory of the run's processes, sampled while it runs: (per agent, all), MB.
#[derive(Debug, Default, Clone, Copy)]
struct Rss {
    per_agent: f64,
    total: f64,
}

/// Samples `/proc` every second until `stop`: the largest total seen.
fn sample_rss(run: String, stop: Arc<AtomicBool>, out: Arc<Mutex<Rss>>) {
    while !stop.load(Ordering::Relaxed) {
        let mut agents = Vec::new();
        let mut total = 0.0;
        if let Ok(entries) = std::fs::read_dir("/proc") {
            for e in entries.flatten() {
                let pid = e.file_name();
                let Some(pid) = pid
                    .to_str()
                    .filter(|p| p.bytes().all(|b| b.is_ascii_digit()))
                else {
                    continue;
                };
                let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
                    continue;
                };
                let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
                if !cmd.contains(&run) {
                    continue;
                }
                let rss = std::fs::read_to_string(format!("/proc/{pid}/status"))
                    .ok()
                    .and_then(|s| {
                        s.lines()
                            .find(|l| l.starts_with("VmRSS:"))
                            .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
                    })
                    .unwrap_or(0.0)
                    / 1024.0;
                total += rss;
                if cmd.contains("convoy-agent") {
                    agents.push(rss);
                }
            }
        }
        if let Ok(mut r) = out.lock() {
            if total > r.total {
                r.total = total;
                r.per_agent = if agents.is_empty() {
                    0.0
                } else {
                    agents.iter().sum::<f64>() / agents.len() as f64
                };
            }
        }
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// CPU time of this process and of its waited-for descendants, ms.
fn cpu_ms() -> f64 {
    use nix::sys::resource::{getrusage, UsageWho};
    let ms = |u: nix::sys::resource::Usage| {
        let t = |tv: nix::sys::time::TimeVal| {
            tv.tv_sec() as f64 * 1000.0 + tv.tv_usec() as f64 / 1000.0
        };
        t(u.user_time()) + t(u.system_time())
    };
    [UsageWho::RUSAGE_SELF, UsageWho::RUSAGE_CHILDREN]
        .into_iter()
        .filter_map(|w| getrusage(w).ok())
        .map(ms)
        .sum()
}

/// How the benchmark's processes reach each other.
#[derive(Debug, Clone, Copy)]
pub struct Network {
    pub topology: Topology,
    /// Mutual TLS and access control (the default), else plain TCP (`--insecure`).
    pub secure: bool,
}

/// Runs the benchmark.
pub fn scale_bench(
    cavs: &[u32],
    beacon_every: u32,
    max_steps: Option<u64>,
    Network { topology, secure }: Network,
    out: &Path,
    sumo: Option<PathBuf>,
    shutdown: &Shutdown,
) -> Result<ScaleBench> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut runs = Vec::new();
    for &n in cavs {
        if shutdown.is_triggered() {
            anyhow::bail!("interrupted");
        }
        let sc = scenario(n, beacon_every, max_steps)?;
        let convoys = sc.convoy.convoys;
        let opts = EpisodeOptions {
            sumo: sumo.clone(),
            // 256 agents start on 2 cores: give them time.
            ready_timeout: 60.0 + f64::from(n) * 0.5,
            fleet: FleetMode::Local {
                zenoh_config: None,
                topology,
                lease_ms: convoy_node::bus::lease_for(n),
            },
            secure,
            ..EpisodeOptions::local(
                sc,
                "rules",
                vec!["--llm".to_owned(), "rules".to_owned()],
                out.join(format!("cavs{n}")),
            )
        };
        eprintln!("bench scale: {n} CAVs in {convoys} convoys");
        let (stop, rss) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(Mutex::new(Rss::default())),
        );
        let sampler = {
            let (run, stop, rss) = (opts.run_id.to_string(), stop.clone(), rss.clone());
            std::thread::spawn(move || sample_rss(run, stop, rss))
        };
        let cpu_before = cpu_ms();
        let outcome = run_episode(&opts, shutdown);
        stop.store(true, Ordering::Relaxed);
        let _ = sampler.join();
        let outcome = outcome?;
        let cpu = cpu_ms() - cpu_before;
        let s = &outcome.summary;
        let rss = rss.lock().map(|r| *r).unwrap_or_default();
        runs.push(ScaleRun {
            cavs: n,
            convoys,
            beacon_every,
            verdict: s.verdict.clone(),
            steps: s.steps,
            steps_per_s: s.steps_per_s,
            step_ms_p50: s.step_ms_p50,
            step_ms_p99: s.step_ms_p99,
            messages_per_cav_step: s.messages_per_cav_step,
            // No steps, no cost per step (the start-up's CPU is not a step's).
            cpu_ms_per_step: if s.steps == 0 {
                0.0
            } else {
                round(cpu / s.steps as f64, 3)
            },
            rss_mb_per_agent: round(rss.per_agent, 1),
            rss_mb_total: round(rss.total, 1),
        });
        eprintln!(
            "bench scale: {n} CAVs: {}, {} steps at {} steps/s",
            s.verdict, s.steps, s.steps_per_s
        );
    }
    // The fit and the plot are over the runs that stepped (one that never came up has
    // no step time).
    let stepped: Vec<&ScaleRun> = runs.iter().filter(|r| r.steps > 0).collect();
    let points = |f: fn(&ScaleRun) -> f64| -> Vec<(f64, f64)> {
        stepped.iter().map(|r| (f64::from(r.cavs), f(r))).collect()
    };
    let step_fit = fit(&points(|r| r.step_ms_p50));
    let msg_fit = fit(&points(|r| r.messages_per_cav_step));
    let line = |f: &Fit, label: &str, color: usize| Line {
        label: label.to_owned(),
        points: stepped
            .iter()
            .map(|r| {
                let x = f64::from(r.cavs);
                (x, f.slope * x + f.intercept)
            })
            .collect(),
        color: Some(color),
        bold: false,
    };
    let figure = Figure {
        title: format!("convoy bench scale: beacons every {beacon_every} steps"),
        x_desc: "CAVs (one process each)".to_owned(),
        y_desc: "step time p50 (ms); messages per CAV and step".to_owned(),
        lines: vec![
            Line {
                label: "step time p50 (ms)".to_owned(),
                points: points(|r| r.step_ms_p50),
                color: Some(0),
                bold: true,
            },
            line(
                &step_fit,
                &format!(
                    "fit: {:.3} ms/CAV + {:.2} ms",
                    step_fit.slope, step_fit.intercept
                ),
                0,
            ),
            Line {
                label: "messages per CAV and step".to_owned(),
                points: points(|r| r.messages_per_cav_step),
                color: Some(1),
                bold: true,
            },
            line(&msg_fit, "fit: messages", 1),
        ],
        marker: None,
        y_range: None,
        integer_y: false,
    };
    let plots = match figure.render(&out.join("scale")) {
        Ok(files) => files,
        Err(e) => {
            tracing::warn!(error = %format!("{e:#}"), "cannot draw the scale plot");
            Vec::new()
        }
    };
    Ok(ScaleBench {
        // Secure and insecure are two runs of the benchmark (`--insecure`), one after the
        // other on one machine.
        security: if secure { "mtls" } else { "insecure" }.to_owned(),
        topology: match topology {
            Topology::Mesh => "mesh",
            Topology::Router => "router",
        }
        .to_owned(),
        runs,
        fit: ScaleFit {
            step_ms: step_fit,
            messages_per_cav_step: msg_fit,
        },
        plots,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_is_exact_on_a_line_and_says_how_far_off_otherwise() {
        let f = fit(&[(8.0, 2.0), (16.0, 4.0), (32.0, 8.0)]);
        assert!((f.slope - 0.25).abs() < 1e-9 && f.intercept.abs() < 1e-9 && f.r2 == 1.0);
        let g = fit(&[(8.0, 2.0), (16.0, 5.0), (32.0, 8.0)]);
        assert!(g.r2 < 1.0 && g.residuals.iter().any(|r| r.abs() > 0.1));
    }

    #[test]
    fn scenarios_are_convoys_of_eight_on_a_road_that_fits() {
        let sc = scenario(64, 4, None).unwrap();
        assert_eq!((sc.convoy.cavs, sc.convoy.convoys), (8, 8));
        // Seven more convoy pitches of 155 m: the road, its first edge and the traffic
        // (20 vehicles on 700 m) grow with them.
        assert_eq!((sc.road.first_edge, sc.road.length), (1785.0, 2085.0));
        assert_eq!(sc.traffic.env_vehicles, 51);
        assert_eq!(scenario(4, 4, None).unwrap().convoy.cavs, 4);
        assert!(scenario(12, 4, None).is_err());
    }
}
