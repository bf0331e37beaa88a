//! Plots, written by the program itself (plotters; PNG and SVG, the DejaVu Sans font
//! compiled in so that no system font is needed).
//!
//! - [`run_plots`]: for one run, from its `steps.csv`: speed and position error of every
//!   CAV over time (the paper's Figs. 6-8), lane of every CAV over time, the convoy's
//!   mean speed; the task vehicle drawn thick, the completion step marked.
//! - [`histogram`]: distributions, e.g. per-episode mean convoy speed per density (the
//!   paper's Fig. 4), for `convoy eval`.

use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const SIZE: (u32, u32) = (1200, 675);
pub(crate) const FONT: &str = "sans-serif";

/// One line of a figure.
#[derive(Debug, Clone)]
pub struct Line {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Index into the palette; `None`: black.
    pub color: Option<usize>,
    /// Drawn thick (the task vehicle, the mean).
    pub bold: bool,
}

/// A line chart.
#[derive(Debug, Clone)]
pub struct Figure {
    pub title: String,
    pub x_desc: String,
    pub y_desc: String,
    pub lines: Vec<Line>,
    /// A vertical marker: x and its label.
    pub marker: Option<(f64, String)>,
    /// The y range; `None`: the data's, with a margin.
    pub y_range: Option<Range<f64>>,
    /// Integer y ticks only (lanes).
    pub integer_y: bool,
}

pub(crate) fn font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
            && plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold()).is_ok()
    });
    anyhow::ensure!(ok, "the compiled-in DejaVu Sans font does not load");
    Ok(())
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

/// Ten colours that stay apart on white (matplotlib's tab10).
const COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

fn color(i: Option<usize>) -> RGBAColor {
    match i {
        Some(i) if i < COLOURS.len() => COLOURS[i].mix(1.0),
        Some(i) => Palette99::pick(i).mix(1.0),
        None => BLACK.mix(1.0),
    }
}

impl Figure {
    /// Writes `<stem>.png` and `<stem>.svg`; returns both paths.
    pub fn render(&self, stem: &Path) -> Result<Vec<PathBuf>> {
        font()?;
        let png = stem.with_extension("png");
        let svg = stem.with_extension("svg");
        self.draw(BitMapBackend::new(&png, SIZE).into_drawing_area())
            .with_context(|| format!("cannot draw {}", png.display()))?;
        self.draw(SVGBackend::new(&svg, SIZE).into_drawing_area())
            .with_context(|| format!("cannot draw {}", svg.display()))?;
        Ok(vec![png, svg])
    }

    fn x_range(&self) -> Range<f64> {
        let xs = self
            .lines
            .iter()
            .flat_map(|l| l.points.iter().map(|p| p.0))
            .filter(|x| x.is_finite());
        let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
        if lo.is_finite() && hi > lo {
            lo..hi
        } else if lo.is_finite() {
            lo - 1.0..lo + 1.0
        } else {
            0.0..1.0
        }
    }

    fn y_range(&self) -> Range<f64> {
        if let Some(r) = &self.y_range {
            return r.clone();
        }
        let ys = self.lines.iter().flat_map(|l| l.points.iter().map(|p| p.1));
        let (lo, hi) = ys
            .filter(|y| y.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| {
                (lo.min(y), hi.max(y))
            });
        if !lo.is_finite() {
            return 0.0..1.0;
        }
        let pad = ((hi - lo) * 0.05).max(0.5);
        lo - pad..hi + pad
    }

    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(err)?;
        let (x, y) = (self.x_range(), self.y_range());
        let mut chart = ChartBuilder::on(&root)
            .caption(&self.title, (FONT, 26))
            .margin(18)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(x.clone(), y.clone())
            .map_err(err)?;
        let integer_y = self.integer_y;
        let y_ticks = if integer_y {
            ((y.end - y.start).round() as usize + 1).max(2)
        } else {
            10
        };
        chart
            .configure_mesh()
            .x_desc(&self.x_desc)
            .y_desc(&self.y_desc)
            .axis_desc_style((FONT, 20))
            .label_style((FONT, 15))
            .y_labels(y_ticks)
            .y_label_formatter(&|v| {
                if integer_y {
                    format!("{}", v.round())
                } else {
                    format!("{v:.1}")
                }
            })
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(err)?;
        for line in &self.lines {
            let style = color(line.color).stroke_width(if line.bold { 3 } else { 1 });
            chart
                .draw_series(LineSeries::new(line.points.iter().copied(), style))
                .map_err(err)?
                .label(&line.label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        }
        if let Some((mx, label)) = &self.marker {
            let style = RGBColor(90, 90, 90).stroke_width(2);
            chart
                .draw_series(LineSeries::new(vec![(*mx, y.start), (*mx, y.end)], style))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
        Ok(())
    }
}

/// One CAV's rows of `steps.csv`.
#[derive(Debug, Clone, Default)]
struct Track {
    time: Vec<f64>,
    speed: Vec<f64>,
    error: Vec<f64>,
    lane: Vec<f64>,
}

/// Reads `steps.csv`: the tracks by vehicle, and how many lines did not parse.
fn read_steps(path: &Path, dt: f64) -> Result<(BTreeMap<String, Track>, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no column {name}", path.display()))
    };
    let (c_step, c_vehicle, c_speed, c_err, c_lane) = (
        col("step")?,
        col("vehicle")?,
        col("speed")?,
        col("position_error")?,
        col("lane")?,
    );
    let mut tracks: BTreeMap<String, Track> = BTreeMap::new();
    let mut bad = 0;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok());
        let (Some(step), Some(vehicle), Some(speed), Some(error), Some(lane)) = (
            num(c_step),
            f.get(c_vehicle),
            num(c_speed),
            num(c_err),
            num(c_lane),
        ) else {
            bad += 1;
            continue;
        };
        let t = tracks.entry((*vehicle).to_owned()).or_default();
        t.time.push(step * dt);
        t.speed.push(speed);
        t.error.push(error);
        t.lane.push(lane);
    }
    Ok((tracks, bad))
}

/// What the run plots say about the run.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// e.g. "join, seed 1, rules".
    pub title: String,
    pub dt: f64,
    pub lanes: u8,
    pub task_vehicle: Option<String>,
    pub completion_step: Option<u64>,
    /// The road's lanes (`convoy_proto::RoadInfo`) and the CAVs' size, for the road view.
    pub lane_width: f64,
    pub lane0_y: f64,
    pub cav_length: f64,
    pub cav_width: f64,
}

/// Vehicles in the order people read them: veh2 before veh10.
fn natural(a: &str) -> (String, u64) {
    let digits = a.trim_start_matches(|c: char| !c.is_ascii_digit());
    (
        a[..a.len() - digits.len()].to_owned(),
        digits.parse().unwrap_or(0),
    )
}

/// Writes the run's plots into `<dir>/plots/` from `<dir>/steps.csv`; returns the files.
pub fn run_plots(dir: &Path, info: &RunInfo) -> Result<Vec<PathBuf>> {
    let (tracks, bad) = read_steps(&dir.join("steps.csv"), info.dt)?;
    if bad > 0 {
        tracing::warn!(
            bad,
            "lines of steps.csv that do not parse were left out of the plots"
        );
    }
    let out = dir.join("plots");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut ids: Vec<&String> = tracks.keys().collect();
    ids.sort_by_key(|id| natural(id));
    let marker = info
        .completion_step
        .map(|s| (s as f64 * info.dt, format!("criterion held (step {s})")));
    let lines = |value: &dyn Fn(&Track, usize) -> f64, offset: &dyn Fn(usize) -> f64| {
        ids.iter()
            .enumerate()
            .map(|(i, id)| {
                let t = &tracks[*id];
                let task = info.task_vehicle.as_deref() == Some(id.as_str());
                Line {
                    label: if task {
                        format!("{id} (task vehicle)")
                    } else {
                        (*id).clone()
                    },
                    points: (0..t.time.len())
                        .map(|k| (t.time[k], value(t, k) + offset(i)))
                        .collect(),
                    color: Some(i),
                    bold: task,
                }
            })
            .collect::<Vec<Line>>()
    };
    let mean_speed: Line = {
        let mut by_time: BTreeMap<u64, (f64, u32)> = BTreeMap::new();
        for t in tracks.values() {
            for (k, &s) in t.speed.iter().enumerate() {
                let e = by_time
                    .entry((t.time[k] / info.dt).round() as u64)
                    .or_default();
                e.0 += s;
                e.1 += 1;
            }
        }
        Line {
            label: "convoy mean".to_owned(),
            points: by_time
                .iter()
                .map(|(k, (s, n))| (*k as f64 * info.dt, s / f64::from(*n)))
                .collect(),
            color: None,
            bold: true,
        }
    };
    let time = "time (s)".to_owned();
    let mut files = Vec::new();
    let mut speed = Figure {
        title: format!("Speed of every CAV: {}", info.title),
        x_desc: time.clone(),
        y_desc: "speed (m/s)".to_owned(),
        lines: lines(&|t, k| t.speed[k], &|_| 0.0),
        marker: marker.clone(),
        y_range: None,
        integer_y: false,
    };
    speed.lines.push(mean_speed.clone());
    files.extend(speed.render(&out.join("speed"))?);
    files.extend(
        Figure {
            title: format!("Position error of every CAV: {}", info.title),
            x_desc: time.clone(),
            y_desc: "position error (m)".to_owned(),
            lines: lines(&|t, k| t.error[k], &|_| 0.0),
            marker: marker.clone(),
            y_range: None,
            integer_y: false,
        }
        .render(&out.join("position_error"))?,
    );
    // Lanes: a small offset per vehicle, so that vehicles in one lane stay apart.
    let n = ids.len().max(1) as f64;
    files.extend(
        Figure {
            title: format!("Lane of every CAV: {}", info.title),
            x_desc: time.clone(),
            y_desc: "lane (0 = rightmost)".to_owned(),
            lines: lines(&|t, k| t.lane[k].clamp(-1.0, f64::from(info.lanes)), &|i| {
                (i as f64 - (n - 1.0) / 2.0) * 0.3 / n
            }),
            marker: marker.clone(),
            y_range: Some(-0.5..f64::from(info.lanes.max(1)) - 0.5),
            integer_y: true,
        }
        .render(&out.join("lanes"))?,
    );
    files.extend(
        Figure {
            title: format!("Convoy mean speed: {}", info.title),
            x_desc: time,
            y_desc: "mean speed of the CAVs (m/s)".to_owned(),
            lines: vec![mean_speed],
            marker,
            y_range: None,
            integer_y: false,
        }
        .render(&out.join("mean_speed"))?,
    );
    Ok(files)
}

fn finite(values: &[f64]) -> impl Iterator<Item = f64> + '_ {
    values.iter().copied().filter(|v| v.is_finite())
}

/// Bins of width `bin` over every group's finite values: the first bin's left edge
/// (one empty bin either side) and each group's counts.
pub fn bin_counts(groups: &[(String, Vec<f64>)], bin: f64) -> (f64, Vec<Vec<u32>>) {
    let (lo, hi) = groups
        .iter()
        .flat_map(|g| finite(&g.1))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = if lo.is_finite() {
        (
            (lo / bin).floor() * bin - bin,
            (hi / bin).ceil() * bin + bin,
        )
    } else {
        (0.0, bin)
    };
    let bins = (((hi - lo) / bin).round() as usize).max(1);
    let counts = groups
        .iter()
        .map(|g| {
            let mut counts = vec![0u32; bins];
            for v in finite(&g.1) {
                counts[(((v - lo) / bin).floor() as usize).min(bins - 1)] += 1;
            }
            counts
        })
        .collect();
    (lo, counts)
}

/// A histogram per group as lines over the same bins of width `bin`: e.g. the
/// per-episode mean convoy speed per density.
pub fn histogram(
    title: &str,
    x_desc: &str,
    groups: &[(String, Vec<f64>)],
    bin: f64,
    stem: &Path,
) -> Result<Vec<PathBuf>> {
    let (lo, counts) = bin_counts(groups, bin);
    let lines = groups
        .iter()
        .zip(&counts)
        .enumerate()
        .map(|(i, ((label, _), counts))| {
            // Steps: each bin is a flat segment.
            let mut points = Vec::with_capacity(2 * counts.len());
            for (b, c) in counts.iter().enumerate() {
                let x0 = lo + b as f64 * bin;
                points.push((x0, f64::from(*c)));
                points.push((x0 + bin, f64::from(*c)));
            }
            Line {
                label: format!("{label} ({} episodes)", counts.iter().sum::<u32>()),
                points,
                color: Some(i),
                bold: true,
            }
        })
        .collect();
    Figure {
        title: title.to_owned(),
        x_desc: x_desc.to_owned(),
        y_desc: "episodes".to_owned(),
        lines,
        marker: None,
        y_range: Some(count_range(&counts)),
        integer_y: false,
    }
    .render(stem)
}

/// A histogram's count axis: up to its fullest bin and a tenth more (not to the
/// number of values, which flattened every distribution against the floor).
fn count_range(counts: &[Vec<u32>]) -> Range<f64> {
    let top = counts.iter().flatten().copied().max().unwrap_or(0).max(1);
    0.0..f64::from(top) * 1.1
}

/// For an evaluation with a channel grid of loss rates: success, collisions and mean
/// position error against the loss rate, per task, one line per density (and per burst
/// and delay setting of the grid). `plots/loss_<task>_{success,collisions,error}`.
pub fn loss_plots(rows: &[crate::eval::Row], backend: &str, dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut tasks: Vec<&str> = rows
        .iter()
        .filter(|r| r.channel.as_ref().is_some_and(|c| c.loss.is_some()))
        .map(|r| r.task.as_str())
        .collect();
    tasks.dedup();
    for task in tasks {
        let mine: Vec<&crate::eval::Row> = rows
            .iter()
            .filter(|r| r.task == task && r.episodes > 0)
            .filter(|r| r.channel.as_ref().is_some_and(|c| c.loss.is_some()))
            .collect();
        // One line per density and per the grid's other settings.
        let key = |r: &crate::eval::Row| {
            let c = r.channel.as_ref();
            let mut k = format!("{} env. vehicles", r.env_vehicles);
            if let Some(b) = c.and_then(|c| c.burst.as_ref()) {
                k.push_str(&format!(", burst {b}"));
            }
            if let Some(d) = c.and_then(|c| c.delay) {
                k.push_str(&format!(", delay {d}"));
            }
            k
        };
        let mut keys: Vec<String> = mine.iter().map(|r| key(r)).collect();
        keys.sort();
        keys.dedup();
        type Metric = fn(&crate::eval::Row) -> Option<f64>;
        let metrics: [(&str, &str, Metric); 3] = [
            ("success", "success rate (%)", |r| {
                Some(r.success_rate * 100.0)
            }),
            ("collisions", "collisions (episodes)", |r| {
                Some(f64::from(r.collisions))
            }),
            ("error", "mean position error (m)", |r| {
                r.mean_position_error_m
            }),
        ];
        for (stem, y_desc, metric) in metrics {
            let lines = keys
                .iter()
                .enumerate()
                .map(|(i, k)| {
                    let mut points: Vec<(f64, f64)> = mine
                        .iter()
                        .filter(|r| key(r) == *k)
                        .filter_map(|r| Some((r.channel.as_ref()?.loss?, metric(r)?)))
                        .collect();
                    points.sort_by(|a, b| a.0.total_cmp(&b.0));
                    Line {
                        label: k.clone(),
                        points,
                        color: Some(i),
                        bold: false,
                    }
                })
                .collect();
            let figure = Figure {
                title: format!("{task}, {backend}: {y_desc} against beacon loss"),
                x_desc: "beacon loss rate".to_owned(),
                y_desc: y_desc.to_owned(),
                lines,
                marker: None,
                y_range: (stem == "success").then_some(0.0..105.0),
                integer_y: false,
            };
            files.extend(figure.render(&dir.join(format!("loss_{task}_{stem}")))?);
        }
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_plots_are_written_from_steps_csv() {
        let dir = std::env::temp_dir().join(format!("convoy-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut csv = String::from(crate::results::STEPS_HEADER);
        csv.push('\n');
        for step in 0..200u64 {
            for v in 1..=3 {
                let x = 50.0 + 25.0 * step as f64 * 0.025 + 5.0 * f64::from(v);
                let _ = std::fmt::Write::write_fmt(
                    &mut csv,
                    format_args!(
                        "{step},veh{v},{x:.4},0.0,{},25.0,25.0,1,25.0,{:.4},avoid\n",
                        v % 2,
                        1.0 / (1.0 + step as f64)
                    ),
                );
            }
        }
        csv.push_str("garbage line\n");
        std::fs::write(dir.join("steps.csv"), csv).unwrap();
        let files = run_plots(
            &dir,
            &RunInfo {
                title: "join, seed 1, rules".to_owned(),
                dt: 0.025,
                lanes: 3,
                task_vehicle: Some("veh1".to_owned()),
                completion_step: Some(150),
                lane_width: 3.6,
                lane0_y: -3.6,
                cav_length: 4.0,
                cav_width: 1.8,
            },
        )
        .unwrap();
        assert_eq!(files.len(), 8);
        for f in &files {
            let bytes = std::fs::read(f).unwrap();
            assert!(
                bytes.len() > 1000,
                "{} is {} bytes",
                f.display(),
                bytes.len()
            );
            if f.extension().is_some_and(|e| e == "png") {
                assert_eq!(&bytes[1..4], b"PNG");
            } else {
                let text = String::from_utf8(bytes).unwrap();
                assert!(text.contains("<svg") && text.contains("time (s)"));
                let per_cav = !f.ends_with("mean_speed.svg");
                assert_eq!(
                    text.contains("veh1 (task vehicle)"),
                    per_cav,
                    "{}",
                    f.display()
                );
            }
        }
        let svg = std::fs::read_to_string(dir.join("plots/speed.svg")).unwrap();
        assert!(svg.contains("criterion held (step 150)") && svg.contains("convoy mean"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn histograms_count_every_value() {
        let dir = std::env::temp_dir().join(format!("convoy-hist-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let groups = vec![
            ("20 vehicles".to_owned(), vec![21.0, 21.1, 22.4]),
            ("40 vehicles".to_owned(), vec![19.0, f64::NAN]),
        ];
        let (lo, counts) = bin_counts(&groups, 0.5);
        assert_eq!(lo, 18.5, "one empty bin below the lowest value");
        // Nine bins from 18.5 to 23.0: 19.0 in the second, 21.0 and 21.1 in the sixth,
        // 22.4 in the eighth; NaN in none.
        assert_eq!(counts[0], vec![0, 0, 0, 0, 0, 2, 0, 1, 0]);
        assert_eq!(counts[1], vec![0, 1, 0, 0, 0, 0, 0, 0, 0]);
        // The count axis ends at the fullest bin (2), not at the 3 episodes.
        assert!((count_range(&counts).end - 2.2).abs() < 1e-9);
        assert_eq!(count_range(&[]).end, 1.1);
        let files = histogram("speeds", "m/s", &groups, 0.5, &dir.join("h")).unwrap();
        let svg = std::fs::read_to_string(&files[1]).unwrap();
        assert!(svg.contains("20 vehicles (3 episodes)"));
        assert!(
            svg.contains("40 vehicles (1 episodes)"),
            "NaN is not an episode"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
