//! `deploy/fleet up --faults FILE`: real faults applied from the host to the fleet's
//! containers on a schedule, while the run goes on (the images stay slim: nothing runs
//! inside them). A fault file is TOML:
//!
//! ```toml
//! [[fault]]
//! at_step = 300          # or at_s = 7.5 (simulated time, from the step reports)
//! target = "veh2"        # a CAV (its agent container), a service, or a container name
//! kind = "disconnect"    # disconnect | loss | pause | stop | kill
//! duration_s = 1.0       # wall time; a kill without one stays dead
//! loss = 0.3             # kind = "loss": the share of packets dropped, each way
//! ```
//!
//! - `disconnect`: `docker network disconnect` of the container, connected again after
//!   the duration (it may come back with another address);
//! - `loss`: an iptables `statistic` rule dropping that share of the packets in and out
//!   of the container's network namespace (through `nsenter`; TCP retransmits, so
//!   expect slow steps, not wrong ones);
//! - `pause`: `docker pause` (the cgroup freezer), then `unpause`;
//! - `stop`: SIGSTOP to the container's process, then SIGCONT;
//! - `kill`: `docker kill`, and `docker start` after the duration if one is given.
//!
//! Every fault applied and reverted, with its steps, goes to `faults.json`.

use super::docker;
use anyhow::{bail, Context, Result};
use convoy_proto::VehicleId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    Disconnect,
    Loss,
    Pause,
    Stop,
    Kill,
}

/// One scheduled fault.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    #[serde(default)]
    pub at_step: Option<u64>,
    #[serde(default)]
    pub at_s: Option<f64>,
    pub target: String,
    pub kind: FaultKind,
    #[serde(default)]
    pub duration_s: Option<f64>,
    #[serde(default)]
    pub loss: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FaultFile {
    #[serde(default)]
    fault: Vec<FaultSpec>,
}

/// What became of one fault, in `faults.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Applied {
    pub spec: FaultSpec,
    pub container: Option<String>,
    /// The step of the last report when it was applied, and when reverted.
    pub applied_step: Option<u64>,
    pub reverted_step: Option<u64>,
    /// Wall time it was in effect, s.
    pub held_s: Option<f64>,
    pub error: Option<String>,
}

#[derive(Debug)]
enum State {
    Pending,
    Active { since: Instant, container: String },
    Done,
}

/// The schedule of one fleet.
#[derive(Debug)]
pub struct Schedule {
    network: String,
    faults: Vec<(State, Applied)>,
}

impl Schedule {
    /// Reads and checks a fault file; `network` is the fleet's docker network.
    pub fn load(path: &Path, network: String) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the fault file {}", path.display()))?;
        let file: FaultFile = toml::from_str(&text)
            .with_context(|| format!("malformed fault file {}", path.display()))?;
        for (i, f) in file.fault.iter().enumerate() {
            let at = format!("{}: fault {}", path.display(), i + 1);
            if f.at_step.is_some() == f.at_s.is_some() {
                bail!("{at}: give at_step or at_s, one of them");
            }
            if f.at_s.is_some_and(|t| !(t.is_finite() && t >= 0.0)) {
                bail!("{at}: at_s must be a time ≥ 0 s");
            }
            match f.duration_s {
                Some(d) if !(d.is_finite() && d > 0.0 && d <= 3600.0) => {
                    bail!("{at}: duration_s must be in (0, 3600] s")
                }
                None if f.kind != FaultKind::Kill => {
                    bail!("{at}: a {:?} fault needs duration_s", f.kind)
                }
                _ => {}
            }
            match (f.kind, f.loss) {
                (FaultKind::Loss, Some(p)) if (0.0..=1.0).contains(&p) => {}
                (FaultKind::Loss, _) => bail!("{at}: a loss fault needs loss, 0 to 1"),
                (_, Some(_)) => bail!("{at}: loss goes with kind = \"loss\" only"),
                _ => {}
            }
            if f.target.is_empty() {
                bail!("{at}: name a target (veh3, bridge, memory, router, or a container)");
            }
        }
        Ok(Self {
            network,
            faults: file
                .fault
                .into_iter()
                .map(|spec| {
                    (
                        State::Pending,
                        Applied {
                            spec,
                            container: None,
                            applied_step: None,
                            reverted_step: None,
                            held_s: None,
                            error: None,
                        },
                    )
                })
                .collect(),
        })
    }

    /// Applies the faults that are due at `step` (simulated `time_s`) and reverts those
    /// whose time is up. `containers` are the fleet's (name, service), `claims` which
    /// container holds which CAV. Returns what happened, for the progress line.
    pub fn tick(
        &mut self,
        step: u64,
        time_s: f64,
        containers: &[(String, String)],
        claims: &BTreeMap<String, VehicleId>,
    ) -> Vec<String> {
        let mut said = Vec::new();
        let network = self.network.clone();
        for (state, rec) in &mut self.faults {
            match state {
                State::Pending => {
                    let due = rec.spec.at_step.map_or_else(
                        || rec.spec.at_s.is_some_and(|t| time_s + 1e-9 >= t),
                        |s| step >= s,
                    );
                    if !due {
                        continue;
                    }
                    rec.applied_step = Some(step);
                    let Some(container) = resolve(&rec.spec.target, containers, claims) else {
                        rec.error = Some(format!("no container is {}", rec.spec.target));
                        said.push(format!("fault on {}: no such container", rec.spec.target));
                        *state = State::Done;
                        continue;
                    };
                    rec.container = Some(container.clone());
                    match apply(&rec.spec, &container, &network) {
                        Ok(()) => {
                            said.push(format!(
                                "fault at step {step}: {:?} of {container}",
                                rec.spec.kind
                            ));
                            *state = match rec.spec.duration_s {
                                Some(_) => State::Active {
                                    since: Instant::now(),
                                    container,
                                },
                                None => State::Done,
                            };
                        }
                        Err(e) => {
                            said.push(format!("fault on {container} failed: {e:#}"));
                            rec.error = Some(format!("{e:#}"));
                            *state = State::Done;
                        }
                    }
                }
                State::Active { since, container } => {
                    let dur = Duration::from_secs_f64(rec.spec.duration_s.unwrap_or(0.0));
                    if since.elapsed() < dur {
                        continue;
                    }
                    let held = since.elapsed().as_secs_f64();
                    let container = container.clone();
                    rec.held_s = Some((held * 1000.0).round() / 1000.0);
                    rec.reverted_step = Some(step);
                    if let Err(e) = revert(&rec.spec, &container, &network) {
                        rec.error = Some(format!("revert: {e:#}"));
                        said.push(format!("reverting the fault on {container} failed: {e:#}"));
                    } else {
                        said.push(format!("fault over at step {step}: {container}"));
                    }
                    *state = State::Done;
                }
                State::Done => {}
            }
        }
        said
    }

    /// Reverts every fault still in effect (the run ended first).
    pub fn finish(&mut self, step: Option<u64>) {
        let network = self.network.clone();
        for (state, rec) in &mut self.faults {
            if let State::Active { since, container } = state {
                rec.held_s = Some((since.elapsed().as_secs_f64() * 1000.0).round() / 1000.0);
                rec.reverted_step = step;
                if let Err(e) = revert(&rec.spec, container, &network) {
                    rec.error = Some(format!("revert: {e:#}"));
                }
                *state = State::Done;
            }
        }
    }

    /// Writes `faults.json`.
    pub fn write(&self, out: &Path) -> Result<()> {
        let all: Vec<&Applied> = self.faults.iter().map(|(_, a)| a).collect();
        let path = out.join("faults.json");
        std::fs::write(&path, serde_json::to_string_pretty(&all)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))
    }
}

/// The container a target names: a CAV's agent, a service's first container, or a
/// container by name.
fn resolve(
    target: &str,
    containers: &[(String, String)],
    claims: &BTreeMap<String, VehicleId>,
) -> Option<String> {
    if let Some((name, _)) = containers.iter().find(|(name, _)| name == target) {
        return Some(name.clone());
    }
    if let Ok(v) = target.parse::<VehicleId>() {
        if let Some(host) = claims.iter().find(|(_, id)| **id == v).map(|(h, _)| h) {
            return Some(host.clone());
        }
    }
    containers
        .iter()
        .find(|(_, service)| service == target)
        .map(|(name, _)| name.clone())
}

/// The process id of a container's main process (for nsenter).
fn pid_of(container: &str) -> Result<String> {
    let pid = docker(&["inspect", "--format", "{{.State.Pid}}", container])?
        .trim()
        .to_owned();
    anyhow::ensure!(
        !pid.is_empty() && pid != "0",
        "{container} has no running process"
    );
    Ok(pid)
}

/// iptables in the container's network namespace: `op` is `-I` (add) or `-D` (remove).
fn loss_rules(container: &str, p: f64, op: &str) -> Result<()> {
    let pid = pid_of(container)?;
    for chain in ["INPUT", "OUTPUT"] {
        let out = Command::new("nsenter")
            .args(["-t", &pid, "-n", "iptables", "-w", op, chain])
            .args(["-m", "statistic", "--mode", "random", "--probability"])
            .arg(p.to_string())
            .args(["-j", "DROP"])
            .stdin(Stdio::null())
            .output()
            .context("cannot run nsenter (util-linux) with iptables")?;
        if !out.status.success() {
            bail!(
                "iptables {op} {chain} in {container}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
    }
    Ok(())
}

fn apply(f: &FaultSpec, container: &str, network: &str) -> Result<()> {
    match f.kind {
        FaultKind::Disconnect => {
            docker(&["network", "disconnect", "--force", network, container]).map(drop)
        }
        FaultKind::Loss => loss_rules(container, f.loss.unwrap_or(0.0), "-I"),
        FaultKind::Pause => docker(&["pause", container]).map(drop),
        FaultKind::Stop => docker(&["kill", "--signal", "STOP", container]).map(drop),
        FaultKind::Kill => docker(&["kill", container]).map(drop),
    }
}

fn revert(f: &FaultSpec, container: &str, network: &str) -> Result<()> {
    match f.kind {
        FaultKind::Disconnect => {
            // The service's name stays its name on the network (the router's is how
            // every client finds it).
            let service = docker(&[
                "inspect",
                "--format",
                "{{index .Config.Labels \"com.docker.compose.service\"}}",
                container,
            ])?;
            docker(&[
                "network",
                "connect",
                "--alias",
                service.trim(),
                network,
                container,
            ])
            .map(drop)
        }
        FaultKind::Loss => loss_rules(container, f.loss.unwrap_or(0.0), "-D"),
        FaultKind::Pause => docker(&["unpause", container]).map(drop),
        FaultKind::Stop => docker(&["kill", "--signal", "CONT", container]).map(drop),
        FaultKind::Kill => docker(&["start", container]).map(drop),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<Schedule> {
        let dir = std::env::temp_dir().join(format!("convoy-faults-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let file = dir.join(format!("f{}.toml", text.len()));
        std::fs::write(&file, text)?;
        Schedule::load(&file, "net".into())
    }

    #[test]
    fn fault_files_are_checked() {
        let ok = load(
            "[[fault]]\nat_step = 300\ntarget = \"veh2\"\nkind = \"disconnect\"\nduration_s = 1.0\n\
             [[fault]]\nat_s = 7.5\ntarget = \"veh4\"\nkind = \"loss\"\nloss = 0.3\nduration_s = 2\n\
             [[fault]]\nat_step = 900\ntarget = \"bridge\"\nkind = \"kill\"\n",
        )
        .unwrap();
        assert_eq!(ok.faults.len(), 3);
        for (bad, why) in [
            (
                "[[fault]]\ntarget = \"veh2\"\nkind = \"pause\"\nduration_s = 1\n",
                "at_step or at_s",
            ),
            (
                "[[fault]]\nat_step = 1\ntarget = \"veh2\"\nkind = \"pause\"\n",
                "needs duration_s",
            ),
            (
                "[[fault]]\nat_step = 1\ntarget = \"veh2\"\nkind = \"loss\"\nduration_s = 1\n",
                "needs loss",
            ),
            (
                "[[fault]]\nat_step = 1\ntarget = \"veh2\"\nkind = \"melt\"\nduration_s = 1\n",
                "malformed",
            ),
        ] {
            let e = format!("{:#}", load(bad).unwrap_err());
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn targets_resolve_to_containers() {
        let containers = vec![
            ("p_agent_1".to_owned(), "agent".to_owned()),
            ("p_bridge_1".to_owned(), "bridge".to_owned()),
        ];
        let claims: BTreeMap<String, VehicleId> = [("p_agent_1".to_owned(), VehicleId::cav(3))]
            .into_iter()
            .collect();
        assert_eq!(
            resolve("veh3", &containers, &claims).as_deref(),
            Some("p_agent_1")
        );
        assert_eq!(
            resolve("bridge", &containers, &claims).as_deref(),
            Some("p_bridge_1")
        );
        assert_eq!(
            resolve("p_bridge_1", &containers, &claims).as_deref(),
            Some("p_bridge_1")
        );
        assert_eq!(resolve("veh4", &containers, &claims), None);
    }
}
