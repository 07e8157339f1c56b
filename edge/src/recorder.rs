//! The recorder: a thread between the 30 Hz teaching loop and the spool,
//! so that the loop never waits on the disk.
//!
//! The loop calls [`Recorder::record`], which only puts the step into a
//! queue of [`RECORDER_QUEUE_STEPS`]. When the queue is full the disk has
//! fallen more than that far behind: the episode stops with
//! [`RecorderError::Overrun`] rather than drop steps silently (a
//! demonstration with a hole is not the demonstration the operator gave).
//! Everything queued before is still written.

use crate::spool::{EpisodeSummary, EpisodeWriter, SpoolError};
use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::thread::JoinHandle;
use vtp_proto::episode::Step;

/// Steps the queue holds: 3 s at 30 Hz (about 28 MB of VGA frames).
pub const RECORDER_QUEUE_STEPS: usize = 90;

/// Why recording stopped.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(
        "recording stopped: the disk fell more than {RECORDER_QUEUE_STEPS} steps behind; the steps before are kept"
    )]
    Overrun,
    #[error("recording stopped: {0}")]
    Spool(#[from] SpoolError),
    #[error("recording stopped earlier: {0}")]
    Stopped(String),
}

/// A running recorder for one episode.
pub struct Recorder {
    queue: Option<SyncSender<Step>>,
    thread: Option<JoinHandle<Result<EpisodeWriter, SpoolError>>>,
    overrun: bool,
    /// The writer's error, once reported, for every later call.
    failed: Option<String>,
    /// Wait for room instead of stopping when the queue is full: only for
    /// a simulated cell in lockstep, whose clock waits for the loop.
    wait_for_room: bool,
}

impl Recorder {
    /// Starts the writing thread for this episode.
    pub fn start(writer: EpisodeWriter) -> Recorder {
        let (queue, steps) = mpsc::sync_channel::<Step>(RECORDER_QUEUE_STEPS);
        let thread = std::thread::Builder::new()
            .name("episode-recorder".into())
            .spawn(move || {
                let mut writer = writer;
                for step in steps {
                    writer.append(&step)?;
                }
                Ok(writer)
            })
            .expect("spawning the recorder thread");
        Recorder {
            queue: Some(queue),
            thread: Some(thread),
            overrun: false,
            failed: None,
            wait_for_room: false,
        }
    }

    /// A recorder for a simulated cell in lockstep: the cell's time stands
    /// still while the loop waits, so a full queue waits for the disk
    /// instead of stopping the episode. Never for a real cell, whose loop
    /// must not wait on the disk.
    pub fn start_lockstep(writer: EpisodeWriter) -> Recorder {
        Recorder {
            wait_for_room: true,
            ..Recorder::start(writer)
        }
    }

    /// Queues a step; never blocks. After an error every call fails.
    pub fn record(&mut self, step: Step) -> Result<(), RecorderError> {
        if let Some(reason) = &self.failed {
            return Err(RecorderError::Stopped(reason.clone()));
        }
        // A writer that stopped on a spool error is the real cause, even
        // when the queue filled up behind it.
        if self.thread.as_ref().is_some_and(JoinHandle::is_finished) {
            return Err(self.stop_with_error());
        }
        if self.overrun {
            return Err(RecorderError::Overrun);
        }
        let Some(queue) = &self.queue else {
            return Err(RecorderError::Overrun);
        };
        if self.wait_for_room {
            return match queue.send(step) {
                Ok(()) => Ok(()),
                Err(_) => Err(self.stop_with_error()),
            };
        }
        match queue.try_send(step) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.overrun = true;
                Err(RecorderError::Overrun)
            }
            // The thread ended: it hit a spool error; `finish` reports it.
            Err(TrySendError::Disconnected(_)) => Err(self.stop_with_error()),
        }
    }

    fn stop_with_error(&mut self) -> RecorderError {
        self.queue = None;
        let error = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(Err(error))) => RecorderError::Spool(error),
            _ => RecorderError::Overrun,
        };
        self.failed = Some(error.to_string());
        error
    }

    /// Writes what is queued and leaves the episode incomplete (an
    /// interrupted demonstration: kept, never offered as complete).
    /// Returns the steps written.
    pub fn abort(mut self) -> Result<u64, RecorderError> {
        self.queue = None;
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => Ok(result?.steps()),
            Some(Err(_)) | None => Err(RecorderError::Overrun),
        }
    }

    /// Writes what is queued and ends the episode. A complete episode if
    /// nothing went wrong; otherwise the error, with the steps written
    /// before it kept (the episode stays incomplete).
    pub fn finish(mut self) -> Result<EpisodeSummary, RecorderError> {
        self.queue = None;
        let writer = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => result?,
            Some(Err(_)) | None => return Err(RecorderError::Overrun),
        };
        if self.overrun {
            // Keep what was written, but do not mark it complete.
            drop(writer);
            return Err(RecorderError::Overrun);
        }
        Ok(writer.finish()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spool::Spool;
    use vtp_proto::ImageSize;
    use vtp_proto::episode::EpisodeStart;

    fn start() -> EpisodeStart {
        EpisodeStart {
            cell: "cell-1".parse().unwrap(),
            task: "push".parse().unwrap(),
            episode: 0,
            image: ImageSize {
                width: 640,
                height: 480,
            },
            operator: "test".into(),
            started_unix_ms: 0,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        }
    }

    fn step(sequence: u64) -> Step {
        Step {
            sequence,
            capture_ns: sequence,
            frame: vec![sequence as u8; 640 * 480],
            movement_mm: [0.0, 0.0],
            hand_mm: [0.0; 3],
        }
    }

    #[test]
    fn steps_pass_through_to_a_complete_episode() {
        let directory = tempfile::tempdir().unwrap();
        let spool = Spool::open(directory.path()).unwrap();
        let mut recorder = Recorder::start(spool.begin(start()).unwrap());
        for sequence in 0..40 {
            recorder.record(step(sequence)).unwrap();
        }
        let summary = recorder.finish().unwrap();
        assert_eq!((summary.steps, summary.complete), (40, true));
    }

    #[test]
    fn a_spool_error_reaches_the_loop_and_keeps_earlier_steps() {
        let directory = tempfile::tempdir().unwrap();
        let spool = Spool::open(directory.path()).unwrap();
        let mut recorder = Recorder::start(spool.begin(start()).unwrap());
        recorder.record(step(0)).unwrap();
        recorder.record(step(1)).unwrap();
        // A gap in the sequence: the writer refuses it and stops.
        recorder.record(step(5)).unwrap();
        // The loop keeps ticking: the queue may fill (Overrun) before the
        // writer has stopped; once it has, its error is what is reported.
        let error = loop {
            match recorder.record(step(6)) {
                Ok(()) | Err(RecorderError::Overrun) => std::thread::yield_now(),
                Err(error) => break error,
            }
        };
        assert!(
            matches!(
                error,
                RecorderError::Spool(SpoolError::Sequence {
                    expected: 2,
                    found: 5
                })
            ),
            "{error}"
        );
        let reader = spool.scan(&"cell-1".parse().unwrap(), 0).unwrap();
        assert_eq!((reader.steps(), reader.complete), (2, false));
    }

    #[test]
    fn a_full_queue_stops_the_episode_instead_of_dropping_steps() {
        let directory = tempfile::tempdir().unwrap();
        let spool = Spool::open(directory.path()).unwrap();
        let mut recorder = Recorder::start(spool.begin(start()).unwrap());
        // Far faster than any disk: the queue fills.
        let mut sent = 0;
        let error = loop {
            match recorder.record(step(sent)) {
                Ok(()) => sent += 1,
                Err(error) => break error,
            }
            assert!(sent < 100_000, "the queue never filled");
        };
        assert!(matches!(error, RecorderError::Overrun));
        assert!(matches!(
            recorder.record(step(sent)),
            Err(RecorderError::Overrun)
        ));
        assert!(matches!(recorder.finish(), Err(RecorderError::Overrun)));
        let reader = spool.scan(&"cell-1".parse().unwrap(), 0).unwrap();
        assert_eq!(reader.steps(), sent, "every accepted step is on disk");
        assert!(!reader.complete);
    }

    #[test]
    fn in_lockstep_a_full_queue_waits_for_the_disk() {
        let directory = tempfile::tempdir().unwrap();
        let spool = Spool::open(directory.path()).unwrap();
        let mut recorder = Recorder::start_lockstep(spool.begin(start()).unwrap());
        // The same burst that overruns a real-time recorder.
        let burst = (RECORDER_QUEUE_STEPS * 20) as u64;
        for sequence in 0..burst {
            recorder.record(step(sequence)).unwrap();
        }
        recorder.finish().unwrap();
        let reader = spool.read(&"cell-1".parse().unwrap(), 0).unwrap();
        assert_eq!(reader.steps(), burst);
        assert!(reader.complete);
    }
}
