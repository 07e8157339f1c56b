//! The demo's fleet: the registry service and one deployment agent per
//! cell (started with everything else in `services::start_services`).
//! Versions are registered, rolled out and rolled back through
//! `RegistryClient`, the same requests `vtp register`, `vtp rollout` and
//! `vtp rollback` send; each step is kept for the summary with who asked.

use crate::fleet_wait::{ROLLOUT_LIMIT, cells_online, rollout_finished, slot_runs};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::Path;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use vtp_edge::deploy::DeployAgent;
use vtp_edge::deploy::installed::{ModelSlot, PlaybackLease};
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_proto::jobs::{JobId, JobSpec};
use vtp_proto::registry::{
    Lineage, ModelVersion, RolloutId, RolloutState, RolloutStrategy, TrainingMetrics,
};
use vtp_registry::client::RegistryClient;
use vtp_registry::service::RegistryService;

/// Who the demo says asked for each step (the audit history keeps it).
pub const OPERATOR: &str = "operator-ana";
/// Who rolls versions out and back.
pub const FLEET_MANAGER: &str = "fleet-manager-ben";

/// How long the cells' outboxes may take to have every playback report
/// acknowledged by the registry before the field results are read.
const REPORTS_ACKNOWLEDGED_LIMIT: Duration = Duration::from_secs(30);

/// One step of the fleet story, as it happened.
#[derive(Clone, Debug, Serialize)]
pub struct FleetStep {
    /// What was done, in words.
    pub what: String,
    /// The version registered, rolled out or rolled back to.
    pub version: String,
    /// The rollout, for rollouts and rollbacks.
    pub rollout: Option<u64>,
    /// How it ended (a rollout's final state, or "registered").
    pub outcome: String,
    /// Who asked.
    pub asked_by: String,
    /// From the command to the registry's final state.
    pub seconds: f64,
}

/// A row of the registry's history: what ran where, since when.
#[derive(Clone, Debug, Serialize)]
pub struct HistoryRow {
    pub cell: String,
    pub version: String,
    pub rollout: u64,
    pub requested_by: String,
    pub state: String,
    pub since_unix_ms: u64,
    pub reason: Option<String>,
}

/// A row of the registry's audit history.
#[derive(Clone, Debug, Serialize)]
pub struct AuditRow {
    pub id: u64,
    pub actor: String,
    pub action: String,
    pub subject: String,
    pub detail: String,
}

/// What the fleet did, for the summary and the report.
#[derive(Clone, Debug, Serialize)]
pub struct FleetSummary {
    /// The registry's public key every cell pinned.
    pub registry_key: String,
    pub steps: Vec<FleetStep>,
    /// The registry's history of both cells, oldest first.
    pub history: Vec<HistoryRow>,
    /// Every audit entry.
    pub audit: Vec<AuditRow>,
    /// What each cell runs at the end, by the registry's account.
    pub cells: Vec<(String, Option<String>)>,
    /// The rollback of cell 2: command to the previous model active on
    /// the cell (taken from its own disk).
    pub rollback_seconds: Option<f64>,
    /// The field results the cells reported, by version and cell.
    pub field: Vec<FieldRow>,
}

/// One cell's reported playbacks of one version.
#[derive(Clone, Debug, Serialize)]
pub struct FieldRow {
    pub version: String,
    pub cell: String,
    pub playbacks: u64,
    pub reached_goal: u64,
    pub corrected: u64,
}

/// The running registry and deployment agents.
pub struct Fleet {
    service: RegistryService,
    /// The fleet manager's client: rollouts, rollbacks, status.
    client: RegistryClient,
    /// The operator's client: registrations.
    operator: RegistryClient,
    agents: Vec<(CellId, DeployAgent)>,
    steps: Vec<FleetStep>,
    registry_key: String,
    rollback_seconds: Option<f64>,
}

impl Fleet {
    /// The fleet of the registry `service` (reached through `client`)
    /// and the cells' `agents` (started by `services::start_services`);
    /// returns once every cell is online at the registry.
    pub async fn online(
        service: RegistryService,
        operator: RegistryClient,
        client: RegistryClient,
        agents: Vec<(CellId, DeployAgent)>,
    ) -> Result<Fleet> {
        crate::fleet_wait::registry_answers(&operator, ROLLOUT_LIMIT).await?;
        crate::fleet_wait::registry_answers(&client, ROLLOUT_LIMIT).await?;
        cells_online(&client, agents.len(), ROLLOUT_LIMIT).await?;
        let registry_key = service
            .registry()
            .public_key()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        Ok(Fleet {
            service,
            client,
            operator,
            agents,
            steps: Vec::new(),
            registry_key,
            rollback_seconds: None,
        })
    }

    /// Registers a trained model file as the next version of `name`.
    #[allow(clippy::too_many_arguments)]
    pub async fn register(
        &mut self,
        name: &ModelName,
        task: &TaskId,
        file: &Path,
        job: u64,
        spec: &JobSpec,
        episodes: &[u64],
        metrics: TrainingMetrics,
    ) -> Result<ModelVersion> {
        let started = Instant::now();
        let bytes = tokio::fs::read(file).await?;
        let lineage = Lineage {
            cell: spec.cell.clone(),
            task: task.clone(),
            episodes: episodes.to_vec(),
            job: Some(JobId(job)),
            parameters: Some(spec.clone()),
            metrics: Some(metrics),
            trainer_version: env!("CARGO_PKG_VERSION").into(),
            corrections: Vec::new(),
        };
        let info = self
            .operator
            .register(name, task, &bytes, &lineage, OPERATOR, |_, _| {})
            .await?;
        self.steps.push(FleetStep {
            what: format!(
                "register job {job}'s model (demonstrations of {})",
                spec.cell
            ),
            version: info.model.to_string(),
            rollout: None,
            outcome: "registered".into(),
            asked_by: OPERATOR.into(),
            seconds: started.elapsed().as_secs_f64(),
        });
        Ok(info.model)
    }

    async fn until_finished(&self, rollout: RolloutId) -> Result<RolloutState> {
        rollout_finished(&self.client, rollout, ROLLOUT_LIMIT).await
    }

    /// Rolls `version` out and waits for the outcome; an unsuccessful
    /// rollout is an error (the demo's story needs it to succeed).
    pub async fn rollout(
        &mut self,
        what: &str,
        version: &ModelVersion,
        cells: &[CellId],
        strategy: RolloutStrategy,
    ) -> Result<()> {
        let started = Instant::now();
        let rollout = self
            .client
            .start_rollout(version, cells, &strategy, FLEET_MANAGER)
            .await?;
        let state = self.until_finished(rollout).await?;
        self.steps.push(FleetStep {
            what: what.into(),
            version: version.to_string(),
            rollout: Some(rollout.0),
            outcome: state.as_str().into(),
            asked_by: FLEET_MANAGER.into(),
            seconds: started.elapsed().as_secs_f64(),
        });
        if state != RolloutState::Succeeded {
            let status = self.client.rollout(rollout).await?;
            let cells = status
                .cells
                .iter()
                .map(|cell| match &cell.reason {
                    Some(reason) => format!("{} {} ({reason})", cell.cell, cell.state),
                    None => format!("{} {}", cell.cell, cell.state),
                })
                .collect::<Vec<_>>()
                .join(", ");
            bail!(
                "{what}: rollout {rollout} ended {}{}: {cells}",
                state.as_str(),
                status
                    .reason
                    .map(|reason| format!(" ({reason})"))
                    .unwrap_or_default()
            );
        }
        Ok(())
    }

    /// Rolls `cell` back to its previous version; records how long the
    /// cell took to run it again.
    pub async fn rollback(&mut self, what: &str, cell: &CellId) -> Result<()> {
        let started = Instant::now();
        let agent = &self.agent(cell)?.1;
        let rollout = self.client.rollback_cell(cell, None, FLEET_MANAGER).await?;
        let target = self.client.rollout(rollout).await?.cells[0].target.clone();
        slot_runs(agent.slot(), &target, ROLLOUT_LIMIT)
            .await
            .with_context(|| format!("{cell} rolling back to {target}"))?;
        self.rollback_seconds = Some(started.elapsed().as_secs_f64());
        let state = self.until_finished(rollout).await?;
        self.steps.push(FleetStep {
            what: what.into(),
            version: target.to_string(),
            rollout: Some(rollout.0),
            outcome: state.as_str().into(),
            asked_by: FLEET_MANAGER.into(),
            seconds: started.elapsed().as_secs_f64(),
        });
        Ok(())
    }

    fn agent(&self, cell: &CellId) -> Result<&(CellId, DeployAgent)> {
        self.agents
            .iter()
            .find(|(id, _)| id == cell)
            .with_context(|| format!("no deployment agent for {cell}"))
    }

    /// Reports how a playback of `lease`'s model on `cell` ended, as the
    /// cell does after every playback (its outbox, signed, recorded once
    /// by the registry); the simulator's true error goes with it, and
    /// whether the operator took it over and corrected it.
    pub async fn report_playback(
        &self,
        cell: &CellId,
        lease: &PlaybackLease,
        started_unix_ms: u64,
        played: &vtp_edge::evaluation::Evaluation,
        corrected: bool,
    ) -> Result<()> {
        self.agent(cell)?
            .1
            .report_playback(
                &lease.model,
                vtp_edge::deploy::PlaybackSummary {
                    started_unix_ms,
                    outcome: &played.outcome,
                    true_error_mm: Some(played.positional_error_mm),
                    corrected,
                },
            )
            .await;
        Ok(())
    }

    /// The fleet manager's client of the registry.
    pub fn client(&self) -> &RegistryClient {
        &self.client
    }

    /// What `cell`'s deployment agent runs.
    pub fn slot(&self, cell: &CellId) -> Result<&ModelSlot> {
        Ok(self.agent(cell)?.1.slot())
    }

    /// The model `cell` plays now, held for one playback series (no
    /// switch happens on that cell meanwhile).
    pub fn lease(&self, cell: &CellId) -> Result<PlaybackLease> {
        self.agent(cell)?
            .1
            .slot()
            .begin_playback()
            .with_context(|| format!("{cell} has no model deployed"))
    }

    /// Reads history and audit, then stops the agents and the registry
    /// (after the caller cancelled `shutdown`).
    pub async fn finish(self, shutdown: &CancellationToken) -> Result<FleetSummary> {
        let mut history: Vec<HistoryRow> = self
            .client
            .history(None, None)
            .await?
            .into_iter()
            .map(|record| HistoryRow {
                cell: record.cell.to_string(),
                version: record.model.to_string(),
                rollout: record.rollout.0,
                requested_by: record.requested_by,
                state: record.state.as_str().into(),
                since_unix_ms: record.since_unix_ms,
                reason: record.reason,
            })
            .collect();
        history.sort_by_key(|row| (row.since_unix_ms, row.rollout));
        let audit = self
            .client
            .audit(0, 10_000)
            .await?
            .into_iter()
            .map(|entry| AuditRow {
                id: entry.id,
                actor: entry.actor,
                action: entry.action,
                subject: entry.subject,
                detail: entry.detail,
            })
            .collect();
        // Every playback report acknowledged before the results are read
        // (each cell's outbox sends on its own).
        let acknowledged = vtp_bus::wait::until(
            REPORTS_ACKNOWLEDGED_LIMIT,
            Duration::from_millis(20),
            async || {
                self.agents
                    .iter()
                    .all(|(_, agent)| agent.pending_reports() == 0)
            },
        )
        .await;
        if acknowledged.is_err() {
            bail!(
                "the cells' reports were not acknowledged within {} s",
                REPORTS_ACKNOWLEDGED_LIMIT.as_secs()
            );
        }
        let mut field = Vec::new();
        for model in self.client.models().await? {
            for results in self.client.field_results(&model.name).await? {
                field.push(FieldRow {
                    version: format!("{}@{}", model.name, results.version),
                    cell: results.cell.to_string(),
                    playbacks: results.playbacks,
                    reached_goal: results.reached_goal,
                    corrected: results.corrected,
                });
            }
        }
        let cells = self
            .client
            .cells()
            .await?
            .into_iter()
            .map(|cell| (cell.cell.to_string(), cell.running.map(|v| v.to_string())))
            .collect();
        shutdown.cancel();
        for (_, agent) in self.agents {
            agent.stopped().await?;
        }
        self.service.stopped().await?;
        Ok(FleetSummary {
            field,
            registry_key: self.registry_key,
            steps: self.steps,
            history,
            audit,
            cells,
            rollback_seconds: self.rollback_seconds,
        })
    }
}
