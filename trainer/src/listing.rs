//! The episodes the trainer holds as a remote asker sees them
//! ([`JobRequest::Episodes`](vtp_proto::jobs::JobRequest)): each with where
//! it stands, so that an episode still streaming is told from one whose
//! cell went away and from one that was interrupted.

use crate::store::{EpisodeInfo, Store, StoreError};
use std::collections::BTreeSet;
use std::time::UNIX_EPOCH;
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{ARRIVING_WITHIN_MS, EpisodeArrival, EpisodeSummary, MAX_EPISODES_LISTED};

/// Where an episode stands: complete; records within
/// [`ARRIVING_WITHIN_MS`] of `now` (`last_record_unix_ms`: when its file
/// last grew); its cell offline; or interrupted.
pub fn arrival(
    complete: bool,
    last_record_unix_ms: Option<u64>,
    cell_online: bool,
    now_unix_ms: u64,
) -> EpisodeArrival {
    if complete {
        return EpisodeArrival::Complete;
    }
    let recent = last_record_unix_ms
        .is_some_and(|last| now_unix_ms.saturating_sub(last) <= ARRIVING_WITHIN_MS);
    match (recent, cell_online) {
        (true, _) => EpisodeArrival::Arriving,
        (false, false) => EpisodeArrival::CellOffline,
        (false, true) => EpisodeArrival::Interrupted,
    }
}

/// The newest `limit` episodes (at most [`MAX_EPISODES_LISTED`]) of `cell`
/// or of every cell, newest first, `present` being the cells online now.
pub async fn episodes(
    store: &Store,
    cell: Option<&CellId>,
    limit: u32,
    present: &BTreeSet<CellId>,
    now_unix_ms: u64,
) -> Result<Vec<EpisodeSummary>, StoreError> {
    let mut stored = store.episodes(cell).await?;
    newest_first(&mut stored, limit);
    Ok(stored
        .iter()
        .map(|info| {
            let last_record = (!info.complete)
                .then(|| last_write_unix_ms(store, info))
                .flatten();
            summary(
                info,
                arrival(
                    info.complete,
                    last_record,
                    present.contains(&info.cell),
                    now_unix_ms,
                ),
            )
        })
        .collect())
}

/// Keeps the newest `limit` of `episodes` (at most
/// [`MAX_EPISODES_LISTED`]), newest first: by start at the cell, then
/// number (an episode whose start has not arrived sorts as the newest of
/// its cell).
pub fn newest_first(episodes: &mut Vec<EpisodeInfo>, limit: u32) {
    episodes.sort_by_key(|e| std::cmp::Reverse((e.started_unix_ms.unwrap_or(i64::MAX), e.episode)));
    episodes.truncate(limit.min(MAX_EPISODES_LISTED) as usize);
}

/// When the episode's file last grew: the last record the trainer wrote.
fn last_write_unix_ms(store: &Store, info: &EpisodeInfo) -> Option<u64> {
    let modified = std::fs::metadata(store.episode_path(&info.cell, info.episode))
        .and_then(|m| m.modified())
        .ok()?;
    Some(modified.duration_since(UNIX_EPOCH).ok()?.as_millis() as u64)
}

/// The listing row of `info`, standing as `arrival` says.
pub fn summary(info: &EpisodeInfo, arrival: EpisodeArrival) -> EpisodeSummary {
    EpisodeSummary {
        cell: info.cell.clone(),
        episode: info.episode,
        task: info.task.clone(),
        operator: info.operator.clone(),
        started_unix_ms: info.started_unix_ms.map(|t| t.max(0) as u64),
        steps: info.stored_steps,
        duration_ms: info.duration_ns.map(|d| (d.max(0) / 1_000_000) as u64),
        arrival,
        kind: info.kind,
        corrects: info.corrects.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 1_800_000_000_000;

    #[test]
    fn a_complete_episode_is_complete_whatever_else_holds() {
        assert_eq!(arrival(true, None, false, NOW), EpisodeArrival::Complete);
        assert_eq!(
            arrival(true, Some(NOW), true, NOW),
            EpisodeArrival::Complete
        );
    }

    #[test]
    fn recent_records_mean_arriving_even_from_a_cell_just_gone() {
        assert_eq!(
            arrival(false, Some(NOW - 500), true, NOW),
            EpisodeArrival::Arriving
        );
        assert_eq!(
            arrival(false, Some(NOW - ARRIVING_WITHIN_MS), false, NOW),
            EpisodeArrival::Arriving
        );
    }

    #[test]
    fn a_quiet_episode_waits_for_its_cell_or_was_interrupted() {
        let quiet = Some(NOW - ARRIVING_WITHIN_MS - 1);
        assert_eq!(
            arrival(false, quiet, false, NOW),
            EpisodeArrival::CellOffline
        );
        assert_eq!(
            arrival(false, quiet, true, NOW),
            EpisodeArrival::Interrupted
        );
        // No file at all (nothing stored yet) counts as quiet.
        assert_eq!(arrival(false, None, true, NOW), EpisodeArrival::Interrupted);
    }

    #[test]
    fn a_clock_behind_the_file_counts_as_recent() {
        assert_eq!(
            arrival(false, Some(NOW + 5_000), true, NOW),
            EpisodeArrival::Arriving
        );
    }
}
