//! The road seen from above (the paper's Figs. 6-8 and the authors' episode videos):
//! `plots/road.gif`, 10 frames per simulated second, and stills of the task's key steps
//! (`road-given.png`, `road-halfway.png`, `road-completed.png`), drawn from a run's
//! `steps.csv` (the CAVs), `road.csv` (the environment vehicles) and `links.csv` (the
//! V2V links of each frame). The view follows the convoy; each CAV is labelled and
//! coloured by its task.

use crate::plots::{font, RunInfo};
use anyhow::{Context, Result};
use convoy_proto::RoadFrame;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Width of the view along the road, m.
const VIEW_M: f64 = 160.0;
const WIDTH: u32 = 1000;
const LANE_PX: u32 = 44;
const TOP_PX: u32 = 34;
const BOTTOM_PX: u32 = 30;

/// One CAV in a frame.
#[derive(Debug, Clone, PartialEq)]
struct Cav {
    id: String,
    x: f64,
    y: f64,
    task: String,
}

/// An environment vehicle in a frame.
#[derive(Debug, Clone, PartialEq)]
struct Env {
    x: f64,
    y: f64,
    length: f64,
}

/// What one frame shows.
#[derive(Debug, Clone, Default, PartialEq)]
struct Frame {
    cavs: Vec<Cav>,
    env: Vec<Env>,
    links: Vec<(String, String)>,
}

/// The rows of a CSV file by the named columns, and how many lines did not have them.
fn rows(path: &Path, names: &[&str]) -> Result<(Vec<Vec<String>>, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let cols: Vec<usize> = names
        .iter()
        .map(|n| {
            header
                .iter()
                .position(|h| h == n)
                .with_context(|| format!("{} has no column {n}", path.display()))
        })
        .collect::<Result<_>>()?;
    let mut out = Vec::new();
    let mut bad = 0;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        match cols.iter().map(|&c| f.get(c)).collect::<Option<Vec<_>>>() {
            Some(v) => out.push(v.into_iter().map(|s| (*s).to_owned()).collect()),
            None => bad += 1,
        }
    }
    Ok((out, bad))
}

/// The frames of a run: every `every`-th step of `steps.csv`, with the environment and
/// links of `road.csv` and `links.csv` where they exist (a run recorded before them
/// shows its CAVs alone). Returns the frames and how many lines did not parse.
fn frames(dir: &Path, every: u64) -> Result<(BTreeMap<u64, Frame>, usize)> {
    let mut out: BTreeMap<u64, Frame> = BTreeMap::new();
    let (steps, mut bad) = rows(
        &dir.join("steps.csv"),
        &["step", "vehicle", "x", "y", "task"],
    )?;
    for r in steps {
        let (Ok(step), Ok(x), Ok(y)) = (r[0].parse::<u64>(), r[2].parse(), r[3].parse()) else {
            bad += 1;
            continue;
        };
        if step % every == 0 {
            out.entry(step).or_default().cavs.push(Cav {
                id: r[1].clone(),
                x,
                y,
                task: r[4].clone(),
            });
        }
    }
    let road = dir.join("road.csv");
    if road.exists() {
        let (env, b) = rows(&road, &["step", "x", "y", "length"])?;
        bad += b;
        for r in env {
            let (Ok(step), Ok(x), Ok(y), Ok(length)) = (
                r[0].parse::<u64>(),
                r[1].parse(),
                r[2].parse(),
                r[3].parse(),
            ) else {
                bad += 1;
                continue;
            };
            if let Some(f) = out.get_mut(&step) {
                f.env.push(Env { x, y, length });
            }
        }
    } else {
        tracing::warn!(
            "{} is missing: the animation shows the CAVs alone",
            road.display()
        );
    }
    let links = dir.join("links.csv");
    if links.exists() {
        let (pairs, b) = rows(&links, &["step", "a", "b"])?;
        bad += b;
        for r in pairs {
            let Ok(step) = r[0].parse::<u64>() else {
                bad += 1;
                continue;
            };
            if let Some(f) = out.get_mut(&step) {
                f.links.push((r[1].clone(), r[2].clone()));
            }
        }
    }
    Ok((out, bad))
}

/// The colour of a task (the CAVs' fill).
fn task_colour(task: &str) -> RGBColor {
    match task {
        "join" => RGBColor(44, 160, 44),
        "leave" => RGBColor(255, 127, 14),
        "left" => RGBColor(170, 170, 170),
        "escort" => RGBColor(148, 103, 189),
        _ => RGBColor(31, 119, 180),
    }
}

const TASKS: [&str; 5] = ["avoid", "join", "leave", "left", "escort"];

/// Road geometry in pixels.
struct View {
    lanes: u8,
    lane_width: f64,
    lane0_y: f64,
    cav_length: f64,
    cav_width: f64,
}

impl View {
    fn height(&self) -> u32 {
        TOP_PX + LANE_PX * u32::from(self.lanes) + BOTTOM_PX
    }

    /// Pixels per metre along the road and across it (across is stretched: a lane is
    /// 3.6 m, a view 200 m).
    fn scale(&self) -> (f64, f64) {
        (
            f64::from(WIDTH) / VIEW_M,
            f64::from(LANE_PX) / self.lane_width,
        )
    }

    /// The left edge of the view, m, centred on the convoy (those that have not left).
    fn origin(frame: &Frame) -> f64 {
        let members: Vec<f64> = frame
            .cavs
            .iter()
            .filter(|c| c.task != "left")
            .map(|c| c.x)
            .collect();
        let xs = if members.is_empty() {
            frame.cavs.iter().map(|c| c.x).collect()
        } else {
            members
        };
        if xs.is_empty() {
            return 0.0;
        }
        let (lo, hi) = xs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                (lo.min(x), hi.max(x))
            });
        (lo + hi) / 2.0 - VIEW_M / 2.0
    }

    /// A point of the road in pixels, for a view starting at `x0`.
    fn px(&self, x0: f64, x: f64, y: f64) -> (i32, i32) {
        let (sx, sy) = self.scale();
        let top = self.lane0_y + (f64::from(self.lanes) - 0.5) * self.lane_width;
        (
            ((x - x0) * sx).round() as i32,
            (f64::from(TOP_PX) + (top - y) * sy).round() as i32,
        )
    }

    /// A vehicle's box from its front bumper (x, y), heading along the road; at most
    /// half a lane wide, so that the stretched lanes do not make squares of cars.
    fn vehicle_box(&self, x0: f64, x: f64, y: f64, length: f64) -> [(i32, i32); 2] {
        let half = self.cav_width.min(self.lane_width * 0.45) / 2.0;
        [self.px(x0, x - length, y + half), self.px(x0, x, y - half)]
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        frame: &Frame,
        caption: &str,
    ) -> Result<()> {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("road view: {e}");
        root.fill(&WHITE).map_err(e)?;
        let x0 = Self::origin(frame);
        let top = TOP_PX as i32;
        let bottom = top + (LANE_PX * u32::from(self.lanes)) as i32;
        root.draw(&Rectangle::new(
            [(0, top), (WIDTH as i32, bottom)],
            RGBColor(225, 225, 225).filled(),
        ))
        .map_err(e)?;
        // Lane lines, dashed every 10 m of road (they move as the view follows).
        let (sx, _) = self.scale();
        for l in 1..self.lanes {
            let y = top + (LANE_PX * u32::from(l)) as i32;
            let mut m = (x0 / 10.0).floor() * 10.0;
            while m < x0 + VIEW_M {
                let a = ((m - x0) * sx).round() as i32;
                let b = ((m + 5.0 - x0) * sx).round() as i32;
                root.draw(&PathElement::new(
                    vec![(a, y), (b, y)],
                    WHITE.stroke_width(2),
                ))
                .map_err(e)?;
                m += 10.0;
            }
        }
        for edge in [top, bottom] {
            root.draw(&PathElement::new(
                vec![(0, edge), (WIDTH as i32, edge)],
                RGBColor(90, 90, 90).stroke_width(2),
            ))
            .map_err(e)?;
        }
        for v in &frame.env {
            root.draw(&Rectangle::new(
                self.vehicle_box(x0, v.x, v.y, v.length),
                RGBColor(70, 70, 70).filled(),
            ))
            .map_err(e)?;
        }
        let centre: BTreeMap<&str, (i32, i32)> = frame
            .cavs
            .iter()
            .map(|c| (c.id.as_str(), self.px(x0, c.x - self.cav_length / 2.0, c.y)))
            .collect();
        for (a, b) in &frame.links {
            if let (Some(&p), Some(&q)) = (centre.get(a.as_str()), centre.get(b.as_str())) {
                root.draw(&PathElement::new(
                    vec![p, q],
                    RGBColor(0, 170, 220).stroke_width(2),
                ))
                .map_err(e)?;
            }
        }
        let label = (crate::plots::FONT, 12).into_font().color(&BLACK);
        for c in &frame.cavs {
            let [a, b] = self.vehicle_box(x0, c.x, c.y, self.cav_length);
            root.draw(&Rectangle::new([a, b], task_colour(&c.task).filled()))
                .map_err(e)?;
            root.draw(&Rectangle::new([a, b], BLACK.stroke_width(1)))
                .map_err(e)?;
            root.draw(&Text::new(c.id.clone(), (a.0, a.1 - 13), label.clone()))
                .map_err(e)?;
        }
        let title = (crate::plots::FONT, 16).into_font().color(&BLACK);
        root.draw(&Text::new(caption.to_owned(), (8, 8), title))
            .map_err(e)?;
        // Legend: the tasks' colours, the environment, the links.
        let small = (crate::plots::FONT, 13).into_font().color(&BLACK);
        let y = bottom + 9;
        let mut x = 8;
        let mut key = |colour: RGBColor, text: &str, line: bool| -> Result<()> {
            if line {
                root.draw(&PathElement::new(
                    vec![(x, y + 6), (x + 16, y + 6)],
                    colour.stroke_width(2),
                ))
                .map_err(e)?;
            } else {
                root.draw(&Rectangle::new(
                    [(x, y + 1), (x + 16, y + 11)],
                    colour.filled(),
                ))
                .map_err(e)?;
            }
            root.draw(&Text::new(text.to_owned(), (x + 20, y), small.clone()))
                .map_err(e)?;
            x += 24 + 8 * text.len() as i32;
            Ok(())
        };
        for t in TASKS {
            key(task_colour(t), t, false)?;
        }
        key(RGBColor(70, 70, 70), "environment", false)?;
        key(RGBColor(0, 170, 220), "V2V link", true)?;
        Ok(())
    }
}

/// The task's key steps among the frames: given (the first frame with a CAV on a task
/// other than avoid, else the first), completed (`info.completion_step`, else the
/// last) and halfway between, each the nearest frame at or before it.
fn key_steps(frames: &BTreeMap<u64, Frame>, info: &RunInfo) -> Vec<(&'static str, u64)> {
    let (Some(&first), Some(&last)) = (frames.keys().next(), frames.keys().next_back()) else {
        return Vec::new();
    };
    let given = frames
        .iter()
        .find(|(_, f)| f.cavs.iter().any(|c| c.task != "avoid"))
        .map_or(first, |(s, _)| *s);
    let done = info.completion_step.unwrap_or(last).min(last).max(given);
    let at = |s: u64| frames.range(..=s).next_back().map_or(first, |(k, _)| *k);
    vec![
        ("given", at(given)),
        ("halfway", at(given + (done - given) / 2)),
        ("completed", at(done)),
    ]
}

/// Draws `<dir>/plots/road.gif` and the stills; returns the files.
pub fn animate(dir: &Path, info: &RunInfo) -> Result<Vec<PathBuf>> {
    font()?;
    let every = RoadFrame::every(info.dt);
    let (frames, bad) = frames(dir, every)?;
    if bad > 0 {
        tracing::warn!(
            bad,
            "lines that do not parse were left out of the animation"
        );
    }
    anyhow::ensure!(
        !frames.is_empty(),
        "{} has no steps to animate",
        dir.join("steps.csv").display()
    );
    let view = View {
        lanes: info.lanes.max(1),
        lane_width: info.lane_width,
        lane0_y: info.lane0_y,
        cav_length: info.cav_length,
        cav_width: info.cav_width,
    };
    let out = dir.join("plots");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let caption = |step: u64, f: &Frame| {
        format!(
            "{}   t = {:.1} s (step {step})   {} CAVs, {} env. vehicles",
            info.title,
            step as f64 * info.dt,
            f.cavs.len(),
            f.env.len()
        )
    };
    let size = (WIDTH, view.height());
    let gif = out.join("road.gif");
    {
        let root = BitMapBackend::gif(&gif, size, (1000.0 / RoadFrame::PER_SECOND) as u32)
            .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", gif.display()))?
            .into_drawing_area();
        for (i, (step, f)) in frames.iter().enumerate() {
            view.draw(&root, f, &caption(*step, f))?;
            root.present()
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", gif.display()))?;
            if i % 100 == 99 {
                tracing::info!(frames = i + 1, of = frames.len(), "drawing road.gif");
            }
        }
    }
    let mut files = vec![gif];
    for (name, step) in key_steps(&frames, info) {
        let png = out.join(format!("road-{name}.png"));
        {
            let root = BitMapBackend::new(&png, size).into_drawing_area();
            let f = &frames[&step];
            view.draw(&root, f, &format!("{name}: {}", caption(step, f)))?;
            root.present()
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", png.display()))?;
        }
        files.push(png);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> RunInfo {
        RunInfo {
            title: "join, seed 1".into(),
            dt: 0.025,
            lanes: 3,
            task_vehicle: Some("veh1".into()),
            completion_step: Some(10),
            lane_width: 3.6,
            lane0_y: -3.6,
            cav_length: 4.0,
            cav_width: 1.8,
        }
    }

    #[test]
    fn a_run_becomes_frames_every_tenth_of_a_second_with_stills_of_its_task() {
        let dir = std::env::temp_dir().join(format!("convoy-animate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut steps = String::from(crate::results::STEPS_HEADER);
        steps.push('\n');
        let mut road = String::from(crate::results::ROAD_HEADER);
        road.push('\n');
        let mut links = String::from(crate::results::LINKS_HEADER);
        links.push('\n');
        for s in 0..13u64 {
            let task = if s >= 4 { "join" } else { "avoid" };
            for (id, lane, x0) in [("veh1", 2u8, 40.0), ("veh2", 1, 60.0)] {
                let x = x0 + s as f64;
                let y = -3.6 + f64::from(lane) * 3.6;
                steps.push_str(&format!(
                    "{s},{id},{x},{y},{lane},25,25,{lane},25,0.5,{}\n",
                    if id == "veh1" { task } else { "avoid" }
                ));
            }
            if s % 4 == 0 {
                road.push_str(&format!("{s},env0,{},3.6,2,5\n", 90.0 + s as f64));
                links.push_str(&format!("{s},veh1,veh2\n"));
            }
        }
        steps.push_str("garbage\n");
        std::fs::write(dir.join("steps.csv"), steps).unwrap();
        std::fs::write(dir.join("road.csv"), road).unwrap();
        std::fs::write(dir.join("links.csv"), links).unwrap();
        let (frames, bad) = frames(&dir, 4).unwrap();
        assert_eq!(bad, 1);
        assert_eq!(frames.keys().copied().collect::<Vec<_>>(), [0, 4, 8, 12]);
        assert_eq!(frames[&4].cavs.len(), 2);
        assert_eq!(
            frames[&4].env,
            [Env {
                x: 94.0,
                y: 3.6,
                length: 5.0
            }]
        );
        assert_eq!(frames[&8].links, [("veh1".into(), "veh2".into())]);
        // Given at the first join frame, completed at step 10's frame (8), halfway
        // between (6 → 4).
        assert_eq!(
            key_steps(&frames, &info()),
            [("given", 4), ("halfway", 4), ("completed", 8)]
        );
        let files = animate(&dir, &info()).unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "road.gif",
                "road-given.png",
                "road-halfway.png",
                "road-completed.png"
            ]
        );
        let gif = std::fs::read(dir.join("plots/road.gif")).unwrap();
        assert_eq!(&gif[..6], b"GIF89a");
        // Four frames: each has a graphic control extension (its delay).
        let frames_in_file = gif.windows(3).filter(|w| w == &[0x21, 0xF9, 0x04]).count();
        assert!(frames_in_file >= 4, "{frames_in_file} frames");
        // The view follows the convoy: centred between its first and last CAV.
        assert_eq!(View::origin(&frames[&0]), 50.0 - VIEW_M / 2.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
