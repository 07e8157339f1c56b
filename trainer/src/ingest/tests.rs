use super::*;
use vtp_bus::{BusConfig, free_loopback_endpoint, record_payload};
use vtp_proto::ImageSize;
use vtp_proto::episode::{EpisodeEnd, EpisodeKind, EpisodeStart, Record, Step};
use vtp_proto::keys::Namespace;
use vtp_proto::stream::EpisodeHasher;
use zenoh::Wait;

const IMAGE: ImageSize = ImageSize {
    width: 8,
    height: 4,
};

/// An episode of `steps` steps as the cell's uploader publishes it.
fn episode_records(cell: &CellId, episode: u64, steps: u64) -> Vec<EpisodeRecord> {
    let mut records = vec![Record::Start(EpisodeStart {
        cell: cell.clone(),
        task: "push".parse().unwrap(),
        episode,
        image: IMAGE,
        operator: "ada".into(),
        started_unix_ms: 1_700_000_000_000,
        kind: EpisodeKind::Demonstration,
    })];
    records.extend((0..steps).map(|sequence| {
        Record::Step(Step {
            sequence,
            capture_ns: sequence * 33_333_333,
            frame: vec![sequence as u8; IMAGE.pixels()],
            movement_mm: [0.5, -0.25],
            hand_mm: [200.0, 0.0, 0.0],
        })
    }));
    records.push(Record::End(EpisodeEnd {
        steps,
        duration_ns: steps * 33_333_333,
    }));
    records
        .iter()
        .enumerate()
        .map(|(index, record)| EpisodeRecord {
            cell: cell.clone(),
            episode,
            index: index as u64,
            framed: record.encode(),
        })
        .collect()
}

// One runtime thread, held while the test routes: the cell's worker
// cannot run, so its queue fills exactly as a burst fills it while the
// worker is busy storing.
#[tokio::test(flavor = "multi_thread", worker_threads = 1)]
async fn an_announcement_that_finds_the_queue_full_is_held_and_completes_the_episode() {
    let directory = tempfile::tempdir().unwrap();
    let store = Store::open(directory.path()).await.unwrap();
    let session = vtp_bus::open(&BusConfig::router(free_loopback_endpoint().unwrap()))
        .await
        .unwrap();
    let keys = Keys::new(Namespace::default());
    let cell: CellId = "cell-1".parse().unwrap();
    // Past the queue: its last records, the `End` among them, are dropped.
    let steps = CELL_QUEUE_INPUTS as u64 + 6;
    let records = episode_records(&cell, 0, steps);
    let dropped = records.len() as u64 - CELL_QUEUE_INPUTS as u64;
    let mut hasher = EpisodeHasher::default();
    records.iter().for_each(|record| hasher.add(&record.framed));
    // The cell's spool, answering back-fill as the uploader does.
    let spool = records.clone();
    let _queryable = session
        .declare_queryable(keys.spool(&cell))
        .callback(move |query| {
            let request: BackfillRequest = decode(query.payload().unwrap()).unwrap();
            let from = request.from_index as usize;
            let until = (from + request.max_records as usize).min(spool.len());
            for record in &spool[from..until] {
                query
                    .reply(query.key_expr(), record_payload(record.clone()))
                    .wait()
                    .unwrap();
            }
        })
        .await
        .unwrap();
    let shutdown = CancellationToken::new();
    let (completed, mut completions) = mpsc::channel(4);
    let ingest = Ingest::start_notifying(
        store.clone(),
        session.clone(),
        keys,
        shutdown.clone(),
        Some(completed),
    )
    .await
    .unwrap();
    let (release, released) = std::sync::mpsc::channel::<()>();
    let (holding, held) = std::sync::mpsc::channel::<()>();
    tokio::spawn(async move {
        // Blocks the runtime's one thread on purpose (see above).
        holding.send(()).unwrap();
        released.recv().unwrap();
    });
    held.recv().unwrap();
    for record in &records {
        ingest
            .router
            .route(cell.clone(), Input::Record(record.clone()));
    }
    // The cell's one announcement of the episode with its digest; the
    // test sends no other (a real cell repeats it every second).
    ingest.router.route(
        cell.clone(),
        Input::Announce(EpisodeAnnounce {
            cell: cell.clone(),
            episodes: vec![SpoolEpisode {
                episode: 0,
                records: records.len() as u64,
                complete: Some(hasher.finish()),
            }],
        }),
    );
    let stats = ingest.stats().clone();
    assert_eq!(stats.dropped_queue_full.load(Ordering::Relaxed), dropped);
    assert_eq!(stats.announcements_held.load(Ordering::Relaxed), 1);
    release.send(()).unwrap();
    // Dropped with the records, the announcement would leave the episode
    // without its `End` for good: no completion would ever come.
    let done = tokio::time::timeout(Duration::from_secs(60), completions.recv())
        .await
        .expect("the episode completes from the held announcement")
        .unwrap();
    assert_eq!(
        done,
        CompletedEpisode {
            cell: cell.clone(),
            episode: 0
        }
    );
    assert_eq!(
        stats.backfilled.load(Ordering::Relaxed),
        dropped,
        "exactly the dropped records were back-filled"
    );
    assert_eq!(
        store.read_steps(&cell, 0).await.unwrap().len() as u64,
        steps
    );
    shutdown.cancel();
    ingest.stopped().await;
}
