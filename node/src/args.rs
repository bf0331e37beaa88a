//! Every convoy binary's command line: its own arguments, after the JSON list of
//! arguments in `$CONVOY_ARGS`, if set. A compose service hands its process the run's
//! settings that way (one variable, any characters, no shell quoting); arguments given
//! on the real command line come later and so win (the binaries parse with
//! `args_override_self`).

use std::ffi::OsString;

/// The variable read by [`command_line`].
pub const ENV: &str = "CONVOY_ARGS";

/// argv\[0\], the arguments in `$CONVOY_ARGS`, then argv\[1..\].
pub fn command_line() -> Result<Vec<OsString>, String> {
    let mut argv = std::env::args_os();
    let mut out: Vec<OsString> = argv.next().into_iter().collect();
    out.extend(from_env(std::env::var(ENV).ok().as_deref())?);
    out.extend(argv);
    Ok(out)
}

/// Parses [`command_line`] as `T`; a malformed `$CONVOY_ARGS` is an error line and exit
/// code 2, as a malformed flag is.
pub fn parse<T: clap::Parser>() -> T {
    match command_line() {
        Ok(argv) => T::parse_from(argv),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2)
        }
    }
}

/// The arguments in a `$CONVOY_ARGS` value: a JSON list of strings (empty or unset: none).
pub fn from_env(value: Option<&str>) -> Result<Vec<OsString>, String> {
    match value.map(str::trim) {
        None | Some("") => Ok(Vec::new()),
        Some(text) => serde_json::from_str::<Vec<String>>(text)
            .map(|v| v.into_iter().map(OsString::from).collect())
            .map_err(|e| format!("${ENV} is not a JSON list of strings: {e}")),
    }
}

/// `args` as a `$CONVOY_ARGS` value.
pub fn to_env(args: &[String]) -> String {
    serde_json::to_string(args).unwrap_or_else(|_| "[]".to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_json_list_round_trips_any_characters() {
        let args = vec!["--out".to_owned(), "a b/'c' \"$d\" #e\nf".to_owned()];
        let back: Vec<String> = from_env(Some(&to_env(&args)))
            .unwrap()
            .into_iter()
            .map(|a| a.into_string().unwrap())
            .collect();
        assert_eq!(back, args);
        assert!(from_env(None).unwrap().is_empty());
        assert!(from_env(Some(" ")).unwrap().is_empty());
        assert!(from_env(Some("--llm rules"))
            .unwrap_err()
            .contains("CONVOY_ARGS"));
    }
}
