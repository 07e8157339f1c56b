//! The router as a service while the authority's roster changes under it:
//! a revoked cell's certificate is shut out and a newly issued one let in,
//! without anyone restarting anything, on real sessions and certificates.

use std::time::Duration;
use tokio_util::sync::CancellationToken;
use vtp_auth::Authority;
use vtp_bus::router::{RouterService, RouterState};
use vtp_bus::secure::SecureFleet;
use vtp_proto::auth::Role;
use vtp_proto::keys::Namespace;
use zenoh::handlers::FifoChannelHandler;
use zenoh::sample::Sample;

const WAIT: Duration = Duration::from_secs(30);

/// Puts on `key` from `session` until `records` hears one from that key
/// (declarations and a relinked client take a moment to reach the router).
async fn delivered(
    session: &zenoh::Session,
    key: &str,
    text: &str,
    records: &FifoChannelHandler<Sample>,
) {
    tokio::time::timeout(WAIT, async {
        loop {
            session.put(key, text).await.unwrap();
            while let Ok(Ok(sample)) =
                tokio::time::timeout(Duration::from_millis(200), records.recv_async()).await
            {
                if sample.key_expr().as_str() == key {
                    return;
                }
            }
        }
    })
    .await
    .unwrap_or_else(|_| panic!("{text} did not reach the trainer"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_roster_change_reaches_the_running_router() {
    let dir = tempfile::tempdir().unwrap();
    let fleet = SecureFleet::create(
        dir.path(),
        Namespace::default(),
        &[
            ("trainer", Role::Trainer),
            ("cell-1", Role::Cell),
            ("cell-2", Role::Cell),
        ],
    )
    .unwrap();
    let keys = fleet.keys();
    let shutdown = CancellationToken::new();
    let router = RouterService::start(fleet.router_service_config().unwrap(), shutdown.clone())
        .await
        .unwrap();
    let mut state = router.state();
    assert_eq!(
        *state.borrow(),
        RouterState {
            reloads: 0,
            members: 4
        }
    );
    let trainer = fleet.open_linked("trainer", WAIT).await.unwrap();
    let cell_1 = fleet.open_linked("cell-1", WAIT).await.unwrap();
    let cell_2 = fleet.open_linked("cell-2", WAIT).await.unwrap();
    let records = trainer
        .declare_subscriber(keys.all_records())
        .await
        .unwrap();
    let cell_1_key = keys.records(&"cell-1".parse().unwrap());
    let cell_2_key = keys.records(&"cell-2".parse().unwrap());
    let cell_3_key = keys.records(&"cell-3".parse().unwrap());
    delivered(&cell_1, &cell_1_key, "cell-1 before", &records).await;
    delivered(&cell_2, &cell_2_key, "cell-2 before", &records).await;

    // While everything runs: cell-2's key is withdrawn and cell-3 enrolled.
    let authority = Authority::open(&fleet.pki_dir()).unwrap();
    authority.revoke(&"cell-2".parse().unwrap()).unwrap();
    authority
        .issue(
            &"cell-3".parse().unwrap(),
            Role::Cell,
            &[],
            30,
            false,
            &fleet.identity_dir("cell-3"),
        )
        .unwrap();
    tokio::time::timeout(WAIT, state.wait_for(|now| now.reloads >= 1))
        .await
        .expect("the router reloads within its poll interval")
        .unwrap();
    // One reload or two (the two writes may straddle a poll); the rules in
    // force are the last roster's: the router, trainer, cell-1 and cell-3.
    tokio::time::timeout(WAIT, state.wait_for(|now| now.members == 4))
        .await
        .unwrap()
        .unwrap();

    // The trainer and cell-1 link again by themselves, their declarations
    // with them; cell-3 links for the first time, with no router restart.
    delivered(&cell_1, &cell_1_key, "cell-1 after", &records).await;
    let cell_3 = fleet.open_linked("cell-3", WAIT).await.unwrap();
    delivered(&cell_3, &cell_3_key, "cell-3 after", &records).await;

    // cell-2's certificate still passes TLS but matches no rule: what it
    // publishes goes nowhere. Its puts come before cell-1's last one, and
    // the trainer hears that one; then a second more for stragglers.
    for _ in 0..20 {
        cell_2.put(&cell_2_key, "cell-2 revoked").await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    delivered(&cell_1, &cell_1_key, "cell-1 last", &records).await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    while let Some(sample) = records.try_recv().unwrap() {
        assert_ne!(
            sample.key_expr().as_str(),
            cell_2_key,
            "a revoked cell's record reached the trainer"
        );
    }

    shutdown.cancel();
    tokio::time::timeout(WAIT, router.stopped())
        .await
        .expect("the router stops on shutdown");
}
