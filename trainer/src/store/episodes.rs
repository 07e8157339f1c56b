//! Demonstrations in the store: appended record by record, in order,
//! checked, synced, then counted.

use super::group_commit::Position;
use super::{Store, StoreError, io_error, now_unix_ms};
use sqlx::Row;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::PathBuf;
use vtp_proto::ImageSize;
use vtp_proto::episode::{
    EpisodeClass, EpisodeEnd, EpisodeStart, Record, RecordError, RecordKind, Step,
};
use vtp_proto::ids::{CellId, TaskId};
use vtp_proto::stream::{EpisodeDigest, EpisodeHasher};

/// How far an episode has arrived.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeState {
    /// Records stored from index 0 without a gap.
    pub committed_records: u64,
    /// Steps of the episode, once its `End` is stored.
    pub steps: Option<u64>,
    /// Every record stored and the cell's digest matched.
    pub complete: bool,
}

impl EpisodeState {
    /// The `End` record is stored: nothing more will come.
    pub fn ended(&self) -> bool {
        self.steps.is_some()
    }
}

/// What an append did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AppendOutcome {
    /// Records stored from index 0 after this append.
    pub committed_records: u64,
    /// Records skipped because they were already stored.
    pub duplicates: u64,
    /// The `End` record is stored.
    pub ended: bool,
}

/// One demonstration as listed.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeInfo {
    /// The cell that recorded it.
    pub cell: CellId,
    /// Episode number within the cell.
    pub episode: u64,
    /// The task taught (known once the `Start` record is stored).
    pub task: Option<TaskId>,
    /// Who taught it.
    pub operator: Option<String>,
    /// Frame size.
    pub image: Option<ImageSize>,
    /// Wall-clock start at the cell, ms since the Unix epoch.
    pub started_unix_ms: Option<i64>,
    /// Steps stored so far.
    pub stored_steps: u64,
    /// Duration, from the `End` record.
    pub duration_ns: Option<i64>,
    /// Every record stored and the digest verified.
    pub complete: bool,
    /// The verified digest, hex.
    pub digest: Option<String>,
    /// For a correction (a takeover of a playback that stopped short):
    /// what it corrects, in words (`push@3 (no progress)`); `None` for a
    /// demonstration.
    pub corrects: Option<String>,
    /// Demonstration, correction or retake (a demonstration until the
    /// `Start` record is stored).
    pub kind: EpisodeClass,
}

impl Store {
    /// The file holding an episode's records.
    pub fn episode_path(&self, cell: &CellId, episode: u64) -> PathBuf {
        self.root
            .join("episodes")
            .join(cell.as_str())
            .join(format!("{episode:08}.records"))
    }

    /// How far `episode` of `cell` has arrived, if any of it has.
    pub async fn episode_state(
        &self,
        cell: &CellId,
        episode: u64,
    ) -> Result<Option<EpisodeState>, StoreError> {
        let row = sqlx::query(
            "SELECT committed_records, steps, complete FROM episodes WHERE cell = ? AND episode = ?",
        )
        .bind(cell.as_str())
        .bind(episode as i64)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row.map(|row| EpisodeState {
            committed_records: row.get::<i64, _>(0) as u64,
            steps: row.get::<Option<i64>, _>(1).map(|s| s as u64),
            complete: row.get::<i64, _>(2) != 0,
        }))
    }

    /// Stores `framed` records, the first of which has index `first_index`.
    ///
    /// Records already stored are skipped (counted as duplicates); a first
    /// new record past the next expected index is a [`StoreError::Gap`] and
    /// stores nothing. Every record is decoded and checked (checksum,
    /// order, that it belongs to this cell and episode) before any is
    /// written; the file is synced before the new count is committed.
    /// Callers serialise appends to one episode.
    pub async fn append(
        &self,
        cell: &CellId,
        episode: u64,
        first_index: u64,
        mut framed: Vec<Vec<u8>>,
    ) -> Result<AppendOutcome, StoreError> {
        let state = self.episode_state(cell, episode).await?;
        let (committed_records, committed_bytes, mut steps) = match &state {
            Some(_) => {
                let row = sqlx::query(
                    "SELECT committed_records, committed_bytes, steps FROM episodes WHERE cell = ? AND episode = ?",
                )
                .bind(cell.as_str())
                .bind(episode as i64)
                .fetch_one(&self.pool)
                .await?;
                (
                    row.get::<i64, _>(0) as u64,
                    row.get::<i64, _>(1) as u64,
                    row.get::<Option<i64>, _>(2).map(|s| s as u64),
                )
            }
            None => (0, 0, None),
        };
        let batch = check_batch(
            cell,
            episode,
            StoredSoFar {
                records: committed_records,
                ended: steps.is_some(),
            },
            first_index,
            &framed,
        )?;
        let skip = batch.duplicates;
        // Moved, not copied, to the writing thread and back.
        let new = framed.split_off(skip as usize);
        if new.is_empty() {
            return Ok(AppendOutcome {
                committed_records,
                duplicates: skip,
                ended: steps.is_some(),
            });
        }
        let start = batch.start;
        if let Some(end) = &batch.end {
            steps = Some(end.steps);
        }
        let path = self.episode_path(cell, episode);
        // The records' digest goes on from what is committed, taken before
        // the append and put back once its count is committed.
        let mut running = self.take_running_digest(cell, episode, committed_bytes);
        let (written, new) = tokio::task::spawn_blocking({
            let path = path.clone();
            move || (append_synced(&path, committed_bytes, &new), new)
        })
        .await
        .expect("the append thread does not panic");
        let written = written?;
        let committed_records = committed_records + new.len() as u64;
        let committed_bytes = match written {
            Appended::To(bytes) => bytes,
            Appended::FileShort(file_bytes) => {
                self.forget(cell, episode).await?;
                return Err(StoreError::FileShort {
                    cell: cell.clone(),
                    episode,
                    file_bytes,
                    committed_bytes,
                });
            }
        };

        self.group
            .commit(
                &self.pool,
                Position {
                    cell: cell.clone(),
                    episode,
                    first_seen_unix_ms: now_unix_ms(),
                    start,
                    committed_records,
                    committed_bytes,
                    steps,
                    duration_ns: batch.end.map(|end| end.duration_ns as i64),
                },
            )
            .await?;
        if let Some(hasher) = running.as_mut() {
            for record in &new {
                hasher.add(record);
            }
        }
        if let Some(hasher) = running {
            self.put_running_digest(cell, episode, committed_bytes, hasher);
        }
        Ok(AppendOutcome {
            committed_records,
            duplicates: skip,
            ended: steps.is_some(),
        })
    }

    /// Marks an ended episode complete if the digest of its stored records
    /// is the cell's. Returns whether it is complete. On a mismatch the
    /// stored records are forgotten (so they are fetched again) and the
    /// mismatch is an error.
    pub async fn complete(
        &self,
        cell: &CellId,
        episode: u64,
        digest: EpisodeDigest,
    ) -> Result<bool, StoreError> {
        let Some(state) = self.episode_state(cell, episode).await? else {
            return Ok(false);
        };
        if state.complete {
            return Ok(true);
        }
        if !state.ended() {
            return Ok(false);
        }
        let bytes = self.committed_bytes(cell, episode).await?;
        let stored = match self.take_running_digest(cell, episode, bytes) {
            Some(running) if bytes > 0 => running.finish(),
            _ => {
                let path = self.episode_path(cell, episode);
                let cell = cell.clone();
                tokio::task::spawn_blocking(move || digest_of(&path, bytes, &cell, episode))
                    .await
                    .expect("the digest thread does not panic")?
            }
        };
        if stored != digest {
            self.forget(cell, episode).await?;
            return Err(StoreError::BadRecord {
                cell: cell.clone(),
                episode,
                index: 0,
                reason: format!(
                    "the stored episode's digest {} is not the cell's {}; fetching it again",
                    stored.to_hex(),
                    digest.to_hex()
                ),
            });
        }
        sqlx::query(
            "UPDATE episodes SET complete = 1, digest = ?, completed_unix_ms = ?
             WHERE cell = ? AND episode = ?",
        )
        .bind(digest.to_hex())
        .bind(now_unix_ms())
        .bind(cell.as_str())
        .bind(episode as i64)
        .execute(&self.pool)
        .await?;
        Ok(true)
    }

    async fn committed_bytes(&self, cell: &CellId, episode: u64) -> Result<u64, StoreError> {
        let row =
            sqlx::query("SELECT committed_bytes FROM episodes WHERE cell = ? AND episode = ?")
                .bind(cell.as_str())
                .bind(episode as i64)
                .fetch_optional(&self.pool)
                .await?
                .ok_or_else(|| StoreError::NoSuchEpisode {
                    cell: cell.clone(),
                    episode,
                })?;
        Ok(row.get::<i64, _>(0) as u64)
    }

    /// The running digest of `episode` if it covers exactly its first
    /// `committed_bytes` (a fresh one for an empty episode); it is taken
    /// out, so a failed append or a forgotten episode leaves none.
    fn take_running_digest(
        &self,
        cell: &CellId,
        episode: u64,
        committed_bytes: u64,
    ) -> Option<EpisodeHasher> {
        let mut digests = self.digests.lock().unwrap_or_else(|p| p.into_inner());
        match digests.take(&(cell.clone(), episode)) {
            Some((covered, hasher)) if covered == committed_bytes => Some(hasher),
            _ if committed_bytes == 0 => Some(EpisodeHasher::default()),
            _ => None,
        }
    }

    fn put_running_digest(&self, cell: &CellId, episode: u64, covered: u64, hasher: EpisodeHasher) {
        let mut digests = self.digests.lock().unwrap_or_else(|p| p.into_inner());
        digests.put((cell.clone(), episode), covered, hasher);
    }

    /// Resets an episode to nothing stored (its records will be fetched
    /// again from the cell, which keeps them until the episode is complete).
    async fn forget(&self, cell: &CellId, episode: u64) -> Result<(), StoreError> {
        {
            let mut digests = self.digests.lock().unwrap_or_else(|p| p.into_inner());
            digests.take(&(cell.clone(), episode));
        }
        sqlx::query(
            "UPDATE episodes SET committed_records = 0, committed_bytes = 0, steps = NULL,
             duration_ns = NULL, complete = 0, digest = NULL WHERE cell = ? AND episode = ?",
        )
        .bind(cell.as_str())
        .bind(episode as i64)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Every stored episode, of one cell or of all, by cell then episode.
    pub async fn episodes(&self, cell: Option<&CellId>) -> Result<Vec<EpisodeInfo>, StoreError> {
        let rows = sqlx::query(
            "SELECT cell, episode, task, operator, image_width, image_height, started_unix_ms,
             committed_records, steps, duration_ns, complete, digest, corrects, kind
             FROM episodes WHERE (?1 IS NULL OR cell = ?1) ORDER BY cell, episode",
        )
        .bind(cell.map(|c| c.as_str().to_owned()))
        .fetch_all(&self.pool)
        .await?;
        rows.into_iter().map(episode_info).collect()
    }

    /// The complete demonstrations of one cell's task, oldest first.
    pub async fn complete_episodes(
        &self,
        cell: &CellId,
        task: &TaskId,
    ) -> Result<Vec<EpisodeInfo>, StoreError> {
        Ok(self
            .episodes(Some(cell))
            .await?
            .into_iter()
            .filter(|e| e.complete && e.task.as_ref() == Some(task))
            .collect())
    }

    /// The committed steps of an episode, read back and checked.
    pub async fn read_steps(&self, cell: &CellId, episode: u64) -> Result<Vec<Step>, StoreError> {
        let bytes = self.committed_bytes(cell, episode).await?;
        let path = self.episode_path(cell, episode);
        let cell = cell.clone();
        tokio::task::spawn_blocking(move || read_steps(&path, bytes, &cell, episode))
            .await
            .expect("the read thread does not panic")
    }
}

fn episode_info(row: sqlx::sqlite::SqliteRow) -> Result<EpisodeInfo, StoreError> {
    let cell: String = row.get(0);
    let cell: CellId = cell.parse().map_err(|e| {
        StoreError::Database(sqlx::Error::Decode(format!("stored cell ID: {e}").into()))
    })?;
    let task = row
        .get::<Option<String>, _>(2)
        .map(|t| t.parse::<TaskId>())
        .transpose()
        .map_err(|e| {
            StoreError::Database(sqlx::Error::Decode(format!("stored task ID: {e}").into()))
        })?;
    let image = match (row.get::<Option<i64>, _>(4), row.get::<Option<i64>, _>(5)) {
        (Some(width), Some(height)) => Some(ImageSize {
            width: width as u32,
            height: height as u32,
        }),
        _ => None,
    };
    let committed: i64 = row.get(7);
    let kind: String = row.get(13);
    let kind = EpisodeClass::from_name(&kind).ok_or_else(|| {
        StoreError::Database(sqlx::Error::Decode(
            format!("stored episode kind {kind:?} is not one this build knows").into(),
        ))
    })?;
    Ok(EpisodeInfo {
        cell,
        episode: row.get::<i64, _>(1) as u64,
        task,
        operator: row.get(3),
        image,
        started_unix_ms: row.get(6),
        // Records minus the Start and, once ended, the End.
        stored_steps: match row.get::<Option<i64>, _>(8) {
            Some(steps) => steps as u64,
            None => (committed - 1).max(0) as u64,
        },
        duration_ns: row.get(9),
        complete: row.get::<i64, _>(10) != 0,
        digest: row.get(11),
        corrects: row.get(12),
        kind,
    })
}

enum Appended {
    /// The file now holds this many committed-or-new bytes.
    To(u64),
    /// The file is shorter than the committed bytes: it was damaged.
    FileShort(u64),
}

/// What the store holds of an episode before a batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct StoredSoFar {
    /// Records committed, from index 0.
    pub records: u64,
    /// Its End is among them.
    pub ended: bool,
}

/// A batch of records, checked against the episode's stored records.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CheckedBatch {
    /// How many of the batch's first records are stored already (a
    /// back-fill overlapping a live sample, a resent batch).
    pub duplicates: u64,
    /// The episode's Start, when the batch holds record 0.
    pub start: Option<EpisodeStart>,
    /// The episode's End, when the batch ends it.
    pub end: Option<EpisodeEnd>,
}

/// The record-order rule of the store, without the store: `framed`, the
/// records from `first_index` on, may only continue the `stored` records
/// where they end (a batch from beyond them is a gap), begin with the
/// Start of this cell's `episode` at index 0, carry steps numbered
/// without gaps, and end with an End that counts them; nothing follows
/// the End. Every record is checked here: a step peeked (its frame is not
/// copied), the Start and End decoded.
pub(crate) fn check_batch(
    cell: &CellId,
    episode: u64,
    stored: StoredSoFar,
    first_index: u64,
    framed: &[Vec<u8>],
) -> Result<CheckedBatch, StoreError> {
    let duplicates = stored
        .records
        .saturating_sub(first_index)
        .min(framed.len() as u64);
    let new = &framed[duplicates as usize..];
    let mut batch = CheckedBatch {
        duplicates,
        start: None,
        end: None,
    };
    if new.is_empty() {
        return Ok(batch);
    }
    let next_index = first_index + duplicates;
    if next_index > stored.records {
        return Err(StoreError::Gap {
            cell: cell.clone(),
            episode,
            index: next_index,
            committed: stored.records,
        });
    }
    let bad = |index: u64, reason: String| StoreError::BadRecord {
        cell: cell.clone(),
        episode,
        index,
        reason,
    };
    let mut ended = stored.ended;
    for (offset, bytes) in new.iter().enumerate() {
        let index = next_index + offset as u64;
        if ended {
            return Err(bad(index, "the episode already ended".into()));
        }
        // Peeked first: a step's frame is checked in place, not copied out
        // only to be dropped (a copy of every frame at 16 cells of VGA);
        // only the small Start and End are decoded.
        let (kind, used) = Record::peek(bytes).map_err(|e| bad(index, e.to_string()))?;
        if used != bytes.len() {
            return Err(bad(
                index,
                format!("{} bytes after the record", bytes.len() - used),
            ));
        }
        let decoded = || match Record::decode(bytes) {
            Ok((record, _)) => Ok(record),
            Err(error) => Err(bad(index, error.to_string())),
        };
        match (index, kind) {
            (0, RecordKind::Start) => {
                let Record::Start(record) = decoded()? else {
                    return Err(bad(0, "the first record is not a Start".into()));
                };
                if record.cell != *cell || record.episode != episode {
                    return Err(bad(
                        0,
                        format!(
                            "Start names cell {} episode {}",
                            record.cell, record.episode
                        ),
                    ));
                }
                batch.start = Some(record);
            }
            (0, _) => return Err(bad(0, "the first record is not a Start".into())),
            (_, RecordKind::Start) => return Err(bad(index, "a second Start".into())),
            (_, RecordKind::Step { sequence }) if sequence == index - 1 => {}
            (_, RecordKind::Step { sequence }) => {
                return Err(bad(
                    index,
                    format!("step has sequence {sequence}, expected {}", index - 1),
                ));
            }
            (_, RecordKind::End) => {
                let Record::End(end) = decoded()? else {
                    return Err(bad(index, "an End that does not decode as one".into()));
                };
                if end.steps != index - 1 {
                    return Err(bad(
                        index,
                        format!(
                            "End counts {} steps, {} were recorded",
                            end.steps,
                            index - 1
                        ),
                    ));
                }
                ended = true;
                batch.end = Some(end);
            }
        }
    }
    Ok(batch)
}

/// Cuts the file back to `committed_bytes` (a crash may have left more),
/// appends `records`, syncs.
fn append_synced(
    path: &std::path::Path,
    committed_bytes: u64,
    records: &[Vec<u8>],
) -> Result<Appended, StoreError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(io_error(parent))?;
    }
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(io_error(path))?;
    let length = file.metadata().map_err(io_error(path))?.len();
    if length < committed_bytes {
        file.set_len(0).map_err(io_error(path))?;
        return Ok(Appended::FileShort(length));
    }
    if length > committed_bytes {
        file.set_len(committed_bytes).map_err(io_error(path))?;
    }
    file.seek(SeekFrom::Start(committed_bytes))
        .map_err(io_error(path))?;
    let mut end = committed_bytes;
    for record in records {
        file.write_all(record).map_err(io_error(path))?;
        end += record.len() as u64;
    }
    file.sync_data().map_err(io_error(path))?;
    Ok(Appended::To(end))
}

fn committed_prefix(path: &std::path::Path, bytes: u64) -> Result<Vec<u8>, StoreError> {
    let mut file = File::open(path).map_err(io_error(path))?;
    let mut data = Vec::with_capacity(bytes as usize);
    Read::by_ref(&mut file)
        .take(bytes)
        .read_to_end(&mut data)
        .map_err(io_error(path))?;
    Ok(data)
}

/// Episodes whose digest is kept up to date in memory; beyond it the
/// oldest is forgotten (its file is read when it completes). Far more than
/// a trainer's cells stream at once.
pub(crate) const MAX_RUNNING_DIGESTS: usize = 1024;

/// The digests of the episodes being streamed: the bytes each covers and
/// its hasher, and their order of last use.
#[derive(Default)]
pub(crate) struct RunningDigests {
    running: std::collections::HashMap<(CellId, u64), (u64, EpisodeHasher)>,
    order: std::collections::VecDeque<(CellId, u64)>,
}

impl RunningDigests {
    /// Takes `key`'s digest out (with the bytes it covers).
    fn take(&mut self, key: &(CellId, u64)) -> Option<(u64, EpisodeHasher)> {
        let taken = self.running.remove(key)?;
        self.order.retain(|other| other != key);
        Some(taken)
    }

    /// Keeps `key`'s digest, as the most recently used; beyond
    /// [`MAX_RUNNING_DIGESTS`] the least recently used is forgotten (that
    /// episode's file is read when it completes).
    fn put(&mut self, key: (CellId, u64), covered: u64, hasher: EpisodeHasher) {
        self.take(&key);
        while self.running.len() >= MAX_RUNNING_DIGESTS {
            let Some(oldest) = self.order.pop_front() else {
                break;
            };
            self.running.remove(&oldest);
        }
        self.order.push_back(key.clone());
        self.running.insert(key, (covered, hasher));
    }
}

impl std::fmt::Debug for RunningDigests {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RunningDigests({} episodes)", self.running.len())
    }
}

/// The digest of the first `bytes` of a stored episode, read back (after a
/// restart, or for an episode whose running digest was forgotten); each
/// record's frame is checked again on the way.
fn digest_of(
    path: &std::path::Path,
    bytes: u64,
    cell: &CellId,
    episode: u64,
) -> Result<EpisodeDigest, StoreError> {
    let data = committed_prefix(path, bytes)?;
    let mut hasher = EpisodeHasher::default();
    walk_stored(&data, cell, episode, |rest| {
        let (_, used) = Record::check_frame(rest)?;
        hasher.add(&rest[..used]);
        Ok(used)
    })?;
    Ok(hasher.finish())
}

/// Hands `read` the stored bytes from each record on, in turn; it returns
/// the bytes that record used. A record that no longer reads back is the
/// store's error, naming its index.
fn walk_stored(
    data: &[u8],
    cell: &CellId,
    episode: u64,
    mut read: impl FnMut(&[u8]) -> Result<usize, RecordError>,
) -> Result<(), StoreError> {
    let (mut offset, mut index) = (0, 0);
    while offset < data.len() {
        offset += read(&data[offset..]).map_err(|e| StoreError::BadRecord {
            cell: cell.clone(),
            episode,
            index,
            reason: format!("stored record no longer reads back: {e}"),
        })?;
        index += 1;
    }
    Ok(())
}

fn read_steps(
    path: &std::path::Path,
    bytes: u64,
    cell: &CellId,
    episode: u64,
) -> Result<Vec<Step>, StoreError> {
    let data = committed_prefix(path, bytes)?;
    let mut steps = Vec::new();
    walk_stored(&data, cell, episode, |rest| {
        let (record, used) = Record::decode(rest)?;
        if let Record::Step(step) = record {
            steps.push(step);
        }
        Ok(used)
    })?;
    Ok(steps)
}

#[cfg(test)]
mod check_batch_tests {
    use super::*;

    fn cell() -> CellId {
        "cell-1".parse().unwrap()
    }

    fn start(cell: &str, episode: u64) -> Vec<u8> {
        Record::Start(EpisodeStart {
            cell: cell.parse().unwrap(),
            task: "push".parse().unwrap(),
            episode,
            image: ImageSize {
                width: 2,
                height: 1,
            },
            operator: "ana".into(),
            started_unix_ms: 5,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .encode()
    }

    fn step(sequence: u64) -> Vec<u8> {
        Record::Step(Step {
            sequence,
            capture_ns: sequence * 33_000_000,
            frame: vec![1, 2],
            movement_mm: [0.5, 0.0],
            hand_mm: [200.0, 10.0, 24.0],
        })
        .encode()
    }

    fn end(steps: u64) -> Vec<u8> {
        Record::End(EpisodeEnd {
            steps,
            duration_ns: 7,
        })
        .encode()
    }

    const NOTHING: StoredSoFar = StoredSoFar {
        records: 0,
        ended: false,
    };

    fn refusal(result: Result<CheckedBatch, StoreError>) -> (u64, String) {
        match result {
            Err(StoreError::BadRecord { index, reason, .. }) => (index, reason),
            other => panic!("not a bad record: {other:?}"),
        }
    }

    #[test]
    fn a_whole_episode_is_accepted_with_its_start_and_end() {
        let framed = vec![start("cell-1", 3), step(0), step(1), end(2)];
        let batch = check_batch(&cell(), 3, NOTHING, 0, &framed).unwrap();
        assert_eq!(batch.duplicates, 0);
        assert_eq!(batch.start.unwrap().operator, "ana");
        assert_eq!(
            batch.end,
            Some(EpisodeEnd {
                steps: 2,
                duration_ns: 7
            })
        );
    }

    #[test]
    fn records_already_stored_are_duplicates_and_a_batch_past_them_is_a_gap() {
        let stored = StoredSoFar {
            records: 2,
            ended: false,
        };
        // Records 1..=3 after 0 and 1 are stored: one duplicate, then 2, 3.
        let batch = check_batch(&cell(), 3, stored, 1, &[step(0), step(1), step(2)]).unwrap();
        assert_eq!((batch.duplicates, batch.start, batch.end), (1, None, None));
        // Entirely stored already.
        let batch = check_batch(&cell(), 3, stored, 0, &[start("cell-1", 3)]).unwrap();
        assert_eq!(batch.duplicates, 1);
        // Record 3 cannot follow record 1.
        match check_batch(&cell(), 3, stored, 3, &[step(2)]) {
            Err(StoreError::Gap {
                index, committed, ..
            }) => assert_eq!((index, committed), (3, 2)),
            other => panic!("not a gap: {other:?}"),
        }
    }

    #[test]
    fn records_out_of_order_or_not_of_this_episode_are_refused_by_index() {
        let cases: [(&[Vec<u8>], u64, &str); 6] = [
            (&[step(0)], 0, "the first record is not a Start"),
            (
                &[start("cell-2", 3)],
                0,
                "Start names cell cell-2 episode 3",
            ),
            (
                &[start("cell-1", 4)],
                0,
                "Start names cell cell-1 episode 4",
            ),
            (
                &[start("cell-1", 3), start("cell-1", 3)],
                1,
                "a second Start",
            ),
            (
                &[start("cell-1", 3), step(1)],
                1,
                "step has sequence 1, expected 0",
            ),
            (
                &[start("cell-1", 3), step(0), end(2)],
                2,
                "End counts 2 steps, 1 were recorded",
            ),
        ];
        for (framed, index, reason) in cases {
            assert_eq!(
                refusal(check_batch(&cell(), 3, NOTHING, 0, framed)),
                (index, reason.to_owned())
            );
        }
    }

    #[test]
    fn nothing_follows_an_end_and_a_record_is_whole() {
        let framed = vec![start("cell-1", 3), end(0), step(0)];
        assert_eq!(
            refusal(check_batch(&cell(), 3, NOTHING, 0, &framed)),
            (2, "the episode already ended".to_owned())
        );
        let ended = StoredSoFar {
            records: 2,
            ended: true,
        };
        assert_eq!(
            refusal(check_batch(&cell(), 3, ended, 2, &[step(1)])),
            (2, "the episode already ended".to_owned())
        );
        let mut padded = start("cell-1", 3);
        padded.extend_from_slice(&[0, 0]);
        assert_eq!(
            refusal(check_batch(&cell(), 3, NOTHING, 0, &[padded])),
            (0, "2 bytes after the record".to_owned())
        );
        let mut flipped = step(0);
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        let (index, _) = refusal(check_batch(
            &cell(),
            3,
            StoredSoFar {
                records: 1,
                ended: false,
            },
            1,
            &[flipped],
        ));
        assert_eq!(index, 1);
    }
}

#[cfg(test)]
mod running_digest_tests {
    use super::*;

    fn key(episode: u64) -> (CellId, u64) {
        ("cell-1".parse().unwrap(), episode)
    }

    #[test]
    fn the_running_digests_stay_within_their_bound_forgetting_the_least_recent() {
        let mut digests = RunningDigests::default();
        for episode in 0..MAX_RUNNING_DIGESTS as u64 + 5 {
            digests.put(key(episode), episode, EpisodeHasher::default());
            // Taken and put back, as every append does.
            let (covered, hasher) = digests.take(&key(episode)).unwrap();
            digests.put(key(episode), covered + 1, hasher);
        }
        assert_eq!(digests.running.len(), MAX_RUNNING_DIGESTS);
        assert_eq!(digests.order.len(), MAX_RUNNING_DIGESTS);
        assert!(digests.take(&key(4)).is_none(), "the oldest are forgotten");
        assert_eq!(digests.take(&key(5)).map(|(covered, _)| covered), Some(6));
        assert_eq!(digests.order.len(), MAX_RUNNING_DIGESTS - 1);
    }
}
