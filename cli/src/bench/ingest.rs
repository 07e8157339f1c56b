//! `vtp bench ingest`: many simulated cells stream VGA demonstrations at
//! 30 Hz into one trainer over Zenoh on loopback, through the product's
//! recorder, spool, uploader, ingest and store; then counts what arrived.

use super::fleet::BenchFleet;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_edge::recorder::Recorder;
use vtp_edge::spool::Spool;
use vtp_edge::uploader::{Uploader, UploaderConfig};
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::episode::{EpisodeStart, Step};
use vtp_proto::ids::CellId;
use vtp_trainer::ingest::Ingest;
use vtp_trainer::store::Store;

/// Distinct frames each cell cycles through (rendering every frame would
/// measure the renderer, not ingest).
const FRAME_POOL: usize = 8;
/// The teaching rate.
const PERIOD: Duration = Duration::from_nanos(33_333_333);
/// A cell sustains the rate when, as recording stops, the trainer is at
/// most this far behind it (1 s of records).
const SUSTAINED_LAG_RECORDS: u64 = 30;

#[derive(clap::Args)]
pub struct IngestArgs {
    /// Simulated cells streaming at once.
    #[arg(long, default_value_t = 16)]
    cells: usize,
    /// Seconds each cell records (one episode each).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Where spools and the trainer's store go (a temporary directory
    /// inside it, removed afterwards). Needs about 2 x cells x seconds x
    /// 9.2 MB of disk at VGA.
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Frame width and height (default VGA).
    #[arg(long, default_value = "640x480", value_name = "WxH")]
    image: String,
    /// Seconds to wait, after recording stops, for the trainer to hold
    /// everything.
    #[arg(long, default_value_t = 180.0)]
    drain_seconds: f64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Plain TCP on loopback, without certificates or access control (the
    /// default is the secure setup): what security costs.
    #[arg(long)]
    plain: bool,
}

#[derive(Serialize)]
struct IngestReport {
    /// The Zenoh setup measured.
    transport: &'static str,
    cells: usize,
    seconds: f64,
    image: String,
    records_sent: u64,
    records_committed: u64,
    records_lost: u64,
    records_duplicated: u64,
    episodes_complete: usize,
    mb_per_s: f64,
    /// Records the trainer was behind, summed over cells, when recording stopped.
    lag_records_at_end: u64,
    /// Most records any one cell was behind when recording stopped.
    max_cell_lag_records: u64,
    /// Every cell within SUSTAINED_LAG_RECORDS of its recorder at the end.
    sustained: bool,
    /// From recording stopped to every episode complete at the trainer.
    drain_seconds: f64,
    records_published_live: u64,
    records_backfilled: u64,
    recorder_overruns: u64,
    decode_errors: u64,
    /// UDP datagrams the kernel dropped for a full receive buffer during
    /// the run, machine-wide (`null` where it does not say): what slows
    /// QUIC links down (each drop is resent, and the rate halved).
    kernel_udp_drops: Option<u64>,
}

fn parse_image(text: &str) -> Result<ImageSize> {
    let (width, height) = text
        .split_once('x')
        .context("--image is WIDTHxHEIGHT, e.g. 640x480")?;
    Ok(ImageSize {
        width: width.parse().context("--image width")?,
        height: height.parse().context("--image height")?,
    })
}

pub fn run(args: &IngestArgs) -> Result<()> {
    crate::service_cmd::init_logging();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let report = runtime.block_on(measure(args))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "ingest: {} cells x {:.0} s of {} frames at 30 Hz -> one trainer on loopback, over {}",
            report.cells, report.seconds, report.image, report.transport
        );
        println!(
            "  records sent {}  committed {}  lost {}  duplicated {}  ({:.1} MB/s)",
            report.records_sent,
            report.records_committed,
            report.records_lost,
            report.records_duplicated,
            report.mb_per_s
        );
        println!(
            "  behind at the end: {} records (worst cell {}), sustained: {}; drained in {:.1} s",
            report.lag_records_at_end,
            report.max_cell_lag_records,
            report.sustained,
            report.drain_seconds
        );
        println!(
            "  live {}  back-filled {}  recorder overruns {}  decode errors {}",
            report.records_published_live,
            report.records_backfilled,
            report.recorder_overruns,
            report.decode_errors
        );
        if let Some(drops) = report.kernel_udp_drops {
            println!(
                "  UDP datagrams the kernel dropped for full receive buffers (whole machine): {drops}"
            );
        }
    }
    Ok(())
}

async fn measure(args: &IngestArgs) -> Result<IngestReport> {
    let image = parse_image(&args.image)?;
    let drops_before = vtp_bus::udp_buffers::kernel_receive_drops();
    let parent = args.data.clone().unwrap_or_else(std::env::temp_dir);
    std::fs::create_dir_all(&parent)?;
    let scratch = tempfile::Builder::new()
        .prefix("vtp-bench-ingest-")
        .tempdir_in(&parent)
        .with_context(|| format!("creating a scratch directory in {}", parent.display()))?;
    let cells: Vec<CellId> = (0..args.cells)
        .map(|i| format!("bench-{i:02}").parse())
        .collect::<Result<_, _>>()?;
    let mut members = vec![("trainer", Role::Trainer)];
    members.extend(cells.iter().map(|cell| (cell.as_str(), Role::Cell)));
    let fleet = BenchFleet::start(
        &scratch.path().join("pki"),
        "bench-ingest",
        &members,
        args.plain,
    )
    .await?;
    let keys = fleet.keys();
    // The trainer hosts the router, as in the benchmark's earlier
    // figures: with the router a separate session on these 2 cores, the
    // router's link to the trainer was closed under 16 VGA streams
    // ("unable to push non droppable network message") and records were
    // lost to back-fill timeouts, in both setups (open issue).
    let trainer = fleet.router_session();
    let store = Store::open(scratch.path().join("trainer")).await?;
    let shutdown = CancellationToken::new();
    let ingest = Ingest::start(
        store.clone(),
        trainer.clone(),
        keys.clone(),
        shutdown.clone(),
    )
    .await?;

    let mut uploaders = Vec::new();
    for cell in &cells {
        let session = fleet.open_as(cell.as_str()).await?;
        let spool = Spool::open(scratch.path().join("spool").join(cell.as_str()))?;
        uploaders.push(Uploader::start(
            UploaderConfig {
                cell: cell.clone(),
                spool,
                keys: keys.clone(),
            },
            session,
        )?);
    }

    let stop = Arc::new(AtomicBool::new(false));
    let steps_recorded: Arc<Vec<AtomicU64>> =
        Arc::new((0..args.cells).map(|_| AtomicU64::new(0)).collect());
    let overruns = Arc::new(AtomicU64::new(0));
    let mut recorders = Vec::new();
    for (index, cell) in cells.iter().enumerate() {
        let spool = Spool::open(scratch.path().join("spool").join(cell.as_str()))?;
        let cell = cell.clone();
        let stop = stop.clone();
        let steps_recorded = steps_recorded.clone();
        let overruns = overruns.clone();
        recorders.push(std::thread::spawn(move || -> Result<()> {
            let pool: Vec<Vec<u8>> = (0..FRAME_POOL)
                .map(|f| {
                    let mut state = (index * FRAME_POOL + f) as u64 * 0x9e37_79b9_7f4a_7c15 + 1;
                    (0..image.pixels())
                        .map(|_| {
                            state ^= state << 13;
                            state ^= state >> 7;
                            state ^= state << 17;
                            state as u8
                        })
                        .collect()
                })
                .collect();
            let writer = spool.begin(EpisodeStart {
                cell,
                task: "push".parse()?,
                episode: 0,
                image,
                operator: "bench".into(),
                started_unix_ms: 0,
                kind: vtp_proto::episode::EpisodeKind::Demonstration,
            })?;
            let mut recorder = Recorder::start(writer);
            let started = Instant::now();
            let mut sequence = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let due = started + PERIOD * sequence as u32;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let step = Step {
                    sequence,
                    capture_ns: started.elapsed().as_nanos() as u64,
                    frame: pool[sequence as usize % FRAME_POOL].clone(),
                    movement_mm: [0.5, 0.0],
                    hand_mm: [200.0, 0.0, 0.0],
                };
                if recorder.record(step).is_err() {
                    overruns.fetch_add(1, Ordering::Relaxed);
                    break;
                }
                sequence += 1;
                steps_recorded[index].store(sequence, Ordering::Relaxed);
            }
            recorder.finish()?;
            Ok(())
        }));
    }

    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new((args.seconds * 10.0) as u64)
    };
    bar.set_style(ProgressStyle::with_template(
        "{spinner} recording [{bar:30}] {elapsed} {msg}",
    )?);
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < args.seconds {
        tokio::time::sleep(Duration::from_millis(100)).await;
        bar.set_position((started.elapsed().as_secs_f64() * 10.0) as u64);
        bar.set_message(format!(
            "{} records stored",
            ingest.stats().records_committed.load(Ordering::Relaxed)
        ));
    }
    // How far behind is each cell as recording stops?
    let mut lags = Vec::new();
    for (index, cell) in cells.iter().enumerate() {
        let recorded = steps_recorded[index].load(Ordering::Relaxed) + 1; // + Start
        let committed = store
            .episode_state(cell, 0)
            .await?
            .map_or(0, |s| s.committed_records);
        lags.push(recorded.saturating_sub(committed));
    }
    let committed_during = ingest.stats().records_committed.load(Ordering::Relaxed);
    let recording_seconds = started.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for recorder in recorders {
        tokio::task::spawn_blocking(move || recorder.join())
            .await?
            .expect("recorder threads do not panic")?;
    }
    bar.finish_and_clear();

    let drain_started = Instant::now();
    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new_spinner().with_message("waiting for the trainer to hold every record")
    };
    bar.enable_steady_tick(Duration::from_millis(100));
    loop {
        let states = store.episodes(None).await?;
        if states.iter().filter(|e| e.complete).count() == cells.len()
            || drain_started.elapsed().as_secs_f64() > args.drain_seconds
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let drain_seconds = drain_started.elapsed().as_secs_f64();
    bar.finish_and_clear();

    let mut records_sent = 0;
    let mut records_committed = 0;
    let mut episodes_complete = 0;
    let episodes = store.episodes(None).await?;
    for (index, cell) in cells.iter().enumerate() {
        let steps = steps_recorded[index].load(Ordering::Relaxed);
        records_sent += steps + 2;
        if let Some(state) = store.episode_state(cell, 0).await? {
            records_committed += state.committed_records;
        }
        episodes_complete += episodes
            .iter()
            .filter(|e| &e.cell == cell && e.complete && e.stored_steps == steps)
            .count();
    }
    let stats = ingest.stats().clone();
    let live: u64 = uploaders
        .iter()
        .map(|u| u.stats().records_published.load(Ordering::Relaxed))
        .sum();
    shutdown.cancel();
    for uploader in uploaders {
        tokio::task::spawn_blocking(move || uploader.stop()).await??;
    }
    ingest.stopped().await;
    store.close().await;
    trainer.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;

    let frame_bytes = image.pixels() as f64;
    Ok(IngestReport {
        transport: fleet.transport(),
        cells: args.cells,
        seconds: recording_seconds,
        image: format!("{}x{}", image.width, image.height),
        records_sent,
        records_committed,
        records_lost: records_sent.saturating_sub(records_committed),
        // The store appends strictly in index order and a complete episode's
        // digest equals the cell's, so a duplicate would show as more records
        // committed than sent.
        records_duplicated: records_committed.saturating_sub(records_sent),
        episodes_complete,
        mb_per_s: committed_during as f64 * frame_bytes / recording_seconds / 1e6,
        lag_records_at_end: lags.iter().sum(),
        max_cell_lag_records: lags.iter().copied().max().unwrap_or(0),
        sustained: lags.iter().all(|&lag| lag <= SUSTAINED_LAG_RECORDS),
        drain_seconds,
        records_published_live: live,
        records_backfilled: stats.backfilled.load(Ordering::Relaxed),
        recorder_overruns: overruns.load(Ordering::Relaxed),
        decode_errors: stats.decode_errors.total(),
        kernel_udp_drops: drops_before
            .zip(vtp_bus::udp_buffers::kernel_receive_drops())
            .map(|(before, after)| after.saturating_sub(before)),
    })
}
