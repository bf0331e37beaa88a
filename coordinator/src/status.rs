//! One live status line on standard error, for a run's progress and an evaluation's bar:
//! redrawn in place on a terminal, printed as a plain line now and then otherwise
//! (logs stay readable); messages go above it.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

#[derive(Debug)]
pub struct StatusLine {
    enabled: bool,
    tty: bool,
    every: Duration,
    last: Option<Instant>,
}

impl StatusLine {
    /// Redrawn at most every `tty_every` on a terminal, printed at most every
    /// `log_every` otherwise; `enabled: false` draws nothing (messages still print).
    pub fn new(enabled: bool, tty_every: Duration, log_every: Duration) -> Self {
        let tty = std::io::stderr().is_terminal();
        Self {
            enabled,
            tty,
            every: if tty { tty_every } else { log_every },
            last: None,
        }
    }

    /// Whether standard error is a terminal (the line is redrawn in place).
    pub fn tty(&self) -> bool {
        self.tty
    }

    /// Whether a new line would be drawn now.
    pub fn due(&self) -> bool {
        self.enabled && self.last.is_none_or(|t| t.elapsed() >= self.every)
    }

    /// Draws `line` (whether or not it is due: check [`StatusLine::due`] first to
    /// spare formatting it).
    pub fn draw(&mut self, line: &str) {
        if !self.enabled {
            return;
        }
        self.last = Some(Instant::now());
        let mut err = std::io::stderr();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(err, "{line}");
        }
        let _ = err.flush();
    }

    /// A message on its own line, above the status line.
    pub fn message(&self, text: &str) {
        let mut err = std::io::stderr();
        if self.tty && self.enabled {
            let _ = write!(err, "\r\x1b[2K");
        }
        let _ = writeln!(err, "{text}");
    }

    /// Leaves the last status line in place and ends it.
    pub fn finish(&self) {
        if self.tty && self.enabled && self.last.is_some() {
            let _ = writeln!(std::io::stderr());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_at_once_then_at_most_every_interval_and_never_when_disabled() {
        let hour = Duration::from_secs(3600);
        let mut line = StatusLine::new(true, hour, hour);
        assert!(line.due(), "the first line is drawn at once");
        line.draw("step 1");
        assert!(!line.due(), "not again within the interval");
        let mut often = StatusLine::new(true, Duration::ZERO, Duration::ZERO);
        often.draw("step 1");
        assert!(often.due());
        let mut off = StatusLine::new(false, Duration::ZERO, Duration::ZERO);
        assert!(!off.due());
        off.draw("nothing");
        assert!(!off.due() && off.last.is_none());
    }
}
