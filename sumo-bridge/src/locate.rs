//! Finding SUMO's binaries: `--sumo PATH`, else `$SUMO_HOME/bin/sumo`, else the
//! `eclipse-sumo` pip package's. The `sumo` that
//! pip puts on PATH is a Python wrapper: signals and waits would reach Python, not SUMO,
//! so we never use it.

use std::path::{Path, PathBuf};

/// SUMO could not be found.
#[derive(Debug, thiserror::Error)]
pub enum LocateError {
    #[error("SUMO binary {0} does not exist (run scripts/setup to install SUMO 1.28)")]
    Missing(PathBuf),
    #[error("SUMO not found: SUMO_HOME is not set and no --sumo was given (run scripts/setup, then export SUMO_HOME=$(python3 -c 'import sumo; print(sumo.SUMO_HOME)'))")]
    NoSumoHome,
}

/// SUMO_HOME of the `eclipse-sumo` pip package, when SUMO_HOME is not set.
fn pip_sumo_home() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let home = String::from_utf8(out.stdout).ok()?;
    (out.status.success() && !home.trim().is_empty()).then(|| PathBuf::from(home.trim()))
}

/// The two SUMO programs the bridge needs.
#[derive(Debug, Clone)]
pub struct SumoBinaries {
    pub sumo: PathBuf,
    pub netconvert: PathBuf,
}

impl SumoBinaries {
    /// `explicit` is the path of the `sumo` binary; netconvert is looked up beside it.
    pub fn locate(explicit: Option<&Path>) -> Result<Self, LocateError> {
        let sumo = match explicit {
            Some(p) => p.to_owned(),
            None => match std::env::var_os("SUMO_HOME") {
                Some(home) if !home.is_empty() => PathBuf::from(home).join("bin").join("sumo"),
                _ => pip_sumo_home()
                    .ok_or(LocateError::NoSumoHome)?
                    .join("bin")
                    .join("sumo"),
            },
        };
        if !sumo.is_file() {
            return Err(LocateError::Missing(sumo));
        }
        let netconvert = sumo.with_file_name("netconvert");
        if !netconvert.is_file() {
            return Err(LocateError::Missing(netconvert));
        }
        Ok(Self { sumo, netconvert })
    }
}
