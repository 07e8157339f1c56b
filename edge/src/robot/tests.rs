use super::*;
use vtp_sim::controller::{ControllerConfig, ControllerSim, alarm};

fn wait_until(what: &str, done: impl FnMut() -> bool) {
    vtp_bus::wait::until_blocking(Duration::from_secs(10), Duration::from_millis(2), done)
        .unwrap_or_else(|timed_out| panic!("waiting for {what}: {timed_out}"));
}

#[test]
fn limiter_respects_speed_and_acceleration_and_stops_on_target() {
    let mut limiter = MotionLimiter {
        position: [0.0; 3],
        velocity: [0.0; 3],
    };
    let (dt, speed, accel) = (0.0071, 200.0, 1000.0);
    let mut previous = limiter;
    for cycle in 0..2000 {
        limiter.step([100.0, 0.0, 0.0], dt, speed, accel);
        let velocity = norm(limiter.velocity);
        assert!(velocity <= speed + 1e-3, "cycle {cycle}: speed {velocity}");
        let change = norm(sub(limiter.velocity, previous.velocity));
        let landed = limiter.position == [100.0, 0.0, 0.0] && previous.position != limiter.position;
        let bound = if landed { 2.0 } else { 1.0 } * accel * dt + 1e-3;
        assert!(
            change <= bound,
            "cycle {cycle}: acceleration {}",
            change / dt
        );
        assert!(
            limiter.position[0] <= 100.0 + 1e-4,
            "overshoot at cycle {cycle}"
        );
        previous = limiter;
    }
    assert_eq!(limiter.position, [100.0, 0.0, 0.0]);
    assert_eq!(limiter.velocity, [0.0; 3]);
}

#[test]
fn moves_the_simulated_arm_without_tripping_the_controller() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let home = ControllerConfig::default().home;
    let driver = RobotDriver::connect(controller.local_addr(), DriverConfig::default()).unwrap();
    let status = driver.status();
    assert_eq!((status.feedback.x, status.feedback.y), (home.x, home.y));
    let target = [home.x + 100.0, home.y + 40.0, home.z];
    driver.set_target(target).unwrap();
    wait_until("the arm to reach the target", || {
        let status = driver.status();
        status.commanded_mm == target && (status.feedback.x - target[0]).abs() < 1e-3
    });
    assert_eq!(controller.status().alarm, alarm::NONE);
    assert_eq!(controller.hand_mm(), [target[0], target[1]]);
    let last = driver.stop().unwrap();
    assert!(last.stopped && last.cycles > 50);
    wait_until("the controller to see END", || {
        !controller.status().in_session
    });
}

#[test]
fn a_controller_alarm_stops_the_driver_with_a_clear_error() {
    // The driver is allowed to go faster than the controller: overspeed.
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let config = DriverConfig {
        max_speed_mm_s: 3000.0,
        max_accel_mm_s2: 1e6,
        ..DriverConfig::default()
    };
    let driver = RobotDriver::connect(controller.local_addr(), config).unwrap();
    let home = ControllerConfig::default().home;
    driver.set_target([home.x + 100.0, home.y, home.z]).unwrap();
    wait_until("the driver to stop", || driver.fault().is_some());
    let error = driver.fault().unwrap();
    assert_eq!(
        error,
        DriverError::Alarm {
            code: alarm::OVERSPEED
        }
    );
    assert!(error.to_string().contains("overspeed") && error.to_string().contains("teach pendant"));
    assert_eq!(
        driver.set_target([home.x, home.y, home.z]),
        Err(error.clone())
    );
    assert_eq!(driver.stop(), Err(error));
}

#[test]
fn a_dead_link_stops_the_driver() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let driver = RobotDriver::connect(controller.local_addr(), DriverConfig::default()).unwrap();
    wait_until("cycles to run", || driver.status().cycles > 10);
    controller.shutdown();
    wait_until("the driver to notice", || driver.fault().is_some());
    let error = driver.fault().unwrap();
    assert!(
        matches!(error, DriverError::LinkLost { lost: 5, .. }),
        "{error}"
    );
    assert!(driver.status().stopped);
}

#[test]
fn legacy_64_byte_packets_work_end_to_end() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let config = DriverConfig {
        legacy_packets: true,
        ..DriverConfig::default()
    };
    let driver = RobotDriver::connect(controller.local_addr(), config).unwrap();
    let home = ControllerConfig::default().home;
    let target = [home.x + 10.0, home.y, home.z];
    driver.set_target(target).unwrap();
    wait_until("the move", || driver.status().commanded_mm == target);
    wait_until("feedback", || {
        (driver.status().feedback.x - target[0]).abs() < 1e-3
    });
    driver.stop().unwrap();
}

#[test]
fn no_controller_is_a_clear_error() {
    // A socket that never answers.
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let error = RobotDriver::connect(silent.local_addr().unwrap(), DriverConfig::default())
        .err()
        .expect("no controller");
    assert!(matches!(error, DriverError::NoController { .. }));
    assert!(
        error.to_string().contains("real-time external control"),
        "{error}"
    );
}

#[test]
fn halt_stops_moves_within_one_cycle_and_holds() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let driver = RobotDriver::connect(controller.local_addr(), DriverConfig::default()).unwrap();
    let home = ControllerConfig::default().home;
    driver.set_target([home.x + 200.0, home.y, home.z]).unwrap();
    wait_until("motion", || driver.status().speed_mm_s > 50.0);
    driver.halt();
    let moves_at_halt = controller.status().moves;
    let cycles_at_halt = driver.status().cycles;
    wait_until("a few cycles", || {
        driver.status().cycles > cycles_at_halt + 5
    });
    // At most the MOVE of the cycle in progress went out after halt().
    assert!(controller.status().moves <= moves_at_halt + 1);
    let held = controller.hand_mm();
    wait_until("more cycles", || {
        driver.status().cycles > cycles_at_halt + 10
    });
    assert_eq!(controller.hand_mm(), held, "the arm must hold");
    assert_eq!(controller.status().alarm, alarm::NONE);
    driver.stop().unwrap();
}

#[test]
fn late_replies_count_as_lost_and_stop_the_driver() {
    // A controller that answers the first packet at once and every later
    // one 40 ms late (the driver waits 20 ms).
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let address = socket.local_addr().unwrap();
    let responder = std::thread::spawn(move || {
        let mut buffer = [0u8; 512];
        let mut answered = 0u32;
        socket
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        while let Ok((length, peer)) = socket.recv_from(&mut buffer) {
            let Ok(command) = MxtPacket::decode_command(&buffer[..length]) else {
                continue;
            };
            if command.command == Command::End {
                break;
            }
            answered += 1;
            if answered > 1 {
                std::thread::sleep(Duration::from_millis(40));
            }
            // The reply echoes the command's counter, as the controller's does.
            let mut reply = command;
            reply.payload = Payload::Pose(ControllerConfig::default().home);
            let _ = socket.send_to(&reply.encode(), peer);
        }
    });
    let driver = RobotDriver::connect(address, DriverConfig::default()).unwrap();
    wait_until("the driver to give up", || driver.fault().is_some());
    assert!(
        matches!(
            driver.fault(),
            Some(DriverError::LinkLost {
                lost: 5,
                timeout_ms: 20
            })
        ),
        "{:?}",
        driver.fault()
    );
    assert!(driver.status().lost_replies >= 5);
    drop(driver);
    responder.join().unwrap();
}

#[test]
fn a_target_out_of_reach_is_refused_before_the_arm_moves() {
    // The controller simulator enforces the same envelope.
    let sim = ControllerConfig::default();
    assert_eq!(
        (sim.min_reach_mm, sim.reach_mm),
        (RV1A_REACH.min_radius_mm, RV1A_REACH.max_radius_mm)
    );
    let controller = ControllerSim::spawn("127.0.0.1:0", sim.clone()).unwrap();
    let driver = RobotDriver::connect(controller.local_addr(), DriverConfig::default()).unwrap();
    for target in [
        [1000.0, 1000.0, 24.0],
        [50.0, 0.0, 24.0],
        [300.0, 0.0, 500.0],
    ] {
        let error = driver.set_target(target).unwrap_err();
        assert!(matches!(error, DriverError::OutOfReach { .. }), "{error}");
        assert!(error.to_string().contains("120-418 mm"), "{error}");
    }
    // Still in control, nothing moved, no alarm.
    assert_eq!(driver.fault(), None);
    let cycles = driver.status().cycles;
    wait_until("a few cycles", || driver.status().cycles > cycles + 5);
    // (The driver's MOVEs each cycle hold the hand where it was.)
    let home = sim.home;
    assert_eq!(controller.hand_mm(), [home.x, home.y]);
    assert_eq!(controller.status().alarm, alarm::NONE);
    driver.stop().unwrap();
}

#[test]
fn a_real_time_driver_cycles_at_real_time_priority_where_the_process_may() {
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let lockstep = DriverConfig {
        real_time: false,
        ..DriverConfig::default()
    };
    let driver = RobotDriver::connect(controller.local_addr(), lockstep).unwrap();
    wait_until("a few lockstep cycles", || driver.status().cycles > 3);
    assert!(!driver.runs_real_time(), "a lockstep driver never asks");
    driver.stop().unwrap();
    // Whether this process may schedule a thread SCHED_FIFO at all (root
    // in a container can lack CAP_SYS_NICE): tried on a scratch thread.
    let allowed = std::thread::spawn(|| {
        let parameters = libc::sched_param { sched_priority: 1 };
        // SAFETY: the calling thread, parameters outliving the call.
        let error = unsafe {
            libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &parameters)
        };
        error == 0
    })
    .join()
    .unwrap();
    if !allowed {
        eprintln!(
            "SKIPPED: this process may not use SCHED_FIFO (no CAP_SYS_NICE); the driver says so and cycles on"
        );
        return;
    }
    let driver = RobotDriver::connect(controller.local_addr(), DriverConfig::default()).unwrap();
    wait_until("the cycle thread to take real-time priority", || {
        driver.runs_real_time()
    });
    assert!(driver.status().cycles < 1000);
    driver.stop().unwrap();
}
