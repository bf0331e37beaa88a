//! The channel's settings: a scenario's `[channel]` section and the flags that set it
//! (`--loss`, `--burst`, `--delay`, `--cut`, `--partition`, `--channel FILE`), parsed
//! and range-checked. The bridge's radio channel plays them.

use convoy_proto::VehicleId;
use serde::{Deserialize, Serialize};
use std::str::FromStr;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelSettings {
    /// Independent loss probability per link and beacon.
    pub loss: f64,
    /// Gilbert-Elliott bursts.
    pub burst: Option<Burst>,
    /// Steps between a beacon's sending and its arrival.
    pub delay: u32,
    /// Scheduled cuts: every link of a vehicle, or both links of a pair.
    pub cut: Vec<Cut>,
    /// Scheduled partitions: the vehicles of a set hear nobody outside it.
    pub partition: Vec<Partition>,
}

/// A Gilbert-Elliott channel per link: from good to bad with `p_gb` per beacon step,
/// back with `p_bg`; a beacon is lost with `loss_bad` in the bad state and `loss_good`
/// in the good one. The mean loss is `(p_gb·loss_bad + p_bg·loss_good) / (p_gb + p_bg)`,
/// the mean burst `1 / p_bg` beacon steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Burst {
    pub p_gb: f64,
    pub p_bg: f64,
    #[serde(default = "one")]
    pub loss_bad: f64,
    #[serde(default)]
    pub loss_good: f64,
}

fn one() -> f64 {
    1.0
}

/// Who a cut isolates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CutTarget {
    /// The convoy's lead (its front CAV) when the cut starts.
    Lead,
    Vehicle(VehicleId),
}

impl std::fmt::Display for CutTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CutTarget::Lead => f.write_str("lead"),
            CutTarget::Vehicle(v) => write!(f, "{v}"),
        }
    }
}

impl FromStr for CutTarget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "lead" {
            Ok(CutTarget::Lead)
        } else {
            s.parse()
                .map(CutTarget::Vehicle)
                .map_err(|e| format!("{s:?}: {e} (a CAV id or `lead`)"))
        }
    }
}

impl Serialize for CutTarget {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for CutTarget {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// Every link of `vehicle` (or only those between `vehicle` and `with`) is down from
/// `at_s` for `duration_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cut {
    pub vehicle: CutTarget,
    #[serde(default)]
    pub with: Option<CutTarget>,
    pub at_s: f64,
    pub duration_s: f64,
}

impl FromStr for Cut {
    type Err = String;
    /// `VEH[-VEH]@START_S+DURATION_S`, e.g. `lead@8+1`, `veh3-veh5@2.5+0.5`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (who, (at_s, duration_s)) = split_window(s, "VEH[-VEH]@START_S+DURATION_S")?;
        let (vehicle, with) = match who.split_once('-') {
            Some((a, b)) => (a.parse()?, Some(b.parse()?)),
            None => (who.parse()?, None),
        };
        Ok(Cut {
            vehicle,
            with,
            at_s,
            duration_s,
        })
    }
}

/// The `vehicles` hear nobody outside the set, and nobody outside hears them, from
/// `at_s` for `duration_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Partition {
    pub vehicles: Vec<VehicleId>,
    pub at_s: f64,
    pub duration_s: f64,
}

impl FromStr for Partition {
    type Err = String;
    /// `VEH,VEH,…@START_S+DURATION_S`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (who, (at_s, duration_s)) = split_window(s, "VEH,VEH,…@START_S+DURATION_S")?;
        let vehicles = who
            .split(',')
            .map(|v| v.parse().map_err(|e| format!("{v:?}: {e}")))
            .collect::<Result<Vec<VehicleId>, String>>()?;
        Ok(Partition {
            vehicles,
            at_s,
            duration_s,
        })
    }
}

impl FromStr for Burst {
    type Err = String;
    /// `P_GB,P_BG[,LOSS_BAD]`.
    fn from_str(s: &str) -> Result<Self, String> {
        let v = s
            .split(',')
            .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
            .collect::<Result<Vec<f64>, String>>()?;
        match v[..] {
            [p_gb, p_bg] => Ok(Burst {
                p_gb,
                p_bg,
                loss_bad: 1.0,
                loss_good: 0.0,
            }),
            [p_gb, p_bg, loss_bad] => Ok(Burst {
                p_gb,
                p_bg,
                loss_bad,
                loss_good: 0.0,
            }),
            _ => Err(format!("{s:?}: expected P_GB,P_BG[,LOSS_BAD]")),
        }
    }
}

/// `WHO@START+DURATION` → (WHO, (START, DURATION)).
fn split_window<'a>(s: &'a str, form: &str) -> Result<(&'a str, (f64, f64)), String> {
    let bad = || format!("{s:?}: expected {form}");
    let (who, window) = s.split_once('@').ok_or_else(bad)?;
    let (at, dur) = window.split_once('+').ok_or_else(bad)?;
    let at: f64 = at.trim().parse().map_err(|_| bad())?;
    let dur: f64 = dur.trim().parse().map_err(|_| bad())?;
    Ok((who, (at, dur)))
}

impl ChannelSettings {
    /// Whether the channel is range only.
    pub fn is_perfect(&self) -> bool {
        *self == ChannelSettings::default()
    }

    /// Checks every field's range; `cavs` are the run's CAVs.
    pub fn validate(&self, cavs: &[VehicleId]) -> Result<(), String> {
        let probability = |name: &str, p: f64| {
            if (0.0..=1.0).contains(&p) {
                Ok(())
            } else {
                Err(format!(
                    "channel.{name} = {p}: use a probability from 0 to 1"
                ))
            }
        };
        probability("loss", self.loss)?;
        if let Some(b) = &self.burst {
            probability("burst.p_gb", b.p_gb)?;
            probability("burst.p_bg", b.p_bg)?;
            probability("burst.loss_bad", b.loss_bad)?;
            probability("burst.loss_good", b.loss_good)?;
            if b.p_gb + b.p_bg <= 0.0 {
                return Err("channel.burst: p_gb and p_bg cannot both be 0".into());
            }
        }
        if self.delay > 400 {
            return Err(format!(
                "channel.delay = {}: use 0 to 400 steps",
                self.delay
            ));
        }
        let window = |what: &str, at: f64, dur: f64| {
            if at.is_finite() && at >= 0.0 && dur.is_finite() && dur > 0.0 {
                Ok(())
            } else {
                Err(format!(
                    "channel.{what}: at_s {at}, duration_s {dur}: use a finite at_s ≥ 0 and duration_s > 0"
                ))
            }
        };
        let known = |t: &CutTarget| match t {
            CutTarget::Lead => Ok(()),
            CutTarget::Vehicle(v) if cavs.contains(v) => Ok(()),
            CutTarget::Vehicle(v) => Err(format!("channel.cut: {v} is not a CAV of the run")),
        };
        for c in &self.cut {
            window("cut", c.at_s, c.duration_s)?;
            known(&c.vehicle)?;
            if let Some(w) = &c.with {
                known(w)?;
            }
        }
        for p in &self.partition {
            window("partition", p.at_s, p.duration_s)?;
            if p.vehicles.is_empty() {
                return Err("channel.partition: name at least one vehicle".into());
            }
            if let Some(v) = p.vehicles.iter().find(|v| !cavs.contains(v)) {
                return Err(format!("channel.partition: {v} is not a CAV of the run"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(n: u32) -> VehicleId {
        VehicleId::cav(n)
    }

    #[test]
    fn specs_parse_and_bad_ones_say_why() {
        let c: Cut = "veh3-veh5@2.5+0.5".parse().unwrap();
        assert_eq!(c.with, Some(CutTarget::Vehicle(v(5))));
        assert_eq!((c.at_s, c.duration_s), (2.5, 0.5));
        assert_eq!("lead@8+1".parse::<Cut>().unwrap().vehicle, CutTarget::Lead);
        assert!("veh3@8"
            .parse::<Cut>()
            .unwrap_err()
            .contains("START_S+DURATION_S"));
        let p: Partition = "veh1,veh2@1+2".parse().unwrap();
        assert_eq!(p.vehicles, vec![v(1), v(2)]);
        let b: Burst = "0.1,0.4,0.9".parse().unwrap();
        assert_eq!(b.loss_bad, 0.9);
        assert!("0.1".parse::<Burst>().is_err());
        let cavs = [v(1), v(2)];
        let bad = ChannelSettings {
            loss: 1.5,
            ..ChannelSettings::default()
        };
        assert!(bad.validate(&cavs).unwrap_err().contains("channel.loss"));
        let unknown = ChannelSettings {
            cut: vec!["veh9@1+1".parse().unwrap()],
            ..ChannelSettings::default()
        };
        assert!(unknown.validate(&cavs).unwrap_err().contains("veh9"));
    }
}
