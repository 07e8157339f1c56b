//! `vtp demos`: the demonstrations and corrections a trainer holds, asked
//! of the trainer over the bus (from any machine), or read from its data
//! directory with `--data` (on the trainer's machine, trainer running or
//! not).

use crate::registry_cmd::local_time;
use crate::service_cmd::{BusArgs, runtime};
use anyhow::Result;
use std::path::PathBuf;
use vtp_bus::BusMode;
use vtp_proto::episode::EpisodeClass;
use vtp_proto::ids::CellId;
use vtp_proto::jobs::{EpisodeArrival, EpisodeSummary, MAX_EPISODES_LISTED};
use vtp_trainer::client::TrainerClient;
use vtp_trainer::store::Store;

/// `vtp demos`.
#[derive(clap::Args)]
pub struct DemosArgs {
    /// Read this trainer data directory instead of asking the trainer
    /// (on its machine; it need not be running). Whether an incomplete
    /// episode is still arriving is then not known.
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Only this cell's demonstrations.
    #[arg(long)]
    cell: Option<String>,
    /// At most this many, newest first.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=i64::from(MAX_EPISODES_LISTED)))]
    limit: u32,
    /// One JSON array instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    bus: BusArgs,
}

/// One listed episode: what the trainer says, or (from a directory) the
/// same without its arrival.
struct Row {
    summary: EpisodeSummary,
    /// `None` when read from a directory.
    arrival: Option<EpisodeArrival>,
    /// The verified digest, known only from a directory.
    digest: Option<String>,
}

pub fn demos(args: &DemosArgs) -> Result<()> {
    let cell = crate::cell_args::cell_filter(args.cell.as_deref())?;
    let rows = match &args.data {
        Some(data) => read_directory(data, cell.as_ref(), args.limit)?,
        None => ask_trainer(&args.bus, cell, args.limit)?,
    };
    if args.json {
        let rows: Vec<_> = rows
            .iter()
            .map(|row| {
                let e = &row.summary;
                serde_json::json!({
                    "cell": e.cell.as_str(),
                    "episode": e.episode,
                    "task": e.task.as_ref().map(|t| t.as_str()),
                    "operator": e.operator,
                    "started_unix_ms": e.started_unix_ms,
                    "steps": e.steps,
                    "duration_s": e.duration_ms.map(|d| d as f64 / 1e3),
                    "complete": e.arrival == EpisodeArrival::Complete,
                    "arrival": row.arrival.map(EpisodeArrival::as_str),
                    "digest": row.digest,
                    "kind": e.kind.name(),
                    "corrects": e.corrects,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    if rows.is_empty() {
        println!("no demonstrations yet: record with `vtp teach` and stream with `vtp edge`");
        return Ok(());
    }
    println!(
        "{:<16} {:>7}  {:<12} {:<12} {:>6} {:>9}  {:<25}  complete",
        "cell", "episode", "task", "operator", "steps", "duration", "started (local time)"
    );
    for row in &rows {
        let e = &row.summary;
        let complete = match row.arrival {
            Some(arrival) => arrival.describe(),
            None if e.arrival == EpisodeArrival::Complete => "yes",
            None => "no (ask the running trainer, without --data, whether it is arriving)",
        };
        println!(
            "{:<16} {:>7}  {:<12} {:<12} {:>6} {:>9}  {:<25}  {complete}",
            e.cell.as_str(),
            e.episode,
            e.task.as_ref().map_or("?", |t| t.as_str()),
            e.operator.as_deref().unwrap_or("?"),
            e.steps,
            e.duration_ms
                .map_or("-".into(), |d| format!("{:.1} s", d as f64 / 1e3)),
            e.started_unix_ms.map_or("?".into(), local_time),
        );
        if let Some(corrects) = &e.corrects {
            let what = match e.kind {
                EpisodeClass::Retake => "a retake",
                _ => "a correction",
            };
            println!("{:<16} {:>7}  {what} of {corrects}", "", "");
        }
    }
    Ok(())
}

fn ask_trainer(bus: &BusArgs, cell: Option<CellId>, limit: u32) -> Result<Vec<Row>> {
    runtime()?.block_on(async {
        let config = bus.config(BusMode::Client, &[], &["tcp/127.0.0.1:7447"])?;
        let identity = bus.load_identity()?.map(std::sync::Arc::new);
        let session = vtp_bus::open(&config).await?;
        let trainer = TrainerClient::new(session.clone(), config.keys()).with_identity(identity);
        let listed = trainer.episodes(cell, limit).await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(listed?
            .into_iter()
            .map(|summary| Row {
                arrival: Some(summary.arrival),
                summary,
                digest: None,
            })
            .collect())
    })
}

fn read_directory(data: &std::path::Path, cell: Option<&CellId>, limit: u32) -> Result<Vec<Row>> {
    if data.exists() && !data.is_dir() {
        anyhow::bail!(
            "{} is a file, not a directory: pass the trainer's --data directory",
            data.display()
        );
    }
    if !data.join(vtp_trainer::store::DATABASE_FILE).exists() {
        anyhow::bail!(
            "{} holds no trainer database; pass the trainer's --data directory",
            data.display()
        );
    }
    runtime()?.block_on(async {
        let store = Store::open_read_only(data).await?;
        let episodes = store.episodes(cell).await;
        store.close().await;
        let mut episodes = episodes?;
        vtp_trainer::listing::newest_first(&mut episodes, limit);
        Ok(episodes
            .into_iter()
            .map(|info| Row {
                digest: info.digest.clone(),
                summary: vtp_trainer::listing::summary(
                    &info,
                    if info.complete {
                        EpisodeArrival::Complete
                    } else {
                        // Not known from a directory; only "complete" is
                        // shown from it.
                        EpisodeArrival::Interrupted
                    },
                ),
                arrival: None,
            })
            .collect())
    })
}
