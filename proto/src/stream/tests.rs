use super::*;
use crate::wire::{WireError, decode, encode};

fn cell() -> CellId {
    "cell-1".parse().unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

// Golden bytes: a change here is a wire-format change and needs a version
// bump of the message type.

#[test]
fn episode_record_golden_bytes() {
    let message = EpisodeRecord {
        cell: cell(),
        episode: 3,
        index: 300,
        framed: vec![0xde, 0xad],
    };
    let bytes = encode(&message);
    assert_eq!(
        hex(&bytes),
        concat!("5652454301", "00", "0663656c6c2d31", "03", "ac02", "02dead")
    );
    assert_eq!(decode::<EpisodeRecord>(&bytes).unwrap(), message);
    let (head, framed) = message.into_wire_parts();
    assert_eq!(
        hex(&head),
        concat!("5652454301", "00", "0663656c6c2d31", "03", "ac02", "02")
    );
    assert_eq!(framed, [0xde, 0xad]);
}

#[test]
fn a_record_in_two_parts_is_the_same_bytes_whatever_its_length() {
    // Lengths at each width of the length prefix, and a VGA frame's.
    for length in [0, 1, 127, 128, 16_383, 16_384, 307_250, 2_097_152] {
        let message = EpisodeRecord {
            cell: cell(),
            episode: u64::MAX,
            index: 1 << 40,
            framed: (0..length).map(|i| (i * 7) as u8).collect(),
        };
        let whole = encode(&message);
        let (mut head, framed) = message.clone().into_wire_parts();
        assert_eq!(framed, message.framed);
        head.extend_from_slice(&framed);
        assert_eq!(head, whole, "length {length}");
    }
}

#[test]
fn announce_golden_bytes() {
    let message = EpisodeAnnounce {
        cell: cell(),
        episodes: vec![
            SpoolEpisode {
                episode: 1,
                records: 5,
                complete: Some(EpisodeDigest([7; 32])),
            },
            SpoolEpisode {
                episode: 2,
                records: 9,
                complete: None,
            },
        ],
    };
    let bytes = encode(&message);
    assert_eq!(
        hex(&bytes),
        format!(
            "56414e4e0200{}{}010501{}{}",
            "0663656c6c2d31",
            "02",
            "07".repeat(32),
            "020900"
        )
    );
    assert_eq!(decode::<EpisodeAnnounce>(&bytes).unwrap(), message);
}

#[test]
fn backfill_and_commit_golden_bytes() {
    let request = BackfillRequest {
        episode: 2,
        from_index: 130,
        max_records: 32,
    };
    assert_eq!(hex(&encode(&request)), "56424651010002820120");
    let commit = Commit {
        cell: cell(),
        episode: 2,
        committed_records: 131,
        complete: true,
    };
    let bytes = encode(&commit);
    assert_eq!(hex(&bytes), "56434f4d01000663656c6c2d3102830101");
    assert_eq!(decode::<Commit>(&bytes).unwrap(), commit);
}

#[test]
fn strict_decoding_names_what_is_wrong() {
    let commit = Commit {
        cell: cell(),
        episode: 2,
        committed_records: 131,
        complete: true,
    };
    let bytes = encode(&commit);
    assert_eq!(decode::<Commit>(&bytes[..3]), Err(WireError::Short(3)));
    assert!(matches!(
        decode::<EpisodeRecord>(&bytes),
        Err(WireError::WrongTag { .. })
    ));
    let mut future = bytes.clone();
    future[4] = 2;
    assert_eq!(
        decode::<Commit>(&future),
        Err(WireError::FutureVersion {
            found: 2,
            supported: 1
        })
    );
    let mut old = bytes.clone();
    old[4] = 0;
    assert!(matches!(
        decode::<Commit>(&old),
        Err(WireError::OldVersion { .. })
    ));
    let mut trailing = bytes.clone();
    trailing.push(0);
    assert_eq!(
        decode::<Commit>(&trailing),
        Err(WireError::TrailingBytes(1))
    );
    assert!(matches!(
        decode::<Commit>(&bytes[..bytes.len() - 1]),
        Err(WireError::Malformed(_))
    ));
    // A cell ID that breaks the ID grammar does not decode either.
    let mut bad_cell = bytes.clone();
    bad_cell[7] = b'C';
    assert!(matches!(
        decode::<Commit>(&bad_cell),
        Err(WireError::Malformed(_))
    ));
}

#[test]
fn the_digest_covers_every_record_in_order() {
    let mut forward = EpisodeHasher::default();
    forward.add(b"start");
    forward.add(b"step");
    let mut swapped = EpisodeHasher::default();
    swapped.add(b"step");
    swapped.add(b"start");
    assert_ne!(forward.finish(), swapped.finish());
    assert_eq!(forward.finish().to_hex().len(), 64);
}

#[test]
fn the_digest_is_over_the_frame_headers_in_order() {
    use crate::episode::{EpisodeEnd, FRAME_HEADER_LEN, Record};
    let records: Vec<Vec<u8>> = (1..=3)
        .map(|steps| {
            Record::End(EpisodeEnd {
                steps,
                duration_ns: steps * 33_333_333,
            })
            .encode()
        })
        .collect();
    let digest = |order: &[usize]| {
        let mut hasher = EpisodeHasher::default();
        order.iter().for_each(|&i| hasher.add(&records[i]));
        hasher.finish()
    };
    let mut headers = blake3::Hasher::new();
    records.iter().for_each(|r| {
        headers.update(&r[..FRAME_HEADER_LEN]);
    });
    assert_eq!(
        digest(&[0, 1, 2]),
        EpisodeDigest(*headers.finalize().as_bytes())
    );
    assert_ne!(digest(&[0, 2, 1]), digest(&[0, 1, 2]), "order counts");
    assert_ne!(
        digest(&[0, 1]),
        digest(&[0, 1, 2]),
        "a missing record counts"
    );
}
