use super::*;

/// Bytes from a hex string with spaces, for readable golden packets.
fn hex(text: &str) -> Vec<u8> {
    let digits: String = text.split_whitespace().collect();
    (0..digits.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&digits[i..i + 2], 16).unwrap())
        .collect()
}

/// A full-size packet: `head` (the first 64 bytes, as hex) then zeros,
/// with monitor slot types patched in.
fn golden(head: &str, monitor_types: [u8; 3]) -> Vec<u8> {
    let mut bytes = hex(head);
    assert_eq!(bytes.len(), 64);
    bytes.resize(PACKET_LEN, 0);
    for (slot, kind) in monitor_types.iter().enumerate() {
        bytes[64 + slot * 44] = *kind;
    }
    bytes
}

fn move_packet() -> MxtPacket {
    let mut packet = MxtPacket::new(Command::Move);
    packet.send_type = DataType::Pose;
    packet.recv_type = DataType::Pose;
    packet.payload = Payload::Pose(Pose {
        x: 300.0,
        y: -20.5,
        z: 15.0,
        a: std::f32::consts::PI,
        b: 0.0,
        c: std::f32::consts::PI,
        sflg1: 7,
        ..Pose::default()
    });
    packet.c_count = 42;
    packet.monitors = Some([
        Monitor::request(DataType::FeedbackPose),
        Monitor::EMPTY,
        Monitor::EMPTY,
    ]);
    packet
}

#[test]
fn golden_null_packet() {
    let mut packet = MxtPacket::new(Command::Null);
    packet.recv_type = DataType::Pose;
    packet.c_count = 1;
    let expected = golden(
        "0000 0000 0100 0000
         00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000
         0000 0000 0000 0000 0000 0000 01000000",
        [0, 0, 0],
    );
    assert_eq!(packet.encode(), expected);
    assert_eq!(MxtPacket::decode_command(&expected).unwrap(), packet);
}

#[test]
fn golden_move_packet() {
    // x 300.0 = 0x43960000, y -20.5 = 0xc1a40000, z 15.0 = 0x41700000,
    // pi = 0x40490fdb; little-endian on the wire.
    let expected = golden(
        "0100 0100 0100 0000
         00009643 0000a4c1 00007041 db0f4940 00000000 db0f4940 00000000 00000000 07000000 00000000
         0000 0000 0000 0000 0000 0000 2a000000",
        [7, 0, 0],
    );
    assert_eq!(move_packet().encode(), expected);
    assert_eq!(MxtPacket::decode_command(&expected).unwrap(), move_packet());
}

#[test]
fn golden_end_packet() {
    let mut packet = MxtPacket::new(Command::End);
    packet.c_count = 9;
    let expected = golden(
        "ff00 0000 0000 0000
         00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000 00000000
         0000 0000 0000 0000 0000 0000 09000000",
        [0, 0, 0],
    );
    assert_eq!(packet.encode(), expected);
}

#[test]
fn reply_data_is_typed_by_recv_type() {
    // A joint MOVE whose reply carries a pose: the reply's data is a pose.
    let mut reply = move_packet();
    reply.send_type = DataType::Joint;
    let bytes = reply.encode();
    assert_eq!(
        MxtPacket::decode_reply(&bytes)
            .unwrap()
            .payload
            .pose()
            .unwrap()
            .x,
        300.0
    );
    assert!(matches!(
        MxtPacket::decode_command(&bytes).unwrap().payload,
        Payload::Joint(_)
    ));
}

#[test]
fn legacy_64_byte_packets_round_trip() {
    let mut packet = move_packet();
    packet.monitors = None;
    let bytes = packet.encode();
    assert_eq!(bytes.len(), LEGACY_PACKET_LEN);
    assert_eq!(&bytes[..], &move_packet().encode()[..64]);
    assert_eq!(MxtPacket::decode_command(&bytes).unwrap(), packet);
}

#[test]
fn every_type_round_trips_in_the_monitor_slots() {
    for code in 0..12u16 {
        let kind = DataType::from_code(code).unwrap();
        let mut packet = MxtPacket::new(Command::Null);
        let payload = Payload::decode(kind, &(0..40).map(|b| b as u8).collect::<Vec<_>>());
        packet.monitors = Some([
            Monitor {
                kind,
                reserve: 3,
                payload,
            },
            Monitor::EMPTY,
            Monitor::EMPTY,
        ]);
        assert_eq!(
            MxtPacket::decode_reply(&packet.encode()).unwrap(),
            packet,
            "type {code}"
        );
    }
}

#[test]
fn malformed_packets_are_typed_errors() {
    let good = move_packet().encode();
    for size in [0, 63, 65, 195, 197] {
        let bytes = vec![0u8; size];
        assert_eq!(
            MxtPacket::decode_command(&bytes),
            Err(MxtError::WrongSize(size))
        );
    }
    let mut unknown_command = good.clone();
    unknown_command[0] = 2;
    assert_eq!(
        MxtPacket::decode_command(&unknown_command),
        Err(MxtError::UnknownCommand(2))
    );
    let mut unknown_type = good.clone();
    unknown_type[2] = 12;
    assert_eq!(
        MxtPacket::decode_command(&unknown_type),
        Err(MxtError::UnknownType(12))
    );
    let mut unknown_monitor = good;
    unknown_monitor[64 + 44] = 99;
    assert_eq!(
        MxtPacket::decode_reply(&unknown_monitor),
        Err(MxtError::UnknownType(99))
    );
}
