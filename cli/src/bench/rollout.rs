//! `vtp bench rollout`: a registry and many cells' deployment agents over
//! Zenoh on loopback, each with its own session and deployment directory;
//! a model of the paper's size (VGA, 50 components: 33 MB, 61 MB before
//! the components were stored as half floats) rolled out to all of them,
//! then one cell rolled back to the model it still holds.
//!
//! "Healthy" is the registry's word: the rollout has succeeded when every
//! cell reported `Activated`, which each sends only after verifying the
//! signed order, fetching the artifact, checking its hash, passing the
//! probe health check and switching its model slot.

use super::fleet::BenchFleet;
use super::spinner;
use crate::fleet_wait::{cells_online, rollout_finished, slot_runs};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_edge::deploy::{DeployAgent, DeployConfig};
use vtp_policy::ComponentPrecision;
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::registry::{Lineage, ModelVersion, RolloutCellState, RolloutState, RolloutStrategy};
use vtp_registry::client::RegistryClient;
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_trainer::synthetic_model::probed_model;

/// Longest a step may take before the benchmark gives up.
const STEP_LIMIT: Duration = Duration::from_secs(300);
/// Rollbacks timed (the report gives the median and the worst).
const ROLLBACKS: usize = 5;
/// Who the benchmark says asked, in the registry's audit history.
const ACTOR: &str = "bench";

#[derive(clap::Args)]
pub struct RolloutArgs {
    /// Cells, each with its own Zenoh session and deployment agent.
    #[arg(long, default_value_t = 16)]
    cells: usize,
    /// Principal components of the model (the paper: 50).
    #[arg(long, default_value_t = 50)]
    components: usize,
    /// Frame width and height (default VGA).
    #[arg(long, default_value = "640x480", value_name = "WxH",
          value_parser = crate::service_cmd::parse_image_size)]
    image: ImageSize,
    /// Where the registry and the cells keep their files (a temporary
    /// directory inside it, removed afterwards). Needs about (cells + 2) x
    /// the model size.
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Plain TCP on loopback, without certificates, access control or
    /// signatures (the default is the secure setup): what security costs.
    #[arg(long)]
    plain: bool,
}

#[derive(Serialize)]
struct RolloutReport {
    /// The Zenoh setup measured.
    transport: &'static str,
    cells: usize,
    image: String,
    components: usize,
    model_bytes: usize,
    /// Uploading both versions to the registry and registering them.
    register_seconds: f64,
    /// From the rollout command to the registry's "succeeded" (every cell
    /// reported Activated after its health check).
    seconds_to_all_healthy: f64,
    /// Cells that did not activate.
    failed_cells: Vec<String>,
    /// Artifacts the cells fetched from the registry.
    downloads: u64,
    /// Rollback of one cell, from the command to the previous model being
    /// the cell's active one (served from the cell's own disk).
    rollback_seconds_median: f64,
    rollback_seconds_max: f64,
    rollback_seconds_all: Vec<f64>,
    /// Rollbacks that needed a download (should be 0: the model is cached).
    rollback_downloads: u64,
}

pub fn run(args: &RolloutArgs) -> Result<()> {
    crate::service_cmd::init_logging();
    if args.cells == 0 {
        bail!("--cells must be at least 1");
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let report = runtime.block_on(measure(args))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("over {}", report.transport);
        println!(
            "rollout of a {:.1} MB model ({} {} components) to {} cells: all healthy in {:.2} s (target <= 5 s), {} failed",
            report.model_bytes as f64 / 1e6,
            report.image,
            report.components,
            report.cells,
            report.seconds_to_all_healthy,
            report.failed_cells.len()
        );
        println!(
            "rollback of one cell to its cached previous model: median {:.3} s, worst {:.3} s over {} (target <= 1 s), {} downloads",
            report.rollback_seconds_median,
            report.rollback_seconds_max,
            report.rollback_seconds_all.len(),
            report.rollback_downloads
        );
    }
    Ok(())
}

async fn measure(args: &RolloutArgs) -> Result<RolloutReport> {
    let scratch = match &args.data {
        Some(dir) => tempfile::tempdir_in(dir),
        None => tempfile::tempdir(),
    }
    .context("creating the benchmark's data directory")?;
    let cells: Vec<CellId> = (0..args.cells)
        .map(|index| format!("bench-{index:02}").parse())
        .collect::<Result<_, _>>()?;
    let mut members = vec![
        ("registry", Role::Registry),
        ("bench-operator", Role::Operator),
        ("bench-manager", Role::FleetManager),
    ];
    members.extend(cells.iter().map(|cell| (cell.as_str(), Role::Cell)));
    let fleet = BenchFleet::start(
        &scratch.path().join("pki"),
        "bench-rollout",
        &members,
        args.plain,
    )
    .await?;
    let keys = fleet.keys();
    let shutdown = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: scratch.path().join("registry"),
            keys: keys.clone(),
            authority: fleet.authority(),
            identity: fleet.identity("registry")?,
        },
        fleet.open_as("registry").await?,
        shutdown.clone(),
    )
    .await?;
    let operator = RegistryClient::new(fleet.open_as("bench-operator").await?, keys.clone())
        .with_identity(fleet.identity("bench-operator")?);
    let manager = RegistryClient::new(fleet.open_as("bench-manager").await?, keys.clone())
        .with_identity(fleet.identity("bench-manager")?);
    let pinned = service.registry().public_key();
    crate::fleet_wait::registry_answers(&operator, STEP_LIMIT).await?;
    crate::fleet_wait::registry_answers(&manager, STEP_LIMIT).await?;

    let progress = (!args.json).then(|| spinner("making two synthetic models of the paper's size"));
    let (image, components) = (args.image, args.components);
    let artifacts = tokio::task::spawn_blocking(move || -> Result<Vec<Vec<u8>>> {
        Ok(vec![
            probed_model(image, components, 1)?.encode(),
            probed_model(image, components, 2)?.encode(),
        ])
    })
    .await??;
    let model_bytes = artifacts[0].len();
    if let Some(progress) = &progress {
        progress.set_message(format!(
            "registering two {:.1} MB versions",
            model_bytes as f64 / 1e6
        ));
    }
    let name: ModelName = "bench".parse()?;
    let task: TaskId = "bench".parse()?;
    let registered = Instant::now();
    let mut versions: Vec<ModelVersion> = Vec::new();
    for artifact in &artifacts {
        let lineage = Lineage {
            cell: "bench-00".parse()?,
            task: task.clone(),
            episodes: Vec::new(),
            job: None,
            parameters: None,
            metrics: None,
            trainer_version: "synthetic".into(),
            corrections: Vec::new(),
        };
        let info = operator
            .register(&name, &task, artifact, &lineage, ACTOR, |_, _| {})
            .await?;
        versions.push(info.model);
    }
    let register_seconds = registered.elapsed().as_secs_f64();
    drop(artifacts);

    if let Some(progress) = &progress {
        progress.set_message(format!("starting {} cells", args.cells));
    }
    let mut agents = Vec::new();
    for cell in &cells {
        let session = fleet.open_as(cell.as_str()).await?;
        let agent = DeployAgent::start(
            DeployConfig {
                cell: cell.clone(),
                keys: keys.clone(),
                dir: scratch.path().join("cells").join(cell.as_str()),
                registry_key: pinned,
                image,
                precision: ComponentPrecision::Int8,
                identity: fleet.identity(cell.as_str())?,
                fetch_patience: vtp_edge::deploy::FETCH_PATIENCE,
            },
            session.clone(),
            shutdown.clone(),
        )
        .await?;
        agents.push((session, agent));
    }
    cells_online(&manager, cells.len(), STEP_LIMIT).await?;

    if let Some(progress) = &progress {
        progress.set_message(format!(
            "rolling {} out to {} cells",
            versions[0],
            cells.len()
        ));
    }
    let started = Instant::now();
    let rollout = manager
        .start_rollout(&versions[0], &cells, &RolloutStrategy::List, ACTOR)
        .await?;
    let state = rollout_finished(&manager, rollout, STEP_LIMIT).await?;
    let seconds_to_all_healthy = started.elapsed().as_secs_f64();
    let status = manager.rollout(rollout).await?;
    let failed_cells: Vec<String> = status
        .cells
        .iter()
        .filter(|cell| cell.state != RolloutCellState::Activated)
        .map(|cell| format!("{}: {}", cell.cell, cell.reason.clone().unwrap_or_default()))
        .collect();
    if state != RolloutState::Succeeded && failed_cells.is_empty() {
        bail!("rollout ended {} with no failed cell", state.as_str());
    }
    let downloads: u64 = agents
        .iter()
        .map(|(_, agent)| {
            agent
                .stats()
                .downloads
                .load(std::sync::atomic::Ordering::Relaxed)
        })
        .sum();

    // One cell goes to v2 and back, ROLLBACKS times; each rollback finds
    // v1 on the cell's disk as last-known-good.
    if let Some(progress) = &progress {
        progress.set_message("timing rollbacks of one cell");
    }
    let (_, first_agent) = &agents[0];
    let fetched_before = first_agent
        .stats()
        .downloads
        .load(std::sync::atomic::Ordering::Relaxed);
    let mut rollback_seconds_all = Vec::with_capacity(ROLLBACKS);
    for round in 0..ROLLBACKS {
        let forward = manager
            .start_rollout(&versions[1], &cells[..1], &RolloutStrategy::Single, ACTOR)
            .await?;
        if rollout_finished(&manager, forward, STEP_LIMIT).await? != RolloutState::Succeeded {
            bail!(
                "rolling {} out to {} failed (round {round})",
                versions[1],
                cells[0]
            );
        }
        let started = Instant::now();
        let back = manager.rollback_cell(&cells[0], None, ACTOR).await?;
        slot_runs(first_agent.slot(), &versions[0], STEP_LIMIT).await?;
        rollback_seconds_all.push(started.elapsed().as_secs_f64());
        rollout_finished(&manager, back, STEP_LIMIT).await?;
    }
    // The forward rollouts fetch v2 once, then find it on disk (kept as
    // last-known-good while v1 runs).
    let rollback_downloads = first_agent
        .stats()
        .downloads
        .load(std::sync::atomic::Ordering::Relaxed)
        - fetched_before
        - 1;
    if let Some(progress) = progress {
        progress.finish_and_clear();
    }

    shutdown.cancel();
    for (session, agent) in agents {
        agent.stopped().await?;
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    service.stopped().await?;
    let mut sorted = rollback_seconds_all.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(RolloutReport {
        transport: fleet.transport(),
        cells: cells.len(),
        image: image.to_string(),
        components,
        model_bytes,
        register_seconds,
        seconds_to_all_healthy,
        failed_cells,
        downloads,
        rollback_seconds_median: sorted[sorted.len() / 2],
        rollback_seconds_max: sorted[sorted.len() - 1],
        rollback_seconds_all,
        rollback_downloads,
    })
}
