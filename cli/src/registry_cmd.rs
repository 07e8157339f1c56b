//! `vtp registry` (the service) and the fleet commands that talk to it:
//! `vtp models`, `vtp model show NAME@VERSION`, `vtp cells`, `vtp rollout`,
//! `vtp rollback`, `vtp history`, `vtp register`.

use crate::service_cmd::BusArgs;
use anyhow::{Context, Result};
use serde_json::json;
use std::path::PathBuf;
use vtp_bus::BusMode;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::registry::{
    FieldResults, Lineage, ModelVersion, RolloutId, RolloutState, RolloutStrategy, VersionInfo,
};
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{self, RegistryConfig};

/// `vtp registry`.
#[derive(clap::Args)]
pub struct RegistryArgs {
    /// Data directory: the database, the signing key, the artifacts.
    #[arg(long, default_value = "vtp-data/registry")]
    data: PathBuf,
    #[command(flatten)]
    bus: BusArgs,
}

/// Options every fleet command shares.
#[derive(clap::Args)]
pub struct FleetArgs {
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Who asks, for a registry without a fleet authority. With
    /// --identity the registry records the key's holder instead.
    #[arg(long = "as", default_value = "operator")]
    requested_by: String,
    #[command(flatten)]
    bus: BusArgs,
}

/// `vtp rollout`.
#[derive(clap::Args)]
pub struct RolloutArgs {
    /// The version, NAME@VERSION.
    target: String,
    /// The cells, comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    cells: Vec<String>,
    /// This cell first; the others once it activated.
    #[arg(long, value_name = "CELL")]
    canary: Option<String>,
    /// With --canary: the others only after the canary has played the new
    /// version to the goal this many times (its playback reports); once it
    /// has played it this many times, a lower success rate than with the
    /// version it replaced rolls the rollout back by itself.
    #[arg(long, value_name = "N", requires = "canary", value_parser = clap::value_parser!(u32).range(1..))]
    canary_successes: Option<u32>,
    #[command(flatten)]
    follow: FollowArgs,
    #[command(flatten)]
    fleet: FleetArgs,
}

/// Following a rollout or rollback to its end.
#[derive(clap::Args)]
pub struct FollowArgs {
    /// Stay until it ends, printing each cell's answer as it comes; exit
    /// status 1 if it was aborted (with the cells' reasons).
    #[arg(long)]
    wait: bool,
    /// With --wait: give up waiting (the rollout goes on) after this long.
    #[arg(long, value_name = "SECONDS", default_value_t = 600, requires = "wait")]
    wait_limit: u64,
}

/// `vtp rollback`.
#[derive(clap::Args)]
pub struct RollbackArgs {
    /// Put this cell back.
    #[arg(long, conflicts_with = "rollout", required_unless_present = "rollout")]
    cell: Option<String>,
    /// With --cell: this version (NAME@VERSION); default the one before.
    #[arg(long, requires = "cell")]
    to: Option<String>,
    /// Undo this whole rollout: a finished one goes back as a new rollout;
    /// one still under way (a canary waiting for its successes) is stopped,
    /// and the cells it switched go back.
    #[arg(long)]
    rollout: Option<u64>,
    #[command(flatten)]
    follow: FollowArgs,
    #[command(flatten)]
    fleet: FleetArgs,
}

/// `vtp history`.
#[derive(clap::Args)]
pub struct HistoryArgs {
    /// Only this cell.
    #[arg(long)]
    cell: Option<String>,
    /// Only what ran at this moment: 2026-12-18T14:35 (local time),
    /// 2026-12-18T14:35:02+01:00, 2h (ago) or ms since the Unix epoch.
    #[arg(long, value_name = "WHEN", value_parser = crate::when::parse)]
    at: Option<u64>,
    /// Only what entered its state at or after this time (same forms as
    /// --at: `--since 1d` is the last day).
    #[arg(long, value_name = "WHEN", value_parser = crate::when::parse)]
    since: Option<u64>,
    /// Only what entered its state at or before this time.
    #[arg(long, value_name = "WHEN", value_parser = crate::when::parse)]
    until: Option<u64>,
    #[command(flatten)]
    fleet: FleetArgs,
}

/// `vtp register`.
#[derive(clap::Args)]
pub struct RegisterArgs {
    /// The model's name.
    #[arg(long)]
    model: String,
    /// The task it plays.
    #[arg(long, default_value = "push")]
    task: String,
    /// The cell whose demonstrations it was fitted on (lineage).
    #[arg(long)]
    cell: String,
    /// The model file.
    #[arg(
        long,
        value_name = "MODEL.vtpm",
        conflicts_with = "job",
        required_unless_present = "job"
    )]
    file: Option<PathBuf>,
    /// Fetch the model of this finished trainer job instead.
    #[arg(long)]
    job: Option<u64>,
    #[command(flatten)]
    fleet: FleetArgs,
}

fn cell(text: &str) -> Result<CellId> {
    text.parse().with_context(|| format!("cell {text:?}"))
}

async fn client(bus: &BusArgs) -> Result<(zenoh::Session, RegistryClient)> {
    let config = bus.config(BusMode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let identity = bus.load_identity()?.map(std::sync::Arc::new);
    let session = vtp_bus::open(&config).await?;
    Ok((
        session.clone(),
        RegistryClient::new(session, config.keys()).with_identity(identity),
    ))
}

/// Runs `work` with a registry client, then closes the session.
pub fn with_client<T>(
    bus: &BusArgs,
    work: impl AsyncFnOnce(&RegistryClient) -> Result<T>,
) -> Result<T> {
    crate::service_cmd::runtime()?.block_on(async {
        let (session, registry) = client(bus).await?;
        let result = work(&registry).await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        result
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn registry(args: &RegistryArgs) -> Result<()> {
    crate::service_cmd::init_logging();
    let bus = args
        .bus
        .config(BusMode::Router, &["tcp/127.0.0.1:7447"], &[])?;
    let runtime = crate::service_cmd::runtime()?;
    let shutdown = crate::service_cmd::shutdown_on_signal(&runtime);
    runtime.block_on(async {
        let session = vtp_bus::open(&bus).await?;
        let identity = args.bus.service_identity(vtp_proto::auth::Role::Registry)?;
        let config = RegistryConfig {
            data: args.data.clone(),
            keys: bus.keys(),
            authority: identity.as_ref().map(|identity| identity.authority_key()),
            identity: identity.map(std::sync::Arc::new),
        };
        let started = service::RegistryService::start(&config, session.clone(), shutdown.clone())
            .await?;
        println!("{}", hex(&started.registry().public_key()));
        eprintln!(
            "registry: data {}, {}, namespace {}; public key above (pin it at each edge); Ctrl-C stops",
            args.data.display(),
            crate::service_cmd::links(&bus),
            bus.namespace
        );
        shutdown.cancelled().await;
        started.stopped().await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })
}

pub fn models(args: &FleetArgs) -> Result<()> {
    let (models, field) = with_client(&args.bus, async |r| {
        let models = r.models().await?;
        let mut field = Vec::with_capacity(models.len());
        for model in &models {
            field.push(r.field_results(&model.name).await?);
        }
        Ok((models, field))
    })?;
    if args.json {
        let rows: Vec<_> = models
            .iter()
            .zip(&field)
            .map(|(model, field)| {
                let mut row = serde_json::to_value(model).unwrap_or_default();
                row["field_results"] = serde_json::to_value(field).unwrap_or_default();
                row
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    if models.is_empty() {
        println!("no models yet: add one with `vtp register`");
        return Ok(());
    }
    println!(
        "{:<20} {:<12} {:>7}  {:<12}",
        "model", "task", "latest", "created by"
    );
    for (m, field) in models.iter().zip(&field) {
        println!(
            "{:<20} {:<12} {:>7}  {:<12}",
            m.name.as_str(),
            m.task.as_str(),
            m.latest_version,
            m.created_by
        );
        // The field results per version and cell, as the cells reported.
        for results in field {
            println!(
                "  @{:<4} {:<16} {:>4} of {:>4} playbacks reached the goal ({:.0} %), {} corrected",
                results.version,
                results.cell.as_str(),
                results.reached_goal,
                results.playbacks,
                100.0 * results.reached_goal as f64 / results.playbacks.max(1) as f64,
                results.corrected
            );
        }
    }
    Ok(())
}

fn print_version(info: &VersionInfo, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(info)?);
        return Ok(());
    }
    println!("version      {}", info.model);
    println!("task         {}", info.task.as_str());
    println!(
        "artifact     {} ({} bytes)",
        info.artifact_hash, info.artifact_bytes
    );
    println!(
        "registered   {} by {}",
        local_time(info.created_unix_ms),
        info.created_by
    );
    let l = &info.lineage;
    println!(
        "lineage      cell {}, episodes {:?}, job {}, vtp {}",
        l.cell,
        l.episodes,
        l.job.map_or("-".into(), |j| j.0.to_string()),
        l.trainer_version
    );
    for correction in &l.corrections {
        println!(
            "learned from correction {} of {}: a takeover of {}",
            correction.episode, l.cell, correction.corrects
        );
    }
    Ok(())
}

/// The artifact of `target`, fetched from the registry in chunks; its bytes
/// hash to what the registry records for the version (checked by the
/// client) and have the recorded size. With an identity, the registry's
/// signature over the artifact is checked against the registry's credential,
/// which the fleet authority pinned in the caller's bundle vouches for: an
/// answer from anything but the fleet's registry is refused.
pub fn fetch_artifact(target: &ModelVersion, bus: &BusArgs) -> Result<Vec<u8>> {
    let identity = bus.load_identity()?;
    with_client(bus, async |r| {
        let info = r.version(target).await?;
        let mut bytes = Vec::new();
        r.download_artifact(&info.artifact_hash, &mut bytes, |_, _| {})
            .await
            .with_context(|| format!("fetching {target}'s artifact"))?;
        anyhow::ensure!(
            bytes.len() as u64 == info.artifact_bytes,
            "{target}'s artifact is {} bytes, the registry records {}",
            bytes.len(),
            info.artifact_bytes
        );
        match &identity {
            Some(identity) => {
                let revocations =
                    vtp_auth::Revocations::of_bundle(identity.dir(), &identity.authority_key())
                        .context("the revocation list in --identity")?;
                let registry_key = r
                    .verified_registry_key(&identity.authority_key(), &revocations)
                    .await
                    .with_context(|| format!("checking who signed {target}"))?;
                let signed = r.artifact_signature(&info.artifact_hash).await?;
                vtp_registry::trust::verify_artifact(&registry_key, &signed, &bytes)
                    .with_context(|| format!("{target}'s artifact is not the registry's"))?;
            }
            None => eprintln!(
                "note: {target} is not checked against the fleet's registry (no --identity): use this only on one machine"
            ),
        }
        Ok(bytes)
    })
}

/// `vtp model show NAME@VERSION`.
pub fn show_version(target: &ModelVersion, bus: &BusArgs, json: bool) -> Result<()> {
    let (info, field) = with_client(bus, async |r| {
        let info = r.version(target).await?;
        let field: Vec<FieldResults> = r
            .field_results(&target.name)
            .await?
            .into_iter()
            .filter(|results| results.version == target.version)
            .collect();
        Ok((info, field))
    })?;
    if json {
        let mut shown = serde_json::to_value(&info)?;
        shown["field_results"] = serde_json::to_value(&field)?;
        println!("{}", serde_json::to_string_pretty(&shown)?);
        return Ok(());
    }
    print_version(&info, false)?;
    if field.is_empty() {
        println!("field        no playbacks reported yet");
    }
    for results in &field {
        println!(
            "field        {}: {} of {} playbacks reached the goal ({:.0} %), {} corrected",
            results.cell,
            results.reached_goal,
            results.playbacks,
            100.0 * results.reached_goal as f64 / results.playbacks.max(1) as f64,
            results.corrected
        );
    }
    Ok(())
}

pub fn cells(args: &FleetArgs) -> Result<()> {
    let cells = with_client(&args.bus, async |r| Ok(r.cells().await?))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&cells)?);
        return Ok(());
    }
    if cells.is_empty() {
        println!("no cells seen yet: start `vtp edge` on a cell");
        return Ok(());
    }
    println!(
        "{:<16} {:<8} {:<20} {:<10}",
        "cell", "online", "running", "rollout"
    );
    for c in &cells {
        println!(
            "{:<16} {:<8} {:<20} {:<10}",
            c.cell.as_str(),
            if c.online { "yes" } else { "no" },
            c.running.as_ref().map_or("-".into(), |m| m.to_string()),
            c.active_rollout.map_or("-".into(), |r| r.0.to_string())
        );
    }
    Ok(())
}

fn started(id: RolloutId, what: &str, json: bool) {
    if json {
        println!("{}", json!({ "rollout": id.0, "kind": what }));
    } else {
        println!("{what} started as {id}; follow it with `vtp cells` and `vtp history`");
    }
}

/// How often `--wait` asks the registry how a rollout stands.
const FOLLOW_POLL: std::time::Duration = std::time::Duration::from_millis(200);

/// Starts a rollout or rollback with `start`, then, with `--wait`, follows
/// it to its end on the same session: a line per cell answer, the end, and
/// an error if it was aborted.
fn start_and_follow(
    fleet: &FleetArgs,
    follow: &FollowArgs,
    what: &str,
    start: impl AsyncFnOnce(&RegistryClient) -> Result<RolloutId>,
) -> Result<()> {
    with_client(&fleet.bus, async |registry| {
        let id = start(registry).await?;
        if !follow.wait {
            started(id, what, fleet.json);
            return Ok(());
        }
        if !fleet.json {
            println!("{what} started as {id}; waiting for its cells");
        }
        let begun = std::time::Instant::now();
        let limit = std::time::Duration::from_secs(follow.wait_limit);
        let mut said = std::collections::HashMap::new();
        let status = loop {
            let status = registry.rollout(id).await?;
            for cell in &status.cells {
                let line = match &cell.reason {
                    Some(reason) => format!("{}: {} ({reason})", cell.cell, cell.state),
                    None => format!("{}: {} {}", cell.cell, cell.state, cell.target),
                };
                if said.get(&cell.cell) != Some(&line) {
                    if !fleet.json {
                        println!("  {line}");
                    }
                    said.insert(cell.cell.clone(), line);
                }
            }
            if !status.state.holds_cells() {
                break status;
            }
            if begun.elapsed() > limit {
                anyhow::bail!(
                    "{what} {id} is still {} after {} s; it goes on: follow it with `vtp cells` and `vtp history`",
                    status.state,
                    follow.wait_limit
                );
            }
            tokio::time::sleep(FOLLOW_POLL).await;
        };
        if fleet.json {
            println!("{}", serde_json::to_string_pretty(&status)?);
        } else {
            println!(
                "{what} {id} {} after {:.1} s",
                status.state,
                begun.elapsed().as_secs_f64()
            );
        }
        if status.state == RolloutState::Aborted {
            anyhow::bail!(
                "{what} {id} was aborted: {}",
                status.reason.as_deref().unwrap_or("no reason given")
            );
        }
        Ok(())
    })
}

pub fn rollout(args: &RolloutArgs) -> Result<()> {
    let target: ModelVersion = args.target.parse()?;
    let cells = args
        .cells
        .iter()
        .map(|c| cell(c))
        .collect::<Result<Vec<_>>>()?;
    let strategy = match (&args.canary, cells.len()) {
        (Some(canary), _) => match args.canary_successes {
            Some(successes) => RolloutStrategy::CanaryPlaybacks {
                canary: cell(canary)?,
                successes,
            },
            None => RolloutStrategy::Canary {
                canary: cell(canary)?,
            },
        },
        (None, 1) => RolloutStrategy::Single,
        (None, _) => RolloutStrategy::List,
    };
    start_and_follow(&args.fleet, &args.follow, "rollout", async |r| {
        Ok(
            r.start_rollout(&target, &cells, &strategy, &args.fleet.requested_by)
                .await?,
        )
    })
}

pub fn rollback(args: &RollbackArgs) -> Result<()> {
    let by = &args.fleet.requested_by;
    match (&args.cell, args.rollout) {
        (Some(target_cell), _) => {
            let target_cell = cell(target_cell)?;
            let to = args
                .to
                .as_deref()
                .map(str::parse::<ModelVersion>)
                .transpose()?;
            start_and_follow(&args.fleet, &args.follow, "rollback", async |r| {
                Ok(r.rollback_cell(&target_cell, to.as_ref(), by).await?)
            })
        }
        (None, Some(rollout)) => {
            start_and_follow(&args.fleet, &args.follow, "rollback", async |r| {
                Ok(r.rollback_rollout(RolloutId(rollout), by).await?)
            })
        }
        (None, None) => anyhow::bail!("say --cell ID or --rollout ID"),
    }
}

pub fn history(args: &HistoryArgs) -> Result<()> {
    let only = args.cell.as_deref().map(cell).transpose()?;
    let (records, rollouts) = with_client(&args.fleet.bus, async |r| {
        let records = r.history(only.as_ref(), args.at).await?;
        let rollouts = r.rollouts(false).await?;
        Ok((records, rollouts))
    })?;
    let records: Vec<_> = records
        .into_iter()
        .filter(|d| args.since.is_none_or(|since| d.since_unix_ms >= since))
        .filter(|d| args.until.is_none_or(|until| d.since_unix_ms <= until))
        .collect();
    if args.fleet.json {
        println!("{}", serde_json::to_string_pretty(&records)?);
        return Ok(());
    }
    if records.is_empty() {
        println!("no deployments recorded");
        return Ok(());
    }
    // A rollback is a rollout of kind rollback: named as what it was.
    let kinds: std::collections::HashMap<RolloutId, vtp_proto::registry::RolloutKind> =
        rollouts.iter().map(|r| (r.id, r.kind)).collect();
    println!(
        "{:<16} {:<20} {:<12} {:<20} {:<20} {:<25}  reason",
        "cell", "version", "by", "state", "asked by", "since (local time)"
    );
    for d in &records {
        let by = match kinds.get(&d.rollout) {
            Some(vtp_proto::registry::RolloutKind::Rollback) => format!("rollback {}", d.rollout.0),
            _ => format!("rollout {}", d.rollout.0),
        };
        println!(
            "{:<16} {:<20} {:<12} {:<20} {:<20} {:<25}  {}",
            d.cell.as_str(),
            d.model.to_string(),
            by,
            d.state.as_str(),
            d.requested_by,
            local_time(d.since_unix_ms),
            d.reason.as_deref().unwrap_or("")
        );
    }
    Ok(())
}

/// `unix_ms` as a person reads it: ISO 8601 in this machine's time zone
/// (`2026-12-18T14:35:02+01:00`), or the raw milliseconds if the time
/// zone or the time cannot be read.
pub fn local_time(unix_ms: u64) -> String {
    let zone = jiff::tz::TimeZone::try_system().unwrap_or(jiff::tz::TimeZone::UTC);
    time_in(unix_ms, zone)
}

/// `unix_ms` in ISO 8601 in `zone`.
fn time_in(unix_ms: u64, zone: jiff::tz::TimeZone) -> String {
    match jiff::Timestamp::from_millisecond(unix_ms.min(i64::MAX as u64) as i64) {
        Ok(at) => at
            .to_zoned(zone)
            .strftime("%Y-%m-%dT%H:%M:%S%:z")
            .to_string(),
        Err(_) => format!("{unix_ms} ms"),
    }
}

pub fn register(args: &RegisterArgs) -> Result<()> {
    let name: ModelName = args.model.parse().context("--model")?;
    let task: TaskId = args.task.parse().context("--task")?;
    let lineage_cell = cell(&args.cell)?;
    let info = crate::service_cmd::runtime()?.block_on(async {
        let (session, registry) = client(&args.fleet.bus).await?;
        let mut lineage = Lineage {
            cell: lineage_cell,
            task: task.clone(),
            episodes: Vec::new(),
            job: None,
            parameters: None,
            metrics: None,
            trainer_version: env!("CARGO_PKG_VERSION").into(),
            corrections: Vec::new(),
        };
        let bytes = match (&args.file, args.job) {
            (Some(file), _) => {
                std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?
            }
            (None, Some(job)) => {
                // By hand, for a job that finished while the trainer did not
                // publish (`vtp trainer --publish` registers by itself).
                let trainer = vtp_trainer::client::TrainerClient::new(
                    session.clone(),
                    args.fleet.bus.config(BusMode::Client, &[], &[])?.keys(),
                );
                let job = vtp_proto::jobs::JobId(job);
                let status = trainer.status(job).await?;
                let result = status
                    .result
                    .with_context(|| format!("job {} has no model ({})", job.0, status.state))?;
                lineage.episodes = result.episodes.clone();
                lineage.job = Some(job);
                lineage.parameters = Some(status.spec.clone());
                lineage.metrics = Some((&result).into());
                let temporary = tempfile::NamedTempFile::new()?;
                trainer.download(job, temporary.path(), |_, _| {}).await?;
                std::fs::read(temporary.path())?
            }
            (None, None) => anyhow::bail!("say --file MODEL.vtpm or --job N"),
        };
        let info = registry
            .register(
                &name,
                &task,
                &bytes,
                &lineage,
                &args.fleet.requested_by,
                |_, _| {},
            )
            .await;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok::<_, anyhow::Error>(info?)
    })?;
    print_version(&info, args.fleet.json)
}

#[cfg(test)]
mod tests {
    use super::time_in;
    use jiff::tz::{Offset, TimeZone};

    #[test]
    fn times_read_as_iso_8601_in_the_zone() {
        assert_eq!(time_in(0, TimeZone::UTC), "1970-01-01T00:00:00+00:00");
        let plus_one = TimeZone::fixed(Offset::constant(1));
        assert_eq!(
            time_in(1_797_602_046_632, plus_one),
            "2026-12-18T14:54:06+01:00"
        );
        assert_eq!(time_in(u64::MAX, TimeZone::UTC), format!("{} ms", u64::MAX));
    }
}
