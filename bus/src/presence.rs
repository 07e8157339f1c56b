//! Who is present now: the cells whose liveliness tokens the session sees.
//! The registry resyncs its cells from it, the trainer tells an episode
//! still arriving from one whose cell is gone, the fleet page shows it.

use std::collections::BTreeSet;
use std::time::Duration;
use vtp_proto::ids::CellId;
use vtp_proto::keys::Keys;
use zenoh::Session;

/// How long a presence query waits for tokens to be reported: they are
/// known to the routers, so the answer is quick; the bound is for a session
/// that has lost its link.
pub const PRESENCE_TIMEOUT: Duration = Duration::from_secs(10);

/// The cells of `keys`' namespace whose tokens are present.
pub async fn cells_present(session: &Session, keys: &Keys) -> Result<BTreeSet<CellId>, String> {
    let replies = session
        .liveliness()
        .get(keys.all_cells_alive())
        .timeout(PRESENCE_TIMEOUT)
        .await
        .map_err(|error| error.to_string())?;
    let mut present = BTreeSet::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result()
            && let Some(cell) = keys.cell_of(sample.key_expr().as_str())
        {
            present.insert(cell);
        }
    }
    Ok(present)
}
