use super::*;
use vtp_proto::ImageSize;
use vtp_proto::episode::{EpisodeClass, EpisodeEnd, EpisodeStart, Record, Step};
use vtp_proto::stream::{EpisodeDigest, EpisodeHasher};

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

const IMAGE: ImageSize = ImageSize {
    width: 8,
    height: 4,
};

/// The framed records of an episode of `steps` steps, Start and End included.
fn episode_records(episode: u64, steps: u64) -> Vec<Vec<u8>> {
    let mut records = vec![
        Record::Start(EpisodeStart {
            cell: cell(),
            task: "push".parse().unwrap(),
            episode,
            image: IMAGE,
            operator: "ada".into(),
            started_unix_ms: 1_700_000_000_000,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .encode(),
    ];
    for sequence in 0..steps {
        records.push(
            Record::Step(Step {
                sequence,
                capture_ns: sequence * 33_333_333,
                frame: vec![sequence as u8; IMAGE.pixels()],
                movement_mm: [0.5, -0.25],
                hand_mm: [200.0 + sequence as f32, 0.0, 0.0],
            })
            .encode(),
        );
    }
    records.push(
        Record::End(EpisodeEnd {
            steps,
            duration_ns: steps * 33_333_333,
        })
        .encode(),
    );
    records
}

fn digest(records: &[Vec<u8>]) -> EpisodeDigest {
    let mut hasher = EpisodeHasher::default();
    for record in records {
        hasher.add(record);
    }
    hasher.finish()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn appends_of_many_episodes_at_once_commit_in_groups_and_each_is_kept() {
    let directory = tempfile::tempdir().unwrap();
    let store = Store::open(directory.path()).await.unwrap();
    const EPISODES: u64 = 16;
    const STEPS: u64 = 10;
    // Each episode appended record by record by its own task, as ingest's
    // per-cell workers do, all at once.
    let appends = (0..EPISODES).map(|episode| {
        let store = store.clone();
        tokio::spawn(async move {
            let records = episode_records(episode, STEPS);
            for (index, record) in records.iter().enumerate() {
                let outcome = store
                    .append(&cell(), episode, index as u64, vec![record.clone()])
                    .await
                    .unwrap();
                assert_eq!(outcome.committed_records, index as u64 + 1);
            }
            assert!(
                store
                    .complete(&cell(), episode, digest(&records))
                    .await
                    .unwrap()
            );
        })
    });
    for append in appends.collect::<Vec<_>>() {
        append.await.unwrap();
    }
    let appended = EPISODES * (STEPS + 2);
    let groups = store
        .group
        .groups
        .load(std::sync::atomic::Ordering::Relaxed);
    // 16 appends wait while each group syncs; a commit per append (or
    // groups that shrink to one under load) would give `appended`.
    assert!(
        groups * 2 <= appended,
        "{groups} transactions for {appended} appends: hardly any were grouped"
    );
    // Every episode whole, and so again after reopening: every position
    // was durable.
    for reopened in [false, true] {
        let store = if reopened {
            Store::open(directory.path()).await.unwrap()
        } else {
            store.clone()
        };
        for episode in 0..EPISODES {
            let state = store.episode_state(&cell(), episode).await.unwrap();
            let state = state.unwrap();
            assert!(state.complete && state.steps == Some(STEPS), "{state:?}");
            assert_eq!(state.committed_records, STEPS + 2);
            let steps = store.read_steps(&cell(), episode).await.unwrap();
            assert_eq!(steps.len() as u64, STEPS);
        }
    }
}

#[tokio::test]
async fn records_arrive_once_in_order_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let records = episode_records(4, 5);
    let first = store
        .append(&cell(), 4, 0, records[..3].to_vec())
        .await
        .unwrap();
    assert_eq!(first.committed_records, 3);
    // A resend overlapping what is stored: only the new part is stored.
    let second = store
        .append(&cell(), 4, 1, records[1..5].to_vec())
        .await
        .unwrap();
    assert_eq!((second.committed_records, second.duplicates), (5, 2));
    // A gap stores nothing.
    let gap = store.append(&cell(), 4, 6, records[6..].to_vec()).await;
    assert!(
        matches!(
            gap,
            Err(StoreError::Gap {
                index: 6,
                committed: 5,
                ..
            })
        ),
        "{gap:?}"
    );
    let last = store
        .append(&cell(), 4, 5, records[5..].to_vec())
        .await
        .unwrap();
    assert!(last.ended);
    assert_eq!(last.committed_records, 7);
    // Not complete until the digest is checked.
    assert!(
        !store
            .episode_state(&cell(), 4)
            .await
            .unwrap()
            .unwrap()
            .complete
    );
    assert!(store.complete(&cell(), 4, digest(&records)).await.unwrap());
    let steps = store.read_steps(&cell(), 4).await.unwrap();
    assert_eq!(steps.len(), 5);
    assert_eq!(steps[3].frame, vec![3u8; IMAGE.pixels()]);
    let listed = store.episodes(None).await.unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].stored_steps, 5);
    assert_eq!(listed[0].task.as_ref().unwrap().as_str(), "push");
    assert!(listed[0].complete);
    // Anything after the End is refused.
    let after = store.append(&cell(), 4, 7, vec![records[2].clone()]).await;
    assert!(
        matches!(after, Err(StoreError::BadRecord { .. })),
        "{after:?}"
    );
}

#[tokio::test]
async fn damaged_or_foreign_records_are_refused_and_store_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let records = episode_records(1, 3);
    let mut corrupt = records[0].clone();
    let last = corrupt.len() - 1;
    corrupt[last] ^= 1;
    let refused = store.append(&cell(), 1, 0, vec![corrupt]).await;
    assert!(
        matches!(refused, Err(StoreError::BadRecord { index: 0, .. })),
        "{refused:?}"
    );
    // Records of episode 1 offered as episode 2.
    let foreign = store.append(&cell(), 2, 0, records[..1].to_vec()).await;
    assert!(
        matches!(foreign, Err(StoreError::BadRecord { .. })),
        "{foreign:?}"
    );
    // Steps out of order.
    store
        .append(&cell(), 1, 0, records[..1].to_vec())
        .await
        .unwrap();
    let swapped = store.append(&cell(), 1, 1, vec![records[2].clone()]).await;
    assert!(
        matches!(swapped, Err(StoreError::BadRecord { .. })),
        "{swapped:?}"
    );
    assert_eq!(
        store
            .episode_state(&cell(), 1)
            .await
            .unwrap()
            .unwrap()
            .committed_records,
        1
    );
    assert!(store.episode_state(&cell(), 2).await.unwrap().is_none());
}

#[tokio::test]
async fn a_crash_between_file_and_database_loses_nothing_committed() {
    let dir = tempfile::tempdir().unwrap();
    let records = episode_records(9, 4);
    {
        let store = Store::open(dir.path()).await.unwrap();
        store
            .append(&cell(), 9, 0, records[..3].to_vec())
            .await
            .unwrap();
        // The process wrote more bytes and died before committing them,
        // and the last of them is torn.
        let path = store.episode_path(&cell(), 9);
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        std::io::Write::write_all(&mut file, &records[3]).unwrap();
        std::io::Write::write_all(&mut file, &records[4][..10]).unwrap();
        store.close().await;
    }
    let store = Store::open(dir.path()).await.unwrap();
    let state = store.episode_state(&cell(), 9).await.unwrap().unwrap();
    assert_eq!(state.committed_records, 3);
    store
        .append(&cell(), 9, 3, records[3..].to_vec())
        .await
        .unwrap();
    assert!(store.complete(&cell(), 9, digest(&records)).await.unwrap());
    assert_eq!(store.read_steps(&cell(), 9).await.unwrap().len(), 4);
}

#[tokio::test]
async fn a_wrong_digest_or_a_shortened_file_means_fetch_again() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    let records = episode_records(2, 3);
    store.append(&cell(), 2, 0, records.clone()).await.unwrap();
    let wrong = store.complete(&cell(), 2, EpisodeDigest([0; 32])).await;
    assert!(wrong.is_err());
    let state = store.episode_state(&cell(), 2).await.unwrap().unwrap();
    assert_eq!((state.committed_records, state.complete), (0, false));

    store
        .append(&cell(), 2, 0, records[..4].to_vec())
        .await
        .unwrap();
    let path = store.episode_path(&cell(), 2);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(20)
        .unwrap();
    let short = store.append(&cell(), 2, 4, records[4..].to_vec()).await;
    assert!(
        matches!(short, Err(StoreError::FileShort { .. })),
        "{short:?}"
    );
    assert_eq!(
        store
            .episode_state(&cell(), 2)
            .await
            .unwrap()
            .unwrap()
            .committed_records,
        0
    );
    store.append(&cell(), 2, 0, records.clone()).await.unwrap();
    assert!(store.complete(&cell(), 2, digest(&records)).await.unwrap());
}

#[tokio::test]
async fn the_digest_is_kept_as_records_arrive_and_read_from_the_file_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let records = episode_records(5, 6);
    // Kept in memory across three appends.
    let store = Store::open(dir.path()).await.unwrap();
    store
        .append(&cell(), 5, 0, records[..2].to_vec())
        .await
        .unwrap();
    store
        .append(&cell(), 5, 2, records[2..5].to_vec())
        .await
        .unwrap();
    store
        .append(&cell(), 5, 5, records[5..].to_vec())
        .await
        .unwrap();
    assert!(store.complete(&cell(), 5, digest(&records)).await.unwrap());
    // A restart between appends: the rest of the episode is hashed from
    // the file, and a wrong digest is still refused.
    store
        .append(&cell(), 6, 0, episode_records(6, 6)[..3].to_vec())
        .await
        .unwrap();
    drop(store);
    let store = Store::open(dir.path()).await.unwrap();
    let records = episode_records(6, 6);
    store
        .append(&cell(), 6, 3, records[3..].to_vec())
        .await
        .unwrap();
    assert!(
        store
            .complete(&cell(), 6, EpisodeDigest([7; 32]))
            .await
            .is_err()
    );
    store.append(&cell(), 6, 0, records.clone()).await.unwrap();
    assert!(store.complete(&cell(), 6, digest(&records)).await.unwrap());
}

/// `episode_records` with the start's kind set to `kind`.
fn episode_records_of_kind(
    episode: u64,
    steps: u64,
    kind: vtp_proto::episode::EpisodeKind,
) -> Vec<Vec<u8>> {
    let mut records = episode_records(episode, steps);
    let (Record::Start(mut start), _) = Record::decode(&records[0]).unwrap() else {
        unreachable!("episode_records begins with its start")
    };
    start.kind = kind;
    records[0] = Record::Start(start).encode();
    records
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_from_before_retakes_keeps_its_corrections_and_stores_retakes() {
    use vtp_proto::episode::{EpisodeKind, Takeover};
    let directory = tempfile::tempdir().unwrap();
    // The schema as the builds before retakes left it: migrations 1 to 4,
    // with a correction stored.
    let before = tempfile::tempdir().unwrap();
    let migrations = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("migrations");
    for name in [
        "0001_episodes.sql",
        "0002_jobs.sql",
        "0003_publication.sql",
        "0004_corrections.sql",
    ] {
        std::fs::copy(migrations.join(name), before.path().join(name)).unwrap();
    }
    {
        let pool =
            vtp_files::database::open_durable(&directory.path().join(DATABASE_FILE), 1, false)
                .await
                .unwrap();
        sqlx::migrate::Migrator::new(before.path())
            .await
            .unwrap()
            .run(&pool)
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO episodes (cell, episode, task, kind, corrects, first_seen_unix_ms)
             VALUES ('cell-1', 0, 'push', 'correction', 'push@3 (no progress)', 1)",
        )
        .execute(&pool)
        .await
        .unwrap();
        pool.close().await;
    }

    let store = Store::open(directory.path()).await.unwrap();
    let kind_of = |episode: i64| {
        sqlx::query_scalar::<_, String>("SELECT kind FROM episodes WHERE episode = ?")
            .bind(episode)
            .fetch_one(&store.pool)
    };
    assert_eq!(kind_of(0).await.unwrap(), "correction", "kept as it was");
    let takeover = Takeover {
        model: Some("push@3".parse().unwrap()),
        artifact: vtp_proto::model::ContentHash([1; 32]),
        playback_started_unix_ms: 1_700_000_000_000,
        policy_steps: 12,
        stop_kind: "no progress".into(),
        stop_reason: "no progress for 2 s".into(),
        policy_steps_recorded: 0,
    };
    let records = episode_records_of_kind(1, 3, EpisodeKind::Retake(takeover));
    for (index, record) in records.iter().enumerate() {
        store
            .append(&cell(), 1, index as u64, vec![record.clone()])
            .await
            .unwrap();
    }
    assert!(store.complete(&cell(), 1, digest(&records)).await.unwrap());
    assert_eq!(kind_of(1).await.unwrap(), "retake");
    let listed = store.episodes(Some(&cell())).await.unwrap();
    assert_eq!(listed[0].corrects.as_deref(), Some("push@3 (no progress)"));
    assert_eq!(listed[0].kind, EpisodeClass::Correction);
    assert_eq!(listed[1].kind, EpisodeClass::Retake);
    assert_eq!(
        listed[1].corrects.as_deref(),
        Some("push@3 (no progress), taught again from its start")
    );
    // Any other kind is still refused by the schema.
    let refused = sqlx::query("UPDATE episodes SET kind = 'rumour' WHERE episode = 1")
        .execute(&store.pool)
        .await;
    assert!(refused.is_err(), "the kind's check was lost");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_group_whose_commit_fails_tells_every_member_and_loses_nothing_committed() {
    let directory = tempfile::tempdir().unwrap();
    let store = Store::open(directory.path()).await.unwrap();
    const EPISODES: u64 = 4;
    let records: Vec<Vec<Vec<u8>>> = (0..EPISODES).map(|e| episode_records(e, 6)).collect();
    for (episode, records) in records.iter().enumerate() {
        store
            .append(&cell(), episode as u64, 0, records[..3].to_vec())
            .await
            .unwrap();
    }
    // The database refuses every new position from now on, as a full disk
    // or a failing sync would (the file appends before it succeed).
    sqlx::query(
        "CREATE TRIGGER refuse_positions BEFORE UPDATE OF committed_records ON episodes
         BEGIN SELECT RAISE(ABORT, 'database or disk is full'); END",
    )
    .execute(store.pool())
    .await
    .unwrap();
    let appends = records.iter().enumerate().map(|(episode, records)| {
        let (store, rest) = (store.clone(), records[3..].to_vec());
        tokio::spawn(async move { store.append(&cell(), episode as u64, 3, rest).await })
    });
    for append in appends.collect::<Vec<_>>() {
        // Every member of whichever group it went out in hears the failure,
        // with the database's words.
        let error = append.await.unwrap().unwrap_err();
        assert!(matches!(error, StoreError::GroupCommit(_)), "{error}");
        assert!(error.to_string().contains("disk is full"), "{error}");
    }
    // Nothing moved: the positions committed before stand, no episode
    // counts records its commit did not make durable.
    for episode in 0..EPISODES {
        let state = store
            .episode_state(&cell(), episode)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(state.committed_records, 3, "episode {episode}");
        assert!(!state.complete && state.steps.is_none());
    }
    // Once the database takes positions again, the same records are sent
    // again from the committed count (as ingest's back-fill does) and every
    // episode is whole, also after a restart.
    sqlx::query("DROP TRIGGER refuse_positions")
        .execute(store.pool())
        .await
        .unwrap();
    for (episode, records) in records.iter().enumerate() {
        let outcome = store
            .append(&cell(), episode as u64, 3, records[3..].to_vec())
            .await
            .unwrap();
        assert_eq!(outcome.committed_records, records.len() as u64);
        assert_eq!(
            outcome.duplicates, 0,
            "the refused records were not counted"
        );
        assert!(
            store
                .complete(&cell(), episode as u64, digest(records))
                .await
                .unwrap()
        );
    }
    store.close().await;
    let store = Store::open(directory.path()).await.unwrap();
    for episode in 0..EPISODES {
        assert_eq!(store.read_steps(&cell(), episode).await.unwrap().len(), 6);
    }
}
