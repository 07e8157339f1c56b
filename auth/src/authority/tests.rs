use super::*;
use crate::identity::Identity;
use crate::policy::{Action, authorize};
use crate::verify::{AuthError, REPLAY_WINDOW_MS, Verifier};
use std::os::unix::fs::PermissionsExt;
use vtp_proto::jobs::{JobId, JobRequest};
use vtp_proto::keys::Namespace;

fn issue(authority: &Authority, dir: &Path, name: &str, role: Role) -> Identity {
    let out = dir.join(name);
    authority
        .issue(&name.parse().unwrap(), role, &[], 30, false, &out)
        .unwrap();
    Identity::load(&out).unwrap()
}

#[test]
fn an_issued_bundle_loads_signs_and_verifies() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    let alice = issue(&authority, dir.path(), "alice", Role::Operator);
    assert_eq!(alice.name(), "alice");
    assert_eq!(alice.role(), Role::Operator);
    assert_eq!(alice.authority_key(), authority.public_key());

    let namespace = Namespace::default();
    let mut verifier = Verifier::new(&authority.public_key(), &namespace).unwrap();
    let signed = alice
        .sign(&JobRequest::Status(JobId(7)), &namespace)
        .unwrap();
    let verified = verifier.check(&signed, now_unix_ms()).unwrap();
    assert_eq!(verified.credential.name.as_str(), "alice");
    assert_eq!(
        verified.decode::<JobRequest>().unwrap(),
        JobRequest::Status(JobId(7))
    );

    // The same bytes again are a replay.
    assert_eq!(
        verifier.check(&signed, now_unix_ms()).unwrap_err(),
        AuthError::Replayed
    );

    let roster = authority.roster().unwrap();
    assert_eq!(roster.len(), 1);
    assert_eq!(roster[0].name.as_str(), "alice");
    assert_eq!(roster[0].public_key, hex(&alice.public_key()));
}

#[test]
fn secrets_are_written_for_the_owner_only() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let authority = Authority::init(&pki).unwrap();
    issue(&authority, dir.path(), "cell-1", Role::Cell);
    for secret in [
        pki.join(AUTHORITY_SECRET_FILE),
        dir.path().join("cell-1/key.pem"),
    ] {
        let mode = std::fs::metadata(&secret).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{}", secret.display());
    }
    let mode = std::fs::metadata(dir.path().join("cell-1/cert.pem"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o644);
}

#[test]
fn a_second_authority_and_a_second_issue_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let authority = Authority::init(&pki).unwrap();
    assert!(matches!(Authority::init(&pki), Err(PkiError::Exists(_))));
    issue(&authority, dir.path(), "bob", Role::FleetManager);
    let again = authority.issue(
        &"bob".parse().unwrap(),
        Role::Operator,
        &[],
        30,
        false,
        &dir.path().join("bob-2"),
    );
    let error = again.unwrap_err().to_string();
    assert!(error.contains("--replace"), "{error}");
    // With --replace: a new key, one roster entry.
    authority
        .issue(
            &"bob".parse().unwrap(),
            Role::Operator,
            &[],
            30,
            true,
            &dir.path().join("bob-2"),
        )
        .unwrap();
    let roster = authority.roster().unwrap();
    assert_eq!(roster.len(), 1);
    assert_eq!(roster[0].role, Role::Operator);
    // Reopened from disk, it signs the same way.
    let reopened = Authority::open(&pki).unwrap();
    assert_eq!(reopened.public_key(), authority.public_key());
}

#[test]
fn what_another_fleet_signed_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ours = Authority::init(&dir.path().join("ours")).unwrap();
    let theirs = Authority::init(&dir.path().join("theirs")).unwrap();
    let mallory = issue(&theirs, dir.path(), "alice", Role::Operator);
    let namespace = Namespace::default();
    let mut verifier = Verifier::new(&ours.public_key(), &namespace).unwrap();
    let signed = mallory
        .sign(&JobRequest::Status(JobId(1)), &namespace)
        .unwrap();
    assert_eq!(
        verifier.check(&signed, now_unix_ms()).unwrap_err(),
        AuthError::UnknownAuthority
    );
}

#[test]
fn a_flipped_byte_anywhere_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    let alice = issue(&authority, dir.path(), "alice", Role::Operator);
    let namespace = Namespace::default();
    let signed = alice
        .sign(&JobRequest::Status(JobId(3)), &namespace)
        .unwrap();
    for index in 0..signed.len() {
        let mut bent = signed.clone();
        bent[index] ^= 0x01;
        let mut verifier = Verifier::new(&authority.public_key(), &namespace).unwrap();
        assert!(
            verifier.check(&bent, now_unix_ms()).is_err(),
            "byte {index} of {} flipped and accepted",
            signed.len()
        );
    }
}

#[test]
fn old_future_and_foreign_namespace_signatures_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    let alice = issue(&authority, dir.path(), "alice", Role::Operator);
    let namespace = Namespace::default();
    let now = now_unix_ms();
    let mut verifier = Verifier::new(&authority.public_key(), &namespace).unwrap();
    let old = alice
        .sign_at(
            &JobRequest::Status(JobId(1)),
            &namespace,
            now - REPLAY_WINDOW_MS - 1000,
        )
        .unwrap();
    assert!(matches!(
        verifier.check(&old, now),
        Err(AuthError::Stale { .. })
    ));
    let future = alice
        .sign_at(
            &JobRequest::Status(JobId(1)),
            &namespace,
            now + REPLAY_WINDOW_MS + 1000,
        )
        .unwrap();
    assert!(matches!(
        verifier.check(&future, now),
        Err(AuthError::Stale { .. })
    ));
    let test_fleet: Namespace = "test".parse().unwrap();
    let foreign = alice
        .sign(&JobRequest::Status(JobId(1)), &test_fleet)
        .unwrap();
    assert!(matches!(
        verifier.check(&foreign, now),
        Err(AuthError::WrongNamespace { .. })
    ));
    // Within the window, either way, is accepted (clocks differ).
    let skewed = alice
        .sign_at(
            &JobRequest::Status(JobId(1)),
            &namespace,
            now + REPLAY_WINDOW_MS / 2,
        )
        .unwrap();
    verifier.check(&skewed, now).unwrap();
}

#[test]
fn an_expired_credential_is_refused_saying_so() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    let alice = issue(&authority, dir.path(), "alice", Role::Operator);
    let namespace = Namespace::default();
    let mut verifier = Verifier::new(&authority.public_key(), &namespace).unwrap();
    let in_31_days = now_unix_ms() + 31 * DAY_MS;
    let signed = alice
        .sign_at(&JobRequest::Status(JobId(1)), &namespace, in_31_days)
        .unwrap();
    let error = verifier.check(&signed, in_31_days).unwrap_err();
    assert!(matches!(error, AuthError::Expired { .. }), "{error}");
    assert!(error.to_string().contains("vtp pki issue"), "{error}");
}

#[test]
fn a_bundle_with_another_holders_key_does_not_load() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    issue(&authority, dir.path(), "alice", Role::Operator);
    issue(&authority, dir.path(), "bob", Role::Operator);
    std::fs::copy(
        dir.path().join("bob/key.pem"),
        dir.path().join("alice/key.pem"),
    )
    .unwrap();
    let error = Identity::load(&dir.path().join("alice")).unwrap_err();
    assert!(error.to_string().contains("different issues"), "{error}");
    let missing = Identity::load(&dir.path().join("nobody")).unwrap_err();
    assert!(missing.to_string().contains("vtp pki issue"), "{missing}");
}

#[test]
fn roles_do_what_the_table_says() {
    let dir = tempfile::tempdir().unwrap();
    let authority = Authority::init(&dir.path().join("pki")).unwrap();
    let operator = issue(&authority, dir.path(), "alice", Role::Operator);
    let manager = issue(&authority, dir.path(), "bob", Role::FleetManager);
    let cell = issue(&authority, dir.path(), "cell-1", Role::Cell);
    let trainer = issue(&authority, dir.path(), "trainer", Role::Trainer);
    let cell_1: vtp_proto::ids::CellId = "cell-1".parse().unwrap();
    let cell_2: vtp_proto::ids::CellId = "cell-2".parse().unwrap();

    authorize(operator.credential(), Action::SubmitJob).unwrap();
    authorize(operator.credential(), Action::RegisterModel).unwrap();
    authorize(trainer.credential(), Action::RegisterModel).unwrap();
    authorize(manager.credential(), Action::StartRollout).unwrap();
    authorize(cell.credential(), Action::ReportDeployment(&cell_1)).unwrap();

    let refused = authorize(operator.credential(), Action::StartRollout).unwrap_err();
    assert_eq!(
        refused.to_string(),
        "alice (operator) may not start rollouts: that takes the fleet-manager role"
    );
    authorize(manager.credential(), Action::SubmitJob).unwrap_err();
    authorize(cell.credential(), Action::SubmitJob).unwrap_err();
    authorize(trainer.credential(), Action::Rollback).unwrap_err();
    let other = authorize(cell.credential(), Action::ReportDeployment(&cell_2)).unwrap_err();
    assert!(
        other.to_string().contains("cell-2's own credential"),
        "{other}"
    );
}

#[test]
fn a_roster_written_before_certificate_names_still_reads() {
    // Its certificates carry the bare name, so access control must too.
    let legacy = r#"[{"name":"cell-1","role":"Cell","public_key":"00","not_after_unix_ms":1}]"#;
    let roster: Vec<RosterEntry> = serde_json::from_str(legacy).unwrap();
    assert_eq!(roster[0].common_name(), "cell-1");
}
