use super::*;
use crate::identity::Identity;
use crate::verify::{AuthError, Verifier};
use crate::{Authority, PkiError, now_unix_ms};
use vtp_proto::auth::Role;
use vtp_proto::jobs::{JobId, JobRequest};
use vtp_proto::keys::Namespace;

fn issue(authority: &Authority, out: &Path, name: &str, replace: bool) -> Identity {
    authority
        .issue(
            &name.parse().unwrap(),
            Role::Operator,
            &[],
            30,
            replace,
            out,
        )
        .unwrap();
    Identity::load(out).unwrap()
}

fn request(identity: &Identity) -> Vec<u8> {
    identity
        .sign(&JobRequest::Status(JobId(1)), &Namespace::default())
        .unwrap()
}

fn verifier(authority: &Authority, revocations: &Revocations) -> Verifier {
    Verifier::new(&authority.public_key(), &Namespace::default())
        .unwrap()
        .with_revocations(revocations.clone())
}

#[test]
fn a_revoked_key_is_refused_and_the_others_are_not() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let authority = Authority::init(&pki).unwrap();
    let alice = issue(&authority, &dir.path().join("alice"), "alice", false);
    let bob = issue(&authority, &dir.path().join("bob"), "bob", false);
    let revocations = Revocations::default();
    let mut verifier = verifier(&authority, &revocations);
    verifier.check(&request(&alice), now_unix_ms()).unwrap();

    let revoked = authority.revoke(&"alice".parse().unwrap()).unwrap();
    assert_eq!(revoked.public_key, alice.public_key());
    // Until the service holds the list, nothing changes: it is the list
    // that withdraws the key, not the roster.
    verifier.check(&request(&alice), now_unix_ms()).unwrap();
    let mut file = RevocationFile::new(pki.join(REVOCATIONS_FILE), authority.public_key());
    assert_eq!(file.poll(&revocations).unwrap(), Some(1));
    let error = verifier.check(&request(&alice), now_unix_ms()).unwrap_err();
    assert!(matches!(&error, AuthError::Revoked { name, .. } if name == "alice"));
    assert_eq!(error.kind(), "revoked");
    assert!(error.to_string().contains("revoked"), "{error}");
    verifier.check(&request(&bob), now_unix_ms()).unwrap();

    // Off the roster, so the router's access control leaves alice out.
    let roster = authority.roster().unwrap();
    assert_eq!(roster.len(), 1);
    let acl = crate::acl::access_control(&Namespace::default(), &roster).to_string();
    assert!(!acl.contains("\"alice\""), "{acl}");
    assert!(acl.contains("\"bob\""), "{acl}");

    // The same file again changes nothing; a second revocation is list 2.
    assert_eq!(file.poll(&revocations).unwrap(), None);
    authority.revoke(&"bob".parse().unwrap()).unwrap();
    assert_eq!(file.poll(&revocations).unwrap(), Some(2));
    assert!(verifier.check(&request(&bob), now_unix_ms()).is_err());
    assert_eq!(revocations.len(), 2);

    let unknown = authority.revoke(&"carol".parse().unwrap()).unwrap_err();
    assert!(matches!(unknown, PkiError::NotIssued { .. }), "{unknown}");
}

#[test]
fn reissuing_a_name_revokes_its_old_key() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let authority = Authority::init(&pki).unwrap();
    let old = issue(&authority, &dir.path().join("old"), "alice", false);
    let new = issue(&authority, &dir.path().join("new"), "alice", true);
    let revocations = Revocations::default();
    // The new bundle carries the list that withdrew the old key, so a
    // service started with it refuses the old key from its first request.
    let mut file = RevocationFile::new(new.dir().join(REVOCATIONS_FILE), authority.public_key());
    assert_eq!(file.poll(&revocations).unwrap(), Some(1));
    let mut verifier = verifier(&authority, &revocations);
    assert!(matches!(
        verifier.check(&request(&old), now_unix_ms()),
        Err(AuthError::Revoked { .. })
    ));
    verifier.check(&request(&new), now_unix_ms()).unwrap();
    let roster = authority.roster().unwrap();
    assert_eq!(roster.len(), 1);

    // The router's access control names the new certificate only: the old
    // one (same name, other key) is another subject, which no rule allows.
    let name = "alice".parse().unwrap();
    let new_subject = crate::authority::certificate_name(&name, &new.public_key());
    let old_subject = crate::authority::certificate_name(&name, &old.public_key());
    assert_eq!(roster[0].common_name(), new_subject);
    let acl = crate::acl::access_control(&Namespace::default(), &roster).to_string();
    assert!(acl.contains(&new_subject), "{acl}");
    assert!(!acl.contains(&old_subject), "{acl}");
}

#[test]
fn a_forged_or_older_list_is_refused_and_the_held_one_stays() {
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    let authority = Authority::init(&pki).unwrap();
    let other = Authority::init(&dir.path().join("other")).unwrap();
    issue(&authority, &dir.path().join("alice"), "alice", false);
    issue(&authority, &dir.path().join("bob"), "bob", false);
    let list_path = pki.join(REVOCATIONS_FILE);
    authority.revoke(&"alice".parse().unwrap()).unwrap();
    let first = std::fs::read(&list_path).unwrap();
    authority.revoke(&"bob".parse().unwrap()).unwrap();
    let second = std::fs::read(&list_path).unwrap();

    let watched = dir.path().join("service").join(REVOCATIONS_FILE);
    std::fs::create_dir_all(watched.parent().unwrap()).unwrap();
    let revocations = Revocations::default();
    let mut file = RevocationFile::new(watched.clone(), authority.public_key());
    // No file yet: nothing withdrawn, and no error.
    assert_eq!(file.poll(&revocations).unwrap(), None);
    std::fs::write(&watched, &second).unwrap();
    assert_eq!(file.poll(&revocations).unwrap(), Some(2));

    // An old copy put back would give alice's key back: refused.
    std::fs::write(&watched, &first).unwrap();
    let error = file.poll(&revocations).unwrap_err();
    assert_eq!(error, RevocationError::Older { found: 1, held: 2 });
    assert_eq!(revocations.sequence(), 2);

    // A list signed by another authority (an empty one, which would
    // withdraw nothing): refused.
    let forged = other.sign_list(&RevocationList {
        sequence: 9,
        issued_unix_ms: now_unix_ms(),
        revoked: Vec::new(),
    });
    std::fs::write(&watched, vtp_proto::wire::encode(&forged)).unwrap();
    assert_eq!(
        file.poll(&revocations).unwrap_err(),
        RevocationError::UnknownAuthority
    );
    // Garbage: refused, and reported once, not on every poll.
    std::fs::write(&watched, b"not a list").unwrap();
    assert!(matches!(
        file.poll(&revocations),
        Err(RevocationError::Malformed(_))
    ));
    assert_eq!(file.poll(&revocations).unwrap(), None);
    // Deleted: the keys stay withdrawn.
    std::fs::remove_file(&watched).unwrap();
    assert_eq!(file.poll(&revocations).unwrap(), None);
    assert_eq!(revocations.len(), 2);
    assert_eq!(revocations.sequence(), 2);
}
