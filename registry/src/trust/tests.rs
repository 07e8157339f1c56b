use super::*;
use vtp_proto::registry::{ModelVersion, RolloutId};

fn cell(name: &str) -> CellId {
    name.parse().unwrap()
}

fn key(seed: u8) -> RegistryKey {
    RegistryKey::from_secret_bytes(&[seed; 32])
}

const ARTIFACT: &[u8] = b"VTPM\x01\x00 a model's bytes";

fn order(to: &str, issued_unix_ms: u64, nonce: u8) -> DeploymentOrder {
    DeploymentOrder {
        cell: cell(to),
        model: ModelVersion::new("push".parse().unwrap(), 3),
        artifact_hash: ContentHash::of(ARTIFACT),
        artifact_bytes: ARTIFACT.len() as u64,
        rollout: RolloutId(4),
        issued_unix_ms,
        nonce: [nonce; 16],
    }
}

fn guard() -> ReplayGuard {
    ReplayGuard::new(DEFAULT_REPLAY_WINDOW_MS)
}

#[test]
fn a_signed_order_for_this_cell_is_accepted_once() {
    let registry = key(1);
    let signed = registry.sign_order(&order("cell-1", 1000, 1));
    let mut guard = guard();
    let accepted = verify_order(&registry.public_key(), &signed, &cell("cell-1"), &mut guard);
    assert_eq!(accepted.unwrap(), order("cell-1", 1000, 1));
    assert_eq!(guard.newest_issued_unix_ms(), 1000);
    verify_artifact_bytes(&order("cell-1", 1000, 1), ARTIFACT).unwrap();
}

#[test]
fn every_flipped_bit_of_the_order_or_signature_is_refused() {
    let registry = key(1);
    let signed = registry.sign_order(&order("cell-1", 1000, 1));
    for byte in 0..signed.order.len() {
        for bit in 0..8 {
            let mut tampered = signed.clone();
            tampered.order[byte] ^= 1 << bit;
            let refused = verify_order(
                &registry.public_key(),
                &tampered,
                &cell("cell-1"),
                &mut guard(),
            );
            assert_eq!(
                refused,
                Err(OrderRefused::BadSignature),
                "byte {byte} bit {bit}"
            );
        }
    }
    for byte in 0..64 {
        let mut tampered = signed.clone();
        tampered.signature.0[byte] ^= 0x10;
        let refused = verify_order(
            &registry.public_key(),
            &tampered,
            &cell("cell-1"),
            &mut guard(),
        );
        assert_eq!(
            refused,
            Err(OrderRefused::BadSignature),
            "signature byte {byte}"
        );
    }
}

#[test]
fn unsigned_or_otherwise_signed_orders_are_refused() {
    let registry = key(1);
    let order = order("cell-1", 1000, 1);
    let mut guard = guard();
    let unsigned = SignedOrder {
        order: wire::encode(&order),
        signature: Signature([0; 64]),
    };
    let by_another_key = key(2).sign_order(&order);
    for signed in [unsigned, by_another_key] {
        let refused = verify_order(&registry.public_key(), &signed, &cell("cell-1"), &mut guard);
        assert_eq!(refused, Err(OrderRefused::BadSignature));
    }
    // Refusals leave no trace: the genuine order is still accepted.
    assert_eq!(guard.newest_issued_unix_ms(), 0);
    let genuine = registry.sign_order(&order);
    verify_order(
        &registry.public_key(),
        &genuine,
        &cell("cell-1"),
        &mut guard,
    )
    .unwrap();
}

#[test]
fn an_artifact_identity_signature_is_not_an_order_signature() {
    let registry = key(1);
    let identity = registry.sign_artifact(&ArtifactIdentity {
        hash: ContentHash::of(ARTIFACT),
        bytes: ARTIFACT.len() as u64,
    });
    let confused = SignedOrder {
        order: identity.identity.clone(),
        signature: identity.signature,
    };
    let refused = verify_order(
        &registry.public_key(),
        &confused,
        &cell("cell-1"),
        &mut guard(),
    );
    assert!(
        matches!(
            refused,
            Err(OrderRefused::Malformed(WireError::WrongTag { .. }))
        ),
        "{refused:?}"
    );
}

#[test]
fn an_order_for_another_cell_is_refused() {
    let registry = key(1);
    let signed = registry.sign_order(&order("cell-2", 1000, 1));
    let mut guard = guard();
    let refused = verify_order(&registry.public_key(), &signed, &cell("cell-1"), &mut guard);
    assert_eq!(
        refused,
        Err(OrderRefused::OtherCell {
            order_cell: cell("cell-2"),
            my_cell: cell("cell-1")
        })
    );
    assert!(refused.unwrap_err().to_string().contains("for cell cell-2"));
    assert_eq!(guard.newest_issued_unix_ms(), 0);
}

#[test]
fn a_replayed_order_is_refused_also_after_the_guard_was_persisted() {
    let registry = key(1);
    let first = registry.sign_order(&order("cell-1", 1000, 1));
    let second = registry.sign_order(&order("cell-1", 2000, 2));
    let public = registry.public_key();
    let mut guard = guard();
    verify_order(&public, &first, &cell("cell-1"), &mut guard).unwrap();
    let refused = verify_order(&public, &first, &cell("cell-1"), &mut guard).unwrap_err();
    assert_eq!(refused.kind(), "replayed");
    verify_order(&public, &second, &cell("cell-1"), &mut guard).unwrap();

    // The edge restarts with its persisted guard.
    let mut restarted =
        ReplayGuard::from_bytes(DEFAULT_REPLAY_WINDOW_MS, &guard.to_bytes()).unwrap();
    assert_eq!(restarted, guard);
    let refused = verify_order(&public, &second, &cell("cell-1"), &mut restarted).unwrap_err();
    assert_eq!(refused.kind(), "replayed");
    // The older order is refused by its age: its nonce was pruned.
    let refused = verify_order(&public, &first, &cell("cell-1"), &mut restarted).unwrap_err();
    assert_eq!(
        refused,
        OrderRefused::Stale {
            issued_unix_ms: 1000,
            newest_unix_ms: 2000,
            window_ms: 0
        }
    );
    assert_eq!(restarted.to_bytes().len(), guard.to_bytes().len());
}

#[test]
fn a_window_accepts_reordered_orders_but_not_their_replays() {
    let registry = key(1);
    let public = registry.public_key();
    let mut guard = ReplayGuard::new(500);
    let late = registry.sign_order(&order("cell-1", 1600, 2));
    let early = registry.sign_order(&order("cell-1", 1200, 1));
    let too_old = registry.sign_order(&order("cell-1", 1000, 3));
    verify_order(&public, &late, &cell("cell-1"), &mut guard).unwrap();
    verify_order(&public, &early, &cell("cell-1"), &mut guard).unwrap();
    assert_eq!(guard.newest_issued_unix_ms(), 1600);
    let replay = verify_order(&public, &early, &cell("cell-1"), &mut guard).unwrap_err();
    assert_eq!(replay.kind(), "replayed");
    let stale = verify_order(&public, &too_old, &cell("cell-1"), &mut guard).unwrap_err();
    assert_eq!(stale.kind(), "stale");
}

#[test]
fn artifact_bytes_that_do_not_match_the_signed_hash_are_refused() {
    let registry = key(1);
    let order = order("cell-1", 1000, 1);
    let mut tampered = ARTIFACT.to_vec();
    tampered[8] ^= 1;
    assert!(matches!(
        verify_artifact_bytes(&order, &tampered),
        Err(ArtifactRefused::WrongHash { .. })
    ));
    assert_eq!(
        verify_artifact_bytes(&order, &ARTIFACT[1..]),
        Err(ArtifactRefused::WrongSize {
            expected: ARTIFACT.len() as u64,
            found: ARTIFACT.len() as u64 - 1
        })
    );

    let identity = ArtifactIdentity {
        hash: ContentHash::of(ARTIFACT),
        bytes: ARTIFACT.len() as u64,
    };
    let signed = registry.sign_artifact(&identity);
    let public = registry.public_key();
    assert_eq!(
        verify_artifact(&public, &signed, ARTIFACT).unwrap(),
        identity
    );
    assert!(matches!(
        verify_artifact(&public, &signed, &tampered),
        Err(ArtifactRefused::WrongHash { .. })
    ));
    let by_another_key = key(2).sign_artifact(&identity);
    assert_eq!(
        verify_artifact(&public, &by_another_key, ARTIFACT),
        Err(ArtifactRefused::Unsigned(OrderRefused::BadSignature))
    );
}

#[test]
fn keys_round_trip_and_generated_keys_differ() {
    let generated = RegistryKey::generate().unwrap();
    let again = RegistryKey::from_secret_bytes(&generated.secret_bytes());
    assert_eq!(again.public_key(), generated.public_key());
    assert_ne!(
        RegistryKey::generate().unwrap().public_key(),
        generated.public_key()
    );
    assert!(!format!("{generated:?}").contains(&hex(&generated.secret_bytes())));
    assert_ne!(new_nonce().unwrap(), new_nonce().unwrap());
}

#[test]
fn a_pinned_key_that_is_no_key_refuses_everything() {
    // y = 2 is not on the curve (its x^2 is a non-residue): no valid key.
    let mut not_a_point = [0u8; 32];
    not_a_point[0] = 2;
    let signed = key(1).sign_order(&order("cell-1", 1000, 1));
    let refused = verify_order(&not_a_point, &signed, &cell("cell-1"), &mut guard());
    assert!(
        matches!(
            refused,
            Err(OrderRefused::BadPublicKey | OrderRefused::BadSignature)
        ),
        "{refused:?}"
    );
}

#[test]
fn a_printed_public_key_parses_back_and_bad_text_is_refused() {
    let registry = key(3);
    assert_eq!(
        parse_public_key(&format!(" {} \n", registry.public_key_hex())).unwrap(),
        registry.public_key()
    );
    let error = parse_public_key("abc").unwrap_err();
    assert!(error.to_string().contains("64 hex digits"), "{error}");
    assert!(parse_public_key(&"zz".repeat(32)).is_err());
}
