//! The channel grid of an evaluation: `convoy eval --loss 0,0.1,0.3 --burst …
//! --delay …` runs every episode under every combination (a single value is a grid of
//! one). Each combination is a [`ChannelVariant`]: the flags its episodes' `convoy run`
//! gets, a folder name, and the values the table and the plots show.

use anyhow::{Context, Result};
use convoy_scenario::channel::{Burst, ChannelSettings};
use serde::Serialize;

/// One combination of the grid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChannelVariant {
    /// The folder of its episodes (`loss0.3`, `loss0.1-burst0.0125_0.05_1-delay2`);
    /// empty when the evaluation has no grid (the folders stay as before).
    pub label: String,
    pub loss: Option<f64>,
    pub burst: Option<String>,
    pub delay: Option<u32>,
    /// The flags of its `convoy run`s.
    #[serde(skip)]
    pub args: Vec<String>,
}

impl ChannelVariant {
    /// No grid: the runs' own channel.
    pub fn none() -> Self {
        Self {
            label: String::new(),
            loss: None,
            burst: None,
            delay: None,
            args: Vec::new(),
        }
    }

    /// The channel as the table writes it.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(l) = self.loss {
            parts.push(format!("loss {l}"));
        }
        if let Some(b) = &self.burst {
            parts.push(format!("burst {b}"));
        }
        if let Some(d) = self.delay {
            parts.push(format!("delay {d}"));
        }
        if parts.is_empty() {
            "–".to_owned()
        } else {
            parts.join(", ")
        }
    }
}

/// The grid's flags, as `convoy eval` takes them.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GridArgs {
    /// Independent beacon loss rates, one grid value each: `0,0.1,0.3,0.5`.
    #[arg(long, value_delimiter = ',')]
    pub loss: Vec<f64>,
    /// Gilbert-Elliott settings, `;`-separated: `0.0125,0.05;0.05,0.2,0.8`.
    #[arg(long, value_delimiter = ';')]
    pub burst: Vec<String>,
    /// Channel delays in steps: `0,2,4`.
    #[arg(long, value_delimiter = ',')]
    pub delay: Vec<u32>,
}

impl GridArgs {
    /// Every combination, in the order given (loss outermost).
    pub fn variants(&self) -> Result<Vec<ChannelVariant>> {
        for l in &self.loss {
            anyhow::ensure!((0.0..=1.0).contains(l), "--loss {l}: a probability, 0 to 1");
        }
        for d in &self.delay {
            let c = ChannelSettings {
                delay: *d,
                ..ChannelSettings::default()
            };
            c.validate(&[])
                .map_err(|e| anyhow::anyhow!(e))
                .with_context(|| format!("--delay {d}"))?;
        }
        for b in &self.burst {
            b.parse::<Burst>()
                .map_err(|e| anyhow::anyhow!(e))
                .with_context(|| format!("--burst {b}"))?;
        }
        if self.loss.is_empty() && self.burst.is_empty() && self.delay.is_empty() {
            return Ok(vec![ChannelVariant::none()]);
        }
        let axis = |n: usize| {
            if n == 0 {
                vec![None]
            } else {
                (0..n).map(Some).collect()
            }
        };
        let mut out = Vec::new();
        for l in axis(self.loss.len()) {
            for b in axis(self.burst.len()) {
                for d in axis(self.delay.len()) {
                    let loss = l.map(|i| self.loss[i]);
                    let burst = b.map(|i| self.burst[i].clone());
                    let delay = d.map(|i| self.delay[i]);
                    let mut label = Vec::new();
                    let mut args = Vec::new();
                    if let Some(l) = loss {
                        label.push(format!("loss{l}"));
                        args.extend(["--loss".to_owned(), l.to_string()]);
                    }
                    if let Some(b) = &burst {
                        // No commas in a folder name: SUMO reads them as list separators.
                        label.push(format!("burst{}", b.replace(',', "_")));
                        args.extend(["--burst".to_owned(), b.clone()]);
                    }
                    if let Some(d) = delay {
                        label.push(format!("delay{d}"));
                        args.extend(["--delay".to_owned(), d.to_string()]);
                    }
                    out.push(ChannelVariant {
                        label: label.join("-"),
                        loss,
                        burst,
                        delay,
                        args,
                    });
                }
            }
        }
        let mut labels: Vec<&str> = out.iter().map(|v| v.label.as_str()).collect();
        labels.sort_unstable();
        labels.dedup();
        anyhow::ensure!(
            labels.len() == out.len(),
            "the channel grid repeats a value"
        );
        Ok(out)
    }

    /// The flags again, for the evaluation's manifest.
    pub fn to_args(&self) -> Vec<String> {
        let join = |v: Vec<String>, sep: &str| v.join(sep);
        let mut a = Vec::new();
        if !self.loss.is_empty() {
            a.extend([
                "--loss".to_owned(),
                join(self.loss.iter().map(ToString::to_string).collect(), ","),
            ]);
        }
        if !self.burst.is_empty() {
            a.extend(["--burst".to_owned(), self.burst.join(";")]);
        }
        if !self.delay.is_empty() {
            a.extend([
                "--delay".to_owned(),
                join(self.delay.iter().map(ToString::to_string).collect(), ","),
            ]);
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_is_every_combination_and_none_without_flags() {
        assert_eq!(
            GridArgs::default().variants().unwrap(),
            [ChannelVariant::none()]
        );
        let g = GridArgs {
            loss: vec![0.0, 0.3],
            burst: Vec::new(),
            delay: vec![0, 2],
        };
        let v = g.variants().unwrap();
        let labels: Vec<&str> = v.iter().map(|v| v.label.as_str()).collect();
        assert_eq!(
            labels,
            [
                "loss0-delay0",
                "loss0-delay2",
                "loss0.3-delay0",
                "loss0.3-delay2"
            ]
        );
        assert_eq!(v[3].args, ["--loss", "0.3", "--delay", "2"]);
        assert_eq!(v[3].describe(), "loss 0.3, delay 2");
        let b = GridArgs {
            burst: vec!["0.0125,0.05".into()],
            ..GridArgs::default()
        };
        assert_eq!(b.variants().unwrap()[0].label, "burst0.0125_0.05");
        let bad = GridArgs {
            loss: vec![1.5],
            ..GridArgs::default()
        };
        assert!(bad.variants().is_err());
        let bad = GridArgs {
            burst: vec!["0.1".into()],
            ..GridArgs::default()
        };
        assert!(bad.variants().is_err());
    }
}
