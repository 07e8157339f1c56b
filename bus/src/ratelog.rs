//! Log lines of repeated refusals, at most one per interval per kind.
//!
//! A flood of malformed or refused requests must not become a flood of log
//! lines (disk, and the one line that matters lost among them): the first
//! refusal of a kind is logged, the rest within [`REFUSAL_LOG_INTERVAL`]
//! are only counted, and the next line logged says how many were left out.
//! The pure part ([`RateLimitedLog::admit`]) takes the time as an argument,
//! so it is tested without a clock.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

/// Shortest time between two log lines of one kind of refusal.
pub const REFUSAL_LOG_INTERVAL: Duration = Duration::from_secs(10);

/// One kind's state: when it was last logged and how many were left out
/// since.
#[derive(Clone, Copy, Debug, Default)]
struct Gate {
    last_logged: Option<Instant>,
    left_out: u64,
}

/// Which refusals to log, per kind. `K` is a kind from a closed set (a
/// `&'static str` error kind, a pair of them): the map holds one small
/// entry per kind the code can produce, so it needs no bound of its own.
#[derive(Debug)]
pub struct RateLimitedLog<K> {
    interval: Duration,
    gates: BTreeMap<K, Gate>,
}

impl<K> Default for RateLimitedLog<K> {
    fn default() -> Self {
        RateLimitedLog::new(REFUSAL_LOG_INTERVAL)
    }
}

impl<K> RateLimitedLog<K> {
    /// At most one line per `interval` per kind.
    pub fn new(interval: Duration) -> Self {
        RateLimitedLog {
            interval,
            gates: BTreeMap::new(),
        }
    }
}

impl<K: Ord + Copy> RateLimitedLog<K> {
    /// Whether a refusal of `kind` seen at `now` is to be logged: `Some(n)`
    /// if so, with `n` the refusals of that kind left out since the last
    /// line; `None` if it is only counted. (The count left out after the
    /// last line of a burst is said by the next line of that kind; the
    /// service's counters have the totals.)
    pub fn admit(&mut self, kind: K, now: Instant) -> Option<u64> {
        let gate = self.gates.entry(kind).or_default();
        let due = gate
            .last_logged
            .is_none_or(|last| now.saturating_duration_since(last) >= self.interval);
        if !due {
            gate.left_out += 1;
            return None;
        }
        gate.last_logged = Some(now);
        Some(std::mem::take(&mut gate.left_out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_per_interval_per_kind_with_the_count_left_out() {
        let mut log = RateLimitedLog::new(Duration::from_secs(10));
        let start = Instant::now();
        let at = |seconds: u64| start + Duration::from_secs(seconds);
        assert_eq!(log.admit("bad tag", at(0)), Some(0));
        // A burst: only counted.
        for second in 1..=9 {
            assert_eq!(log.admit("bad tag", at(second)), None);
            assert_eq!(log.admit("bad tag", at(second)), None);
        }
        // Another kind has its own interval.
        assert_eq!(log.admit("too short", at(5)), Some(0));
        assert_eq!(log.admit("too short", at(6)), None);
        // The interval is over: one line, saying how many were left out.
        assert_eq!(log.admit("bad tag", at(10)), Some(18));
        assert_eq!(log.admit("bad tag", at(11)), None);
        // A quiet spell: the next is logged at once, with what was left out.
        assert_eq!(log.admit("bad tag", at(100)), Some(1));
        assert_eq!(log.admit("too short", at(100)), Some(1));
        assert_eq!(log.admit("too short", at(200)), Some(0));
    }
}
