//! Runner tests, and the helpers the scheduler's tests share: synthetic
//! demonstrations stored through `Store::append`, small job specs, a
//! progress channel.

use super::*;
use crate::queue::JobQueue;
use crate::synthetic;
use tokio::sync::mpsc;
use vtp_proto::Model;
use vtp_proto::episode::{EpisodeEnd, EpisodeStart, Record};
use vtp_proto::jobs::{JobId, JobSpec, TrainingParams};
use vtp_proto::stream::EpisodeHasher;

/// Small frames, so that a real fit takes milliseconds.
pub(crate) const TINY: ImageSize = ImageSize {
    width: 32,
    height: 24,
};

/// Longest a test waits for an event before it fails.
pub(crate) const PATIENCE: Duration = Duration::from_secs(60);

pub(crate) fn cell(name: &str) -> CellId {
    name.parse().unwrap()
}

pub(crate) fn push() -> TaskId {
    "push".parse().unwrap()
}

/// A job that fits in milliseconds on [`TINY`] demonstrations.
pub(crate) fn tiny_spec(cell_name: &str) -> JobSpec {
    JobSpec {
        components: 4,
        hidden: 8,
        training: TrainingParams {
            batch_size: 16,
            max_epochs: 300,
            time_budget_s: 30.0,
            ..TrainingParams::default()
        },
        ..JobSpec::paper(cell(cell_name), push())
    }
}

/// A job whose BPM runs until it is stopped (two minutes at most).
pub(crate) fn endless_spec(cell_name: &str) -> JobSpec {
    let mut spec = tiny_spec(cell_name);
    spec.training.max_epochs = u32::MAX;
    spec.training.patience = u32::MAX;
    spec.training.time_budget_s = 120.0;
    spec
}

/// Renders a synthetic demonstration of `steps` steps at `image` and
/// stores it as `episode` of `cell` through the store's append path; a
/// complete one also gets its `End` and its digest checked.
pub(crate) async fn store_demo(
    store: &Store,
    cell: &CellId,
    task: &TaskId,
    episode: u64,
    image: ImageSize,
    steps: usize,
    complete: bool,
) {
    let plan = synthetic::DemoPlan {
        steps,
        ..synthetic::paper_plans()[(episode % 2) as usize]
    };
    let demo = synthetic::demonstrations(image, &[plan], episode).remove(0);
    let mut records = vec![
        Record::Start(EpisodeStart {
            cell: cell.clone(),
            task: task.clone(),
            episode,
            image,
            operator: "ada".into(),
            started_unix_ms: 1_700_000_000_000,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .encode(),
    ];
    for (sequence, frame) in demo.frames.iter().enumerate() {
        let hand = demo.hand_mm[sequence];
        records.push(
            Record::Step(Step {
                sequence: sequence as u64,
                capture_ns: sequence as u64 * 33_333_333,
                frame: frame.clone(),
                movement_mm: demo.movements[sequence],
                hand_mm: [hand[0], hand[1], 0.0],
            })
            .encode(),
        );
    }
    if complete {
        records.push(
            Record::End(EpisodeEnd {
                steps: demo.frames.len() as u64,
                duration_ns: demo.frames.len() as u64 * 33_333_333,
            })
            .encode(),
        );
    }
    let mut hasher = EpisodeHasher::default();
    records.iter().for_each(|record| hasher.add(record));
    store.append(cell, episode, 0, records).await.unwrap();
    if complete {
        assert!(
            store
                .complete(cell, episode, hasher.finish())
                .await
                .unwrap()
        );
    }
}

/// Two complete demonstrations of `push`, episodes 1 and 2.
pub(crate) async fn store_two_demos(store: &Store, cell: &CellId) {
    store_demo(store, cell, &push(), 1, TINY, 30, true).await;
    store_demo(store, cell, &push(), 2, TINY, 40, true).await;
}

/// A progress callback that never blocks, and the receiving end. The
/// receiver sees `None` once every copy of the callback is dropped.
pub(crate) fn progress_channel() -> (
    impl Fn(JobProgress) + Send + Sync + 'static,
    mpsc::UnboundedReceiver<JobProgress>,
) {
    let (sender, receiver) = mpsc::unbounded_channel();
    (
        move |progress| {
            let _ = sender.send(progress);
        },
        receiver,
    )
}

/// Waits for the first report matching `wanted`.
pub(crate) async fn first_report(
    receiver: &mut mpsc::UnboundedReceiver<JobProgress>,
    wanted: impl Fn(&JobProgress) -> bool,
) -> JobProgress {
    tokio::time::timeout(PATIENCE, async {
        loop {
            let progress = receiver.recv().await.expect("progress ended first");
            if wanted(&progress) {
                return progress;
            }
        }
    })
    .await
    .expect("the report came in time")
}

fn job(spec: JobSpec) -> Job {
    Job {
        id: JobId(7),
        spec,
        attempts: 1,
        submitted_by: "ada".into(),
    }
}

/// Runs `job` with nothing kept from earlier jobs and no cancellation.
async fn run_alone(
    store: &Store,
    job: &Job,
    progress: impl Fn(JobProgress) + Send + Sync + 'static,
) -> Result<JobResult, JobError> {
    run_job(
        store,
        job,
        &Arc::default(),
        progress,
        CancellationToken::new(),
    )
    .await
}

fn models(store: &Store) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(store.models_dir())
        .unwrap()
        .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[tokio::test]
async fn a_job_fits_stored_demonstrations_into_a_matching_artifact() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let a = cell("cell-a");
    store_two_demos(&store, &a).await;
    let spec = JobSpec {
        episodes: Some(vec![2, 1]),
        ..tiny_spec("cell-a")
    };
    let (sink, mut receiver) = progress_channel();
    let result = run_alone(&store, &job(spec), sink).await.unwrap();

    assert_eq!(result.episodes, [2, 1]);
    assert_eq!((result.frames, result.training_images), (70, 70));
    assert!(result.epochs >= 1 && result.epochs <= 300);
    assert!(result.final_residual.is_finite());
    let bytes = std::fs::read(artifact_path(&store, &result)).unwrap();
    assert_eq!(bytes.len() as u64, result.model_bytes);
    assert_eq!(ContentHash::of(&bytes), result.model_hash);
    let model = Model::decode(&bytes).unwrap();
    assert_eq!((model.image, model.component_count()), (TINY, 4));
    assert_eq!(model.network.hidden, 8);
    assert_eq!(model.training.frames, 70);
    assert_eq!(model.termination.goals.len(), 2);
    let expected_name = format!("job-7-{}.vtpm", &result.model_hash.to_string()[..12]);
    assert_eq!(result.model_path, format!("models/{expected_name}"));
    assert_eq!(models(&store), [expected_name], "no temporary file is left");

    let mut reports = Vec::new();
    while let Some(progress) = receiver.recv().await {
        reports.push(progress);
    }
    let phases: Vec<JobPhase> = reports.iter().map(|p| p.phase).collect();
    let mut distinct = phases.clone();
    distinct.dedup();
    assert_eq!(
        distinct,
        [
            JobPhase::Loading,
            JobPhase::Pca,
            JobPhase::Bpm,
            JobPhase::Saving
        ]
    );
    assert!(reports.windows(2).all(|w| w[0].fraction <= w[1].fraction));
    assert!(reports.iter().all(|p| p.job == JobId(7) && p.cell == a));
    let bpm = reports.iter().find(|p| p.phase == JobPhase::Bpm).unwrap();
    assert_eq!(bpm.epoch, Some(1));
    assert!(bpm.eta_seconds.unwrap() >= 0.0 && bpm.pca_seconds.is_some());
    let saving = reports.last().unwrap();
    assert_eq!(saving.epoch, Some(result.epochs));
}

#[tokio::test]
async fn without_a_list_every_complete_demonstration_of_the_task_is_fitted() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let a = cell("cell-a");
    store_two_demos(&store, &a).await;
    let other: TaskId = "stack".parse().unwrap();
    store_demo(&store, &a, &other, 3, TINY, 20, true).await;
    store_demo(&store, &a, &push(), 4, TINY, 20, false).await;
    store_demo(&store, &cell("cell-b"), &push(), 5, TINY, 20, true).await;
    let (sink, _receiver) = progress_channel();
    let result = run_alone(&store, &job(tiny_spec("cell-a")), sink)
        .await
        .unwrap();
    assert_eq!(result.episodes, [1, 2]);
}

#[tokio::test]
async fn missing_incomplete_or_mismatched_episodes_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let a = cell("cell-a");
    store_two_demos(&store, &a).await;
    store_demo(&store, &a, &"stack".parse().unwrap(), 3, TINY, 20, true).await;
    store_demo(&store, &a, &push(), 4, TINY, 20, false).await;
    let half = ImageSize {
        width: 16,
        height: 12,
    };
    store_demo(&store, &a, &push(), 5, half, 20, true).await;

    let run = |episodes: Option<Vec<u64>>, cell_name: &'static str| {
        let store = store.clone();
        async move {
            let spec = JobSpec {
                episodes,
                ..tiny_spec(cell_name)
            };
            let (sink, _receiver) = progress_channel();
            run_alone(&store, &job(spec), sink).await.unwrap_err()
        }
    };
    let missing = run(Some(vec![1, 9]), "cell-a").await;
    assert!(matches!(
        missing,
        JobError::MissingEpisode { episode: 9, .. }
    ));
    assert_eq!(
        missing.to_string(),
        "cell cell-a episode 9 is not in the trainer's store"
    );
    let incomplete = run(Some(vec![4]), "cell-a").await;
    assert!(
        incomplete
            .to_string()
            .starts_with("cell cell-a episode 4 is not complete in the trainer's store"),
        "{incomplete}"
    );
    let wrong_task = run(Some(vec![3]), "cell-a").await;
    assert_eq!(
        wrong_task.to_string(),
        "cell cell-a episode 3 teaches task stack, not push"
    );
    let sizes = run(Some(vec![1, 5]), "cell-a").await;
    assert!(
        matches!(sizes, JobError::FrameSizesDiffer { episode: 5, .. }),
        "{sizes}"
    );
    assert!(sizes.to_string().contains("16x12"), "{sizes}");
    let none = run(None, "cell-b").await;
    assert_eq!(
        none.to_string(),
        "cell cell-b has no complete demonstration of task push to train on"
    );
    assert!(models(&store).is_empty());
}

#[tokio::test]
async fn cancelling_stops_bpm_and_writes_no_artifact() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    store_two_demos(&store, &cell("cell-a")).await;
    let (sink, mut receiver) = progress_channel();
    let cancel = CancellationToken::new();
    let running = tokio::spawn({
        let store = store.clone();
        let cancel = cancel.clone();
        async move {
            run_job(
                &store,
                &job(endless_spec("cell-a")),
                &Arc::default(),
                sink,
                cancel,
            )
            .await
        }
    });
    first_report(&mut receiver, |p| p.phase == JobPhase::Bpm).await;
    cancel.cancel();
    let outcome = tokio::time::timeout(PATIENCE, running)
        .await
        .unwrap()
        .unwrap();
    assert!(matches!(outcome, Err(JobError::Cancelled)), "{outcome:?}");
    assert!(models(&store).is_empty());
}

#[tokio::test]
async fn dropping_a_running_job_stops_its_fitting_thread() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    store_two_demos(&store, &cell("cell-a")).await;
    let (sink, mut receiver) = progress_channel();
    let running = tokio::spawn({
        let store = store.clone();
        async move { run_alone(&store, &job(endless_spec("cell-a")), sink).await }
    });
    first_report(&mut receiver, |p| p.phase == JobPhase::Bpm).await;
    running.abort();
    // The fitting thread holds the callback: the channel closes when that
    // thread ends, long before BPM's two-minute budget.
    let ended = tokio::time::timeout(PATIENCE, async {
        while let Some(progress) = receiver.recv().await {
            assert_ne!(progress.phase, JobPhase::Saving);
        }
    })
    .await;
    assert!(ended.is_ok(), "the fitting thread kept running");
    assert!(models(&store).is_empty());
}

#[tokio::test]
async fn the_paper_spec_fits_with_the_fitting_defaults() {
    let spec = JobSpec::paper(cell("cell-a"), push());
    let defaults = FitConfig::default();
    assert_eq!(spec.components as usize, defaults.components);
    assert_eq!(spec.bpm_params(), defaults.bpm);
    assert_eq!(spec.lighting, defaults.lighting);
    // A queue over the same store accepts it.
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    JobQueue::new(store.pool().clone())
        .submit(&spec, "ada")
        .await
        .unwrap();
}

#[tokio::test]
async fn a_retrain_starts_from_the_model_of_fewer_episodes_and_a_damaged_one_is_passed_over() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    store_two_demos(&store, &cell("cell-a")).await;
    let queue = JobQueue::new(store.pool().clone());
    let memory: Arc<JobMemory> = Arc::default();
    // Runs a job on these episodes through the queue; the message with
    // which its PCA phase begins, and its result.
    let run = async |episodes: Vec<u64>| {
        let spec = JobSpec {
            episodes: Some(episodes),
            ..tiny_spec("cell-a")
        };
        let id = queue.submit(&spec, "ada").await.unwrap();
        let job = queue.claim_next(1).await.unwrap().unwrap();
        assert_eq!(job.id, id);
        let (sink, mut receiver) = progress_channel();
        let result = run_job(&store, &job, &memory, sink, CancellationToken::new())
            .await
            .unwrap();
        queue.succeed(id, &result).await.unwrap();
        let pca = first_report(&mut receiver, |p| p.phase == JobPhase::Pca).await;
        (id, pca.message.unwrap(), result)
    };
    let (first, message, first_result) = run(vec![1]).await;
    assert!(message.ends_with("BPM from random weights"), "{message}");
    // The trainer kept the first episode's Gram block for the next job.
    let kept = memory.gram.lock().unwrap().bytes();
    assert_eq!(kept, 30 * 30 * size_of::<i64>());
    let (_, message, _) = run(vec![1, 2]).await;
    assert!(
        message.ends_with(&format!("BPM from job {}'s network", first.0)),
        "{message}"
    );
    // The same episodes again: the model of the same episodes is not one
    // of fewer, and the one-episode model's file is damaged, so BPM starts
    // afresh (logged), and the job still succeeds.
    std::fs::write(artifact_path(&store, &first_result), b"not a model").unwrap();
    let (_, message, result) = run(vec![2, 1]).await;
    assert!(message.ends_with("BPM from random weights"), "{message}");
    assert!(result.final_residual.is_finite());
}

#[tokio::test]
async fn a_retrain_takes_the_steps_it_kept_and_fits_the_same_model_from_them() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let cell_a = cell("cell-a");
    store_two_demos(&store, &cell_a).await;
    let queue = JobQueue::new(store.pool().clone());
    let run = async |memory: &Arc<JobMemory>| {
        let spec = JobSpec {
            episodes: Some(vec![1, 2]),
            ..tiny_spec("cell-a")
        };
        let id = queue.submit(&spec, "ada").await.unwrap();
        let job = queue.claim_next(1).await.unwrap().unwrap();
        let (sink, _receiver) = progress_channel();
        let result = run_job(&store, &job, memory, sink, CancellationToken::new())
            .await
            .unwrap();
        queue.succeed(id, &result).await.unwrap();
        result
    };
    let memory: Arc<JobMemory> = Arc::default();
    let first = run(&memory).await;
    // Both episodes' frames (30 and 40 of them) are kept.
    let kept = memory.steps.lock().unwrap().bytes();
    assert_eq!(kept, 70 * TINY.pixels());
    // The next job does not read the store: its episode files are gone.
    for episode in [1, 2] {
        std::fs::remove_file(store.episode_path(&cell_a, episode)).unwrap();
    }
    let again = run(&memory).await;
    let model = |result: &JobResult| {
        Model::decode(&std::fs::read(artifact_path(&store, result)).unwrap()).unwrap()
    };
    let (first, again) = (model(&first), model(&again));
    // The same model (what it records of how long training took aside).
    assert_eq!(again.pca, first.pca);
    assert_eq!(again.network, first.network);
    assert_eq!(again.termination, first.termination);
    assert_eq!(again.training.epochs, first.training.epochs);
    // Without the kept steps the job has to read them, and cannot.
    let spec = JobSpec {
        episodes: Some(vec![1, 2]),
        ..tiny_spec("cell-a")
    };
    queue.submit(&spec, "ada").await.unwrap();
    let job = queue.claim_next(1).await.unwrap().unwrap();
    let (sink, _receiver) = progress_channel();
    let fresh: Arc<JobMemory> = Arc::default();
    assert!(
        run_job(&store, &job, &fresh, sink, CancellationToken::new())
            .await
            .is_err()
    );
}
