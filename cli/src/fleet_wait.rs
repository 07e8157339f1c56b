//! Waiting on the fleet from the outside, as the demo and `vtp bench
//! rollout` do: the state awaited is another service's (the registry's, a
//! cell agent's), seen by asking it, so these poll with a deadline.

use anyhow::{Result, bail};
use std::time::Duration;
use vtp_bus::wait::{Waited, until, until_ok};
use vtp_edge::deploy::installed::ModelSlot;
use vtp_proto::registry::{ModelVersion, RolloutId, RolloutState};
use vtp_registry::client::{ClientError, RegistryClient};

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
    let answered = until_ok(limit, REGISTRY_POLL, async || match client.models().await {
        Ok(_) => Ok(Some(())),
        // Not routed yet: ask again until the limit.
        Err(ClientError::NoAnswer(_)) => Ok(None),
        Err(error) => Err(error),
    })
    .await;
    match answered {
        Ok(()) => Ok(()),
        Err(Waited::Failed(error)) => bail!("asking the registry failed: {error}"),
        Err(Waited::TimedOut(_)) => bail!(
            "the registry did not answer within {} s: is `vtp registry` running and reachable?",
            limit.as_secs()
        ),
    }
}

/// Waits until `count` cells are online at the registry.
pub async fn cells_online(client: &RegistryClient, count: usize, limit: Duration) -> Result<()> {
    let mut online = 0;
    let came = until_ok(limit, REGISTRY_POLL, async || {
        online = client.cells().await?.iter().filter(|c| c.online).count();
        Ok::<_, ClientError>((online == count).then_some(()))
    })
    .await;
    match came {
        Ok(()) => Ok(()),
        Err(Waited::Failed(error)) => Err(error.into()),
        Err(Waited::TimedOut(_)) => bail!(
            "only {online} of {count} cells came online at the registry within {} s",
            limit.as_secs()
        ),
    }
}

/// Waits until `rollout` no longer holds its cells; its final state.
pub async fn rollout_finished(
    client: &RegistryClient,
    rollout: RolloutId,
    limit: Duration,
) -> Result<RolloutState> {
    let mut state = None;
    let finished = until_ok(limit, REGISTRY_POLL, async || {
        let status = client.rollout(rollout).await?;
        state = Some(status.state);
        Ok::<_, ClientError>((!status.state.holds_cells()).then_some(status.state))
    })
    .await;
    match finished {
        Ok(state) => Ok(state),
        Err(Waited::Failed(error)) => Err(error.into()),
        Err(Waited::TimedOut(_)) => bail!(
            "rollout {rollout} still {} after {} s",
            state.map_or("unknown", |state| state.as_str()),
            limit.as_secs()
        ),
    }
}

/// Waits until `slot` holds `version` (a cell's agent switched to it).
pub async fn slot_runs(slot: &ModelSlot, version: &ModelVersion, limit: Duration) -> Result<()> {
    let mut current = None;
    let switched = until(limit, SLOT_POLL, async || {
        current = slot.current().map(|model| model.version.clone());
        current.as_ref() == Some(version)
    })
    .await;
    if switched.is_err() {
        bail!(
            "the cell runs {}, not {version}, after {} s",
            current.map_or("no model".to_owned(), |running| running.to_string()),
            limit.as_secs()
        );
    }
    Ok(())
}
