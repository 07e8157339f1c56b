use super::*;
use crate::wire::{WireError, decode, encode};

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

fn push(version: u32) -> ModelVersion {
    ModelVersion::new("push".parse().unwrap(), version)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn round_trip<M: WireMessage + PartialEq + fmt::Debug>(message: &M, expected: &str) {
    let bytes = encode(message);
    assert_eq!(hex(&bytes), expected, "{message:?}");
    assert_eq!(&decode::<M>(&bytes).unwrap(), message);
}

// Golden bytes: a change here is a wire-format change and needs a version
// bump of the message type. Expected values follow postcard's rules
// (varint integers, f32/f64 little-endian, enum variant index as varint,
// Option as 0/1, length-prefixed strings, fixed arrays raw).

/// "cell-1".
const CELL: &str = "0663656c6c2d31";
/// push@3.
const PUSH_3: &str = "047075736803";
/// 1_700_000_000_000 ms.
const T0: &str = "80d095ffbc31";

#[test]
fn model_version_is_name_at_number() {
    assert_eq!(push(3).to_string(), "push@3");
    assert_eq!("push@3".parse::<ModelVersion>().unwrap(), push(3));
    assert_eq!("a-b@12".parse::<ModelVersion>().unwrap().version, 12);
    for bad in [
        "push", "push@", "push@0", "push@03", "push@+3", "push@x", "@3", "Push@3",
    ] {
        assert!(bad.parse::<ModelVersion>().is_err(), "{bad:?} accepted");
    }
    assert!(matches!(
        "Push@3".parse::<ModelVersion>(),
        Err(ModelVersionError::BadName { .. })
    ));
    assert!(
        "push@0"
            .parse::<ModelVersion>()
            .unwrap_err()
            .to_string()
            .contains("whole number from 1")
    );
}

fn order() -> DeploymentOrder {
    DeploymentOrder {
        cell: cell(),
        model: push(3),
        artifact_hash: ContentHash([7; 32]),
        artifact_bytes: 1000,
        rollout: RolloutId(4),
        issued_unix_ms: 1_700_000_000_000,
        nonce: [9; 16],
    }
}

#[test]
fn order_golden_bytes() {
    round_trip(
        &order(),
        &format!(
            "56444f520100{CELL}{PUSH_3}{}e80704{T0}{}",
            "07".repeat(32),
            "09".repeat(16)
        ),
    );
}

#[test]
fn signed_messages_golden_bytes() {
    round_trip(
        &SignedOrder {
            order: vec![0xde, 0xad],
            signature: Signature([5; 64]),
        },
        &format!("56534f52010002dead{}", "05".repeat(64)),
    );
    round_trip(
        &ArtifactIdentity {
            hash: ContentHash([7; 32]),
            bytes: 1000,
        },
        &format!("564149440100{}e807", "07".repeat(32)),
    );
    round_trip(
        &SignedArtifactHash {
            identity: vec![1, 2],
            signature: Signature([5; 64]),
        },
        &format!("565341480100020102{}", "05".repeat(64)),
    );
}

#[test]
fn a_short_signature_does_not_decode() {
    let bytes = encode(&SignedOrder {
        order: vec![0xde, 0xad],
        signature: Signature([5; 64]),
    });
    assert!(matches!(
        decode::<SignedOrder>(&bytes[..bytes.len() - 1]),
        Err(WireError::Malformed(_))
    ));
}

#[test]
fn report_golden_bytes() {
    let report = |outcome| DeploymentReport {
        cell: cell(),
        rollout: RolloutId(4),
        model: push(3),
        order_nonce: [9; 16],
        outcome,
        at_unix_ms: 1_700_000_000_000,
    };
    let prefix = format!("564452500200{CELL}04{PUSH_3}{}", "09".repeat(16));
    round_trip(
        &report(DeploymentOutcome::Activated),
        &format!("{prefix}00{T0}"),
    );
    round_trip(
        &report(DeploymentOutcome::HealthCheckFailed("dark".into())),
        &format!("{prefix}01046461726b{T0}"),
    );
    round_trip(
        &report(DeploymentOutcome::Refused("x".into())),
        &format!("{prefix}020178{T0}"),
    );
}

fn lineage() -> Lineage {
    Lineage {
        cell: cell(),
        task: "push".parse().unwrap(),
        episodes: vec![1, 2],
        job: Some(JobId(12)),
        parameters: None,
        metrics: Some(TrainingMetrics {
            frames: 817,
            training_images: 817,
            epochs: 100,
            final_residual: 0.5,
            stop_reason: StopReason::Converged,
            pca_seconds: 1.0,
            bpm_seconds: 2.0,
        }),
        trainer_version: "0.1.0".into(),
        corrections: vec![LineageCorrection {
            episode: 2,
            corrects: "x".into(),
        }],
    }
}

/// [`lineage`]'s body (after the tag and version when alone).
const LINEAGE_BODY: &str = concat!(
    "0663656c6c2d31",                   // cell-1
    "0470757368",                       // task
    "020102",                           // episodes
    "010c",                             // job 12
    "00",                               // no parameters
    "01b106b106640000003f00",           // metrics: frames .. stop reason
    "000000000000f03f0000000000000040", // PCA 1 s, BPM 2 s
    "05302e312e30",                     // "0.1.0"
    "01020178"                          // episode 2 corrects "x"
);

/// A lineage stored by a registry before corrections (format 1) still
/// reads, with none.
#[test]
fn a_format_1_lineage_reads_with_no_corrections() {
    let body = LINEAGE_BODY.strip_suffix("01020178").unwrap();
    let hex = format!("564c494e0100{body}");
    let bytes: Vec<u8> = (0..hex.len())
        .step_by(2)
        .map(|at| u8::from_str_radix(&hex[at..at + 2], 16).unwrap())
        .collect();
    let read = Lineage::decode_stored(&bytes).unwrap();
    assert_eq!(
        read,
        Lineage {
            corrections: Vec::new(),
            ..lineage()
        }
    );
    assert!(
        decode::<Lineage>(&bytes).is_err(),
        "strict decode refuses it"
    );
    assert_eq!(
        Lineage::decode_stored(&encode(&lineage())).unwrap(),
        lineage()
    );
}

#[test]
fn lineage_golden_bytes() {
    round_trip(&lineage(), &format!("564c494e0200{LINEAGE_BODY}"));
}

#[test]
fn version_registered_golden_bytes() {
    round_trip(
        &VersionRegistered {
            model: push(3),
            task: "push".parse().unwrap(),
            artifact_hash: ContentHash([7; 32]),
            artifact_bytes: 1000,
            cell: cell(),
            job: Some(JobId(12)),
            created_by: "ada".into(),
            created_unix_ms: 1_700_000_000_000,
        },
        &format!(
            "565652470100{PUSH_3}0470757368{}e807{CELL}010c03616461{T0}",
            "07".repeat(32)
        ),
    );
}

#[test]
fn replay_guard_state_golden_bytes() {
    round_trip(
        &ReplayGuardState {
            newest_issued_unix_ms: 1_700_000_000_000,
            recent: vec![(1_700_000_000_000, [9; 16])],
        },
        &format!("565250470100{T0}01{T0}{}", "09".repeat(16)),
    );
}

#[test]
fn request_golden_bytes() {
    let h = "565252510300";
    let requests = [
        (RegistryRequest::Models, format!("{h}00")),
        (
            RegistryRequest::Versions("push".parse().unwrap()),
            format!("{h}010470757368"),
        ),
        (RegistryRequest::Cells, format!("{h}02")),
        (
            RegistryRequest::History {
                cell: Some(cell()),
                at_unix_ms: Some(1_700_000_000_000),
            },
            format!("{h}0301{CELL}01{T0}"),
        ),
        (
            RegistryRequest::Audit {
                after: 10,
                limit: 100,
            },
            format!("{h}040a64"),
        ),
        (RegistryRequest::Rollout(RolloutId(4)), format!("{h}0504")),
        (
            RegistryRequest::Rollouts { active_only: true },
            format!("{h}0601"),
        ),
        (
            RegistryRequest::StartRollout {
                target: push(3),
                cells: vec![cell(), "cell-2".parse().unwrap()],
                strategy: RolloutStrategy::Canary { canary: cell() },
                requested_by: "ada".into(),
            },
            format!("{h}07{PUSH_3}02{CELL}0663656c6c2d3202{CELL}03616461"),
        ),
        (
            RegistryRequest::StartRollout {
                target: push(3),
                cells: vec![cell()],
                strategy: RolloutStrategy::CanaryPlaybacks {
                    canary: cell(),
                    successes: 5,
                },
                requested_by: "ada".into(),
            },
            format!("{h}07{PUSH_3}01{CELL}03{CELL}0503616461"),
        ),
        (
            RegistryRequest::RollbackCell {
                cell: cell(),
                to: None,
                requested_by: "bob".into(),
            },
            format!("{h}08{CELL}0003626f62"),
        ),
        (
            RegistryRequest::RollbackRollout {
                rollout: RolloutId(4),
                requested_by: "bob".into(),
            },
            format!("{h}090403626f62"),
        ),
        (RegistryRequest::PublicKey, format!("{h}0a")),
        (
            RegistryRequest::Artifact {
                hash: ContentHash([7; 32]),
                offset: 0,
                max_bytes: MAX_ARTIFACT_CHUNK,
            },
            format!("{h}0b{}0080808002", "07".repeat(32)),
        ),
        (
            RegistryRequest::UploadArtifact {
                hash: ContentHash([7; 32]),
                total: 2,
                offset: 0,
                bytes: vec![0xde, 0xad],
            },
            format!("{h}0c{}020002dead", "07".repeat(32)),
        ),
        (
            RegistryRequest::Register {
                name: "push".parse().unwrap(),
                task: "push".parse().unwrap(),
                artifact: ContentHash([7; 32]),
                lineage: Box::new(lineage()),
                created_by: "ada".into(),
            },
            format!(
                "{h}0d04707573680470757368{}{LINEAGE_BODY}03616461",
                "07".repeat(32)
            ),
        ),
        (
            RegistryRequest::ArtifactSignature(ContentHash([7; 32])),
            format!("{h}0e{}", "07".repeat(32)),
        ),
        (RegistryRequest::Credential, format!("{h}0f")),
        (
            RegistryRequest::Report(DeploymentReport {
                cell: cell(),
                rollout: RolloutId(4),
                model: push(3),
                order_nonce: [9; 16],
                outcome: DeploymentOutcome::Refused("x".into()),
                at_unix_ms: 1_700_000_000_000,
            }),
            format!("{h}10{CELL}04{PUSH_3}{}020178{T0}", "09".repeat(16)),
        ),
        (
            RegistryRequest::PlaybackReport(PlaybackReport {
                cell: cell(),
                model: push(3),
                started_unix_ms: 1_700_000_000_000,
                steps: 40,
                duration_ms: 1333,
                reached_goal: false,
                stop_kind: "x".into(),
                stop_reason: "y".into(),
                true_error_mm: Some(1.5),
                corrected: true,
            }),
            format!("{h}11{CELL}{PUSH_3}{T0}28b50a00017801790100 00c03f01").replace(' ', ""),
        ),
        (
            RegistryRequest::FieldResults("push".parse().unwrap()),
            format!("{h}120470757368"),
        ),
        (
            RegistryRequest::Playbacks {
                cell: Some(cell()),
                limit: 300,
            },
            format!("{h}1301{CELL}ac02"),
        ),
        (
            RegistryRequest::Playbacks {
                cell: None,
                limit: 1,
            },
            format!("{h}130001"),
        ),
    ];
    for (request, expected) in requests {
        round_trip(&request, &expected);
    }
}

#[test]
fn response_golden_bytes() {
    let h = "565252530300";
    let rollout = RolloutStatus {
        id: RolloutId(4),
        kind: RolloutKind::Rollout,
        target: Some(push(3)),
        strategy: RolloutStrategy::Canary { canary: cell() },
        state: RolloutState::Active,
        requested_by: "ada".into(),
        created_unix_ms: 1_700_000_000_000,
        finished_unix_ms: None,
        reason: None,
        undoes: None,
        cells: vec![RolloutCellStatus {
            cell: cell(),
            target: push(3),
            previous: Some(push(2)),
            state: RolloutCellState::Ordered,
            reason: None,
            updated_unix_ms: 1_700_000_000_000,
        }],
    };
    let responses = [
        (
            RegistryResponse::Models(vec![ModelSummary {
                name: "push".parse().unwrap(),
                task: "push".parse().unwrap(),
                latest_version: 3,
                created_unix_ms: 1_700_000_000_000,
                created_by: "ada".into(),
            }]),
            format!("{h}000104707573680470757368{}{T0}03616461", "03"),
        ),
        (
            RegistryResponse::Cells(vec![CellStatus {
                cell: cell(),
                online: true,
                last_seen_unix_ms: 1_700_000_000_000,
                running: Some(push(3)),
                active_rollout: None,
            }]),
            format!("{h}0201{CELL}01{T0}01{PUSH_3}00"),
        ),
        (
            RegistryResponse::History(vec![DeploymentRecord {
                cell: cell(),
                model: push(3),
                rollout: RolloutId(4),
                requested_by: "ada".into(),
                state: DeploymentState::Activated,
                ordered_unix_ms: 1_700_000_000_000,
                since_unix_ms: 1_700_000_001_000,
                reason: None,
            }]),
            format!("{h}0301{CELL}{PUSH_3}040361646101{T0}e8d795ffbc3100"),
        ),
        (
            RegistryResponse::Audit(vec![AuditEntry {
                id: 1,
                at_unix_ms: 1_700_000_000_000,
                actor: "ada".into(),
                action: "register".into(),
                subject: "push@3".into(),
                detail: String::new(),
            }]),
            format!(
                "{h}040101{T0}03616461087265676973746572{}00",
                "06707573684033"
            ),
        ),
        (
            RegistryResponse::Rollout(Box::new(rollout)),
            format!(
                "{h}05{}{}{}{}{}",
                "040001047075736803",         // rollout 4, forward, Some(push@3)
                format_args!("02{CELL}00"),   // canary cell-1, active
                format_args!("03616461{T0}"), // "ada", created
                "000000",                     // not finished, no reason, undoes none
                format_args!("01{CELL}{PUSH_3}01047075736802" /* previous */),
            ) + &format!("0100{T0}"), // ordered, no reason, updated
        ),
        (RegistryResponse::Started(RolloutId(4)), format!("{h}0704")),
        (
            RegistryResponse::PublicKey([3; 32]),
            format!("{h}08{}", "03".repeat(32)),
        ),
        (
            RegistryResponse::ArtifactChunk {
                hash: ContentHash([7; 32]),
                offset: 0,
                total: 2,
                bytes: vec![0xde, 0xad],
            },
            format!("{h}09{}000202dead", "07".repeat(32)),
        ),
        (
            RegistryResponse::Refused("no".into()),
            format!("{h}0a026e6f"),
        ),
        (
            RegistryResponse::Uploaded {
                hash: ContentHash([7; 32]),
                received: 10,
            },
            format!("{h}0b{}0a", "07".repeat(32)),
        ),
        (
            RegistryResponse::Registered(Box::new(VersionInfo {
                model: push(3),
                task: "push".parse().unwrap(),
                artifact_hash: ContentHash([7; 32]),
                artifact_bytes: 1000,
                lineage: lineage(),
                created_unix_ms: 1_700_000_000_000,
                created_by: "ada".into(),
            })),
            format!(
                "{h}0c{PUSH_3}0470757368{}e807{LINEAGE_BODY}{T0}03616461",
                "07".repeat(32)
            ),
        ),
        (
            RegistryResponse::ArtifactSignature(SignedArtifactHash {
                identity: vec![1, 2],
                signature: Signature([5; 64]),
            }),
            format!("{h}0d020102{}", "05".repeat(64)),
        ),
        (
            RegistryResponse::ReportRecorded("ok".into()),
            format!("{h}0f026f6b"),
        ),
        (
            RegistryResponse::FieldResults(vec![FieldResults {
                version: 3,
                cell: cell(),
                playbacks: 5,
                reached_goal: 4,
                corrected: 1,
                last_unix_ms: 1_700_000_000_000,
            }]),
            format!("{h}100103{CELL}050401{T0}"),
        ),
        (
            RegistryResponse::Playbacks(vec![PlaybackReport {
                cell: cell(),
                model: push(3),
                started_unix_ms: 1_700_000_000_000,
                steps: 40,
                duration_ms: 1333,
                reached_goal: true,
                stop_kind: "x".into(),
                stop_reason: "y".into(),
                true_error_mm: None,
                corrected: false,
            }]),
            format!("{h}1101{CELL}{PUSH_3}{T0}28b50a01017801790000"),
        ),
    ];
    for (response, expected) in responses {
        round_trip(&response, &expected);
    }
}

#[test]
fn state_names_round_trip_and_unknown_names_are_refused() {
    for state in RolloutCellState::ALL {
        assert_eq!(state.as_str().parse::<RolloutCellState>().unwrap(), *state);
    }
    for state in RolloutState::ALL {
        assert_eq!(state.to_string().parse::<RolloutState>().unwrap(), *state);
    }
    for state in DeploymentState::ALL {
        assert_eq!(state.as_str().parse::<DeploymentState>().unwrap(), *state);
    }
    let error = "done".parse::<RolloutState>().unwrap_err();
    assert!(error.to_string().contains("active, reverting"), "{error}");
}

#[test]
fn an_answer_names_its_kind_in_words() {
    assert_eq!(RegistryResponse::Refused("x".into()).kind(), "a refusal");
    assert_eq!(
        RegistryResponse::FieldResults(vec![]).kind(),
        "field results"
    );
    assert_eq!(RegistryResponse::Playbacks(vec![]).kind(), "playbacks");
}
