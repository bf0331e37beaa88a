//! The docker side of the fleet: the engine and docker-compose as commands, a compose
//! project (up, down, its containers), and the guard that takes a project down.

use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `docker args…`; its standard output, or an error with its standard error.
pub fn docker(args: &[&str]) -> Result<String> {
    let out = Command::new("docker")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .context("cannot run docker (is Docker Engine installed?)")?;
    if !out.status.success() {
        bail!(
            "docker {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Checks that the engine answers.
pub fn check_docker() -> Result<()> {
    docker(&["info", "--format", "{{.ServerVersion}}"]).map_err(|e| {
        anyhow::anyhow!(
            "the fleet needs Docker Engine with docker-compose, and the engine does not answer ({e:#}); start it (`service docker start`) and try again"
        )
    })?;
    let v = Command::new("docker-compose")
        .arg("version")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    if !v.is_ok_and(|s| s.success()) {
        bail!("the fleet needs docker-compose (1.29 or later; `apt-get install docker-compose`)");
    }
    Ok(())
}

/// The deploy folder.
pub fn deploy_dir(given: Option<&Path>) -> Result<PathBuf> {
    let candidates = match given {
        Some(d) => vec![d.to_owned()],
        None => vec![
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy"),
            PathBuf::from("deploy"),
        ],
    };
    candidates
        .into_iter()
        .find(|d| d.join("compose.yml").is_file())
        .map(|d| std::path::absolute(&d).unwrap_or(d))
        .context("no deploy/compose.yml found: give --deploy DIR (the project's deploy folder)")
}

/// A compose project of this fleet.
#[derive(Debug)]
pub struct Project {
    pub name: String,
    pub files: Vec<PathBuf>,
    pub env: BTreeMap<String, String>,
}

impl Project {
    pub fn compose(&self, args: &[&str]) -> Command {
        let mut c = Command::new("docker-compose");
        c.arg("--project-name").arg(&self.name);
        for f in &self.files {
            c.arg("--file").arg(f);
        }
        c.args(args).envs(&self.env).stdin(Stdio::null());
        c
    }

    pub fn run(&self, args: &[&str]) -> Result<()> {
        let out = self
            .compose(args)
            .output()
            .context("cannot run docker-compose")?;
        if !out.status.success() {
            bail!(
                "docker-compose {}: {}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(())
    }

    /// Stops and removes the containers and networks (never the memory volume). A
    /// network another project's router is still attached to (a split fleet) is
    /// removed once that router has gone, waiting up to 30 s.
    pub fn down(&self) {
        match self
            .compose(&["down", "--remove-orphans", "--timeout", "3"])
            .output()
        {
            Ok(o) if o.status.success() => tracing::info!(project = %self.name, "fleet down"),
            Ok(o) => tracing::debug!(
                project = %self.name,
                stderr = %String::from_utf8_lossy(&o.stderr).trim(),
                "docker-compose down did not finish"
            ),
            Err(e) => eprintln!("warning: cannot run docker-compose down: {e}"),
        }
        // What `down` left (in CI once a network of the project outlived the command,
        // cause not known; a container not yet removed holds its network): removed by
        // hand until a listing shows none, for up to 30 s.
        let label = format!("label=com.docker.compose.project={}", self.name);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            // A listing that fails is no listing of nothing: tried again.
            let (containers, networks, mut last) = match (
                docker(&["ps", "--all", "--quiet", "--filter", &label]),
                docker(&["network", "ls", "--quiet", "--filter", &label]),
            ) {
                (Ok(c), Ok(n)) if c.trim().is_empty() && n.trim().is_empty() => break,
                (Ok(c), Ok(n)) => (c, n, None),
                (c, n) => {
                    let e = c
                        .as_ref()
                        .err()
                        .or(n.as_ref().err())
                        .map(|e| format!("{e:#}"));
                    (c.unwrap_or_default(), n.unwrap_or_default(), e)
                }
            };
            for id in containers.split_whitespace() {
                if let Err(e) = docker(&["rm", "--force", id]) {
                    last = Some(format!("{e:#}"));
                }
            }
            for net in networks.split_whitespace() {
                if let Err(e) = docker(&["network", "rm", net]) {
                    last = Some(format!("{e:#}"));
                }
            }
            if Instant::now() >= deadline {
                eprintln!(
                    "warning: cannot take {} down: left containers [{}] networks [{}]{}",
                    self.name,
                    containers.split_whitespace().collect::<Vec<_>>().join(" "),
                    networks.split_whitespace().collect::<Vec<_>>().join(" "),
                    last.map(|e| format!(" ({e})")).unwrap_or_default()
                );
                break;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    /// The project's containers: (id, name, service).
    pub fn containers(&self) -> Result<Vec<(String, String, String)>> {
        let label = format!("label=com.docker.compose.project={}", self.name);
        let out = docker(&[
            "ps",
            "--all",
            "--no-trunc",
            "--filter",
            &label,
            "--format",
            "{{.ID}} {{.Names}} {{.Label \"com.docker.compose.service\"}}",
        ])?;
        let mut v: Vec<(String, String, String)> = out
            .lines()
            .filter_map(|l| {
                let mut f = l.split_whitespace();
                Some((
                    f.next()?.to_owned(),
                    f.next()?.to_owned(),
                    f.next()?.to_owned(),
                ))
            })
            .collect();
        v.sort_by(|a, b| a.1.cmp(&b.1));
        Ok(v)
    }
}

/// Takes the fleet down when dropped: on success, failure and Ctrl-C alike.
#[derive(Debug)]
pub struct Down<'a>(pub &'a Project);

impl Drop for Down<'_> {
    fn drop(&mut self) {
        self.0.down();
    }
}
