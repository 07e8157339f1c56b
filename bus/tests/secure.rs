//! The fleet's Zenoh links over mutual TLS with the router's access
//! control, on real sessions with real certificates: who may send and hear
//! what, and that nothing without a certificate gets in.

use std::time::Duration;
use vtp_bus::secure::SecureFleet;
use vtp_bus::{BusConfig, open};
use vtp_proto::auth::Role;
use vtp_proto::keys::Namespace;
use zenoh::sample::Sample;

const WAIT: Duration = Duration::from_secs(20);

fn fleet(dir: &std::path::Path) -> SecureFleet {
    SecureFleet::create(
        dir,
        Namespace::default(),
        &[
            ("trainer", Role::Trainer),
            ("cell-1", Role::Cell),
            ("cell-2", Role::Cell),
            ("alice", Role::Operator),
            ("bob", Role::FleetManager),
        ],
    )
    .unwrap()
}

async fn next(receiver: &zenoh::handlers::FifoChannelHandler<Sample>) -> Sample {
    tokio::time::timeout(WAIT, receiver.recv_async())
        .await
        .expect("a sample in time")
        .unwrap()
}

/// Puts `payload` from `session` again every 200 ms until `receiver`
/// hears something (a subscription reaches the publisher's router on its
/// own time), for at most [`WAIT`].
async fn put_until_heard(
    session: &zenoh::Session,
    key: &str,
    payload: &str,
    receiver: &zenoh::handlers::FifoChannelHandler<Sample>,
) -> Result<Sample, tokio::time::error::Elapsed> {
    tokio::time::timeout(WAIT, async {
        loop {
            session.put(key, payload).await.unwrap();
            if let Ok(Ok(sample)) =
                tokio::time::timeout(Duration::from_millis(200), receiver.recv_async()).await
            {
                break sample;
            }
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_holder_sends_and_hears_only_what_its_role_allows() {
    let dir = tempfile::tempdir().unwrap();
    let fleet = fleet(dir.path());
    let keys = fleet.keys();
    let _router = open(&fleet.router().unwrap()).await.unwrap();
    let trainer = fleet.open_linked("trainer", WAIT).await.unwrap();
    let cell_1 = fleet.open_linked("cell-1", WAIT).await.unwrap();
    let cell_2 = fleet.open_linked("cell-2", WAIT).await.unwrap();
    let alice = fleet.open_linked("alice", WAIT).await.unwrap();
    let bob = fleet.open_linked("bob", WAIT).await.unwrap();
    let records = trainer
        .declare_subscriber(keys.all_records())
        .await
        .unwrap();
    // Alice asks for everything; the router lets her declare only what
    // her rules include, so `**` brings her nothing.
    let everything = alice.declare_subscriber("**").await.unwrap();
    let progress = bob
        .declare_subscriber(keys.all_job_progress())
        .await
        .unwrap();

    let cell_1_key = keys.records(&"cell-1".parse().unwrap());
    let cell_2_key = keys.records(&"cell-2".parse().unwrap());
    // Declarations travel to the publishers' router before the first
    // put is routed: retry the first legitimate put until it arrives.
    let first = put_until_heard(&cell_1, &cell_1_key, "from cell-1", &records)
        .await
        .expect("cell-1's record reaches the trainer");
    assert_eq!(first.key_expr().as_str(), cell_1_key);

    // cell-2 publishing as cell-1 is dropped at the router; its own record,
    // sent after on the same link, arrives: so the forgery would have too.
    cell_2.put(&cell_1_key, "forged by cell-2").await.unwrap();
    cell_2.put(&cell_2_key, "from cell-2").await.unwrap();
    loop {
        let sample = next(&records).await;
        let text = sample.payload().try_to_string().unwrap().into_owned();
        assert_ne!(text, "forged by cell-2");
        if sample.key_expr().as_str() == cell_2_key {
            break;
        }
    }

    // An operator cannot publish job progress (only the trainer does);
    // the trainer's progress, sent after, is what Bob hears first. (Alice
    // would hear her own put: a session delivers to itself.)
    let progress_key = keys.job_progress(1);
    alice.put(&progress_key, "forged progress").await.unwrap();
    cell_1
        .put(&cell_1_key, "seen by the trainer only")
        .await
        .unwrap();
    let _ = next(&records).await;
    // Bob's subscription, too, travels to the trainer's router on its own
    // time (on a loaded machine it once had not arrived here): retry the
    // trainer's put until Bob hears one.
    let heard = put_until_heard(&trainer, &progress_key, "real progress", &progress)
        .await
        .expect("the trainer's progress reaches Bob");
    assert_eq!(heard.payload().try_to_string().unwrap(), "real progress");
    // Alice's `**` hears her own put (local delivery) and nothing else.
    while let Some(sample) = everything.try_recv().unwrap() {
        let text = sample.payload().try_to_string().unwrap().into_owned();
        assert_eq!(
            text,
            "forged progress",
            "a `**` subscriber heard {}",
            sample.key_expr()
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nothing_without_the_fleets_certificate_links() {
    let dir = tempfile::tempdir().unwrap();
    let fleet = fleet(dir.path());
    let _router = open(&fleet.router().unwrap()).await.unwrap();
    let _member = fleet.open_linked("cell-1", WAIT).await.unwrap();

    // Plain TCP to the TLS port, and TLS with another fleet's certificate:
    // neither gets a router. (An absence has no event to await: the
    // member above linked within this time, these must not.)
    let plain_port = fleet.endpoint().rsplit(':').next().unwrap().to_owned();
    // Opening may fail outright (nothing answers) or leave a session that
    // never links: both keep the outsider out.
    let outsider = open(&BusConfig::client(format!("tcp/127.0.0.1:{plain_port}"))).await;
    let other_dir = tempfile::tempdir().unwrap();
    let other = SecureFleet::create(
        other_dir.path(),
        Namespace::default(),
        &[("cell-1", Role::Cell)],
    )
    .unwrap();
    let impostor_config = vtp_bus::secure::client_config(
        &other.identity("cell-1").unwrap(),
        fleet.endpoint().to_owned(),
    );
    let impostor = open(&impostor_config).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    for session in [outsider, impostor].into_iter().flatten() {
        assert!(session.info().routers_zid().await.next().is_none());
    }
}

#[test]
fn plain_links_beyond_loopback_are_refused_saying_how_to_enrol() {
    let config = BusConfig::router("tcp/0.0.0.0:7447");
    let error = config.check().unwrap_err().to_string();
    assert!(error.contains("vtp pki issue"), "{error}");
    assert!(error.contains("--identity"), "{error}");
    BusConfig::router("tcp/127.0.0.1:7447").check().unwrap();
    BusConfig::client("tcp/localhost:7447").check().unwrap();
    BusConfig::client("tcp/[::1]:7447").check().unwrap();
    assert!(BusConfig::client("tcp/10.0.0.5:7447").check().is_err());
}
