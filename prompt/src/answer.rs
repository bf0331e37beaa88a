//! Reading a model's answer: the action is the integer after the last `####` (SPEC §5).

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
    match parse(answer) {
        Ok(a) => Some(a.id()),
        Err(AnswerError::OutOfRange(s)) => s.parse::<u8>().ok(),
        Err(_) => None,
    }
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
}
