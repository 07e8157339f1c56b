//! Waiting on the fleet from the outside, as the demo and `vtp bench
//! rollout` do: the state awaited is another service's (the registry's, a
//! cell agent's), seen by asking it, so these poll with a deadline.

use anyhow::{Result, bail};
use std::time::{Duration, Instant};
use vtp_edge::deploy::installed::ModelSlot;
use vtp_proto::registry::{ModelVersion, RolloutId, RolloutState};
use vtp_registry::client::RegistryClient;

/// How long the CLI's fleet drivers (the demo, `vtp improve`, `vtp bench
/// retrain`) let a rollout take to reach a cell, or to finish, before
/// giving up.
pub const ROLLOUT_LIMIT: Duration = Duration::from_secs(120);

/// How often the registry is asked how things stand.
const REGISTRY_POLL: Duration = Duration::from_millis(5);
/// How often a cell's slot is looked at (in-process: cheap, and a
/// rollback is timed by it).
const SLOT_POLL: Duration = Duration::from_millis(1);

/// Waits until the registry answers `client` (through a router, its
/// queryable reaches a client a moment after it was declared).
pub async fn registry_answers(client: &RegistryClient, limit: Duration) -> Result<()> {
    let deadline = Instant::now() + limit;
    loop {
        match client.models().await {
            Ok(_) => return Ok(()),
            // Not routed yet: ask again until the deadline.
            Err(vtp_registry::client::ClientError::NoAnswer(_)) if Instant::now() < deadline => {}
            Err(error) => bail!("the registry did not answer within {limit:?}: {error}"),
        }
        tokio::time::sleep(REGISTRY_POLL).await;
    }
}

/// Waits until `count` cells are online at the registry.
pub async fn cells_online(client: &RegistryClient, count: usize, limit: Duration) -> Result<()> {
    let deadline = Instant::now() + limit;
    loop {
        let online = client.cells().await?.iter().filter(|c| c.online).count();
        if online == count {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("only {online} of {count} cells came online at the registry within {limit:?}");
        }
        tokio::time::sleep(REGISTRY_POLL).await;
    }
}

/// Waits until `rollout` no longer holds its cells; its final state.
pub async fn rollout_finished(
    client: &RegistryClient,
    rollout: RolloutId,
    limit: Duration,
) -> Result<RolloutState> {
    let deadline = Instant::now() + limit;
    loop {
        let status = client.rollout(rollout).await?;
        if !status.state.holds_cells() {
            return Ok(status.state);
        }
        if Instant::now() > deadline {
            bail!(
                "rollout {rollout} still {} after {limit:?}",
                status.state.as_str()
            );
        }
        tokio::time::sleep(REGISTRY_POLL).await;
    }
}

/// Waits until `slot` holds `version` (a cell's agent switched to it).
pub async fn slot_runs(slot: &ModelSlot, version: &ModelVersion, limit: Duration) -> Result<()> {
    let deadline = Instant::now() + limit;
    loop {
        let current = slot.current().map(|model| model.version.clone());
        if current.as_ref() == Some(version) {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("the cell runs {current:?}, not {version}, after {limit:?}");
        }
        tokio::time::sleep(SLOT_POLL).await;
    }
}
