use super::*;

fn start() -> Record {
    Record::Start(EpisodeStart {
        cell: "cell-1".parse().unwrap(),
        task: "push".parse().unwrap(),
        episode: 7,
        image: ImageSize {
            width: 2,
            height: 2,
        },
        operator: "ana".into(),
        started_unix_ms: 1_000,
        kind: EpisodeKind::Demonstration,
    })
}

fn correction_start() -> Record {
    Record::Start(EpisodeStart {
        cell: "cell-1".parse().unwrap(),
        task: "push".parse().unwrap(),
        episode: 8,
        image: ImageSize {
            width: 2,
            height: 2,
        },
        operator: "ana".into(),
        started_unix_ms: 2_000,
        kind: EpisodeKind::Correction(Takeover {
            model: Some("push@3".parse().unwrap()),
            artifact: ContentHash([7; 32]),
            playback_started_unix_ms: 1_500,
            policy_steps: 40,
            stop_kind: "no progress".into(),
            stop_reason: "no progress for 2 s".into(),
            policy_steps_recorded: 0,
        }),
    })
}

fn retake_start() -> Record {
    let Record::Start(mut start) = correction_start() else {
        unreachable!()
    };
    let EpisodeKind::Correction(takeover) = start.kind else {
        unreachable!()
    };
    start.kind = EpisodeKind::Retake(takeover);
    Record::Start(start)
}

/// Hex as bytes.
fn unhex(text: &str) -> Vec<u8> {
    (0..text.len())
        .step_by(2)
        .map(|at| u8::from_str_radix(&text[at..at + 2], 16).unwrap())
        .collect()
}

fn step() -> Record {
    Record::Step(Step {
        sequence: 3,
        capture_ns: 100_000_000,
        frame: vec![1, 2, 3, 4],
        movement_mm: [1.5, -0.5],
        hand_mm: [300.0, 0.0, 24.0],
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `body` framed by hand under `magic` (length, that framing's checksum).
fn frame_by_hand(magic: &[u8; 4], body: &[u8]) -> Vec<u8> {
    let mut framed = magic.to_vec();
    framed.extend_from_slice(&(body.len() as u32).to_le_bytes());
    framed.extend_from_slice(&checksum(magic, body));
    framed.extend_from_slice(body);
    framed
}

#[test]
fn round_trip_and_length() {
    for record in [
        start(),
        correction_start(),
        retake_start(),
        step(),
        Record::End(EpisodeEnd {
            steps: 4,
            duration_ns: 5,
        }),
    ] {
        let bytes = record.encode();
        let (decoded, used) = Record::decode(&bytes).unwrap();
        assert_eq!(decoded, record);
        assert_eq!(used, bytes.len());
        // Followed by more bytes: only the first record is consumed.
        let mut two = bytes.clone();
        two.extend_from_slice(&bytes);
        assert_eq!(Record::decode(&two).unwrap().1, bytes.len());
    }
}

#[test]
fn golden_step_record() {
    let bytes = step().encode();
    // Frame header: "VTPC", body length 33, CRC-32; body: version 3,
    // variant 1 (Step), sequence 3, capture 100 ms as varint, 4 frame
    // bytes, movement 1.5 / -0.5, hand 300 / 0 / 24.
    assert_eq!(&bytes[..8], b"VTPC\x21\x00\x00\x00");
    // CRC-32 of the body (as zlib computes it), little-endian, then zeros.
    assert_eq!(hex(&bytes[8..16]), "d7df5fb600000000");
    assert_eq!(
        hex(&bytes[16..]),
        concat!(
            "0300",
            "01",
            "03",
            "80c2d72f",
            "0401020304",
            "0000c03f",
            "000000bf",
            "00009643",
            "00000000",
            "0000c041"
        )
    );
}

/// The correction start's body after its version: the same in formats 2
/// and 3.
const CORRECTION_START_FIELDS: &str = concat!(
    "00",
    "0663656c6c2d31",
    "0470757368",
    "08",
    "0202",
    "03616e61",
    "d00f",
    "01",
    "01047075736803",
    "0707070707070707070707070707070707070707070707070707070707070707",
    "dc0b",
    "28",
    "0b6e6f2070726f6772657373",
    "136e6f2070726f677265737320666f722032207300",
);

#[test]
fn golden_correction_start_record() {
    let bytes = correction_start().encode();
    // Body: version 3, variant 0 (Start), cell, task, episode 8, 2x2,
    // operator, start 2000 ms; kind variant 1 (Correction): model
    // Some(push@3),
    // 32 bytes of artifact hash, playback start 1500 ms, 40 policy steps,
    // the stop's name and words, 0 policy steps recorded.
    assert_eq!(hex(&bytes[16..]), format!("0300{CORRECTION_START_FIELDS}"));
    // The same start as format 2 wrote it reads as the same record, so no
    // correction spooled or stored before retakes is lost.
    let old = frame_by_hand(
        &RECORD_MAGIC,
        &unhex(&format!("0200{CORRECTION_START_FIELDS}")),
    );
    assert_eq!(Record::decode(&old).unwrap().0, correction_start());
    assert_eq!(Record::peek(&old).unwrap().0, RecordKind::Start);
}

#[test]
fn golden_retake_start_record() {
    let bytes = retake_start().encode();
    // The correction's start with kind variant 2 (Retake) in place of 1.
    let fields = CORRECTION_START_FIELDS.replacen("d00f01", "d00f02", 1);
    assert_eq!(hex(&bytes[16..]), format!("0300{fields}"));
    // Format 2 had no retakes: a format-2 record naming one is refused,
    // by the decode and by the peek alike.
    let forged = frame_by_hand(&RECORD_MAGIC, &unhex(&format!("0200{fields}")));
    for refused in [
        Record::decode(&forged).map(|(record, _)| record.kind()),
        Record::peek(&forged).map(|(kind, _)| kind),
    ] {
        let Err(RecordError::Malformed(why)) = refused else {
            panic!("{refused:?}")
        };
        assert!(why.contains("retake"), "{why}");
    }
}

#[test]
fn a_retake_is_the_operator_s_from_its_first_step_and_names_the_failure() {
    let Record::Start(retake) = retake_start() else {
        unreachable!()
    };
    assert_eq!(retake.kind.name(), "retake");
    assert!(retake.operator_drove(0));
    let EpisodeKind::Retake(corrected) = &retake.kind else {
        unreachable!()
    };
    assert_eq!(corrected.corrects(), "push@3 (no progress)");
    assert_eq!(
        retake.kind.corrects().unwrap(),
        "push@3 (no progress), taught again from its start"
    );
    let Record::Start(taught) = start() else {
        unreachable!()
    };
    assert_eq!(taught.kind.corrects(), None);
}

/// A start record as format 1 wrote it (before corrections): still read,
/// as a demonstration, so no spool or store written then is lost.
#[test]
fn a_format_1_start_reads_as_a_demonstration() {
    let body_hex = concat!(
        "0100",
        "00",
        "0663656c6c2d31",
        "0470757368",
        "07",
        "0202",
        "03616e61",
        "e807"
    );
    let body = unhex(body_hex);
    let framed = frame_by_hand(&RECORD_MAGIC, &body);
    let (record, used) = Record::decode(&framed).unwrap();
    assert_eq!(record, start());
    assert_eq!(used, framed.len());
    // A format-1 step is the same as today's apart from the version.
    let mut step_body = step().encode()[FRAME_HEADER_LEN..].to_vec();
    step_body[..2].copy_from_slice(&RECORD_FORMAT_V1.to_le_bytes());
    let old_step = frame_by_hand(&RECORD_MAGIC, &step_body);
    assert_eq!(Record::decode(&old_step).unwrap().0, step());
    // A version from the future is refused in words.
    let mut future = step().encode();
    future[16..18].copy_from_slice(&4u16.to_le_bytes());
    let body = future[16..].to_vec();
    future[8..16].copy_from_slice(&checksum(&RECORD_MAGIC, &body));
    let error = Record::decode(&future).unwrap_err();
    assert_eq!(error, RecordError::Version(4));
    assert!(error.to_string().contains("reads 1 to 3"), "{error}");
}

#[test]
fn a_correction_says_which_steps_the_operator_drove() {
    let Record::Start(mut start) = correction_start() else {
        unreachable!()
    };
    assert!(start.operator_drove(0), "only the takeover was recorded");
    if let EpisodeKind::Correction(takeover) = &mut start.kind {
        takeover.policy_steps_recorded = 5;
    }
    assert!(!start.operator_drove(4));
    assert!(start.operator_drove(5));
    let Record::Start(taught) = self::start() else {
        unreachable!()
    };
    assert!(taught.operator_drove(0));
}

#[test]
fn every_kind_of_damage_is_detected() {
    let bytes = step().encode();
    for cut in [0, 5, 15, 16, bytes.len() - 1] {
        assert!(
            matches!(
                Record::decode(&bytes[..cut]),
                Err(RecordError::Short { .. })
            ),
            "cut {cut}"
        );
    }
    let mut magic = bytes.clone();
    magic[0] = b'X';
    assert_eq!(Record::decode(&magic), Err(RecordError::BadMagic));
    let mut flipped = bytes.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 1;
    assert_eq!(Record::decode(&flipped), Err(RecordError::Checksum));
    let mut huge = bytes.clone();
    huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        Record::decode(&huge),
        Err(RecordError::TooLong(_))
    ));
}

#[test]
fn a_peek_reads_what_the_decode_reads_without_the_frame() {
    let big_step = Record::Step(Step {
        sequence: 1_234_567,
        capture_ns: 41_152_000_000,
        frame: (0..640 * 480).map(|i| (i % 251) as u8).collect(),
        movement_mm: [0.25, -1.0],
        hand_mm: [255.0, 12.5, 24.0],
    });
    let end = Record::End(EpisodeEnd {
        steps: 4,
        duration_ns: 133_333_333,
    });
    for record in [
        start(),
        correction_start(),
        retake_start(),
        step(),
        big_step,
        end,
    ] {
        let mut bytes = record.encode();
        let used = bytes.len();
        // Another record after it: the peek, like the decode, takes one.
        bytes.extend_from_slice(&step().encode());
        let (kind, peeked) = Record::peek(&bytes).unwrap();
        assert_eq!(peeked, used);
        assert_eq!(kind, Record::decode(&bytes).unwrap().0.kind());
        // As strict as the decode: a changed byte, a cut record.
        let mut damaged = record.encode();
        let last = damaged.len() - 1;
        damaged[last] ^= 1;
        assert_eq!(Record::peek(&damaged), Err(RecordError::Checksum));
        assert!(matches!(
            Record::peek(&record.encode()[..used - 1]),
            Err(RecordError::Short { .. })
        ));
    }
    // A body that checks but holds a trailing byte is refused in words.
    let mut body = step().encode()[FRAME_HEADER_LEN..].to_vec();
    body.push(0);
    let framed = frame_by_hand(&RECORD_MAGIC, &body);
    assert_eq!(
        Record::peek(&framed),
        Err(RecordError::Malformed("1 trailing bytes".into()))
    );
    // A format-1 step peeks as the step it is.
    let mut old_body = step().encode()[FRAME_HEADER_LEN..].to_vec();
    old_body[..2].copy_from_slice(&RECORD_FORMAT_V1.to_le_bytes());
    let old_step = frame_by_hand(&RECORD_MAGIC, &old_body);
    assert_eq!(
        Record::peek(&old_step).unwrap().0,
        RecordKind::Step { sequence: 3 }
    );
}

#[test]
fn a_record_framed_with_blake3_still_reads_and_its_damage_is_found() {
    let current = step().encode();
    let body = &current[FRAME_HEADER_LEN..];
    let old = frame_by_hand(&RECORD_MAGIC_BLAKE3, body);
    assert_eq!(&old[8..16], &blake3::hash(body).as_bytes()[..8]);
    let (decoded, used) = Record::decode(&old).unwrap();
    assert_eq!((decoded, used), (step(), old.len()));
    assert_eq!(Record::peek(&old).unwrap().1, old.len());
    // The same body under the other framing's checksum is refused both
    // ways, and so is one changed byte.
    let mut crossed = old.clone();
    crossed[..4].copy_from_slice(&RECORD_MAGIC);
    assert!(matches!(
        Record::check_frame(&crossed),
        Err(RecordError::Checksum)
    ));
    for mut damaged in [old, current] {
        let last = damaged.len() - 1;
        damaged[last] ^= 1;
        assert!(matches!(
            Record::check_frame(&damaged),
            Err(RecordError::Checksum)
        ));
    }
}
