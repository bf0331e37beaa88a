//! The local fleet: the bridge and one agent per CAV as child processes, each in its
//! own process group (so a terminal's Ctrl-C reaches the coordinator only, which then
//! shuts them down in order), its standard error kept in `logs/<name>.log`.

use anyhow::{Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// One child process.
#[derive(Debug)]
pub struct Member {
    pub name: String,
    child: Child,
    log: PathBuf,
    exited: Option<ExitStatus>,
}

impl Member {
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The last non-empty line of its log: usually its error.
    pub fn last_error(&self) -> String {
        last_error(&self.log)
    }
}

/// The last line of a log that mentions an error, else its last non-empty line.
pub fn last_error(log: &Path) -> String {
    let Ok(file) = File::open(log) else {
        return String::new();
    };
    let lines: Vec<String> = BufReader::new(file)
        .lines()
        .map_while(|l| l.ok())
        .filter(|l| !l.trim().is_empty())
        .collect();
    let pick = lines
        .iter()
        .rev()
        .find(|l| l.contains("error"))
        .or(lines.last());
    pick.cloned().unwrap_or_default()
}

/// Where the binaries live: beside the running `convoy`.
pub fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    Ok(exe
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from(".")))
}

/// Replaces this process with `bin subcommand args…` from beside the running `convoy`
/// (`convoy memory stats` is `convoy-memory stats`): the tools that link the model or
/// the store live in the binaries that need them.
pub fn hand_on(bin: &str, subcommand: &str, args: &[String]) -> Result<std::process::ExitCode> {
    let program = bin_dir()?.join(bin);
    if !program.is_file() {
        anyhow::bail!(
            "{} not found (build it with `cargo build --release`, or run scripts/setup)",
            program.display()
        );
    }
    let err = Command::new(&program).arg(subcommand).args(args).exec();
    Err(anyhow::anyhow!("cannot run {}: {err}", program.display()))
}

/// The bridge and the agents.
#[derive(Debug, Default)]
pub struct Fleet {
    pub members: Vec<Member>,
}

impl Fleet {
    /// Starts `program args…` as `name`, standard error to `logs/<name>.log`.
    pub fn spawn(
        &mut self,
        name: &str,
        program: &Path,
        args: &[String],
        logs: &Path,
    ) -> Result<()> {
        if !program.is_file() {
            anyhow::bail!(
                "{} not found (build it with `cargo build --release`, or run scripts/setup)",
                program.display()
            );
        }
        std::fs::create_dir_all(logs)
            .with_context(|| format!("cannot create {}", logs.display()))?;
        let log = logs.join(format!("{name}.log"));
        let err = File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let child = Command::new(program)
            .args(args)
            // A child gets its settings from its command line, not from ours (nor
            // another process's certificate from our environment).
            .env_remove(convoy_node::args::ENV)
            .env_remove("CONVOY_TLS_DIR")
            .env_remove("CONVOY_TLS_NAME")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .process_group(0)
            .spawn()
            .with_context(|| format!("cannot start {}", program.display()))?;
        self.members.push(Member {
            name: name.to_owned(),
            child,
            log,
            exited: None,
        });
        Ok(())
    }

    /// Members that exited since the last call, with their status.
    pub fn reap(&mut self) -> Vec<(String, ExitStatus, String)> {
        let mut gone = Vec::new();
        for m in &mut self.members {
            if m.exited.is_some() {
                continue;
            }
            if let Ok(Some(status)) = m.child.try_wait() {
                m.exited = Some(status);
                gone.push((m.name.clone(), status, m.last_error()));
            }
        }
        gone
    }

    pub fn get(&self, name: &str) -> Option<&Member> {
        self.members.iter().find(|m| m.name == name)
    }

    /// Asks every member to stop now (SIGTERM: a member that is not meant to exit by
    /// itself, like the memory service), then waits as [`Fleet::stop`] does.
    pub fn terminate(&mut self, grace: Duration) {
        for m in &mut self.members {
            if m.exited.is_none() {
                tracing::debug!(member = %m.name, "terminating");
                let _ = kill(Pid::from_raw(m.child.id() as i32), Signal::SIGTERM);
            }
        }
        self.stop(grace);
    }

    /// Waits up to `grace` for every member to exit, then SIGTERM, then SIGKILL.
    pub fn stop(&mut self, grace: Duration) {
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline && self.members.iter_mut().any(|m| m.exited.is_none()) {
            self.reap();
            std::thread::sleep(Duration::from_millis(20));
        }
        for (signal, wait) in [(Signal::SIGTERM, 2), (Signal::SIGKILL, 2)] {
            let mut any = false;
            for m in &mut self.members {
                if m.exited.is_none() {
                    tracing::warn!(member = %m.name, ?signal, "did not exit, signalling");
                    let _ = kill(Pid::from_raw(m.child.id() as i32), signal);
                    any = true;
                }
            }
            if !any {
                return;
            }
            let deadline = Instant::now() + Duration::from_secs(wait);
            while Instant::now() < deadline && self.members.iter_mut().any(|m| m.exited.is_none()) {
                self.reap();
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for m in &mut self.members {
            if m.exited.is_none() && matches!(m.child.try_wait(), Ok(None)) {
                let _ = m.child.kill();
                let _ = m.child.wait();
            }
        }
    }
}
