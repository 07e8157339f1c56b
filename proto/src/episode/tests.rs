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
    })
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

#[test]
fn round_trip_and_length() {
    for record in [
        start(),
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
    // Frame header: "VTPR", body length 33, checksum; body: version 1,
    // variant 1 (Step), sequence 3, capture 100 ms as varint, 4 frame
    // bytes, movement 1.5 / -0.5, hand 300 / 0 / 24.
    assert_eq!(&bytes[..8], b"VTPR\x21\x00\x00\x00");
    assert_eq!(
        hex(&bytes[16..]),
        concat!(
            "0100",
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
