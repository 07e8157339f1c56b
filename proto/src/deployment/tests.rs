use super::*;
use crate::registry::Signature;
use crate::wire::{decode, encode};

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

// Golden bytes: a change here is a change of the state file's format and
// needs a version bump (cells keep their file across upgrades).
#[test]
fn cell_deployment_golden_bytes() {
    let installed = |byte: u8, at: u64| InstalledModel {
        order: SignedOrder {
            order: vec![byte],
            signature: Signature([byte; 64]),
        },
        activated_unix_ms: at,
    };
    let state = CellDeployment {
        active: Some(installed(2, 300)),
        previous: Some(installed(1, 200)),
        replay_guard: ReplayGuardState {
            newest_issued_unix_ms: 5,
            recent: vec![(5, [9; 16])],
        },
    };
    let active = format!("010102{}ac02", "02".repeat(64));
    let previous = format!("010101{}c801", "01".repeat(64));
    let guard = format!("050105{}", "09".repeat(16));
    let expected = format!("564344500100{active}{previous}{guard}");
    let bytes = encode(&state);
    assert_eq!(hex(&bytes), expected);
    assert_eq!(decode::<CellDeployment>(&bytes).unwrap(), state);
    // A fresh cell: nothing installed.
    assert_eq!(
        hex(&encode(&CellDeployment::default())),
        "56434450010000000000"
    );
}
