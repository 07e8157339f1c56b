//! The cell's reports until the registry has them: a bounded, durable
//! outbox in the deployment directory, and the task that sends it.
//!
//! A report is written to `DIR/outbox/SEQUENCE.report` (a
//! [`DeploymentReport`]'s wire bytes) or `SEQUENCE.playback` (a
//! [`PlaybackReport`]'s), whole or not at all, before it is sent, and
//! removed once the registry answers that it recorded it
//! ([`RegistryClient::report`], [`RegistryClient::report_playback`]).
//! Until then it is sent again, oldest first,
//! with a doubling pause: across a registry that is down, restarting or
//! out of reach, and across the cell's own restart. Each send is signed
//! afresh (a new nonce and time, so the registry's replay check passes);
//! the report itself, its time included, stays the same, and the registry
//! records a report it already holds once.

use super::{DeployError, DeployStats};
use std::collections::VecDeque;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use vtp_proto::registry::{DeploymentReport, PlaybackReport};
use vtp_proto::wire;
use vtp_registry::client::{ClientError, RegistryClient};

/// Reports kept for the registry. Full = the oldest is dropped (counted in
/// [`DeployStats::reports_dropped`] and logged): a cell makes a report only
/// for an order, and the registry signs every order it has no answer to
/// again when it sees the cell, so the order of a dropped report is asked
/// again; the newest reports say what the cell runs now. A cell gets one
/// order per rollout step, so 64 is far more than a registry outage
/// leaves waiting (the order queue alone holds 16).
pub const MAX_PENDING_REPORTS: usize = 64;
/// Playback reports kept for the registry. Full = the oldest is dropped
/// (counted in [`DeployStats::reports_dropped`] and logged): the field
/// results then miss the oldest playbacks, never the newest. A cell plays
/// at most a few parts a minute, so 4096 (about 1 MB) outlasts a registry
/// outage of a day.
pub const MAX_PENDING_PLAYBACK_REPORTS: usize = 4096;
/// First pause before a report is sent again; it doubles up to
/// [`REPORT_RETRY_MAX_PAUSE`].
const REPORT_RETRY_PAUSE: Duration = Duration::from_millis(200);
/// Longest pause between sends of a report: how late a report reaches a
/// registry that came back.
const REPORT_RETRY_MAX_PAUSE: Duration = Duration::from_secs(5);
/// The outbox's directory inside the deployment directory.
const OUTBOX_DIR: &str = "outbox";
/// Extension of a pending deployment report's file.
const REPORT_EXTENSION: &str = "report";
/// Extension of a pending playback report's file.
const PLAYBACK_EXTENSION: &str = "playback";

/// A report the cell owes the registry.
#[derive(Clone, Debug, PartialEq)]
pub enum CellReport {
    /// What the cell did with an order.
    Deployment(DeploymentReport),
    /// How a playback ended.
    Playback(PlaybackReport),
}

impl CellReport {
    fn extension(&self) -> &'static str {
        match self {
            CellReport::Deployment(_) => REPORT_EXTENSION,
            CellReport::Playback(_) => PLAYBACK_EXTENSION,
        }
    }

    fn encode(&self) -> Vec<u8> {
        match self {
            CellReport::Deployment(report) => wire::encode(report),
            CellReport::Playback(report) => wire::encode(report),
        }
    }

    fn limit(&self) -> usize {
        match self {
            CellReport::Deployment(_) => MAX_PENDING_REPORTS,
            CellReport::Playback(_) => MAX_PENDING_PLAYBACK_REPORTS,
        }
    }

    fn same_kind(&self, other: &CellReport) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
    }
}

impl std::fmt::Display for CellReport {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CellReport::Deployment(report) => write!(
                formatter,
                "the report on rollout {} of {}",
                report.rollout.0, report.model
            ),
            CellReport::Playback(report) => write!(
                formatter,
                "the report of the playback of {} started at {} ms",
                report.model, report.started_unix_ms
            ),
        }
    }
}

/// Reports waiting for the registry's acknowledgment, oldest first.
pub struct Outbox {
    /// `DIR/outbox`.
    dir: PathBuf,
    /// (sequence number, report), oldest first.
    pending: VecDeque<(u64, CellReport)>,
    /// The next report's sequence number.
    next: u64,
}

impl Outbox {
    /// The outbox of the deployment directory `dir`, with what a previous
    /// run left unsent; a file that does not decode (a torn write cannot
    /// leave one; a damaged disk can) is removed, and said in the warnings.
    pub fn open(dir: &Path) -> Result<(Outbox, Vec<String>), DeployError> {
        let dir = dir.join(OUTBOX_DIR);
        fs::create_dir_all(&dir).map_err(|error| DeployError::io(&dir, error))?;
        let mut found = Vec::new();
        let mut warnings = Vec::new();
        for entry in fs::read_dir(&dir).map_err(|error| DeployError::io(&dir, error))? {
            let path = entry.map_err(|error| DeployError::io(&dir, error))?.path();
            let extension = path.extension().and_then(|extension| extension.to_str());
            let playback = match extension {
                Some(REPORT_EXTENSION) => false,
                Some(PLAYBACK_EXTENSION) => true,
                _ => {
                    // A write that did not finish: never acknowledged as kept.
                    let _ = fs::remove_file(&path);
                    continue;
                }
            };
            let Some(sequence) = path
                .file_stem()
                .and_then(|stem| stem.to_str()?.parse::<u64>().ok())
            else {
                let _ = fs::remove_file(&path);
                continue;
            };
            let decoded = fs::read(&path)
                .map_err(|error| error.to_string())
                .and_then(|bytes| match playback {
                    false => wire::decode::<DeploymentReport>(&bytes)
                        .map(CellReport::Deployment)
                        .map_err(|error| error.to_string()),
                    true => wire::decode::<PlaybackReport>(&bytes)
                        .map(CellReport::Playback)
                        .map_err(|error| error.to_string()),
                });
            match decoded {
                Ok(report) => found.push((sequence, report)),
                Err(why) => {
                    warnings.push(format!(
                        "the unsent report {} was unreadable ({why}) and was removed",
                        path.display()
                    ));
                    let _ = fs::remove_file(&path);
                }
            }
        }
        found.sort_by_key(|(sequence, _)| *sequence);
        let next = found.last().map_or(0, |(sequence, _)| sequence + 1);
        Ok((
            Outbox {
                dir,
                pending: found.into(),
                next,
            },
            warnings,
        ))
    }

    fn path(&self, sequence: u64, report: &CellReport) -> PathBuf {
        self.dir
            .join(format!("{sequence:020}.{}", report.extension()))
    }

    /// Keeps `report` until it is acknowledged; the report of its kind
    /// dropped to make room, if the outbox held its kind's limit. The
    /// report is kept in memory even if its file cannot be written (then
    /// it does not survive a restart, and the error says so).
    pub fn push(&mut self, report: CellReport) -> (Option<CellReport>, Result<(), DeployError>) {
        let sequence = self.next;
        self.next += 1;
        let written =
            super::installed::write_atomically(&self.path(sequence, &report), &report.encode());
        let of_its_kind = self
            .pending
            .iter()
            .filter(|(_, kept)| kept.same_kind(&report))
            .count();
        let oldest_of_its_kind = (of_its_kind >= report.limit())
            .then(|| {
                self.pending
                    .iter()
                    .position(|(_, kept)| kept.same_kind(&report))
            })
            .flatten();
        let dropped = oldest_of_its_kind.and_then(|index| {
            let (oldest, dropped) = self.pending.remove(index)?;
            let _ = fs::remove_file(self.path(oldest, &dropped));
            Some(dropped)
        });
        self.pending.push_back((sequence, report));
        (dropped, written)
    }

    /// The oldest report not yet acknowledged.
    pub fn oldest(&self) -> Option<(u64, CellReport)> {
        self.pending.front().cloned()
    }

    /// Forgets report `sequence` (acknowledged, or refused for good).
    pub fn remove(&mut self, sequence: u64) -> Result<(), DeployError> {
        let Some(index) = self.pending.iter().position(|(kept, _)| *kept == sequence) else {
            return Ok(());
        };
        let (_, report) = self.pending.remove(index).expect("found");
        let path = self.path(sequence, &report);
        match fs::remove_file(&path) {
            Err(error) if error.kind() != std::io::ErrorKind::NotFound => {
                Err(DeployError::io(&path, error))
            }
            _ => Ok(()),
        }
    }

    /// Reports waiting.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }
}

/// The outbox, whatever a panicking holder left (each change is complete
/// in memory before anything that can panic).
pub(super) fn lock(outbox: &Mutex<Outbox>) -> MutexGuard<'_, Outbox> {
    outbox
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// What the registry did with one report sent.
enum Sent {
    /// Recorded (or already held), with what the registry said.
    Recorded(String),
    /// Refused (a signature or role it does not take): sending it again
    /// would be refused again, so it is forgotten.
    Refused(String),
    /// No answer: kept, and sent again later.
    NoAnswer(ClientError),
}

/// Sends `report` once and classifies the answer, for both ways an
/// outbox is emptied ([`send_reports`], [`send_pending`]).
async fn send_one(client: &RegistryClient, report: &CellReport) -> Sent {
    let sent = match report {
        CellReport::Deployment(deployment) => client.report(deployment).await,
        CellReport::Playback(playback) => client.report_playback(playback).await,
    };
    match sent {
        Ok(effect) => Sent::Recorded(effect),
        Err(ClientError::Refused(reason)) => Sent::Refused(reason),
        Err(error) => Sent::NoAnswer(error),
    }
}

/// What one pass over an outbox delivered ([`send_pending`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Delivery {
    /// Reports the registry recorded (or already held), now forgotten.
    pub sent: usize,
    /// What the registry said it did with the last of them.
    pub last_effect: Option<String>,
    /// Reports the registry refused (a signature or role it does not
    /// take), forgotten with why: sending them again would be refused
    /// again.
    pub refused: Vec<String>,
    /// Why the pass stopped with reports still waiting (the registry did
    /// not answer); `None` when the outbox is empty.
    pub stopped: Option<String>,
}

/// One pass over `outbox` for a command that runs and ends (`vtp play`):
/// its reports sent oldest first, each forgotten once the registry
/// recorded or refused it; the first that gets no answer stops the pass
/// and stays, with every later one, for the next pass (the next run).
/// The registry records a report it already holds once, so a report sent
/// again after a lost answer still counts once.
pub async fn send_pending(
    outbox: &mut Outbox,
    client: &RegistryClient,
) -> Result<Delivery, DeployError> {
    let mut delivery = Delivery::default();
    while let Some((sequence, report)) = outbox.oldest() {
        match send_one(client, &report).await {
            Sent::Recorded(effect) => {
                delivery.sent += 1;
                delivery.last_effect = Some(effect);
            }
            Sent::Refused(reason) => delivery.refused.push(format!("{report}: {reason}")),
            Sent::NoAnswer(error) => {
                delivery.stopped = Some(error.to_string());
                break;
            }
        }
        outbox.remove(sequence)?;
    }
    Ok(delivery)
}

/// Sends the outbox's reports, oldest first, until `shutdown`: each until
/// the registry acknowledges it; one the registry refuses (a signature or
/// role it does not take: sending it again would be refused again) is
/// dropped, counted and logged. `wake` is raised when a report is added.
pub(super) async fn send_reports(
    outbox: Arc<Mutex<Outbox>>,
    client: RegistryClient,
    wake: Arc<Notify>,
    stats: Arc<DeployStats>,
    shutdown: CancellationToken,
) -> Result<(), DeployError> {
    let mut pause = REPORT_RETRY_PAUSE;
    loop {
        // Off the async threads: the worker holds the lock while it syncs a
        // new report's file.
        let oldest = {
            let outbox = outbox.clone();
            tokio::task::spawn_blocking(move || lock(&outbox).oldest())
                .await
                .expect("reading the outbox does not panic")
        };
        let Some((sequence, report)) = oldest else {
            tokio::select! {
                _ = shutdown.cancelled() => return Ok(()),
                _ = wake.notified() => continue,
            }
        };
        let sent = tokio::select! {
            _ = shutdown.cancelled() => return Ok(()),
            sent = send_one(&client, &report) => sent,
        };
        let forget = match sent {
            Sent::Recorded(effect) => {
                stats.reports_sent.fetch_add(1, Ordering::Relaxed);
                tracing::info!(report = %report, %effect, "report acknowledged");
                true
            }
            Sent::Refused(reason) => {
                stats.reports_refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(report = %report, %reason, "the registry refused a report: not sent again");
                true
            }
            Sent::NoAnswer(error) => {
                stats.report_retries.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(report = %report, %error, pause_ms = pause.as_millis() as u64, "sending a report: sent again after a pause");
                tokio::select! {
                    _ = shutdown.cancelled() => return Ok(()),
                    _ = tokio::time::sleep(pause) => {}
                }
                pause = (pause * 2).min(REPORT_RETRY_MAX_PAUSE);
                false
            }
        };
        if forget {
            pause = REPORT_RETRY_PAUSE;
            let outbox = outbox.clone();
            tokio::task::spawn_blocking(move || lock(&outbox).remove(sequence))
                .await
                .expect("removing a report does not panic")?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vtp_proto::registry::{DeploymentOutcome, ModelVersion, RolloutId};

    fn report(at_unix_ms: u64) -> CellReport {
        CellReport::Deployment(DeploymentReport {
            cell: "cell-1".parse().unwrap(),
            rollout: RolloutId(3),
            model: ModelVersion::new("push".parse().unwrap(), 2),
            order_nonce: [7; 16],
            outcome: DeploymentOutcome::Refused("fetching failed".into()),
            at_unix_ms,
        })
    }

    fn at(report: &CellReport) -> u64 {
        match report {
            CellReport::Deployment(report) => report.at_unix_ms,
            CellReport::Playback(report) => report.started_unix_ms,
        }
    }

    fn playback(started_unix_ms: u64) -> CellReport {
        CellReport::Playback(PlaybackReport {
            cell: "cell-1".parse().unwrap(),
            model: ModelVersion::new("push".parse().unwrap(), 2),
            started_unix_ms,
            steps: 40,
            duration_ms: 1333,
            reached_goal: false,
            stop_kind: "no progress".into(),
            stop_reason: "no progress for 2 s".into(),
            true_error_mm: None,
            corrected: false,
        })
    }

    #[test]
    fn unsent_reports_survive_a_restart_in_order_and_the_bound_drops_the_oldest() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, warnings) = Outbox::open(dir.path()).unwrap();
        assert!(warnings.is_empty() && outbox.is_empty());
        for at in 0..3 {
            let (dropped, written) = outbox.push(report(at));
            assert!(dropped.is_none());
            written.unwrap();
        }
        let (first, _) = outbox.oldest().unwrap();
        outbox.remove(first).unwrap();
        // A torn write's leftover and a damaged file.
        fs::write(dir.path().join(OUTBOX_DIR).join("x.partial"), b"torn").unwrap();
        fs::write(
            dir.path()
                .join(OUTBOX_DIR)
                .join(format!("{:020}.report", 99)),
            b"damaged",
        )
        .unwrap();
        drop(outbox);

        let (mut outbox, warnings) = Outbox::open(dir.path()).unwrap();
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].contains("unreadable"), "{warnings:?}");
        let kept: Vec<u64> = outbox.pending.iter().map(|(_, r)| at(r)).collect();
        assert_eq!(kept, [1, 2]);
        assert_eq!(
            fs::read_dir(dir.path().join(OUTBOX_DIR)).unwrap().count(),
            2
        );
        // New reports number on after the kept ones.
        outbox.push(report(3)).1.unwrap();
        assert!(outbox.pending.back().unwrap().0 > outbox.pending[1].0);

        // Full: the oldest goes, on disk too.
        let mut dropped = Vec::new();
        for at in 4..(MAX_PENDING_REPORTS as u64 + 4) {
            if let (Some(report), _) = outbox.push(report(at)) {
                dropped.push(self::at(&report));
            }
        }
        assert_eq!(outbox.len(), MAX_PENDING_REPORTS);
        assert_eq!(dropped, [1, 2, 3]);
        assert_eq!(at(&outbox.oldest().unwrap().1), 4);
        assert_eq!(
            fs::read_dir(dir.path().join(OUTBOX_DIR)).unwrap().count(),
            MAX_PENDING_REPORTS
        );
    }

    #[test]
    fn playback_reports_survive_a_restart_beside_deployment_reports_and_have_their_own_bound() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, _) = Outbox::open(dir.path()).unwrap();
        outbox.push(report(1)).1.unwrap();
        outbox.push(playback(2)).1.unwrap();
        outbox.push(report(3)).1.unwrap();
        drop(outbox);
        let (mut outbox, warnings) = Outbox::open(dir.path()).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        let kept: Vec<CellReport> = outbox.pending.iter().map(|(_, r)| r.clone()).collect();
        assert_eq!(kept, [report(1), playback(2), report(3)]);
        // A full load of playback reports drops only playback reports.
        let mut dropped = Vec::new();
        for started in 10..(MAX_PENDING_PLAYBACK_REPORTS as u64 + 10) {
            if let (Some(gone), _) = outbox.push(playback(started)) {
                dropped.push(gone);
            }
        }
        assert_eq!(dropped, [playback(2)]);
        assert_eq!(outbox.len(), MAX_PENDING_PLAYBACK_REPORTS + 2);
        assert_eq!(outbox.oldest().unwrap().1, report(1));
        let (sequence, _) = outbox.oldest().unwrap();
        outbox.remove(sequence).unwrap();
        assert_eq!(
            fs::read_dir(dir.path().join(OUTBOX_DIR)).unwrap().count(),
            MAX_PENDING_PLAYBACK_REPORTS + 1
        );
    }
}
