//! A cell's report, however it came (acknowledged request or published):
//! recorded by the rollout state machine, then the orders it made due sent.

use super::{ServiceStats, publish_orders};
use crate::ReportEffect;
use crate::store::{Registry, RegistryError};
use std::sync::atomic::Ordering;
use vtp_proto::keys::Keys;
use vtp_proto::registry::DeploymentReport;
use zenoh::Session;

/// Records `report` and sends what it made due; the effect, for the answer.
pub(super) async fn report_received(
    registry: &Registry,
    session: &Session,
    keys: &Keys,
    stats: &ServiceStats,
    report: &DeploymentReport,
) -> Result<ReportEffect, RegistryError> {
    let effect = registry.record_report(report).await?;
    stats.reports_recorded.fetch_add(1, Ordering::Relaxed);
    tracing::info!(cell = %report.cell, rollout = report.rollout.0, outcome = ?report.outcome, effect = ?effect, "report");
    if let ReportEffect::Applied(_) = effect {
        let orders = registry.next_orders(report.rollout).await?;
        publish_orders(session, keys, stats, &orders).await;
    }
    Ok(effect)
}
