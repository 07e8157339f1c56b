//! The request loop of a service's queryable (the trainer's jobs, the
//! registry's requests), the part both services share: wait for the next
//! query unless the service stops, admit its payload through the service's
//! gate (decode, signature, replay window), count and word a refusal the
//! same way, and reply without letting a failed reply stop the loop.

use crate::DecodeErrors;
use tokio_util::sync::CancellationToken;
use vtp_auth::{Admitted, Gate, Refusal};
use vtp_proto::wire::WireMessage;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{Query, Queryable};

/// A service's queryable, its queries waiting in Zenoh's channel (bounded
/// by Zenoh's default FIFO capacity; a full channel makes the sender's
/// query wait).
pub type Requests = Queryable<FifoChannelHandler<Query>>;

/// One query and what the gate made of its payload.
pub struct Request<M> {
    /// The query, to reply to.
    pub query: Query,
    /// The admitted request and its signer, or why it is refused (a query
    /// without a payload is a request that does not decode).
    pub admitted: Result<Admitted<M>, Refusal>,
}

/// The next request on `queryable`; `None` once `shutdown` is cancelled or
/// the queryable is closed.
pub async fn next_request<M: WireMessage>(
    queryable: &Requests,
    gate: &mut Gate,
    shutdown: &CancellationToken,
) -> Option<Request<M>> {
    let query = tokio::select! {
        _ = shutdown.cancelled() => return None,
        query = queryable.recv_async() => query.ok()?,
    };
    let admitted = match query.payload() {
        Some(payload) => gate.admit::<M>(&payload.to_bytes()),
        None => gate.admit::<M>(&[]),
    };
    Some(Request { query, admitted })
}

/// Counts `refusal` of a `what` on `key` in `errors` (as a decode error if
/// it did not decode) and gives the words its reply carries.
pub fn refusal_reply(
    errors: &DecodeErrors,
    what: &'static str,
    key: &str,
    refusal: &Refusal,
) -> String {
    match refusal {
        Refusal::Malformed(error) => errors.record(what, key, error),
        refusal => errors.record_refusal(what, key, refusal),
    }
    refusal.to_string()
}

/// Replies `response` to `query` (on the query's own key, with its
/// congestion control); a reply that cannot be sent is logged, the loop
/// goes on.
pub async fn reply<R: WireMessage>(query: &Query, response: &R, what: &'static str) {
    if let Err(error) = query
        .reply(query.key_expr().clone(), crate::payload(response))
        .await
    {
        tracing::warn!(%error, "replying to a {what}");
    }
}
