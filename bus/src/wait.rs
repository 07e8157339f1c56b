//! Waiting on state that another service, process or thread owns, from
//! outside it. There is no event to await there (the registry's rollout
//! state, a cell's installed model, a spool's upload marks), so these ask
//! again every `interval` until the answer is yes or `limit` has passed:
//! the one polling rule of the CLI's fleet drivers and of the tests.
//!
//! Inside a service, await the event instead (a channel, a `Notify`, a
//! Zenoh subscriber): nothing here is for the real-time loops.

use std::time::{Duration, Instant};

/// The state waited for did not come within the limit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("not so after {} s", .waited.as_secs_f64())]
pub struct TimedOut {
    /// How long it was waited for.
    pub waited: Duration,
}

/// Asks `check` every `interval` until it gives a value, for at most
/// `limit`. `check` is asked at least once, and once more at the limit,
/// so a state that came during the last pause is not missed.
pub async fn until_some<T>(
    limit: Duration,
    interval: Duration,
    mut check: impl AsyncFnMut() -> Option<T>,
) -> Result<T, TimedOut> {
    let started = Instant::now();
    loop {
        let last_chance = started.elapsed() >= limit;
        if let Some(value) = check().await {
            return Ok(value);
        }
        if last_chance {
            return Err(TimedOut {
                waited: started.elapsed(),
            });
        }
        tokio::time::sleep(interval.min(limit.saturating_sub(started.elapsed()))).await;
    }
}

/// [`until_some`] for a yes-or-no `done`.
pub async fn until(
    limit: Duration,
    interval: Duration,
    mut done: impl AsyncFnMut() -> bool,
) -> Result<(), TimedOut> {
    until_some(limit, interval, async || done().await.then_some(())).await
}

/// Why [`until_ok`] gave up.
#[derive(Debug, thiserror::Error)]
pub enum Waited<E> {
    /// The state did not come within the limit.
    #[error(transparent)]
    TimedOut(TimedOut),
    /// Asking failed: not asked again.
    #[error(transparent)]
    Failed(E),
}

/// [`until_some`] for a `check` that can fail (asking another service):
/// the first error ends the wait with it.
pub async fn until_ok<T, E>(
    limit: Duration,
    interval: Duration,
    mut check: impl AsyncFnMut() -> Result<Option<T>, E>,
) -> Result<T, Waited<E>> {
    match until_some(limit, interval, async || check().await.transpose()).await {
        Ok(asked) => asked.map_err(Waited::Failed),
        Err(timed_out) => Err(Waited::TimedOut(timed_out)),
    }
}

/// [`until_some`] on a thread that may block (a synchronous test, a
/// driver's thread): sleeps between the checks instead of yielding.
pub fn until_some_blocking<T>(
    limit: Duration,
    interval: Duration,
    mut check: impl FnMut() -> Option<T>,
) -> Result<T, TimedOut> {
    let started = Instant::now();
    loop {
        let last_chance = started.elapsed() >= limit;
        if let Some(value) = check() {
            return Ok(value);
        }
        if last_chance {
            return Err(TimedOut {
                waited: started.elapsed(),
            });
        }
        std::thread::sleep(interval.min(limit.saturating_sub(started.elapsed())));
    }
}

/// [`until_some_blocking`] for a yes-or-no `done`.
pub fn until_blocking(
    limit: Duration,
    interval: Duration,
    mut done: impl FnMut() -> bool,
) -> Result<(), TimedOut> {
    until_some_blocking(limit, interval, || done().then_some(()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_state_that_comes_is_seen_and_one_that_does_not_times_out() {
        let mut asked = 0;
        let value = until_some_blocking(Duration::from_secs(5), Duration::from_millis(1), || {
            asked += 1;
            (asked == 3).then_some(asked * 10)
        });
        assert_eq!(value, Ok(30));

        let mut asked = 0;
        let started = Instant::now();
        let never = until_blocking(Duration::from_millis(30), Duration::from_millis(5), || {
            asked += 1;
            false
        });
        let waited = never.unwrap_err().waited;
        assert!(waited >= Duration::from_millis(30), "{waited:?}");
        assert!(started.elapsed() < Duration::from_secs(2));
        // Asked at the start, between the pauses and once at the limit.
        assert!(asked >= 3, "{asked}");
        assert_eq!(
            TimedOut {
                waited: Duration::from_millis(1500)
            }
            .to_string(),
            "not so after 1.5 s"
        );
    }

    #[tokio::test]
    async fn the_async_wait_sees_state_changed_by_another_task() {
        let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let setter = std::sync::Arc::clone(&flag);
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(20)).await;
            setter.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        let mut asked = 0;
        until(
            Duration::from_secs(5),
            Duration::from_millis(2),
            async || {
                asked += 1;
                flag.load(std::sync::atomic::Ordering::SeqCst)
            },
        )
        .await
        .unwrap();
        assert!(asked > 1);
        let never = until(
            Duration::from_millis(20),
            Duration::from_millis(5),
            async || false,
        )
        .await;
        assert!(never.is_err());
        // A check that fails ends the wait with its error, asked once.
        let mut asked = 0;
        let failed = until_ok::<(), _>(
            Duration::from_secs(5),
            Duration::from_millis(2),
            async || {
                asked += 1;
                Err("refused")
            },
        )
        .await;
        assert!(matches!(failed, Err(Waited::Failed("refused"))));
        assert_eq!(asked, 1);
        let late = until_ok::<(), &str>(
            Duration::from_millis(10),
            Duration::from_millis(2),
            async || Ok(None),
        )
        .await;
        assert!(matches!(late, Err(Waited::TimedOut(_))));
    }
}
