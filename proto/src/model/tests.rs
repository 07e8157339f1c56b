use super::*;

/// The fields before the components: image 3 x 2, Normalize, N = 2, the
/// mean (24 bytes: 1.0 to 6.0). Macros: `concat!` takes literals only.
macro_rules! head_hex {
    () => {
        concat!(
            "0302",
            "01",
            "02",
            "18",
            "0000803f0000004000004040000080400000a0400000c040",
        )
    };
}

/// The components as formats 1 to 4 wrote them: 48 bytes of f32.
macro_rules! components_f32_hex {
    () => {
        concat!(
            "30",
            "0000003f0000003f0000003f0000003f",
            "000000000000000000000000000000000000000000000000",
            "0000003f000000bf",
        )
    };
}

/// The components as format 5 writes them: 24 bytes of half floats.
macro_rules! components_f16_hex {
    () => {
        concat!(
            "18",
            "0038003800380038",
            "000000000000000000000000",
            "003800b8"
        )
    };
}

/// Every field after the components and before the probes.
macro_rules! tail_hex {
    () => {
        concat!(
            "02000010410000803f000040410403020c000080bf000040bf000000bf000080",
            "be000000000000803e0000003f0000403f0000803f0000a03f0000c03f0000e0",
            "3f03000000000000003f000000bf060000803f000080bf0000003f0000803e00",
            "000000000080be020000003e000000be04000000000000000000000000000000",
            "00040000803f0000803f0000803f0000803f0200000000000000000200000040",
            "000000400000c8430000c03f010200002041000020c1000096430000c8410108",
            "0000803f00000040000040400000803f0000c03f000048430000f0c100009643",
            "000020420707010202cdcc4c3f9a99993f32cdcc4c3d6666663f200188270000",
            "96430ad7233c190c6f12833a000000003f0000803e0474657374",
        )
    };
}

/// Every field before the probes, as formats 1 to 4 encode them.
macro_rules! v1_body_hex {
    () => {
        concat!(head_hex!(), components_f32_hex!(), tail_hex!())
    };
}

/// A 3x2 image, N = 2, 4-3-2 network: small enough to pin its bytes.
fn tiny_model() -> Model {
    Model {
        image: ImageSize {
            width: 3,
            height: 2,
        },
        preprocessing: Preprocessing::Normalize,
        pca: PcaBasis {
            component_count: 2,
            mean: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            components: vec![0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, -0.5],
            eigenvalues: vec![9.0, 1.0],
            total_variance: 12.0,
        },
        network: Network {
            inputs: 4,
            hidden: 3,
            outputs: 2,
            hidden_weights: (0..12).map(|i| i as f32 * 0.25 - 1.0).collect(),
            hidden_bias: vec![0.0, 0.5, -0.5],
            output_weights: vec![1.0, -1.0, 0.5, 0.25, 0.0, -0.25],
            output_bias: vec![0.125, -0.125],
            input_mean: vec![0.0; 4],
            input_scale: vec![1.0; 4],
            output_mean: vec![0.0, 0.0],
            output_scale: vec![2.0, 2.0],
        },
        termination: Termination {
            score_threshold: 400.0,
            position_threshold_mm: 1.5,
            goals: vec![Goal {
                scores: vec![10.0, -10.0],
                hand_mm: [300.0, 25.0],
            }],
        },
        novelty: NoveltyReference {
            sample_count: 1,
            samples: vec![1.0, 2.0],
            spread: 3.0,
            stop_threshold: 1.0,
        },
        envelope: Envelope {
            max_step_mm: 1.5,
            hand_min_mm: [200.0, -30.0],
            hand_max_mm: [300.0, 40.0],
        },
        training: TrainingMeta {
            frames: 7,
            training_images: 7,
            demonstrations: 1,
            lighting: LightingMeasure::Diversify {
                gammas: vec![0.8, 1.2],
            },
            bpm: BpmParams::default(),
            epochs: 12,
            final_residual: 0.001,
            stop_reason: StopReason::Converged,
            pca_seconds: 0.5,
            bpm_seconds: 0.25,
            trainer_version: "test".into(),
        },
        probes: vec![Probe {
            frame: vec![0, 1, 2, 3, 4, 5],
            previous_movement_mm: [0.5, -0.5],
            scores: vec![1.0, 2.0],
            movement_mm: [0.25, -0.25],
        }],
        calibration: Some(Calibration {
            tolerance_mm: 2.0,
            noise_floor: 3.0,
            explicit: false,
            settle_ticks: 3,
            approach_directions: vec![[1.0, 0.0]],
            curves: vec![CalibrationCurve {
                score_errors: vec![10.0, 0.0],
                position_errors_mm: vec![1.0, 0.0],
            }],
        }),
        goal_residual: Some(GoalResidual {
            floor: 1.5,
            threshold: 4.0,
        }),
    }
}

/// The format-1 encoding of `tiny_model()` without probes, as format 1
/// wrote it: format 2 must go on reading it.
const GOLDEN_V1_HEX: &str = concat!(
    // "VTPM", version 1, image 3 x 2, Normalize, N = 2, mean: 24 bytes = 1.0 ...
    "5654504d",
    "0100",
    v1_body_hex!(),
);

/// One probe: 6-byte frame 0..=5, previous (0.5, -0.5), scores (1, 2),
/// movement (0.25, -0.25).
macro_rules! probe_hex {
    () => {
        concat!(
            "01",
            "06000102030405",
            "0000003f000000bf",
            "020000803f00000040",
            "0000803e000080be",
        )
    };
}

/// The format-2 encoding of `tiny_model()` without its calibration, as
/// format 2 wrote it (no checksum): format 3 must go on reading it.
const GOLDEN_V2_HEX: &str = concat!("5654504d", "0200", v1_body_hex!(), probe_hex!());

/// The calibration of `tiny_model()`: Some, tolerance 2.0, floor 3.0, not
/// explicit, settle 3, one direction (1, 0), one curve (10, 0) / (1, 0).
macro_rules! calibration_hex {
    () => {
        concat!(
            "01",
            "00000040",
            "00004040",
            "00",
            "03",
            "01",
            "0000803f00000000",
            "01",
            "020000204100000000",
            "020000803f00000000",
        )
    };
}

/// The format-3 encoding of `tiny_model()` without its goal residual, as
/// format 3 wrote it (with its checksum): format 4 must go on reading it.
const GOLDEN_V3_HEX: &str = concat!(
    "5654504d",
    "0300",
    v1_body_hex!(),
    probe_hex!(),
    calibration_hex!(),
    // blake3 of everything above.
    "3168ca7eaf751ed20526821c0886e591",
    "86cd777d732a7add14ec0bdb757d05c4",
);

/// The format-4 encoding of `tiny_model()` (f32 components), as format 4
/// wrote it: format 5 must go on reading it.
const GOLDEN_V4_HEX: &str = concat!(
    "5654504d",
    "0400",
    v1_body_hex!(),
    probe_hex!(),
    calibration_hex!(),
    // Goal residual: Some, floor 1.5, threshold 4.0.
    "01",
    "0000c03f",
    "00008040",
    // blake3 of everything above.
    "bb56c47f4f1b288867ce5f390741766a",
    "4572411a4cd59a30d0b2a201b77c0cec",
);

/// The encoding of `tiny_model()`. If this test fails, the artifact format
/// changed: bump MODEL_FORMAT_VERSION and keep a reader for the old one
/// instead of editing these bytes.
const GOLDEN_HEX: &str = concat!(
    "5654504d",
    "0500",
    head_hex!(),
    components_f16_hex!(),
    tail_hex!(),
    probe_hex!(),
    calibration_hex!(),
    // Goal residual: Some, floor 1.5, threshold 4.0.
    "01",
    "0000c03f",
    "00008040",
    // blake3 of everything above.
    "ecbe10bc39cf31e504de19a0620cb78b",
    "4ca0163caafb7d1bc29fbfc502bbedd1",
);

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|byte| format!("{byte:02x}")).collect()
}

#[test]
fn round_trip_is_exact() {
    let model = tiny_model();
    let bytes = model.encode();
    assert_eq!(Model::decode(&bytes).unwrap(), model);
}

#[test]
fn golden_bytes() {
    let bytes = tiny_model().encode();
    assert_eq!(&bytes[..4], b"VTPM");
    assert_eq!(&bytes[4..6], &5u16.to_le_bytes());
    assert_eq!(hex(&bytes), GOLDEN_HEX);
}

fn unhex(text: &str) -> Vec<u8> {
    (0..text.len())
        .step_by(2)
        .map(|at| u8::from_str_radix(&text[at..at + 2], 16).unwrap())
        .collect()
}

#[test]
fn format_2_is_read_with_no_calibration_and_no_checksum() {
    let bytes = unhex(GOLDEN_V2_HEX);
    assert_eq!(format_of(&bytes), Some(2));
    let mut expected = tiny_model();
    expected.calibration = None;
    expected.goal_residual = None;
    assert_eq!(Model::decode(&bytes).unwrap(), expected);
}

#[test]
fn format_3_is_read_with_no_goal_residual_and_its_checksum() {
    let bytes = unhex(GOLDEN_V3_HEX);
    assert_eq!(format_of(&bytes), Some(3));
    let mut expected = tiny_model();
    expected.goal_residual = None;
    assert_eq!(Model::decode(&bytes).unwrap(), expected);
    let mut corrupt = bytes.clone();
    corrupt[20] ^= 1;
    assert!(matches!(
        Model::decode(&corrupt),
        Err(ArtifactError::Checksum)
    ));
}

#[test]
fn format_4_is_read_with_its_f32_components() {
    let bytes = unhex(GOLDEN_V4_HEX);
    assert_eq!(format_of(&bytes), Some(4));
    assert_eq!(Model::decode(&bytes).unwrap(), tiny_model());
}

/// `hex` (header and body) with its checksum appended.
fn sealed(hex: &str) -> Vec<u8> {
    let mut bytes = unhex(hex);
    let checksum = *blake3::hash(&bytes).as_bytes();
    bytes.extend_from_slice(&checksum);
    bytes
}

/// The rest of `tiny_model()`'s encoding after its components.
fn after_components_hex() -> String {
    let mut rest = String::from(tail_hex!());
    rest.push_str(probe_hex!());
    rest.push_str(calibration_hex!());
    rest.push_str("010000c03f00008040");
    rest
}

#[test]
fn a_format_4_model_keeps_every_bit_of_its_components() {
    // 0.1 and 1/3 have no exact half float: read as f32, they stay f32.
    let components = [
        0.1f32,
        1.0 / 3.0,
        0.5,
        0.5,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.5,
        -0.5,
    ];
    let components_hex: String = components
        .iter()
        .map(|value| hex(&value.to_le_bytes()))
        .collect();
    let bytes = sealed(&format!(
        "5654504d0400{}30{components_hex}{}",
        head_hex!(),
        after_components_hex()
    ));
    let model = Model::decode(&bytes).unwrap();
    assert_eq!(model.pca.components, components);
    // Written again, it is format 5, with the components rounded.
    let written = Model::decode(&model.encode()).unwrap();
    let mut rounded = components.to_vec();
    components::round_to_stored(&mut rounded);
    assert_eq!(written.pca.components, rounded);
    assert_ne!(written.pca.components, components);
}

#[test]
fn components_of_neither_width_are_refused() {
    // 36 bytes for 12 values: neither 24 (half floats) nor 48 (f32).
    let bytes = sealed(&format!(
        "5654504d0500{}24{}{}",
        head_hex!(),
        "00".repeat(36),
        after_components_hex()
    ));
    let error = Model::decode(&bytes).unwrap_err().to_string();
    assert!(error.contains("components length vs N x pixels"), "{error}");
}

#[test]
fn every_flipped_bit_of_a_format_5_file_is_refused() {
    // The checksum covers header and body, so no flip can pass as another
    // model; a flip in the checksum itself is refused the same way.
    let bytes = tiny_model().encode();
    for index in 0..bytes.len() {
        for bit in 0..8 {
            let mut corrupt = bytes.clone();
            corrupt[index] ^= 1 << bit;
            let error = Model::decode(&corrupt).expect_err("a flipped bit was accepted");
            if index >= 6 {
                assert!(
                    matches!(error, ArtifactError::Checksum),
                    "byte {index} bit {bit}: {error}"
                );
            }
        }
    }
    let error = Model::decode(&{
        let mut corrupt = bytes.clone();
        corrupt[10] ^= 1;
        corrupt
    })
    .unwrap_err();
    assert!(error.to_string().contains("checksum"), "{error}");
}

#[test]
fn format_1_is_read_with_no_probes() {
    let bytes = unhex(GOLDEN_V1_HEX);
    let mut expected = tiny_model();
    expected.probes.clear();
    expected.calibration = None;
    expected.goal_residual = None;
    assert_eq!(Model::decode(&bytes).unwrap(), expected);
}

#[test]
fn hash_names_the_bytes() {
    let bytes = tiny_model().encode();
    let hash = ContentHash::of(&bytes);
    assert_eq!(hash, ContentHash::of(&bytes.clone()));
    let mut other = tiny_model();
    other.termination.score_threshold = 401.0;
    assert_ne!(hash, ContentHash::of(&other.encode()));
    assert_eq!(hash.to_string().len(), 64);
}

#[test]
fn a_hash_made_in_pieces_is_the_hash_of_the_whole() {
    let bytes = tiny_model().encode();
    let mut hasher = ContentHasher::default();
    for piece in bytes.chunks(7) {
        hasher.update(piece);
    }
    assert_eq!(hasher.finish(), ContentHash::of(&bytes));
}

#[test]
fn rejects_bad_header() {
    let bytes = tiny_model().encode();
    assert!(matches!(
        Model::decode(&bytes[..3]),
        Err(ArtifactError::TooShort(3))
    ));
    let mut wrong_magic = bytes.clone();
    wrong_magic[0] = b'X';
    assert!(matches!(
        Model::decode(&wrong_magic),
        Err(ArtifactError::BadMagic(_))
    ));
    let mut wrong_version = bytes.clone();
    wrong_version[4] = 6;
    let error = Model::decode(&wrong_version).unwrap_err();
    assert!(matches!(
        error,
        ArtifactError::UnsupportedVersion { found: 6 }
    ));
    assert!(error.to_string().contains("reads versions 1 to 5"));
}

#[test]
fn rejects_trailing_and_truncated_bytes() {
    // Format 4: the checksum sees added and missing bytes.
    let bytes = tiny_model().encode();
    let mut longer = bytes.clone();
    longer.extend_from_slice(&[0, 0, 0]);
    assert!(matches!(
        Model::decode(&longer),
        Err(ArtifactError::Checksum)
    ));
    assert!(matches!(
        Model::decode(&bytes[..7]),
        Err(ArtifactError::Malformed(_))
    ));
    for cut in [bytes.len() / 2, bytes.len() - 1] {
        assert!(
            matches!(Model::decode(&bytes[..cut]), Err(ArtifactError::Checksum)),
            "truncated at {cut} accepted"
        );
    }
    // Format 2 has no checksum: the body's own framing must tell.
    let old = unhex(GOLDEN_V2_HEX);
    let mut longer = old.clone();
    longer.extend_from_slice(&[0, 0, 0]);
    assert!(matches!(
        Model::decode(&longer),
        Err(ArtifactError::TrailingBytes(3))
    ));
    for cut in [7, old.len() / 2, old.len() - 1] {
        assert!(
            matches!(Model::decode(&old[..cut]), Err(ArtifactError::Malformed(_))),
            "truncated at {cut} accepted"
        );
    }
}

#[test]
fn every_single_byte_corruption_is_rejected_or_detected() {
    // A flipped bit either breaks decoding or yields another model; it can
    // never yield the same model, and the hash always tells.
    let model = tiny_model();
    let bytes = model.encode();
    let hash = ContentHash::of(&bytes);
    for index in 0..bytes.len() {
        let mut corrupt = bytes.clone();
        corrupt[index] ^= 0x10;
        assert_ne!(ContentHash::of(&corrupt), hash);
        if let Ok(decoded) = Model::decode(&corrupt) {
            assert_ne!(decoded, model, "corruption at byte {index} went unseen");
        }
    }
}

#[test]
fn rejects_inconsistent_dimensions() {
    let mut model = tiny_model();
    model.pca.mean.pop();
    let error = Model::decode(&model.encode()).unwrap_err();
    assert!(error.to_string().contains("mean length"), "{error}");

    let mut model = tiny_model();
    model.network.inputs = 5;
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model.envelope.hand_min_mm[0] = 999.0;
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model.termination.goals.clear();
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model.termination.goals[0].scores.push(1.0);
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model.probes[0].frame.pop();
    let error = Model::decode(&model.encode()).unwrap_err();
    assert!(error.to_string().contains("probe 0"), "{error}");

    let mut model = tiny_model();
    model.probes[0].movement_mm[1] = f32::INFINITY;
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model
        .calibration
        .as_mut()
        .unwrap()
        .approach_directions
        .push([0.0, 1.0]);
    let error = Model::decode(&model.encode()).unwrap_err();
    assert!(error.to_string().contains("approach directions"), "{error}");

    let mut model = tiny_model();
    model.termination.score_threshold = f32::NAN;
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));

    let mut model = tiny_model();
    model.pca.components[3] = f32::NAN;
    assert!(matches!(
        Model::decode(&model.encode()),
        Err(ArtifactError::Inconsistent(_))
    ));
}

#[test]
fn lighting_measure_implies_preprocessing() {
    assert_eq!(
        LightingMeasure::Normalize.preprocessing(),
        Preprocessing::Normalize
    );
    assert_eq!(
        LightingMeasure::Diversify { gammas: vec![0.8] }.preprocessing(),
        Preprocessing::None
    );
}

#[test]
fn a_goal_residual_that_is_not_a_finite_positive_threshold_is_refused() {
    for (floor, threshold) in [
        (f32::NAN, 4.0),
        (1.5, f32::INFINITY),
        (1.5, 0.0),
        (-1.0, 4.0),
    ] {
        let mut model = tiny_model();
        model.goal_residual = Some(GoalResidual { floor, threshold });
        let error = Model::decode(&model.encode()).unwrap_err();
        assert!(error.to_string().contains("goal residual"), "{error}");
    }
}
