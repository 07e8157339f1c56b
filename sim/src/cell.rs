//! A whole simulated cell: world, camera, lamps and the pace of time.
//!
//! The product sees the cell only through its interfaces: it commands the
//! hand through the MXT controller simulator (the cell follows
//! [`ControllerSim::hand_mm`]) and reads frames from [`SimCell::capture`]
//! (behind the edge's camera source). Ground truth is for evaluation only.

use crate::camera::{Camera, CameraConfig, HEIGHT, WIDTH};
use crate::controller::ControllerSim;
use crate::lamps::Lamps;
use crate::world::{BlockPose, FRAME_RATE_HZ, World, WorldConfig};
use std::time::{Duration, Instant};

/// How simulated time relates to wall-clock time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pacing {
    /// As fast as the computer allows (teaching and evaluation runs).
    AsFastAsPossible,
    /// One frame per 1/30 s of wall-clock time, on absolute deadlines so
    /// that late frames do not accumulate drift.
    RealTime,
}

/// What the evaluation camera saw when a frame was captured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundTruth {
    /// Frame number.
    pub frame: u64,
    /// Block pose.
    pub block: BlockPose,
    /// Hand position, mm.
    pub hand_mm: [f32; 2],
}

/// World + camera + pacing.
pub struct SimCell {
    world: World,
    camera: Camera,
    pacing: Pacing,
    started: Option<Instant>,
    frames: u64,
}

impl SimCell {
    /// A cell with the block at `block` and the hand at `hand_mm`.
    pub fn new(
        world: &WorldConfig,
        camera: CameraConfig,
        lamps: Lamps,
        block: BlockPose,
        hand_mm: [f32; 2],
        pacing: Pacing,
    ) -> SimCell {
        SimCell {
            world: World::new(world, block, hand_mm),
            camera: Camera::new(camera, lamps),
            pacing,
            started: None,
            frames: 0,
        }
    }

    /// Switches the lamps (the paper's lighting conditions).
    pub fn set_lamps(&mut self, lamps: Lamps) {
        self.camera.set_lamps(lamps);
    }

    /// The camera frame of the current state into `out` (640 x 480), with
    /// the ground truth at that instant.
    pub fn capture(&mut self, out: &mut [u8]) -> GroundTruth {
        assert_eq!(out.len(), WIDTH * HEIGHT, "frame buffer size");
        self.camera.render_into(&self.world, self.frames, out);
        self.ground_truth()
    }

    /// Ground truth now.
    pub fn ground_truth(&self) -> GroundTruth {
        GroundTruth {
            frame: self.frames,
            block: self.world.block(),
            hand_mm: self.world.hand_mm(),
        }
    }

    /// A person puts the block down at `block` (see [`World::put_block`]).
    pub fn put_block(&mut self, block: BlockPose) {
        self.world.put_block(block);
    }

    /// Advances 1/30 s with the hand moving to `hand_target_mm`; in real
    /// time, first waits for the frame's deadline.
    pub fn advance(&mut self, hand_target_mm: [f32; 2]) {
        if self.pacing == Pacing::RealTime {
            let started = *self.started.get_or_insert_with(Instant::now);
            let deadline =
                started + Duration::from_secs_f64((self.frames + 1) as f64 / FRAME_RATE_HZ as f64);
            let now = Instant::now();
            if deadline > now {
                std::thread::sleep(deadline - now);
            }
        }
        self.world.step(hand_target_mm);
        self.frames += 1;
    }

    /// Advances 1/30 s with the hand where the controller commands it.
    pub fn follow(&mut self, controller: &ControllerSim) {
        self.advance(controller.hand_mm());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::ControllerConfig;
    use std::net::UdpSocket;
    use vtp_proto::mxt::{Command, DataType, MxtPacket, Payload};

    #[test]
    fn the_world_follows_moves_sent_over_udp() {
        let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
        let home = ControllerConfig::default().home;
        let block = BlockPose {
            x_mm: home.x + 45.0,
            y_mm: home.y,
            theta_rad: 0.0,
        };
        let mut cell = SimCell::new(
            &WorldConfig::default(),
            CameraConfig::default(),
            Lamps::original(),
            block,
            [home.x, home.y],
            Pacing::AsFastAsPossible,
        );
        let mut before = vec![0u8; WIDTH * HEIGHT];
        cell.capture(&mut before);

        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket.connect(controller.local_addr()).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_secs(1)))
            .unwrap();
        let mut buffer = [0u8; 512];
        let mut target = home;
        // 60 frames at 30 mm/s, about 4.7 controller cycles per frame.
        for frame in 0..60 {
            for _ in 0..5 {
                target.x += 0.2;
                let mut packet = MxtPacket::new(Command::Move);
                packet.send_type = DataType::Pose;
                packet.recv_type = DataType::Pose;
                packet.payload = Payload::Pose(target);
                socket.send(&packet.encode()).unwrap();
                let length = socket.recv(&mut buffer).unwrap();
                assert_eq!(
                    MxtPacket::decode_reply(&buffer[..length]).unwrap().reserve,
                    0,
                    "frame {frame}"
                );
            }
            cell.follow(&controller);
        }
        let truth = cell.ground_truth();
        assert_eq!(truth.frame, 60);
        assert!((truth.hand_mm[0] - (home.x + 60.0)).abs() < 1e-3);
        // The gap was 45 - 30 - 10 = 5 mm: the hand pushed the block ~55 mm.
        let pushed = truth.block.x_mm - block.x_mm;
        assert!((52.0..58.0).contains(&pushed), "pushed {pushed} mm");
        let mut after = vec![0u8; WIDTH * HEIGHT];
        cell.capture(&mut after);
        assert_ne!(before, after);
    }

    #[test]
    fn real_time_pacing_holds_thirty_frames_per_second() {
        let mut cell = SimCell::new(
            &WorldConfig::default(),
            CameraConfig::default(),
            Lamps::original(),
            BlockPose {
                x_mm: 300.0,
                y_mm: 0.0,
                theta_rad: 0.0,
            },
            [200.0, -100.0],
            Pacing::RealTime,
        );
        let started = Instant::now();
        for _ in 0..6 {
            cell.advance([200.0, -100.0]);
        }
        // Six frame deadlines at 1/30 s: at least 0.2 s must have passed.
        assert!(
            started.elapsed() >= Duration::from_millis(199),
            "{:?}",
            started.elapsed()
        );
    }
}
