use super::*;
use vtp_proto::mxt::LEGACY_PACKET_LEN;

fn null() -> MxtPacket {
    let mut packet = MxtPacket::new(Command::Null);
    packet.recv_type = DataType::Pose;
    packet.monitors = Some([
        Monitor::request(DataType::FeedbackPose),
        Monitor::request(DataType::Joint),
        Monitor::request(DataType::FeedbackCurrent),
    ]);
    packet
}

fn move_to(pose: Pose) -> MxtPacket {
    let mut packet = null();
    packet.command = Command::Move;
    packet.send_type = DataType::Pose;
    packet.payload = Payload::Pose(pose);
    packet
}

fn shifted(pose: Pose, dx: f32, dy: f32) -> Pose {
    Pose {
        x: pose.x + dx,
        y: pose.y + dy,
        ..pose
    }
}

#[test]
fn null_reads_the_pose_and_monitors() {
    let mut state = ControllerState::new(ControllerConfig::default());
    let reply = state.handle(&null(), Instant::now());
    let home = ControllerConfig::default().home;
    assert_eq!(reply.payload, Payload::Pose(home));
    let monitors = reply.monitors.unwrap();
    assert_eq!(monitors[0].payload, Payload::Pose(home));
    assert!(matches!(monitors[1].payload, Payload::Joint(_)));
    assert_eq!(state.status().received, 1);
    assert_eq!(reply.reserve, alarm::NONE);
}

#[test]
fn small_moves_are_followed_and_counted() {
    let mut state = ControllerState::new(ControllerConfig::default());
    let now = Instant::now();
    let mut pose = state.status().pose;
    for step in 1..=50 {
        pose = shifted(pose, 1.0, 0.5);
        let mut packet = move_to(pose);
        packet.c_count = 1000 + step;
        let reply = state.handle(&packet, now);
        assert_eq!(reply.payload, Payload::Pose(pose));
        assert_eq!(
            reply.c_count,
            1000 + step,
            "the reply echoes the command's counter"
        );
        assert_eq!(state.status().received, step);
    }
    assert_eq!(state.status().moves, 50);
    assert!((state.status().pose.x - 250.0).abs() < 1e-3);
}

#[test]
fn overspeed_stops_the_arm_until_reset() {
    let mut state = ControllerState::new(ControllerConfig::default());
    let now = Instant::now();
    let home = state.status().pose;
    // 500 mm/s over 7.1 ms with 50 % tolerance allows 5.3 mm per cycle.
    let reply = state.handle(&move_to(shifted(home, 20.0, 0.0)), now);
    assert_eq!(reply.reserve, alarm::OVERSPEED);
    assert_eq!(
        reply.payload,
        Payload::Pose(home),
        "the arm must not have moved"
    );
    // Further moves are refused, even small ones.
    let reply = state.handle(&move_to(shifted(home, 1.0, 0.0)), now);
    assert_eq!(
        (reply.reserve, reply.payload),
        (alarm::OVERSPEED, Payload::Pose(home))
    );
    state.reset_alarm();
    let reply = state.handle(&move_to(shifted(home, 1.0, 0.0)), now);
    assert_eq!(reply.reserve, alarm::NONE);
    assert_eq!(reply.payload, Payload::Pose(shifted(home, 1.0, 0.0)));
}

#[test]
fn targets_out_of_reach_trip_the_workspace_alarm() {
    let config = ControllerConfig::default();
    let mut state = ControllerState::new(config.clone());
    let now = Instant::now();
    let mut pose = Pose {
        x: 410.0,
        y: 0.0,
        ..config.home
    };
    state.status.pose = pose;
    for _ in 0..10 {
        pose = shifted(pose, 2.0, 0.0);
        state.handle(&move_to(pose), now);
    }
    assert_eq!(state.status().alarm, alarm::WORKSPACE);
    assert!(state.status().pose.x <= 418.0);
}

#[test]
fn silence_stops_the_servo() {
    let config = ControllerConfig::default();
    let mut state = ControllerState::new(config.clone());
    let start = Instant::now();
    state.handle(&null(), start);
    state.tick(start + config.timeout / 2);
    assert_eq!(state.status().alarm, alarm::NONE);
    state.tick(start + config.timeout * 2);
    assert_eq!(state.status().alarm, alarm::TIMEOUT);
    assert!(!state.status().in_session);
    // END then silence is not a timeout.
    let mut state = ControllerState::new(config.clone());
    state.handle(&null(), start);
    state.handle(&MxtPacket::new(Command::End), start);
    state.tick(start + config.timeout * 2);
    assert_eq!(state.status().alarm, alarm::NONE);
}

#[test]
fn malformed_packets_are_counted_not_fatal() {
    let mut state = ControllerState::new(ControllerConfig::default());
    let now = Instant::now();
    assert!(state.receive(&[0; 10], now).is_none());
    let mut bad_command = null().encode();
    bad_command[0] = 7;
    assert!(state.receive(&bad_command, now).is_none());
    let mut bad_type = null().encode();
    bad_type[4] = 40;
    assert!(state.receive(&bad_type, now).is_none());
    assert_eq!(
        state.status().errors,
        PacketErrors {
            wrong_size: 1,
            unknown_command: 1,
            unknown_type: 1
        }
    );
    assert!(state.receive(&null().encode(), now).is_some());
}

#[test]
fn joint_and_pulse_targets_move_the_arm() {
    let mut state = ControllerState::new(ControllerConfig::default());
    let now = Instant::now();
    let home = state.status().pose;
    let target = shifted(home, 2.0, -1.0);
    let joints = inverse_kinematics(target);
    let mut packet = null();
    packet.command = Command::Move;
    packet.send_type = DataType::Joint;
    packet.payload = Payload::Joint(joints);
    state.handle(&packet, now);
    let reached = state.status().pose;
    assert!(
        (reached.x - target.x).abs() < 0.01 && (reached.y - target.y).abs() < 0.01,
        "{reached:?}"
    );
    packet.send_type = DataType::Pulse;
    packet.payload =
        Payload::Counts(inverse_kinematics(home).map(|j| (j * PULSES_PER_RAD).round() as i32));
    state.handle(&packet, now);
    let back = state.status().pose;
    assert!(
        (back.x - home.x).abs() < 0.05 && (back.y - home.y).abs() < 0.05,
        "{back:?}"
    );
}

#[test]
fn kinematics_round_trip() {
    for (x, y, z) in [
        (200.0, -100.0, 24.0),
        (350.0, 80.0, 24.0),
        (150.0, 0.0, 200.0),
    ] {
        let pose = Pose {
            x,
            y,
            z,
            ..Pose::default()
        };
        let back = forward_kinematics(inverse_kinematics(pose));
        assert!(
            (back.x - x).abs() < 0.01 && (back.y - y).abs() < 0.01 && (back.z - z).abs() < 0.01
        );
    }
}

/// A bare UDP client: what any program speaking the protocol would do.
fn exchange(socket: &UdpSocket, bytes: &[u8]) -> Option<Vec<u8>> {
    socket.send(bytes).unwrap();
    let mut buffer = [0u8; 512];
    match socket.recv(&mut buffer) {
        Ok(length) => Some(buffer[..length].to_vec()),
        Err(_) => None,
    }
}

fn client(controller: &ControllerSim) -> UdpSocket {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    socket.connect(controller.local_addr()).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    socket
}

#[test]
fn round_trip_over_a_real_udp_socket() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let socket = client(&controller);
    let reply = exchange(&socket, &null().encode()).expect("a reply");
    let reply = MxtPacket::decode_reply(&reply).unwrap();
    let mut pose = reply.payload.pose().unwrap();
    assert_eq!(pose, ControllerConfig::default().home);
    for _ in 0..30 {
        pose = shifted(pose, 1.0, 1.0);
        let reply =
            MxtPacket::decode_reply(&exchange(&socket, &move_to(pose).encode()).unwrap()).unwrap();
        assert_eq!(reply.reserve, alarm::NONE);
    }
    assert_eq!(controller.hand_mm(), [pose.x, pose.y]);

    // Pre-H7 64-byte packets are answered in kind.
    let mut legacy = null();
    legacy.monitors = None;
    let reply = exchange(&socket, &legacy.encode()).expect("a reply");
    assert_eq!(reply.len(), LEGACY_PACKET_LEN);

    // Garbage gets no reply and is counted; the controller keeps serving.
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    assert!(exchange(&socket, b"hello").is_none());
    assert_eq!(controller.status().errors.wrong_size, 1);
    socket
        .set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();

    // Overspeed over the wire: the reply says so.
    let reply = exchange(&socket, &move_to(shifted(pose, 50.0, 0.0)).encode()).unwrap();
    assert_eq!(
        MxtPacket::decode_reply(&reply).unwrap().reserve,
        alarm::OVERSPEED
    );
    let end = exchange(&socket, &MxtPacket::new(Command::End).encode()).unwrap();
    assert_eq!(MxtPacket::decode_reply(&end).unwrap().command, Command::End);
    controller.shutdown();
}

#[test]
fn a_silent_client_stops_the_servo_over_udp() {
    let config = ControllerConfig {
        timeout: Duration::from_millis(30),
        ..ControllerConfig::default()
    };
    let controller = ControllerSim::spawn("127.0.0.1:0", config).unwrap();
    let socket = client(&controller);
    exchange(&socket, &null().encode()).unwrap();
    // Wait for the controller to notice the silence (it polls every 5 ms).
    let deadline = Instant::now() + Duration::from_secs(5);
    while controller.status().alarm != alarm::TIMEOUT {
        assert!(Instant::now() < deadline, "no timeout alarm");
        std::thread::sleep(Duration::from_millis(5));
    }
    let reply = MxtPacket::decode_reply(&exchange(&socket, &null().encode()).unwrap()).unwrap();
    assert_eq!(reply.reserve, alarm::TIMEOUT);
}
