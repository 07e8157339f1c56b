//! A key withdrawn with `vtp pki revoke` while the fleet runs: the registry
//! picks the new list up from its identity directory, without a restart,
//! and refuses the key's requests from then on; everyone else goes on.

use std::sync::atomic::Ordering;
use tokio_util::sync::CancellationToken;
use vtp_auth::Authority;
use vtp_auth::revocation::REVOCATIONS_FILE;
use vtp_proto::ImageSize;
use vtp_proto::auth::Role;
use vtp_proto::ids::{CellId, ModelName, TaskId};
use vtp_registry::client::{ClientError, RegistryClient};
use vtp_registry::service::{RegistryConfig, RegistryService};
use vtp_tests::{TestFleet, test_lineage, until_some};
use vtp_trainer::synthetic_model::probed_model;

const IMAGE: ImageSize = ImageSize {
    width: 32,
    height: 24,
};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_revoked_while_the_registry_runs_is_refused_from_then_on() {
    let fleet = TestFleet::start(
        "t-revoke",
        &[
            ("registry", Role::Registry),
            ("ana", Role::Operator),
            ("carl", Role::Operator),
        ],
    )
    .await;
    let keys = fleet.keys();
    let data = tempfile::tempdir().unwrap();
    let stop = CancellationToken::new();
    let service = RegistryService::start(
        &RegistryConfig {
            data: data.path().to_owned(),
            keys: keys.clone(),
            authority: fleet.authority(),
            identity: Some(fleet.identity("registry")),
        },
        fleet.open_as("registry").await,
        stop.clone(),
    )
    .await
    .unwrap();
    let ana = RegistryClient::new(fleet.open_as("ana").await, keys.clone())
        .with_identity(Some(fleet.identity("ana")));
    let carl = RegistryClient::new(fleet.open_as("carl").await, keys.clone())
        .with_identity(Some(fleet.identity("carl")));
    let name: ModelName = "push".parse().unwrap();
    let task: TaskId = "push".parse().unwrap();
    let cell: CellId = "cell-1".parse().unwrap();
    let lineage = test_lineage(&cell);
    let model = |seed| probed_model(IMAGE, 2, seed).unwrap().encode();

    let first = ana
        .register(&name, &task, &model(1), &lineage, "ana", |_, _| {})
        .await
        .unwrap();
    assert_eq!(first.created_by, "ana");

    // The authority withdraws ana's key; the operator copies the list into
    // the registry's identity directory, as `vtp pki revoke` says to.
    let pki = fleet.fleet.pki_dir();
    Authority::open(&pki)
        .unwrap()
        .revoke(&"ana".parse().unwrap())
        .unwrap();
    std::fs::copy(
        pki.join(REVOCATIONS_FILE),
        fleet.fleet.identity_dir("registry").join(REVOCATIONS_FILE),
    )
    .unwrap();
    let refused_before = service.stats().requests_refused.load(Ordering::Relaxed);

    // The registry re-reads the list within its poll interval: until then
    // ana's uploads still land (each a new version), after it none does.
    let mut seed = 2;
    let reason = until_some("the registry to refuse the revoked key", || {
        seed += 1;
        let (ana, name, task, lineage, bytes) = (&ana, &name, &task, &lineage, model(seed));
        async move {
            match ana
                .register(name, task, &bytes, lineage, "ana", |_, _| {})
                .await
            {
                Err(ClientError::Refused(reason)) => Some(reason),
                Ok(_) => None,
                Err(other) => panic!("expected a refusal or a version, got {other}"),
            }
        }
    })
    .await;
    assert!(reason.contains("ana's key was revoked"), "{reason}");
    assert!(service.stats().requests_refused.load(Ordering::Relaxed) > refused_before);
    let versions_then = service.registry().versions(&name).await.unwrap().len();
    let again = ana
        .register(&name, &task, &model(100), &lineage, "ana", |_, _| {})
        .await;
    assert!(matches!(again, Err(ClientError::Refused(_))), "{again:?}");

    // Another operator is not affected.
    let by_carl = carl
        .register(&name, &task, &model(101), &lineage, "carl", |_, _| {})
        .await
        .unwrap();
    assert_eq!(by_carl.created_by, "carl");
    assert_eq!(
        service.registry().versions(&name).await.unwrap().len(),
        versions_then + 1
    );

    stop.cancel();
    service.stopped().await.unwrap();
}
