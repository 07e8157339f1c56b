use super::*;
use crate::wire::{decode, encode};

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn round_trip<M: WireMessage + PartialEq + fmt::Debug>(message: &M, expected: &str) {
    let bytes = encode(message);
    assert_eq!(hex(&bytes), expected, "{message:?}");
    assert_eq!(&decode::<M>(&bytes).unwrap(), message);
}

// Golden bytes: a change here is a wire-format change and needs a version
// bump of the message type (postcard: varint integers, enum index as
// varint, length-prefixed strings and byte strings, fixed arrays raw).

/// 1_700_000_000_000 ms.
const T0: &str = "80d095ffbc31";

#[test]
fn credential_golden_bytes() {
    round_trip(
        &Credential {
            name: "cell-1".parse().unwrap(),
            role: Role::Cell,
            public_key: [1; 32],
            not_before_unix_ms: 1_700_000_000_000,
            not_after_unix_ms: 1_700_086_400_000,
        },
        &format!(
            "564352440100 0663656c6c2d31 02 {} {T0} 8088afa8bd31",
            "01".repeat(32)
        )
        .replace(' ', ""),
    );
}

#[test]
fn envelope_golden_bytes() {
    round_trip(
        &IssuedCredential {
            credential: vec![0xab, 0xcd],
            authority_signature: Signature([5; 64]),
        },
        &format!("564943520100 02abcd {}", "05".repeat(64)).replace(' ', ""),
    );
    round_trip(
        &Stamp {
            signed_unix_ms: 1_700_000_000_000,
            nonce: [9; 16],
            namespace: "vtp".into(),
            message: vec![1, 2, 3],
        },
        &format!("565354500100 {T0} {} 03767470 03010203", "09".repeat(16)).replace(' ', ""),
    );
    round_trip(
        &SignedEnvelope {
            credential: IssuedCredential {
                credential: vec![0xab],
                authority_signature: Signature([5; 64]),
            },
            stamped: vec![7],
            signature: Signature([6; 64]),
        },
        &format!(
            "5653454e0100 01ab {} 0107 {}",
            "05".repeat(64),
            "06".repeat(64)
        )
        .replace(' ', ""),
    );
}

#[test]
fn revocation_golden_bytes() {
    round_trip(
        &RevocationList {
            sequence: 2,
            issued_unix_ms: 1_700_000_000_000,
            revoked: vec![RevokedKey {
                public_key: [3; 32],
                name: "cell-1".parse().unwrap(),
                revoked_unix_ms: 1_700_000_000_000,
            }],
        },
        &format!(
            "5652564c0100 02 {T0} 01 {} 0663656c6c2d31 {T0}",
            "03".repeat(32)
        )
        .replace(' ', ""),
    );
    round_trip(
        &SignedRevocationList {
            list: vec![0xab, 0xcd],
            authority_signature: Signature([5; 64]),
        },
        &format!("5653524c0100 02abcd {}", "05".repeat(64)).replace(' ', ""),
    );
}

#[test]
fn roles_read_back_from_their_names() {
    for role in Role::ALL {
        assert_eq!(role.name().parse::<Role>().unwrap(), role);
    }
    let error = "admin".parse::<Role>().unwrap_err().to_string();
    assert!(error.contains("fleet-manager"), "{error}");
}

#[test]
fn principal_names_follow_the_id_grammar() {
    assert!("alice".parse::<PrincipalName>().is_ok());
    for bad in ["", "Alice", "a/b", "a*", "*"] {
        let error = bad.parse::<PrincipalName>().unwrap_err().to_string();
        assert!(error.contains("principal name"), "{error}");
    }
}
