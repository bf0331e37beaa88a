//! What SUMO reads, generated from a scenario: the network (by `netconvert`), the
//! routes with the environment traffic of a seed, and the configuration. The traffic
//! depends on the seed only: positions, lanes and speed classes are drawn here with
//! [`SplitMix64`], not by SUMO.

use crate::rng::SplitMix64;
use convoy_proto::Lane;
use convoy_scenario::{EnvRoute, Insertion, Scenario};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Why SUMO's files could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error("invalid scenario: {0}")]
    Crowded(String),
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("netconvert failed ({binary}): {message}")]
    Netconvert { binary: PathBuf, message: String },
}

pub type Result<T> = std::result::Result<T, GenerateError>;

/// An environment vehicle at insertion.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvVehicle {
    pub id: String,
    pub lane: Lane,
    pub x: f64,
    pub max_speed: f64,
}

/// The files SUMO needs for one episode.
#[derive(Debug, Clone)]
pub struct SumoFiles {
    pub net: PathBuf,
    pub routes: PathBuf,
    pub config: PathBuf,
}

/// SUMO's files for a scenario.
pub trait Generate {
    /// The environment vehicles of `seed`: lanes uniform, positions uniform on the
    /// first edge with at least `min_clearance` to any vehicle in the same lane (with
    /// `Insertion::Spaced`; with `Insertion::Sumo`, SUMO draws them and this is unused).
    fn env_vehicles(&self, seed: u64) -> Result<Vec<EnvVehicle>>;
    /// Writes the network (once per directory) and the routes and configuration of
    /// `seed` into `dir`.
    fn write_sumo_files(&self, dir: &Path, seed: u64, netconvert: &Path) -> Result<SumoFiles>;
    /// The route file of `seed`: vehicle types, the CAVs, the environment vehicles.
    fn routes_xml(&self, seed: u64) -> Result<String>;
    /// SUMO's configuration of `seed` over the files `net` and `routes` (names in the
    /// same directory): step length, insertion, collisions, the seed.
    fn config_xml(&self, seed: u64, net: &str, routes: &str) -> String;
}

impl Generate for Scenario {
    /// The environment vehicles of `seed`: lanes uniform, positions uniform on the
    /// first edge with at least `min_clearance` to any vehicle in the same lane.
    fn env_vehicles(&self, seed: u64) -> Result<Vec<EnvVehicle>> {
        let t = &self.traffic;
        let mut rng = SplitMix64::new(seed ^ 0x0C0A_0E5E_ED00_0001);
        let mut taken: Vec<(Lane, f64)> = self.slots().iter().map(|s| (s.lane, s.x)).collect();
        let length = 4.0;
        let mut out = Vec::with_capacity(t.env_vehicles as usize);
        for i in 0..t.env_vehicles {
            let mut placed = None;
            for _ in 0..10_000 {
                let lane = rng.below(u64::from(self.road.lanes)) as Lane;
                let x = length + rng.next_f64() * (self.road.first_edge - length - 1.0);
                let free = taken
                    .iter()
                    .all(|&(l, other)| l != lane || (other - x).abs() >= t.min_clearance);
                if free {
                    placed = Some((lane, x));
                    break;
                }
            }
            let Some((lane, x)) = placed else {
                return Err(GenerateError::Crowded(format!(
                    "cannot place {} environment vehicles {} m apart on a {} m, {}-lane edge",
                    t.env_vehicles, t.min_clearance, self.road.first_edge, self.road.lanes
                )));
            };
            let draw = rng.next_f64();
            let mut acc = 0.0;
            let mut max_speed = t.max_speeds.last().map_or(20.0, |p| p[0]);
            for p in &t.max_speeds {
                acc += p[1];
                if draw < acc {
                    max_speed = p[0];
                    break;
                }
            }
            taken.push((lane, x));
            out.push(EnvVehicle {
                id: format!("env{i}"),
                lane,
                x: (x * 100.0).round() / 100.0,
                max_speed,
            });
        }
        out.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.lane.cmp(&b.lane)));
        Ok(out)
    }

    /// Writes the network (once per directory) and the routes and configuration of
    /// `seed` into `dir`.
    fn write_sumo_files(&self, dir: &Path, seed: u64, netconvert: &Path) -> Result<SumoFiles> {
        let write = |path: PathBuf, text: &str| -> Result<PathBuf> {
            std::fs::write(&path, text).map_err(|source| GenerateError::Write {
                path: path.clone(),
                source,
            })?;
            Ok(path)
        };
        std::fs::create_dir_all(dir).map_err(|source| GenerateError::Write {
            path: dir.to_owned(),
            source,
        })?;
        let r = &self.road;
        let nodes = write(
            dir.join("road.nod.xml"),
            &format!(
                "<nodes>\n  <node id=\"n0\" x=\"0\" y=\"0\"/>\n  <node id=\"n1\" x=\"{}\" y=\"0\"/>\n  <node id=\"n2\" x=\"{}\" y=\"0\"/>\n</nodes>\n",
                r.first_edge, r.length
            ),
        )?;
        let edge = |id: &str, from: &str, to: &str| {
            format!(
                "  <edge id=\"{id}\" from=\"{from}\" to=\"{to}\" numLanes=\"{}\" speed=\"{}\" width=\"{}\" spreadType=\"center\"/>\n",
                r.lanes, r.speed_limit, r.lane_width
            )
        };
        let edges = write(
            dir.join("road.edg.xml"),
            &format!(
                "<edges>\n{}{}</edges>\n",
                edge("e0", "n0", "n1"),
                edge("e1", "n1", "n2")
            ),
        )?;
        let net = dir.join("road.net.xml");
        let output = Command::new(netconvert)
            .arg("--node-files")
            .arg(&nodes)
            .arg("--edge-files")
            .arg(&edges)
            .arg("--output-file")
            .arg(&net)
            .args([
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
                // No junction lanes: netconvert gives the straight-through connection
                // at 700 m a 0.1 m internal lane of zero geometric length, and a CAV
                // moved across it by `moveToXY` then reported a speed 4 m/s too high
                // for one step and the excess decaying for several more (the spike of
                // every run's speed plot). The authors' network has none either.
                "--no-internal-links",
                "true",
                "--no-warnings",
                "true",
            ])
            .output()
            .map_err(|e| GenerateError::Netconvert {
                binary: netconvert.to_owned(),
                message: e.to_string(),
            })?;
        if !output.status.success() {
            return Err(GenerateError::Netconvert {
                binary: netconvert.to_owned(),
                message: String::from_utf8_lossy(&output.stderr).trim().to_owned(),
            });
        }
        let routes = write(
            dir.join(format!("seed{seed}.rou.xml")),
            &self.routes_xml(seed)?,
        )?;
        let config = write(
            dir.join(format!("seed{seed}.sumocfg")),
            &self.config_xml(seed, &file_name(&net), &file_name(&routes)),
        )?;
        Ok(SumoFiles {
            net,
            routes,
            config,
        })
    }

    /// SUMO's configuration: the scenario's step length and insertion (the reference's
    /// 10 s depart delay without eager insertion, ours 0 with it), no collision action
    /// or teleport (the referee judges), continuous lane changes.
    fn config_xml(&self, seed: u64, net: &str, routes: &str) -> String {
        format!(
            "<configuration>\n  <input>\n    <net-file value=\"{net}\"/>\n    <route-files value=\"{routes}\"/>\n  </input>\n  <time>\n    <step-length value=\"{}\"/>\n  </time>\n  <processing>\n    <max-depart-delay value=\"{}\"/>\n    <eager-insert value=\"{}\"/>\n    <collision.action value=\"none\"/>\n    <time-to-teleport value=\"-1\"/>\n    <lanechange.duration value=\"1.5\"/>\n  </processing>\n  <random_number>\n    <seed value=\"{seed}\"/>\n  </random_number>\n  <report>\n    <no-warnings value=\"true\"/>\n    <no-step-log value=\"true\"/>\n    <duration-log.disable value=\"true\"/>\n  </report>\n</configuration>\n",
            self.run.dt,
            self.traffic.max_depart_delay,
            self.traffic.eager_insert
        )
    }

    /// The route file of `seed`: vehicle types, the CAVs, the environment vehicles.
    fn routes_xml(&self, seed: u64) -> Result<String> {
        let c = &self.convoy;
        let mut xml = String::from("<routes>\n");
        let _ = writeln!(
            xml,
            "  <vType id=\"cav\" length=\"{}\" width=\"{}\" maxSpeed=\"{}\" accel=\"1.0\" decel=\"{}\" emergencyDecel=\"{}\" sigma=\"0\" tau=\"0.025\" minGap=\"0\" lcKeepRight=\"0\" color=\"yellow\"/>",
            c.length, c.width, c.max_speed, c.decel, c.emergency_decel
        );
        let t = &self.traffic;
        let sumo_draws = t.insertion == Insertion::Sumo;
        if sumo_draws {
            // SUMO draws each vehicle's class from the distribution.
            xml.push_str("  <vTypeDistribution id=\"env\">\n");
        }
        let tau = t.tau.map(|v| format!(" tau=\"{v}\"")).unwrap_or_default();
        for [speed, p] in &t.max_speeds {
            let probability = if sumo_draws {
                format!(" probability=\"{p}\"")
            } else {
                String::new()
            };
            let _ = writeln!(
                xml,
                "  <vType id=\"env{speed}\" carFollowModel=\"IDM\" length=\"4\" width=\"1.8\" accel=\"5\" decel=\"5\" minGap=\"5\" sigma=\"0.5\" maxSpeed=\"{speed}\"{tau} lcCooperative=\"0.2\" lcStrategic=\"0\" lcSpeedGain=\"0\" lcKeepRight=\"0\" color=\"red\"{probability}/>"
            );
        }
        if sumo_draws {
            xml.push_str("  </vTypeDistribution>\n");
        }
        let _ = writeln!(xml, "  <route id=\"road\" edges=\"e0 e1\"/>");
        let env_route = match t.route {
            EnvRoute::Road => "road",
            EnvRoute::FirstEdge => {
                let _ = writeln!(xml, "  <route id=\"first\" edges=\"e0\"/>");
                "first"
            }
        };
        for s in self.slots() {
            let _ = writeln!(
                xml,
                "  <vehicle id=\"{}\" type=\"cav\" route=\"road\" depart=\"0\" departPos=\"{}\" departLane=\"{}\" departSpeed=\"{}\"/>",
                s.id, s.x, s.lane, c.depart_speed
            );
        }
        if sumo_draws {
            for i in 0..t.env_vehicles {
                let _ = writeln!(
                    xml,
                    "  <vehicle id=\"env{i}\" type=\"env\" route=\"{env_route}\" depart=\"0\" departPos=\"random\" departLane=\"random\" departSpeed=\"max\"/>"
                );
            }
        } else {
            for v in self.env_vehicles(seed)? {
                let _ = writeln!(
                    xml,
                    "  <vehicle id=\"{}\" type=\"env{}\" route=\"{env_route}\" depart=\"0\" departPos=\"{}\" departLane=\"{}\" departSpeed=\"max\"/>",
                    v.id, v.max_speed, v.x, v.lane
                );
            }
        }
        xml.push_str("</routes>\n");
        Ok(xml)
    }
}

/// A path's file name: SUMO resolves the config's paths relative to the config.
fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_depends_on_the_seed_only() {
        let mut s = Scenario::default();
        s.traffic.env_vehicles = 40;
        let a = s.env_vehicles(3).unwrap();
        assert_eq!(a, s.env_vehicles(3).unwrap());
        assert_ne!(a, s.env_vehicles(4).unwrap());
        assert_eq!(a.len(), 40);
        for v in &a {
            assert!(v.x >= 4.0 && v.x < 700.0 && v.lane < 3);
            for w in &a {
                if v.id != w.id && v.lane == w.lane {
                    assert!((v.x - w.x).abs() >= 24.99, "{v:?} {w:?}");
                }
            }
            for c in s.convoy.slots() {
                assert!(c.lane != v.lane || (c.x - v.x).abs() >= 24.99);
            }
        }
        s.traffic.env_vehicles = 1000;
        assert!(s.env_vehicles(1).is_err());
    }

    #[test]
    fn the_reference_config_inserts_late_and_not_eagerly_and_ours_at_once_or_never() {
        let theirs = Scenario::reference().config_xml(7, "road.net.xml", "seed7.rou.xml");
        assert!(
            theirs.contains("<max-depart-delay value=\"10\"/>"),
            "{theirs}"
        );
        assert!(
            theirs.contains("<eager-insert value=\"false\"/>"),
            "{theirs}"
        );
        assert!(
            theirs.contains("<step-length value=\"0.025\"/>"),
            "{theirs}"
        );
        assert!(theirs.contains("<seed value=\"7\"/>"), "{theirs}");
        assert!(
            theirs.contains("<route-files value=\"seed7.rou.xml\"/>"),
            "{theirs}"
        );
        let ours = Scenario::default().config_xml(7, "road.net.xml", "seed7.rou.xml");
        assert!(ours.contains("<max-depart-delay value=\"0\"/>"), "{ours}");
        assert!(ours.contains("<eager-insert value=\"true\"/>"), "{ours}");
    }

    #[test]
    fn the_reference_routes_let_sumo_place_its_traffic_on_the_first_edge() {
        let s = Scenario::reference();
        let xml = s.routes_xml(1).unwrap();
        assert!(xml.contains("<vTypeDistribution id=\"env\">"), "{xml}");
        assert!(xml.contains("maxSpeed=\"22\" tau=\"0.025\""), "{xml}");
        assert!(xml.contains("probability=\"0.6\""), "{xml}");
        assert!(xml.contains("<route id=\"first\" edges=\"e0\"/>"), "{xml}");
        let env: Vec<&str> = xml.lines().filter(|l| l.contains("type=\"env\"")).collect();
        assert_eq!(env.len(), 20);
        assert!(env.iter().all(|l| l.contains("route=\"first\"")
            && l.contains("departPos=\"random\"")
            && l.contains("departLane=\"random\"")));
        assert!(xml.contains("decel=\"50\" emergencyDecel=\"50\""), "{xml}");
        // The default's routes name no distribution, no tau, and one route.
        let ours = Scenario::default().routes_xml(1).unwrap();
        assert!(!ours.contains("vTypeDistribution") && !ours.contains("tau=\"0.025\" lc"));
        assert!(!ours.contains("route=\"first\""));
    }
}
