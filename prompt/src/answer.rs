//! Reading a model's answer: the action is the integer after the last `####` (SPEC §5),
//! read our way ([`parse`]) or the authors' way ([`parse_theirs`], [`checker_theirs`]).

use convoy_proto::Action;

/// Why an answer names no action.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AnswerError {
    #[error("the answer has no `####`")]
    NoMarker,
    #[error("no action id after the last `####`")]
    NoNumber,
    #[error("action id {0} is not one of 0-4")]
    OutOfRange(String),
    /// Their parse: Python's `int()` refuses the text.
    #[error(
        "`{0}` is not an integer (their parse: Python's int() of the part after the last `####`)"
    )]
    NotAnInteger(String),
}

/// The action id after the last `####`: leading spaces and markup (`*`, `` ` ``, `:`,
/// `[`, `<`, `(`, `#`, `=`) are skipped, then the digits are read; anything after them
/// is ignored. A decimal, or an id outside 0-4, is an error.
pub fn parse(answer: &str) -> Result<Action, AnswerError> {
    let (_, tail) = answer.rsplit_once("####").ok_or(AnswerError::NoMarker)?;
    let tail = tail.trim_start_matches(|c: char| {
        c.is_whitespace() || matches!(c, '*' | '`' | ':' | '[' | '<' | '(' | '#' | '=')
    });
    let digits: String = tail.chars().take_while(char::is_ascii_digit).collect();
    if digits.is_empty() {
        return Err(AnswerError::NoNumber);
    }
    // A decimal is no id.
    let mut rest = tail[digits.len()..].chars();
    if rest.next() == Some('.') && rest.next().is_some_and(|c| c.is_ascii_digit()) {
        return Err(AnswerError::OutOfRange(format!("{digits}.…")));
    }
    digits
        .parse::<u8>()
        .ok()
        .and_then(Action::from_id)
        .ok_or(AnswerError::OutOfRange(digits.chars().take(12).collect()))
}

/// The id the answer names, in range or not (for the log's `raw_action`).
pub fn raw_id(answer: &str) -> Option<u8> {
    raw_of(&parse(answer))
}

/// The id a reading of an answer found, in range or not.
pub fn raw_of(read: &Result<Action, AnswerError>) -> Option<u8> {
    match read {
        Ok(a) => Some(a.id()),
        Err(AnswerError::OutOfRange(s)) => s.parse::<u8>().ok(),
        Err(_) => None,
    }
}

/// Longest part of a refused answer an error quotes, characters.
const QUOTE_CAP: usize = 24;

/// Their parse (`reasoning/decisionMaker.py:80-85`): `int()` of the answer's part after
/// its last `####` (the whole answer when it has none, as Python's `split` gives it),
/// then an id outside 0-4 refused. `int()` takes white space around the number, a sign,
/// leading zeros and single underscores between digits (`" +0_3\n"` is 3) and nothing
/// else: `#### **1**`, `#### 1.` and `#### 1 (IDLE)` are refused, where [`parse`] reads
/// them; a bare `1` is read, where [`parse`] wants the marker. One difference is left:
/// `int()` also reads decimal digits of other scripts (`٣`); this reads ASCII digits.
pub fn parse_theirs(answer: &str) -> Result<Action, AnswerError> {
    let id = python_int(after_last_marker(answer))?;
    u8::try_from(id)
        .ok()
        .and_then(Action::from_id)
        .ok_or_else(|| AnswerError::OutOfRange(id.to_string()))
}

/// Their reading of their checker's answer (`reasoning/decisionMaker.py:112`): `int()`
/// of the part after the last `####`, with no range check; an id outside 0-4 matches
/// none of their decoder's branches (`sumo/mutilEnv.py:77-89`), so the CAV keeps its
/// targets: IDLE. `Err` where their `int()` raises (the exception ends their run;
/// the caller decides what ours does).
pub fn checker_theirs(answer: &str) -> Result<(Action, i128), AnswerError> {
    let id = python_int(after_last_marker(answer))?;
    let action = u8::try_from(id)
        .ok()
        .and_then(Action::from_id)
        .unwrap_or(Action::Idle);
    Ok((action, id))
}

fn after_last_marker(answer: &str) -> &str {
    answer.rsplit_once("####").map_or(answer, |(_, t)| t)
}

/// Python's `int(text)` for base 10, saturated to `i128` (an id that long is out of
/// range either way).
fn python_int(text: &str) -> Result<i128, AnswerError> {
    let refused = || AnswerError::NotAnInteger(text.trim().chars().take(QUOTE_CAP).collect());
    let t = text.trim();
    let (negative, digits) = match t.as_bytes().first() {
        Some(b'-') => (true, &t[1..]),
        Some(b'+') => (false, &t[1..]),
        _ => (false, t),
    };
    // Digits, with single underscores between them.
    let b = digits.as_bytes();
    let well_formed = !b.is_empty()
        && b[0].is_ascii_digit()
        && b[b.len() - 1].is_ascii_digit()
        && b.iter().all(|c| c.is_ascii_digit() || *c == b'_')
        && !digits.contains("__");
    if !well_formed {
        return Err(refused());
    }
    let value = b
        .iter()
        .filter(|c| c.is_ascii_digit())
        .fold(0_i128, |v, c| {
            v.saturating_mul(10).saturating_add(i128::from(c - b'0'))
        });
    Ok(if negative { -value } else { value })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_id_after_the_last_marker() {
        assert_eq!(parse("Keep going.\n#### 1"), Ok(Action::Idle));
        assert_eq!(parse("#### 4 first\nthen\n#### 3"), Ok(Action::Accelerate));
        assert_eq!(parse("#### **0**"), Ok(Action::Left));
        assert_eq!(parse("####2."), Ok(Action::Right));
        assert_eq!(parse("#### `4` (decelerate)"), Ok(Action::Decelerate));
    }

    #[test]
    fn refuses_what_is_not_an_id() {
        assert_eq!(parse("I would turn left: 0"), Err(AnswerError::NoMarker));
        assert_eq!(parse("#### left"), Err(AnswerError::NoNumber));
        assert_eq!(parse("####"), Err(AnswerError::NoNumber));
        assert_eq!(parse("#### -1"), Err(AnswerError::NoNumber));
        assert_eq!(parse("#### 7"), Err(AnswerError::OutOfRange("7".into())));
        assert_eq!(parse("#### 12"), Err(AnswerError::OutOfRange("12".into())));
        assert!(matches!(parse("#### 1.5"), Err(AnswerError::OutOfRange(_))));
        let huge = format!("#### {}", "9".repeat(10_000));
        assert!(matches!(parse(&huge), Err(AnswerError::OutOfRange(s)) if s.len() == 12));
        assert_eq!(raw_id("#### 7"), Some(7));
        assert_eq!(raw_id("#### 3"), Some(3));
        assert_eq!(raw_id("nothing"), None);
    }

    #[test]
    fn their_parse_is_pythons_int_of_the_last_part() {
        // What int() reads.
        assert_eq!(parse_theirs("Keep going.\n#### 1"), Ok(Action::Idle));
        assert_eq!(
            parse_theirs("#### 4 first\n#### 3\n"),
            Ok(Action::Accelerate)
        );
        assert_eq!(
            parse_theirs("2"),
            Ok(Action::Right),
            "no marker: the whole answer"
        );
        assert_eq!(parse_theirs("#### +0_3 "), Ok(Action::Accelerate));
        assert_eq!(parse_theirs("####\t-0"), Ok(Action::Left));
        assert_eq!(parse_theirs("#### 004"), Ok(Action::Decelerate));
        // What it refuses, and ours reads.
        for refused in [
            "#### **0**",
            "####2.",
            "#### `4` (decelerate)",
            "#### 1 (IDLE)",
        ] {
            assert!(parse(refused).is_ok(), "{refused}");
            assert!(
                matches!(parse_theirs(refused), Err(AnswerError::NotAnInteger(_))),
                "{refused}"
            );
        }
        for refused in [
            "#### left",
            "####",
            "I would turn left: 0",
            "#### 1__0",
            "#### _1",
            "#### 1_",
            "#### 1.5",
            "#### --1",
        ] {
            assert!(
                matches!(parse_theirs(refused), Err(AnswerError::NotAnInteger(_))),
                "{refused}"
            );
        }
        // In range or not: as int() then their range check.
        assert_eq!(
            parse_theirs("#### 7"),
            Err(AnswerError::OutOfRange("7".into()))
        );
        assert_eq!(
            parse_theirs("#### -1"),
            Err(AnswerError::OutOfRange("-1".into()))
        );
        let huge = format!("#### {}", "9".repeat(10_000));
        assert_eq!(
            parse_theirs(&huge),
            Err(AnswerError::OutOfRange(i128::MAX.to_string()))
        );
        assert_eq!(raw_of(&parse_theirs("#### 7")), Some(7));
        assert_eq!(raw_of(&parse_theirs("#### -1")), None);
        // The error quotes a bounded part.
        let long = format!("#### {}", "x".repeat(1000));
        let e = parse_theirs(&long).unwrap_err().to_string();
        assert!(e.len() < 140, "{e}");
    }

    #[test]
    fn their_checker_reading_keeps_the_targets_for_an_id_out_of_range() {
        assert_eq!(checker_theirs("#### 4"), Ok((Action::Decelerate, 4)));
        assert_eq!(checker_theirs("0"), Ok((Action::Left, 0)));
        assert_eq!(checker_theirs("#### 7"), Ok((Action::Idle, 7)));
        assert_eq!(checker_theirs("#### -3"), Ok((Action::Idle, -3)));
        assert!(matches!(
            checker_theirs("#### four"),
            Err(AnswerError::NotAnInteger(_))
        ));
    }
}
