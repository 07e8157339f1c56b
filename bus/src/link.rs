//! Whether a session still reaches the fleet, so that a service can say
//! when it loses its link and when it has it again (a cell records on
//! without a link; the person watching it should know).

use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use zenoh::Session;

/// How often the session's links are looked at: a lost link is said
/// within this long.
pub const LINK_POLL: Duration = Duration::from_millis(500);

/// A change of the session's link to the fleet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkChange {
    /// Its last router or peer is gone.
    Lost,
    /// It reaches one again after being without for `down`.
    Regained { down: Duration },
}

/// Turns observations (linked or not, at a time) into changes. Before the
/// first link nothing is lost: a service that starts without one says so
/// itself.
#[derive(Clone, Copy, Debug, Default)]
pub struct LinkWatch {
    /// A link was seen at least once.
    seen: bool,
    /// When the link was lost, while it is.
    lost_at: Option<Instant>,
}

impl LinkWatch {
    /// The change `linked` at `now` makes, if any.
    pub fn observe(&mut self, linked: bool, now: Instant) -> Option<LinkChange> {
        match (linked, self.lost_at) {
            (true, Some(lost_at)) => {
                self.lost_at = None;
                Some(LinkChange::Regained {
                    down: now.saturating_duration_since(lost_at),
                })
            }
            (true, None) => {
                self.seen = true;
                None
            }
            (false, None) if self.seen => {
                self.lost_at = Some(now);
                Some(LinkChange::Lost)
            }
            (false, _) => None,
        }
    }
}

/// Calls `on_change` each time `session` loses its last link to a router
/// or peer, and each time it has one again, until `shutdown`.
pub async fn watch_link(
    session: &Session,
    shutdown: &CancellationToken,
    mut on_change: impl FnMut(LinkChange),
) {
    let mut watch = LinkWatch::default();
    let mut tick = tokio::time::interval(LINK_POLL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tick.tick() => {}
        }
        let info = session.info();
        let linked =
            info.routers_zid().await.next().is_some() || info.peers_zid().await.next().is_some();
        if let Some(change) = watch.observe(linked, Instant::now()) {
            on_change(change);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lost_link_is_said_once_and_its_return_with_how_long_it_was_down() {
        let start = Instant::now();
        let at = |seconds: u64| start + Duration::from_secs(seconds);
        let mut watch = LinkWatch::default();
        // No link yet at start-up: nothing was lost.
        assert_eq!(watch.observe(false, at(0)), None);
        assert_eq!(watch.observe(true, at(1)), None);
        assert_eq!(watch.observe(true, at(2)), None);
        assert_eq!(watch.observe(false, at(3)), Some(LinkChange::Lost));
        assert_eq!(watch.observe(false, at(4)), None, "said once");
        assert_eq!(
            watch.observe(true, at(10)),
            Some(LinkChange::Regained {
                down: Duration::from_secs(7)
            })
        );
        assert_eq!(watch.observe(true, at(11)), None);
        assert_eq!(watch.observe(false, at(12)), Some(LinkChange::Lost));
    }
}
