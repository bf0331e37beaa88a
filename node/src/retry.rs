//! Retry arithmetic shared by every client that retries with exponential backoff (the
//! HTTP transport of the model clients, and the flags' checks of a decision's worst
//! case in `convoy run`, which links no HTTP client).

use std::time::Duration;

/// The worst-case duration of one request with retries with these settings:
/// `(retries + 1) × timeout + backoff × (2^retries − 1)`, saturating.
pub fn worst_case(timeout: Duration, retries: u32, backoff: Duration) -> Duration {
    let requests = retries.saturating_add(1);
    let sleeps = (0..retries).fold(Duration::ZERO, |sum, retry| {
        sum.saturating_add(backoff_before(backoff, retry))
    });
    timeout.saturating_mul(requests).saturating_add(sleeps)
}

/// The wait before retry number `retry` (0-based): `backoff × 2^retry`, saturating.
pub fn backoff_before(backoff: Duration, retry: u32) -> Duration {
    backoff.saturating_mul(1u32.checked_shl(retry).unwrap_or(u32::MAX))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worst_case_counts_every_request_and_wait() {
        let s = Duration::from_secs;
        // 2 × 20 s + 0.5 s.
        assert_eq!(
            worst_case(s(20), 1, Duration::from_millis(500)),
            Duration::from_millis(40_500)
        );
        // 3 × 1 s + (1 + 2) s.
        assert_eq!(worst_case(s(1), 2, s(1)), s(6));
        assert_eq!(worst_case(s(1), 0, s(1)), s(1));
        // Saturates instead of overflowing.
        assert!(worst_case(s(20), 40, Duration::from_millis(500)) > s(1_000_000));
    }
}
