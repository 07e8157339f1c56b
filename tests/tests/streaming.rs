//! Demonstrations streamed from edges to the trainer over real Zenoh
//! sessions on loopback, on the secure setup (mutual TLS in QUIC through a
//! router with the fleet's access control): every record arrives exactly
//! once whatever goes down in between, and a cell streams only as itself.

use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::episode::{EpisodeClass, EpisodeKind, EpisodeStart, Step, Takeover};
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use vtp_tests::{TestFleet, until};
use vtp_trainer::ingest::Ingest;
use vtp_trainer::store::Store;

const IMAGE: ImageSize = ImageSize {
    width: 64,
    height: 48,
};

/// The frame an edge records at a step: different per cell, episode, step.
fn frame(cell: usize, episode: u64, sequence: u64) -> Vec<u8> {
    (0..IMAGE.pixels())
        .map(|i| (i as u64 * 7 + cell as u64 * 31 + episode * 13 + sequence) as u8)
        .collect()
}

/// Records `steps` steps into a new episode, one every `period`, calling
/// `at_step` before each (the test's hook to break things mid-episode).
fn record_episode(
    spool: &Spool,
    cell_index: usize,
    episode: u64,
    steps: u64,
    period: Duration,
    at_step: impl FnMut(u64),
) {
    record_episode_of_kind(
        spool,
        cell_index,
        episode,
        steps,
        period,
        EpisodeKind::Demonstration,
        at_step,
    );
}

/// The same, of `kind`.
fn record_episode_of_kind(
    spool: &Spool,
    cell_index: usize,
    episode: u64,
    steps: u64,
    period: Duration,
    kind: EpisodeKind,
    mut at_step: impl FnMut(u64),
) {
    let cell: CellId = format!("cell-{cell_index}").parse().unwrap();
    let mut writer = spool
        .begin(EpisodeStart {
            cell,
            task: "push".parse().unwrap(),
            episode,
            image: IMAGE,
            operator: "test".into(),
            started_unix_ms: 0,
            kind,
        })
        .unwrap();
    for sequence in 0..steps {
        at_step(sequence);
        writer
            .append(&Step {
                sequence,
                capture_ns: sequence * 33_333_333,
                frame: frame(cell_index, episode, sequence),
                movement_mm: [sequence as f32 * 0.01, 0.0],
                hand_mm: [200.0, 0.0, 0.0],
            })
            .unwrap();
        std::thread::sleep(period);
    }
    writer.finish().unwrap();
}

/// A fleet of a trainer and `cells` cells named `cell-0`, `cell-1`...
async fn fleet(namespace: &str, cells: usize) -> TestFleet {
    let names: Vec<String> = (0..cells).map(|index| format!("cell-{index}")).collect();
    let mut members = vec![("trainer", Role::Trainer)];
    members.extend(names.iter().map(|name| (name.as_str(), Role::Cell)));
    TestFleet::start(namespace, &members).await
}

/// The trainer's ingest on its own session and a fresh store (the
/// directory is returned to keep it); cancel the token to stop it.
async fn ingesting(fleet: &TestFleet) -> (tempfile::TempDir, Store, Ingest, CancellationToken) {
    let data = tempfile::tempdir().unwrap();
    let trainer = fleet.open_as("trainer").await;
    let store = Store::open(data.path()).await.unwrap();
    let shutdown = CancellationToken::new();
    let ingest = Ingest::start(store.clone(), trainer, fleet.keys(), shutdown.clone())
        .await
        .unwrap();
    (data, store, ingest, shutdown)
}

/// Waits until every expected episode is complete in the store.
async fn until_complete(store: &Store, expected: &[(CellId, u64)], within: Duration) {
    let mut missing = Vec::new();
    let complete = vtp_bus::wait::until(within, Duration::from_millis(50), async || {
        missing.clear();
        for (cell, episode) in expected {
            let state = store.episode_state(cell, *episode).await.unwrap();
            if !state.is_some_and(|s| s.complete) {
                missing.push((cell.clone(), *episode, state));
            }
        }
        missing.is_empty()
    })
    .await;
    assert!(complete.is_ok(), "not complete in time: {missing:?}");
}

/// Every step of every episode exactly once, in order, with its content.
async fn assert_exactly_once(store: &Store, cell_index: usize, episode: u64, steps: u64) {
    let cell: CellId = format!("cell-{cell_index}").parse().unwrap();
    let stored = store.read_steps(&cell, episode).await.unwrap();
    assert_eq!(stored.len() as u64, steps, "cell {cell} episode {episode}");
    for (sequence, step) in stored.iter().enumerate() {
        assert_eq!(step.sequence, sequence as u64);
        assert!(step.frame == frame(cell_index, episode, sequence as u64));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_edges_stream_while_a_link_drops_and_the_trainer_restarts() {
    const EDGES: usize = 4;
    const STEPS: u64 = 240;
    let fleet = fleet("t-stream-restart", EDGES).await;
    let keys: Keys = fleet.keys();
    let data = tempfile::tempdir().unwrap();
    let mut trainer = fleet.open_as("trainer").await;
    let mut store = Store::open(data.path()).await.unwrap();
    let mut shutdown = CancellationToken::new();
    let mut ingest = Ingest::start(
        store.clone(),
        trainer.clone(),
        keys.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();

    let spools: Vec<_> = (0..EDGES).map(|_| tempfile::tempdir().unwrap()).collect();
    let mut uploaders = Vec::new();
    for (index, spool) in spools.iter().enumerate() {
        let session = fleet.open_as(&format!("cell-{index}")).await;
        let config = UploaderConfig {
            cell: format!("cell-{index}").parse().unwrap(),
            spool: Spool::open(spool.path()).unwrap(),
            keys: keys.clone(),
        };
        uploaders.push(Some((
            Uploader::start(config.clone(), session.clone()).unwrap(),
            session,
            config,
        )));
    }

    // Edge 0's link goes down at step 60 and comes back (a new session, as
    // after a network outage) at step 120.
    let (link_down, link_down_rx) = std::sync::mpsc::channel::<u64>();
    // The trainer restarts when every edge has passed step 100.
    let passed_100 = Arc::new(tokio::sync::Barrier::new(EDGES + 1));
    let writers: Vec<_> = spools
        .iter()
        .enumerate()
        .map(|(index, dir)| {
            let spool = Spool::open(dir.path()).unwrap();
            let link_down = link_down.clone();
            let passed_100 = passed_100.clone();
            let runtime = tokio::runtime::Handle::current();
            std::thread::spawn(move || {
                record_episode(&spool, index, 0, STEPS, Duration::from_millis(4), |step| {
                    if index == 0 && (step == 60 || step == 120) {
                        link_down.send(step).unwrap();
                    }
                    if step == 100 {
                        runtime.block_on(passed_100.wait());
                    }
                });
                record_episode(&spool, index, 1, 30, Duration::from_millis(4), |_| {});
            })
        })
        .collect();
    drop(link_down);

    // Step 60: close edge 0's session.
    assert_eq!(link_down_rx.recv().unwrap(), 60);
    let (uploader, session, config) = uploaders[0].take().unwrap();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    session.close().await.unwrap();

    // Step 100 everywhere: restart the trainer (stop, close, reopen).
    passed_100.wait().await;
    shutdown.cancel();
    ingest.stopped().await;
    trainer.close().await.unwrap();
    store.close().await;
    store = Store::open(data.path()).await.unwrap();
    trainer = fleet.open_as("trainer").await;
    shutdown = CancellationToken::new();
    ingest = Ingest::start(
        store.clone(),
        trainer.clone(),
        keys.clone(),
        shutdown.clone(),
    )
    .await
    .unwrap();

    // Step 120: edge 0 is back.
    assert_eq!(link_down_rx.recv().unwrap(), 120);
    let session = fleet.open_as("cell-0").await;
    uploaders[0] = Some((
        Uploader::start(config.clone(), session.clone()).unwrap(),
        session,
        config,
    ));

    for writer in writers {
        tokio::task::spawn_blocking(move || writer.join().unwrap())
            .await
            .unwrap();
    }
    let expected: Vec<(CellId, u64)> = (0..EDGES)
        .flat_map(|i| [0, 1].map(|e| (format!("cell-{i}").parse().unwrap(), e)))
        .collect();
    until_complete(&store, &expected, Duration::from_secs(60)).await;
    for index in 0..EDGES {
        assert_exactly_once(&store, index, 0, STEPS).await;
        assert_exactly_once(&store, index, 1, 30).await;
    }
    // Some records crossed the outages only by back-fill.
    assert!(
        ingest
            .stats()
            .backfilled
            .load(std::sync::atomic::Ordering::Relaxed)
            > 0
    );
    // Every edge learns that the trainer holds its episodes.
    for (index, spool) in spools.iter().enumerate() {
        let spool = Spool::open(spool.path()).unwrap();
        let cell: CellId = format!("cell-{index}").parse().unwrap();
        until(
            &format!("cell {index} to see its episodes confirmed"),
            async || {
                [0, 1]
                    .iter()
                    .all(|&e| spool.record_log(&cell, e).uploaded())
            },
        )
        .await;
    }
    shutdown.cancel();
    for (uploader, _, _) in uploaders.into_iter().flatten() {
        tokio::task::spawn_blocking(move || uploader.stop())
            .await
            .unwrap()
            .unwrap();
    }
    ingest.stopped().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_and_future_messages_are_counted_and_ingest_goes_on() {
    let fleet = fleet("t-stream-bad", 2).await;
    let keys: Keys = fleet.keys();
    let (_data, store, ingest, shutdown) = ingesting(&fleet).await;
    let edge = fleet.open_as("cell-0").await;
    let cell: CellId = "cell-0".parse().unwrap();

    // Wait until the trainer's subscription reaches the edge.
    let publisher = edge.declare_publisher(keys.records(&cell)).await.unwrap();
    let matching = publisher.matching_listener().await.unwrap();
    while !publisher.matching_status().await.unwrap().matching() {
        matching.recv_async().await.unwrap();
    }
    publisher.put(b"not a message".to_vec()).await.unwrap();
    let mut future = vtp_proto::wire::encode(&vtp_proto::stream::EpisodeRecord {
        cell: cell.clone(),
        episode: 0,
        index: 0,
        framed: vec![1, 2, 3],
    });
    future[4] = 9; // version 9 of the record message
    publisher.put(future).await.unwrap();
    let errors = &ingest.stats().decode_errors;
    until("the two malformed messages to be counted", async || {
        errors.total() >= 2
    })
    .await;
    assert_eq!(errors.of_kind("future_version"), 1);
    assert_eq!(errors.of_kind("wrong_tag"), 1);

    // Cell 1 publishing on cell 0's key: the router drops it. Its own key
    // then carries one more bad message on the same link, which arrives
    // after the first would have: one error more, not two, and nothing is
    // stored for cell 0.
    let impostor = fleet.open_as("cell-1").await;
    let own = impostor
        .declare_publisher(keys.records(&"cell-1".parse().unwrap()))
        .await
        .unwrap();
    let listener = own.matching_listener().await.unwrap();
    while !own.matching_status().await.unwrap().matching() {
        listener.recv_async().await.unwrap();
    }
    impostor
        .put(keys.records(&cell), b"cell 1 as cell 0".to_vec())
        .await
        .unwrap();
    own.put(b"cell 1 as itself".to_vec()).await.unwrap();
    until("the message on the wrong key to be counted", async || {
        errors.total() >= 3
    })
    .await;
    assert_eq!(errors.of_kind("wrong_tag"), 2, "{errors:?}");
    assert_eq!(store.episode_state(&cell, 0).await.unwrap(), None);

    // Still running: a real episode streams and completes.
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    let uploader = Uploader::start(
        UploaderConfig {
            cell: cell.clone(),
            spool: spool.clone(),
            keys: keys.clone(),
        },
        edge.clone(),
    )
    .unwrap();
    let writer = std::thread::spawn(move || {
        record_episode(&spool, 0, 0, 20, Duration::from_millis(2), |_| {})
    });
    tokio::task::spawn_blocking(move || writer.join().unwrap())
        .await
        .unwrap();
    until_complete(&store, &[(cell, 0)], Duration::from_secs(30)).await;
    assert_exactly_once(&store, 0, 0, 20).await;
    shutdown.cancel();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    ingest.stopped().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_correction_streams_and_is_stored_as_a_correction_of_its_playback() {
    let fleet = fleet("t-stream-correction", 1).await;
    let keys: Keys = fleet.keys();
    let (_data, store, ingest, shutdown) = ingesting(&fleet).await;
    let spool_dir = tempfile::tempdir().unwrap();
    let spool = Spool::open(spool_dir.path()).unwrap();
    record_episode(&spool, 0, 0, 20, Duration::ZERO, |_| {});
    let takeover = Takeover {
        model: Some("push@2".parse().unwrap()),
        artifact: vtp_proto::model::ContentHash([3; 32]),
        playback_started_unix_ms: 1_797_000_000_000,
        policy_steps: 57,
        stop_kind: "no progress".into(),
        stop_reason: "neither the view nor the hand came closer for 2.0 s".into(),
        policy_steps_recorded: 0,
    };
    record_episode_of_kind(
        &spool,
        0,
        1,
        25,
        Duration::ZERO,
        EpisodeKind::Correction(takeover.clone()),
        |_| {},
    );
    // The same failure retaken: the start taught again.
    record_episode_of_kind(
        &spool,
        0,
        2,
        30,
        Duration::ZERO,
        EpisodeKind::Retake(takeover.clone()),
        |_| {},
    );
    let session = fleet.open_as("cell-0").await;
    let uploader = Uploader::start(
        UploaderConfig {
            cell: "cell-0".parse().unwrap(),
            spool: Spool::open(spool_dir.path()).unwrap(),
            keys: keys.clone(),
        },
        session.clone(),
    )
    .unwrap();
    let cell: CellId = "cell-0".parse().unwrap();
    until_complete(
        &store,
        &[(cell.clone(), 0), (cell.clone(), 1), (cell.clone(), 2)],
        Duration::from_secs(30),
    )
    .await;
    assert_exactly_once(&store, 0, 1, 25).await;
    assert_exactly_once(&store, 0, 2, 30).await;
    let listed = store.episodes(Some(&cell)).await.unwrap();
    assert_eq!(listed[0].corrects, None, "episode 0 is a demonstration");
    assert_eq!(
        listed[1].corrects.as_deref(),
        Some("push@2 (no progress)"),
        "episode 1 names the playback it corrects"
    );
    assert_eq!(
        listed[2].corrects.as_deref(),
        Some("push@2 (no progress), taught again from its start"),
        "episode 2 names the playback it retakes"
    );
    let kinds: Vec<EpisodeClass> = listed.iter().map(|episode| episode.kind).collect();
    assert_eq!(
        kinds,
        [
            EpisodeClass::Demonstration,
            EpisodeClass::Correction,
            EpisodeClass::Retake
        ]
    );
    // A correction is a demonstration of the task to the fit.
    let task = "push".parse().unwrap();
    let trainable = store.complete_episodes(&cell, &task).await.unwrap();
    assert_eq!(trainable.len(), 3);
    // The stored bytes keep the whole takeover record.
    let path = store.episode_path(&cell, 1);
    let bytes = std::fs::read(path).unwrap();
    let (first, _) = vtp_proto::episode::Record::decode(&bytes).unwrap();
    let vtp_proto::episode::Record::Start(start) = first else {
        panic!("the stored episode does not begin with its start");
    };
    assert_eq!(start.kind, EpisodeKind::Correction(takeover));

    shutdown.cancel();
    tokio::task::spawn_blocking(move || uploader.stop())
        .await
        .unwrap()
        .unwrap();
    ingest.stopped().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cell_revoked_mid_episode_streams_no_more_and_the_others_lose_nothing() {
    const STEPS: u64 = 120;
    const REVOKED_AT: u64 = 40;
    let fleet = TestFleet::without_router(
        "t-stream-revoke",
        &[
            ("trainer", Role::Trainer),
            ("cell-0", Role::Cell),
            ("cell-1", Role::Cell),
        ],
    );
    let router_stop = CancellationToken::new();
    let router = vtp_bus::router::RouterService::start(
        fleet.fleet.router_service_config().unwrap(),
        router_stop.clone(),
    )
    .await
    .unwrap();
    let mut router_state = router.state();
    let (_data, store, ingest, shutdown) = ingesting(&fleet).await;
    let keys = fleet.keys();

    let spools: Vec<_> = (0..2).map(|_| tempfile::tempdir().unwrap()).collect();
    let mut uploaders = Vec::new();
    for (index, spool) in spools.iter().enumerate() {
        uploaders.push(
            Uploader::start(
                UploaderConfig {
                    cell: format!("cell-{index}").parse().unwrap(),
                    spool: Spool::open(spool.path()).unwrap(),
                    keys: keys.clone(),
                },
                fleet.open_as(&format!("cell-{index}")).await,
            )
            .unwrap(),
        );
    }
    // Both cells record; at step REVOKED_AT each waits until the router
    // runs without cell-1 (the authority revokes it meanwhile), then goes
    // on: what cell-0 records across the router's reopen must all arrive,
    // and what cell-1 records after its revocation must not.
    let reloaded = Arc::new(tokio::sync::Barrier::new(3));
    let writers: Vec<_> = spools
        .iter()
        .enumerate()
        .map(|(index, dir)| {
            let spool = Spool::open(dir.path()).unwrap();
            let reloaded = reloaded.clone();
            let runtime = tokio::runtime::Handle::current();
            std::thread::spawn(move || {
                record_episode(&spool, index, 0, STEPS, Duration::from_millis(4), |step| {
                    if step == REVOKED_AT {
                        runtime.block_on(reloaded.wait());
                    }
                });
            })
        })
        .collect();
    // Before the revocation, cell-1's first records do arrive.
    until("cell-1's first records to be stored", async || {
        store
            .episode_state(&"cell-1".parse().unwrap(), 0)
            .await
            .unwrap()
            .is_some()
    })
    .await;
    vtp_auth::Authority::open(&fleet.fleet.pki_dir())
        .unwrap()
        .revoke(&"cell-1".parse().unwrap())
        .unwrap();
    tokio::time::timeout(
        Duration::from_secs(30),
        router_state.wait_for(|state| state.reloads == 1),
    )
    .await
    .expect("the router reloads within its poll interval")
    .unwrap();
    reloaded.wait().await;
    for writer in writers {
        tokio::task::spawn_blocking(move || writer.join().unwrap())
            .await
            .unwrap();
    }

    until_complete(
        &store,
        &[("cell-0".parse().unwrap(), 0)],
        Duration::from_secs(60),
    )
    .await;
    assert_exactly_once(&store, 0, 0, STEPS).await;
    // cell-0 relinked and caught up; cell-1 had as long and its records
    // after the revocation went nowhere (an absence: a bounded look).
    tokio::time::sleep(Duration::from_secs(2)).await;
    let revoked = store
        .episode_state(&"cell-1".parse().unwrap(), 0)
        .await
        .unwrap()
        .expect("its records before the revocation are kept");
    assert!(!revoked.complete, "a revoked cell's episode was completed");
    let stored = store
        .read_steps(&"cell-1".parse().unwrap(), 0)
        .await
        .unwrap();
    assert!(
        stored.iter().all(|step| step.sequence < REVOKED_AT),
        "a step cell-1 recorded after its revocation was stored"
    );

    shutdown.cancel();
    for uploader in uploaders {
        tokio::task::spawn_blocking(move || uploader.stop())
            .await
            .unwrap()
            .unwrap();
    }
    ingest.stopped().await;
    router_stop.cancel();
    router.stopped().await;
}
