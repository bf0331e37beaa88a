//! Helpers for the end-to-end tests: the built binaries, `convoy run` in the
//! background, the processes of a run, results that parse.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The folder of the built binaries (`target/release`): the test executable lives in
/// `target/release/deps`.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    let deps = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    deps.parent().map(Path::to_path_buf).unwrap_or(deps)
}

pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// `$SUMO_HOME`, from the environment or from the pip package.
pub fn sumo_home() -> Result<PathBuf> {
    if let Some(h) = std::env::var_os("SUMO_HOME") {
        return Ok(h.into());
    }
    let out = Command::new("python3")
        .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
        .output()
        .context("python3")?;
    if !out.status.success() {
        bail!("SUMO is not installed: run scripts/setup");
    }
    Ok(PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
}

/// A `convoy` command with SUMO_HOME set.
pub fn convoy() -> Result<Command> {
    let mut c = Command::new(bin("convoy"));
    c.env("SUMO_HOME", sumo_home()?).stdin(Stdio::null());
    Ok(c)
}

/// A fresh folder under the system temp dir.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "convoy-e2e-{name}-{}-{}",
        std::process::id(),
        Instant::now().elapsed().as_nanos()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).ok();
    dir
}

/// Runs `convoy run ARGS --out OUT` to the end; returns (status code, stdout, stderr).
pub fn run_to_end(args: &[&str], out: &Path) -> Result<(i32, String, String)> {
    let output = convoy()?
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .output()
        .context("convoy run")?;
    Ok((
        output.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&output.stdout).into_owned(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    ))
}

/// `convoy run` started in the background.
pub fn spawn_run(args: &[&str], out: &Path) -> Result<Child> {
    convoy()?
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("convoy run")
}

/// Waits for `child` with a timeout; kills it past the timeout.
pub fn wait_with_timeout(child: Child, timeout: Duration) -> Result<(i32, String, String)> {
    let pid = child.id();
    let killer = std::thread::spawn(move || {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if !Path::new(&format!("/proc/{pid}")).exists() {
                return false;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid as i32),
            nix::sys::signal::Signal::SIGKILL,
        );
        true
    });
    let out = child.wait_with_output()?;
    let killed = killer.join().unwrap_or(false);
    if killed {
        bail!("timed out after {timeout:?}");
    }
    Ok((
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

/// Live processes whose command line contains `needle`, as (pid, argv[0] file name).
pub fn processes_with(needle: &str) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return found;
    };
    for e in entries.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        // Zombies keep no command line; skip them.
        let text = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if text.contains(needle) {
            let argv0 = text.split(' ').next().unwrap_or("").to_owned();
            let name = Path::new(&argv0)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            found.push((pid, name));
        }
    }
    found
}

/// Every file under `dir`, recursively.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = e.path();
        if path.is_dir() {
            files.extend(files_under(&path));
        } else {
            files.push(path);
        }
    }
    files
}

/// Polls `f` every 50 ms until it returns `Some`, or fails after `timeout`.
pub fn poll<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> Result<T> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Ok(v);
        }
        if Instant::now() >= deadline {
            bail!("timed out after {timeout:?} waiting for {what}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Lines of `steps.csv` so far.
pub fn csv_lines(out: &Path) -> usize {
    std::fs::read_to_string(out.join("steps.csv"))
        .map(|s| s.lines().count())
        .unwrap_or(0)
}

/// `summary.json`, parsed.
pub fn summary(out: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("summary.json")).context("summary.json")?;
    serde_json::from_str(&text).context("summary.json does not parse")
}

/// Every line of a run's `decisions.jsonl`, parsed.
pub fn decisions(out: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(out.join("decisions.jsonl")).context("decisions.jsonl")?;
    text.lines()
        .map(|l| serde_json::from_str(l).context("decisions.jsonl line"))
        .collect()
}

/// `bus.json` of a run, parsed (`None` until it is written).
fn bus_json(out: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("bus.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The run id and Zenoh endpoint a run writes to `bus.json`.
pub fn bus_of(out: &Path) -> Option<(String, String)> {
    let v = bus_json(out)?;
    Some((
        v["run"].as_str()?.to_owned(),
        v["endpoint"].as_str()?.to_owned(),
    ))
}

/// The certificate folder a secure run gives in `bus.json` (`--tls-dir` of a process
/// started by hand); none for an `--insecure` run.
pub fn tls_dir_of(out: &Path) -> Option<PathBuf> {
    Some(PathBuf::from(bus_json(out)?["tls_dir"].as_str()?))
}

/// [`tls_dir_of`] as flags.
pub fn tls_args_of(out: &Path) -> Vec<String> {
    match tls_dir_of(out) {
        Some(dir) => vec!["--tls-dir".to_owned(), dir.display().to_string()],
        None => Vec::new(),
    }
}

/// Every live process of the run writing to `out`: the bridge and agents (by run id)
/// and SUMO (by its files under `out`).
pub fn fleet_processes(out: &Path) -> Vec<(u32, String)> {
    let mut procs = processes_with(&out.display().to_string());
    if let Some((run, _)) = bus_of(out) {
        for p in processes_with(&format!("--run {run} ")) {
            if !procs.contains(&p) {
                procs.push(p);
            }
        }
    }
    procs
}

/// A child process killed and reaped when dropped, so that a test that fails (panics)
/// leaves no server behind holding its output open.
#[derive(Debug)]
pub struct Reaped(pub Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl std::ops::Deref for Reaped {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for Reaped {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

/// Starts `convoy-fake-llm args…` (an OpenAI-compatible endpoint on a free loopback
/// port); returns it, killed when dropped, with its base URL (`http://127.0.0.1:PORT/v1`).
pub fn fake_llm(args: &[&str]) -> Result<(Reaped, String)> {
    let mut server = Command::new(bin("convoy-fake-llm"))
        .args(args)
        .stdout(Stdio::piped())
        .spawn()?;
    let mut line = String::new();
    let stdout = server.stdout.take().context("convoy-fake-llm's stdout")?;
    std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line)?;
    let port = line
        .trim()
        .strip_prefix("port ")
        .with_context(|| format!("convoy-fake-llm printed {line:?}, not its port"))?
        .to_owned();
    Ok((Reaped(server), format!("http://127.0.0.1:{port}/v1")))
}

/// A hand-written avoid experience for `convoy memory import`: a success whose human
/// message is `description` and the question, answered IDLE, without an embedding (the
/// import embeds it); `step` tells the lines apart in its provenance.
pub fn avoid_experience(description: &str, step: usize) -> serde_json::Value {
    serde_json::json!({
        "task": "Avoid",
        "description": description,
        "human": format!("{description}Which action do you take?"),
        "response": "The lane ahead is clear enough.\n#### 1",
        "action": "Idle",
        "outcome": "success",
        "provenance": {"run": "hand", "episode": 0, "vehicle": "veh7", "step": step, "backend": "rules"},
    })
}
