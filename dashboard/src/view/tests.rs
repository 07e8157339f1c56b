use super::*;
use vtp_proto::episode::EpisodeClass;
use vtp_proto::jobs::{JobPhase, JobSpec, JobState};
use vtp_proto::registry::{DeploymentState, RolloutId, RolloutState, RolloutStrategy};

fn cell(name: &str) -> CellId {
    name.parse().unwrap()
}

fn push(version: u32) -> ModelVersion {
    ModelVersion::new("push".parse().unwrap(), version)
}

fn status(name: &str) -> CellStatus {
    CellStatus {
        cell: cell(name),
        online: true,
        last_seen_unix_ms: 1,
        running: Some(push(1)),
        active_rollout: None,
    }
}

fn playback(name: &str, version: u32, started: u64, reached_goal: bool) -> PlaybackReport {
    PlaybackReport {
        cell: cell(name),
        model: push(version),
        started_unix_ms: started,
        steps: 90,
        duration_ms: 3000,
        reached_goal,
        stop_kind: if reached_goal {
            "reached the goal"
        } else {
            "no progress"
        }
        .into(),
        stop_reason: String::new(),
        true_error_mm: None,
        corrected: false,
    }
}

fn rollout(id: u64, kind: RolloutKind, state: RolloutState) -> RolloutStatus {
    RolloutStatus {
        id: RolloutId(id),
        kind,
        target: Some(push(2)),
        strategy: RolloutStrategy::Single,
        state,
        requested_by: "fm".into(),
        created_unix_ms: id,
        finished_unix_ms: None,
        reason: None,
        undoes: None,
        cells: vec![],
    }
}

fn record(name: &str, rollout: u64, since: u64) -> DeploymentRecord {
    DeploymentRecord {
        cell: cell(name),
        model: push(2),
        rollout: RolloutId(rollout),
        requested_by: "fm".into(),
        state: DeploymentState::Activated,
        ordered_unix_ms: since,
        since_unix_ms: since,
        reason: None,
    }
}

fn job(id: u64, state: JobState) -> JobStatus {
    JobStatus {
        id: JobId(id),
        spec: JobSpec::paper(cell("cell-1"), "push".parse().unwrap()),
        state,
        submitted_by: "ada".into(),
        submitted_unix_ms: id,
        started_unix_ms: None,
        finished_unix_ms: None,
        attempts: 1,
        cancel_requested_by: None,
        error: None,
        result: None,
        progress: None,
        publication: None,
    }
}

fn progress(job: u64, phase: JobPhase) -> JobProgress {
    JobProgress {
        job: JobId(job),
        cell: cell("cell-1"),
        task: "push".parse().unwrap(),
        phase,
        fraction: 0.5,
        pca_seconds: None,
        epoch: Some(10),
        residual: Some(0.1),
        eta_seconds: Some(2.0),
        message: None,
    }
}

fn episode(name: &str, number: u64) -> EpisodeSummary {
    EpisodeSummary {
        cell: cell(name),
        episode: number,
        task: Some("push".parse().unwrap()),
        operator: None,
        started_unix_ms: Some(number),
        steps: 100,
        duration_ms: Some(3300),
        arrival: vtp_proto::jobs::EpisodeArrival::Complete,
        kind: EpisodeClass::Demonstration,
        corrects: None,
    }
}

fn view(registry: &RegistryAnswers, trainer: &TrainerAnswers) -> FleetView {
    assemble(registry, trainer, &BTreeMap::new(), Default::default(), 7)
}

#[test]
fn each_cell_shows_its_newest_playback_and_success_per_version_newest_first() {
    let summary = ModelSummary {
        name: "push".parse().unwrap(),
        task: "push".parse().unwrap(),
        latest_version: 2,
        created_unix_ms: 1,
        created_by: "ada".into(),
    };
    let field = |version, cell_name: &str, playbacks, reached_goal| FieldResults {
        version,
        cell: cell(cell_name),
        playbacks,
        reached_goal,
        corrected: 0,
        last_unix_ms: 0,
    };
    let registry = RegistryAnswers {
        // The registry lists cells in its own order: shown by name.
        cells: vec![status("cell-2"), status("cell-1")],
        playbacks: vec![
            playback("cell-1", 2, 30, false),
            playback("cell-2", 1, 20, true),
            playback("cell-1", 2, 10, true),
        ],
        field: vec![(
            summary,
            vec![
                field(1, "cell-1", 4, 1),
                field(2, "cell-1", 2, 1),
                field(1, "cell-2", 0, 0),
            ],
        )],
        ..Default::default()
    };
    let view = view(&registry, &TrainerAnswers::default());
    let names: Vec<_> = view.cells.iter().map(|c| c.status.cell.as_str()).collect();
    assert_eq!(names, ["cell-1", "cell-2"]);
    let first = &view.cells[0];
    assert_eq!(first.last_playback.as_ref().unwrap().started_unix_ms, 30);
    assert!(!first.last_playback.as_ref().unwrap().reached_goal);
    let rates: Vec<_> = first
        .field
        .iter()
        .map(|f| (f.model.version, f.success_rate))
        .collect();
    assert_eq!(rates, [(2, 0.5), (1, 0.25)]);
    assert_eq!(
        view.cells[1].field[0].success_rate, 0.0,
        "no playbacks: 0, not NaN"
    );
}

#[test]
fn history_is_newest_first_and_names_a_rollback() {
    let registry = RegistryAnswers {
        rollouts: vec![
            rollout(2, RolloutKind::Rollback, RolloutState::Succeeded),
            rollout(1, RolloutKind::Rollout, RolloutState::Succeeded),
        ],
        history: vec![record("cell-1", 1, 100), record("cell-1", 2, 200)],
        ..Default::default()
    };
    let view = view(&registry, &TrainerAnswers::default());
    let rows: Vec<_> = view.history.iter().map(|h| h.ordered_by.as_str()).collect();
    assert_eq!(rows, ["rollback 2", "rollout 1"]);
}

#[test]
fn rollouts_in_progress_come_first_then_a_few_finished() {
    let mut rollouts: Vec<_> = (1..=9)
        .rev()
        .map(|id| rollout(id, RolloutKind::Rollout, RolloutState::Succeeded))
        .collect();
    rollouts[8].state = RolloutState::Active; // the oldest, still running
    let registry = RegistryAnswers {
        rollouts,
        ..Default::default()
    };
    let view = view(&registry, &TrainerAnswers::default());
    let ids: Vec<_> = view.rollouts.iter().map(|r| r.id.0).collect();
    assert_eq!(ids, [1, 9, 8, 7, 6, 5]);
    assert_eq!(view.rollouts.len(), 1 + FINISHED_ROLLOUTS_SHOWN);
}

#[test]
fn live_progress_shows_for_a_running_job_only_and_phases_are_words() {
    let mut done = job(1, JobState::Succeeded);
    done.progress = Some(progress(1, JobPhase::Done));
    let trainer = TrainerAnswers {
        jobs: vec![done, job(2, JobState::Running), job(3, JobState::Queued)],
        episodes: vec![],
    };
    let live = BTreeMap::from([
        (JobId(1), progress(1, JobPhase::Bpm)),
        (JobId(2), progress(2, JobPhase::Bpm)),
    ]);
    let view = assemble(
        &RegistryAnswers::default(),
        &trainer,
        &live,
        Default::default(),
        7,
    );
    let jobs: Vec<_> = view
        .jobs
        .iter()
        .map(|j| (j.status.id.0, j.phase.as_deref()))
        .collect();
    assert_eq!(
        jobs,
        [
            (2, Some("training the network")),
            (3, None),
            (1, Some("done"))
        ],
        "unfinished first; a finished job keeps its own last progress"
    );
}

#[test]
fn demonstrations_are_capped_per_cell() {
    let mut episodes: Vec<_> = (0..8).rev().map(|n| episode("cell-1", n)).collect();
    episodes.push(episode("cell-2", 0));
    let trainer = TrainerAnswers {
        jobs: vec![],
        episodes,
    };
    let view = view(&RegistryAnswers::default(), &trainer);
    let shown: Vec<_> = view
        .demonstrations
        .iter()
        .map(|e| (e.cell.as_str(), e.episode))
        .collect();
    assert_eq!(
        shown,
        [
            ("cell-1", 7),
            ("cell-1", 6),
            ("cell-1", 5),
            ("cell-1", 4),
            ("cell-1", 3),
            ("cell-2", 0)
        ]
    );
}

#[test]
fn the_page_data_carries_the_cli_json_fields() {
    let registry = RegistryAnswers {
        cells: vec![status("cell-1")],
        history: vec![record("cell-1", 1, 100)],
        ..Default::default()
    };
    let json = serde_json::to_value(view(&registry, &TrainerAnswers::default())).unwrap();
    // `vtp cells --json` and `vtp history --json` fields, flattened in.
    let cell = &json["cells"][0];
    assert_eq!(cell["cell"], "cell-1");
    assert_eq!(cell["running"]["version"], 1);
    assert_eq!(cell["online"], true);
    let row = &json["history"][0];
    assert_eq!(row["since_unix_ms"], 100);
    assert_eq!(row["state"], "Activated");
    assert_eq!(row["ordered_by"], "rollout 1");
}
