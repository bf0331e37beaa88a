//! [`SumoProcess`]: the SUMO child process, its captured stderr, and the first
//! connection to it.
//!
//! Spawn `$SUMO_HOME/bin/sumo` itself, not the Python wrapper pip puts on PATH, so that
//! kill and wait reach SUMO (TRACI.md).

use std::fs::File;
use std::io;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::thread;
use std::time::{Duration, Instant};

use super::client::Client;
use super::{Result, TraciError};

/// How often to retry connecting while SUMO starts.
const POLL: Duration = Duration::from_millis(50);
/// Lines of stderr quoted in errors.
const TAIL_LINES: usize = 20;

pub use convoy_node::bus::free_port;

/// A running SUMO. Dropping it kills and reaps the child if it is still running.
#[derive(Debug)]
pub struct SumoProcess {
    child: Child,
    stderr_path: PathBuf,
    port: u16,
}

impl SumoProcess {
    /// Spawn `binary` with `args` plus `--remote-port port` (stdout to null, stderr to
    /// `stderr_path`), poll-connect to 127.0.0.1:`port` every 50 ms while checking the
    /// child is alive, all within `timeout`, then getVersion.
    pub fn start(
        binary: &Path,
        args: &[String],
        port: u16,
        stderr_path: &Path,
        timeout: Duration,
    ) -> Result<(SumoProcess, Client)> {
        if !binary.is_file() {
            return Err(not_installed(binary, io::ErrorKind::NotFound.into()));
        }
        let stderr = File::create(stderr_path).map_err(|e| {
            TraciError::io(
                format!("creating SUMO's stderr file {}", stderr_path.display()),
                e,
            )
        })?;
        let child = Command::new(binary)
            .args(args)
            .arg("--remote-port")
            .arg(port.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .map_err(|e| match e.kind() {
                io::ErrorKind::NotFound | io::ErrorKind::PermissionDenied => {
                    not_installed(binary, e)
                }
                _ => TraciError::io(format!("starting SUMO {}", binary.display()), e),
            })?;
        let mut process = SumoProcess {
            child,
            stderr_path: stderr_path.to_owned(),
            port,
        };
        tracing::debug!(pid = process.pid(), port, "SUMO started");
        let connected = process.connect(timeout).and_then(|mut client| {
            client.get_version()?;
            Ok(client)
        });
        match connected {
            Ok(client) => Ok((process, client)),
            Err(e) => Err(process.explain(e)),
        }
    }

    /// A stderr path in the system temp dir for a SUMO on `port`, for callers that do
    /// not keep their own.
    pub fn temp_stderr_path(port: u16) -> PathBuf {
        std::env::temp_dir().join(format!("convoy-sumo-{}-{port}.log", std::process::id()))
    }

    /// Turn a transport error into [`TraciError::SumoExited`] (with the stderr tail)
    /// when SUMO has exited or exits within a second: after a failed `load`, a crash or
    /// a kill, the socket error alone says nothing about why. Other errors pass through.
    pub fn explain(&mut self, err: TraciError) -> TraciError {
        if !err.is_fatal() {
            return err;
        }
        match self.wait_timeout(Duration::from_secs(1)) {
            Ok(Some(status)) => TraciError::SumoExited {
                status: status.to_string(),
                stderr_tail: self.stderr_tail(TAIL_LINES),
            },
            _ => err,
        }
    }

    fn connect(&mut self, timeout: Duration) -> Result<Client> {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, self.port));
        let deadline = Instant::now() + timeout;
        loop {
            self.check_alive()?;
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                tracing::warn!(
                    port = self.port,
                    stderr = %self.stderr_tail(TAIL_LINES),
                    "SUMO did not accept a TraCI connection in time"
                );
                return Err(TraciError::Timeout);
            }
            match Client::connect(addr, left.min(Duration::from_secs(1))) {
                Ok(client) => return Ok(client),
                Err(e) => tracing::trace!(error = %e, "SUMO not listening yet"),
            }
            thread::sleep(POLL.min(deadline.saturating_duration_since(Instant::now())));
        }
    }

    /// `SumoExited` if the child has exited.
    pub fn check_alive(&mut self) -> Result<()> {
        match self.try_wait()? {
            None => Ok(()),
            Some(status) => Err(TraciError::SumoExited {
                status: status.to_string(),
                stderr_tail: self.stderr_tail(TAIL_LINES),
            }),
        }
    }

    fn try_wait(&mut self) -> Result<Option<ExitStatus>> {
        self.child
            .try_wait()
            .map_err(|e| TraciError::io("checking whether SUMO is still running", e))
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The port SUMO listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Where SUMO's stderr goes.
    pub fn stderr_path(&self) -> &Path {
        &self.stderr_path
    }

    /// Kill SUMO (if still running) and reap it.
    pub fn kill(&mut self) -> Result<ExitStatus> {
        if let Some(status) = self.try_wait()? {
            return Ok(status);
        }
        // Ignored: it may have exited between the check and the kill; wait tells.
        let _ = self.child.kill();
        self.child
            .wait()
            .map_err(|e| TraciError::io("waiting for killed SUMO", e))
    }

    /// Wait up to `timeout` for SUMO to exit; `None` if it is still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Result<Option<ExitStatus>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.try_wait()? {
                return Ok(Some(status));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            thread::sleep(left.min(Duration::from_millis(10)));
        }
    }

    /// The last `n_lines` lines SUMO wrote to stderr ("" if none or unreadable).
    pub fn stderr_tail(&self, n_lines: usize) -> String {
        tail(&self.stderr_path, n_lines)
    }
}

impl Drop for SumoProcess {
    fn drop(&mut self) {
        if let Err(e) = self.kill() {
            tracing::warn!(error = %e, pid = self.pid(), "could not kill SUMO");
        }
    }
}

fn not_installed(binary: &Path, source: io::Error) -> TraciError {
    TraciError::io(
        format!(
            "SUMO binary {} cannot be run: SUMO is not installed there (run scripts/setup, \
             or point SUMO_HOME at an eclipse-sumo install)",
            binary.display()
        ),
        source,
    )
}

/// The last `n` lines of the file at `path`, lossily decoded.
fn tail(path: &Path, n: usize) -> String {
    let Ok(bytes) = std::fs::read(path) else {
        return String::new();
    };
    let text = String::from_utf8_lossy(&bytes);
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_binary_names_the_path_and_says_not_installed() {
        let bin = Path::new("/definitely/not/here/sumo");
        let dir = std::env::temp_dir();
        let stderr = dir.join(format!("convoy-traci-missing-{}.log", std::process::id()));
        let err = SumoProcess::start(bin, &[], 1, &stderr, Duration::from_secs(1))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("/definitely/not/here/sumo"), "{err}");
        assert!(err.contains("not installed"), "{err}");
    }

    #[test]
    fn a_child_that_exits_early_is_reported_with_its_stderr() {
        let dir = std::env::temp_dir();
        let stderr = dir.join(format!("convoy-traci-exit-{}.log", std::process::id()));
        let args = ["-c".to_owned(), "echo boom >&2; exit 3".to_owned()];
        let res = SumoProcess::start(
            Path::new("/bin/sh"),
            &args,
            1,
            &stderr,
            Duration::from_secs(5),
        );
        let _ = std::fs::remove_file(&stderr);
        match res {
            Err(TraciError::SumoExited {
                status,
                stderr_tail,
            }) => {
                assert!(status.contains('3'), "{status}");
                assert_eq!(stderr_tail, "boom");
            }
            other => unreachable!("expected SumoExited, got {other:?}"),
        }
    }

    #[test]
    fn tail_keeps_the_last_lines() -> io::Result<()> {
        let path =
            std::env::temp_dir().join(format!("convoy-traci-tail-{}.log", std::process::id()));
        std::fs::write(&path, "a\nb\nc\n")?;
        assert_eq!(tail(&path, 2), "b\nc");
        assert_eq!(tail(&path, 10), "a\nb\nc");
        std::fs::remove_file(&path)?;
        assert_eq!(tail(&path, 2), "");
        Ok(())
    }
}
