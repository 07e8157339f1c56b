use super::*;
use crate::store::Store;
use vtp_proto::ContentHash;
use vtp_proto::StopReason;
use vtp_proto::jobs::JobPhase;

fn spec(cell: &str) -> JobSpec {
    JobSpec::paper(cell.parse().unwrap(), "push".parse().unwrap())
}

fn result() -> JobResult {
    JobResult {
        model_hash: ContentHash([1; 32]),
        model_bytes: 10,
        model_path: "models/job.vtpm".into(),
        episodes: vec![1],
        frames: 3,
        training_images: 3,
        pca_seconds: 0.1,
        bpm_seconds: 0.2,
        epochs: 4,
        final_residual: 0.5,
        stop_reason: StopReason::Converged,
    }
}

fn progress(job: JobId, phase: JobPhase) -> JobProgress {
    JobProgress {
        job,
        cell: "cell-a".parse().unwrap(),
        task: "push".parse().unwrap(),
        phase,
        fraction: 0.5,
        pca_seconds: None,
        epoch: Some(3),
        residual: Some(0.25),
        eta_seconds: None,
        message: None,
    }
}

async fn open(dir: &tempfile::TempDir) -> (Store, JobQueue) {
    let store = Store::open(dir.path()).await.unwrap();
    let queue = JobQueue::new(store.pool().clone());
    (store, queue)
}

#[tokio::test]
async fn submitted_jobs_are_listed_and_bad_specs_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (_store, queue) = open(&dir).await;
    let first = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    let second = queue.submit(&spec("cell-b"), "bob").await.unwrap();
    assert!(second > first);
    let status = queue.status(first).await.unwrap();
    assert_eq!(status.state, JobState::Queued);
    assert_eq!(status.spec, spec("cell-a"));
    assert_eq!((status.submitted_by.as_str(), status.attempts), ("ada", 0));
    assert!(status.started_unix_ms.is_none() && status.result.is_none());
    let cell_b: CellId = "cell-b".parse().unwrap();
    let only_b = queue.list(Some(&cell_b), false).await.unwrap();
    assert_eq!(only_b.iter().map(|s| s.id).collect::<Vec<_>>(), [second]);
    assert_eq!(queue.list(None, false).await.unwrap().len(), 2);

    let bad = JobSpec {
        components: 0,
        ..spec("cell-a")
    };
    let refused = queue.submit(&bad, "ada").await.unwrap_err();
    assert!(
        matches!(refused, QueueError::InvalidSpec(JobSpecError::NoComponents)),
        "{refused:?}"
    );
    assert!(matches!(
        queue.status(JobId(99)).await,
        Err(QueueError::NoSuchJob(JobId(99)))
    ));
}

#[tokio::test]
async fn a_busy_cell_does_not_starve_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let (_store, queue) = open(&dir).await;
    let mut a = Vec::new();
    for _ in 0..5 {
        a.push(queue.submit(&spec("cell-a"), "ada").await.unwrap());
    }
    let b = queue.submit(&spec("cell-b"), "bob").await.unwrap();
    let mut order = Vec::new();
    while let Some(job) = queue.claim_next(1).await.unwrap() {
        assert_eq!(job.attempts, 1);
        order.push(job.id);
        // A cell C appears while A's second job runs: it goes next.
        if order.len() == 3 {
            let c = queue.submit(&spec("cell-c"), "cy").await.unwrap();
            assert_eq!(queue.claim_next(1).await.unwrap(), None, "one at a time");
            queue.succeed(job.id, &result()).await.unwrap();
            let next = queue.claim_next(1).await.unwrap().unwrap();
            assert_eq!(next.id, c);
            order.push(next.id);
            queue.succeed(next.id, &result()).await.unwrap();
            continue;
        }
        queue.succeed(job.id, &result()).await.unwrap();
    }
    assert_eq!(order.len(), 7);
    assert_eq!(&order[..3], &[a[0], b, a[1]]);
    assert_eq!(&order[4..], &a[2..]);
    let finished = queue.list(None, true).await.unwrap();
    assert!(finished.iter().all(|s| s.state == JobState::Succeeded));
    assert!(queue.list(None, false).await.unwrap().is_empty());
}

#[tokio::test]
async fn at_most_max_running_jobs_run() {
    let dir = tempfile::tempdir().unwrap();
    let (_store, queue) = open(&dir).await;
    for cell in ["cell-a", "cell-b", "cell-c"] {
        queue.submit(&spec(cell), "ada").await.unwrap();
    }
    let first = queue.claim_next(2).await.unwrap().unwrap();
    let second = queue.claim_next(2).await.unwrap().unwrap();
    assert_ne!(first.id, second.id);
    assert_eq!(queue.claim_next(2).await.unwrap(), None);
    queue.fail(first.id, "no frames").await.unwrap();
    let third = queue.claim_next(2).await.unwrap().unwrap();
    assert_eq!(third.spec.cell.as_str(), "cell-c");
    let failed = queue.status(first.id).await.unwrap();
    assert_eq!(failed.state, JobState::Failed);
    assert_eq!(failed.error.as_deref(), Some("no frames"));
    assert!(failed.finished_unix_ms.is_some());
    // Finishing twice is refused, naming the state.
    assert!(matches!(
        queue.succeed(first.id, &result()).await,
        Err(QueueError::NotRunning {
            state: JobState::Failed,
            ..
        })
    ));
}

#[tokio::test]
async fn cancel_queued_running_and_finished_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let (_store, queue) = open(&dir).await;
    let running = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    let queued = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    assert_eq!(queue.claim_next(1).await.unwrap().unwrap().id, running);

    assert_eq!(
        queue.cancel(queued, "bob").await.unwrap(),
        CancelOutcome::Cancelled
    );
    let status = queue.status(queued).await.unwrap();
    assert_eq!(status.state, JobState::Cancelled);
    assert_eq!(status.cancel_requested_by.as_deref(), Some("bob"));

    assert_eq!(queue.cancel_requested(running).await.unwrap(), None);
    assert_eq!(
        queue.cancel(running, "bob").await.unwrap(),
        CancelOutcome::Stopping
    );
    // A second request keeps the first requester.
    assert_eq!(
        queue.cancel(running, "cy").await.unwrap(),
        CancelOutcome::Stopping
    );
    assert_eq!(
        queue.cancel_requested(running).await.unwrap().as_deref(),
        Some("bob")
    );
    assert_eq!(
        queue.running_with_cancel_requested().await.unwrap(),
        [running]
    );
    assert_eq!(
        queue.status(running).await.unwrap().state,
        JobState::Running
    );
    queue.finish_cancelled(running).await.unwrap();

    let refused = queue.cancel(running, "bob").await.unwrap();
    assert_eq!(refused, CancelOutcome::AlreadyFinished(JobState::Cancelled));
    let reason = refused.refusal(running).unwrap();
    assert!(reason.contains("already cancelled"), "{reason}");
    assert!(matches!(
        queue.cancel(JobId(42), "bob").await,
        Err(QueueError::NoSuchJob(JobId(42)))
    ));
}

#[tokio::test]
async fn interrupted_jobs_run_again_until_the_attempts_cap() {
    let dir = tempfile::tempdir().unwrap();
    let (store, queue) = open(&dir).await;
    let job = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    let flagged = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    drop(queue);
    store.close().await;

    // Each round: a trainer starts, claims, and dies (the pool is closed
    // without marking anything).
    for attempt in 1..=MAX_ATTEMPTS {
        let (store, queue) = open(&dir).await;
        let found = queue.requeue_interrupted().await.unwrap();
        if attempt == 1 {
            assert_eq!(found, InterruptedJobs::default());
        } else {
            assert_eq!(found.requeued, [job]);
        }
        let claimed = queue.claim_next(1).await.unwrap().unwrap();
        assert_eq!((claimed.id, claimed.attempts), (job, attempt));
        store.close().await;
    }
    let (_store, queue) = open(&dir).await;
    let found = queue.requeue_interrupted().await.unwrap();
    assert_eq!(found.failed, [job]);
    let status = queue.status(job).await.unwrap();
    assert_eq!((status.state, status.attempts), (JobState::Failed, 3));
    let error = status.error.unwrap();
    assert!(error.contains("each of its 3 attempts"), "{error}");

    // A running job someone asked to cancel ends cancelled, not queued.
    assert_eq!(queue.claim_next(1).await.unwrap().unwrap().id, flagged);
    queue.cancel(flagged, "bob").await.unwrap();
    let found = queue.requeue_interrupted().await.unwrap();
    assert_eq!(found.cancelled, [flagged]);
    assert_eq!(
        queue.status(flagged).await.unwrap().state,
        JobState::Cancelled
    );
}

#[tokio::test]
async fn a_job_handed_back_at_shutdown_keeps_its_attempts() {
    let dir = tempfile::tempdir().unwrap();
    let (_store, queue) = open(&dir).await;
    let job = queue.submit(&spec("cell-a"), "ada").await.unwrap();
    for _ in 0..MAX_ATTEMPTS + 1 {
        queue.claim_next(1).await.unwrap().unwrap();
        queue
            .hand_back(job, &progress(job, JobPhase::Queued))
            .await
            .unwrap();
    }
    let status = queue.status(job).await.unwrap();
    assert_eq!((status.state, status.attempts), (JobState::Queued, 0));
    assert_eq!(status.progress.unwrap().phase, JobPhase::Queued);
    assert_eq!(queue.claim_next(1).await.unwrap().unwrap().attempts, 1);
}

#[tokio::test]
async fn progress_is_kept_across_a_restart_but_not_after_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let job = {
        let (store, queue) = open(&dir).await;
        let job = queue.submit(&spec("cell-a"), "ada").await.unwrap();
        // Progress of a job that is not running is not kept.
        queue
            .record_progress(job, &progress(job, JobPhase::Bpm))
            .await
            .unwrap();
        assert_eq!(queue.status(job).await.unwrap().progress, None);
        queue.claim_next(1).await.unwrap().unwrap();
        queue
            .record_progress(job, &progress(job, JobPhase::Bpm))
            .await
            .unwrap();
        store.close().await;
        job
    };
    let (_store, queue) = open(&dir).await;
    let status = queue.status(job).await.unwrap();
    assert_eq!(status.progress, Some(progress(job, JobPhase::Bpm)));
    queue.succeed(job, &result()).await.unwrap();
    queue
        .record_progress(job, &progress(job, JobPhase::Saving))
        .await
        .unwrap();
    let status = queue.status(job).await.unwrap();
    assert_eq!(status.progress.unwrap().phase, JobPhase::Bpm);
    assert_eq!(status.result, Some(result()));
    // Job numbers are never reused.
    assert!(queue.submit(&spec("cell-a"), "ada").await.unwrap() > job);
}

#[tokio::test]
async fn succeeded_jobs_are_marked_for_publication_and_their_attempts_kept() {
    use super::{MAX_PUBLISH_REFUSALS, PublishAttempt};
    use vtp_proto::jobs::Publication;
    use vtp_proto::registry::ModelVersion;
    let dir = tempfile::tempdir().unwrap();
    let (store, plain) = open(&dir).await;
    let publishing = plain.clone().marking_for_publication(true);
    // Succeeded while publication was off: never offered.
    let before = plain.submit(&spec("cell-a"), "ada").await.unwrap();
    plain.claim_next(1).await.unwrap().unwrap();
    plain.succeed(before, &result()).await.unwrap();
    let mut jobs = Vec::new();
    for _ in 0..2 {
        let job = publishing.submit(&spec("cell-a"), "ada").await.unwrap();
        publishing.claim_next(1).await.unwrap().unwrap();
        publishing.succeed(job, &result()).await.unwrap();
        jobs.push(job);
    }
    // A failed job is not offered either.
    let failed = publishing.submit(&spec("cell-a"), "ada").await.unwrap();
    publishing.claim_next(1).await.unwrap().unwrap();
    publishing.fail(failed, "no").await.unwrap();
    assert_eq!(plain.status(before).await.unwrap().publication, None);
    assert_eq!(plain.status(failed).await.unwrap().publication, None);
    assert_eq!(publishing.pending_publications().await.unwrap(), jobs);

    // Unreachable: pending, without limit; the error is kept.
    for attempt in 1..=MAX_PUBLISH_REFUSALS + 2 {
        let after = publishing
            .record_publish_attempt(jobs[0], &PublishAttempt::Unreachable("down".into()))
            .await
            .unwrap();
        assert_eq!(
            after,
            Some(Publication::Pending {
                attempts: attempt,
                last_error: Some("down".into())
            })
        );
    }
    let version = ModelVersion::new("push".parse().unwrap(), 4);
    let after = publishing
        .record_publish_attempt(jobs[0], &PublishAttempt::Registered(version.clone()))
        .await
        .unwrap();
    assert_eq!(after, Some(Publication::Registered(version.clone())));
    // A late answer does not change a registered job.
    publishing
        .record_publish_attempt(jobs[0], &PublishAttempt::Refused("late".into()))
        .await
        .unwrap();
    assert_eq!(
        plain.status(jobs[0]).await.unwrap().publication,
        Some(Publication::Registered(version))
    );

    // Refused: offered again up to the limit, then not any more.
    for _ in 1..MAX_PUBLISH_REFUSALS {
        let after = publishing
            .record_publish_attempt(jobs[1], &PublishAttempt::Refused("no".into()))
            .await
            .unwrap();
        assert!(
            matches!(after, Some(Publication::Pending { .. })),
            "{after:?}"
        );
    }
    let after = publishing
        .record_publish_attempt(jobs[1], &PublishAttempt::Refused("no".into()))
        .await
        .unwrap();
    assert_eq!(
        after,
        Some(Publication::Refused {
            attempts: MAX_PUBLISH_REFUSALS,
            reason: "no".into()
        })
    );
    assert!(publishing.pending_publications().await.unwrap().is_empty());

    // Kept across a restart.
    store.close().await;
    let (_store, queue) = open(&dir).await;
    assert!(matches!(
        queue.status(jobs[1]).await.unwrap().publication,
        Some(Publication::Refused { .. })
    ));
}
