//! The simulated cell's camera (the `sim` feature).

use super::{CameraError, CameraSource, CaptureInfo};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use vtp_proto::ImageSize;
use vtp_sim::camera::{HEIGHT, WIDTH};
use vtp_sim::cell::SimCell;
use vtp_sim::controller::ControllerSim;
use vtp_sim::world::FRAME_RATE_HZ;

/// How long before delivery a wall-clock simulated frame is rendered (the
/// render takes about 2 ms; the simulator's budget is 5).
const WALL_CLOCK_EXPOSURE: Duration = Duration::from_millis(6);

/// How long a lockstep simulated camera waits for the controller's cycles
/// before it reports no frame (a hung cell still stops).
pub const LOCKSTEP_FRAME_TIMEOUT: Duration = Duration::from_secs(5);

/// The simulated cell's camera. Its clock is the controller simulator's
/// servo cycles: a frame is due every 1/30 s of cycles, and before it is
/// taken the world advances that 1/30 s with the hand where the controller
/// has commanded it. Driven by a real-time client it runs at 30 Hz; driven
/// as fast as possible, the whole cell runs faster than real time.
pub struct SimCamera {
    cell: Arc<Mutex<SimCell>>,
    controller: Arc<ControllerSim>,
    /// Wall-clock 30 Hz instead of the controller's cycles.
    wall_clock: Option<std::time::Instant>,
    cycles_per_frame: f64,
    next_frame_cycle: f64,
    frames: u64,
    timeout: Duration,
}

impl SimCamera {
    /// A camera on this cell, clocked by this controller.
    ///
    /// A frame waits for the driver's cycles, and a loaded machine (the
    /// test suite's parallel cells on two cores) can hold the driver's
    /// thread off for longer than a second: [`LOCKSTEP_FRAME_TIMEOUT`].
    pub fn new(cell: Arc<Mutex<SimCell>>, controller: Arc<ControllerSim>) -> SimCamera {
        let cycles_per_frame = 1.0 / (FRAME_RATE_HZ as f64 * controller.cycle().as_secs_f64());
        let now = controller.status().cycles as f64;
        SimCamera {
            cell,
            controller,
            wall_clock: None,
            cycles_per_frame,
            next_frame_cycle: now + cycles_per_frame,
            frames: 0,
            timeout: LOCKSTEP_FRAME_TIMEOUT,
        }
    }
}

impl SimCamera {
    /// Frames at 30 Hz of wall-clock time, like a free-running camera
    /// beside a real-time controller (the world follows the controller at
    /// each frame).
    pub fn wall_clock(mut self) -> SimCamera {
        self.wall_clock = Some(std::time::Instant::now());
        self
    }
}

impl CameraSource for SimCamera {
    fn name(&self) -> &str {
        "simulated camera"
    }

    fn image(&self) -> ImageSize {
        ImageSize {
            width: WIDTH as u32,
            height: HEIGHT as u32,
        }
    }

    fn capture(&mut self, frame: &mut [u8]) -> Result<CaptureInfo, CameraError> {
        if frame.len() != WIDTH * HEIGHT {
            return Err(CameraError::BufferSize {
                source_name: self.name().into(),
                found: frame.len(),
                expected: WIDTH * HEIGHT,
            });
        }
        let mut deliver_at = None;
        if let Some(started) = self.wall_clock {
            // Like a real camera, the frame is exposed shortly before it is
            // delivered: render WALL_CLOCK_EXPOSURE ahead, deliver on time.
            let due =
                started + Duration::from_secs_f64((self.frames + 1) as f64 / FRAME_RATE_HZ as f64);
            if let Some(wait) =
                (due - WALL_CLOCK_EXPOSURE).checked_duration_since(std::time::Instant::now())
            {
                std::thread::sleep(wait);
            }
            deliver_at = Some(due);
        } else {
            // A frame's worth of cycles after this request at least: the
            // target the loop set since the last frame has then been driven
            // for that long, not for however few cycles the driver happened
            // to run (between frames it runs on slowly, one cycle per
            // `LOCKSTEP_REPLY_HOLD`), so the hand in the frame does not
            // depend on the process's timing.
            let now = self.controller.status().cycles as f64;
            self.next_frame_cycle = self.next_frame_cycle.max(now + self.cycles_per_frame);
            let due = self.next_frame_cycle.ceil() as u64;
            // The cycles between frames are asked for, not run ahead.
            self.controller.demand_cycles(due);
            if self.controller.wait_for_cycles(due, self.timeout) < due {
                return Err(CameraError::Timeout {
                    source_name: self.name().into(),
                    waited_ms: self.timeout.as_millis() as u64,
                });
            }
            self.next_frame_cycle += self.cycles_per_frame;
        }
        {
            let mut cell = self.cell.lock().unwrap_or_else(PoisonError::into_inner);
            cell.follow(&self.controller);
            cell.capture(frame);
        }
        if let Some(due) = deliver_at
            && let Some(wait) = due.checked_duration_since(std::time::Instant::now())
        {
            std::thread::sleep(wait);
        }
        let info = CaptureInfo {
            sequence: self.frames,
            capture_ns: (self.frames as f64 * 1e9 / FRAME_RATE_HZ as f64) as u64,
        };
        self.frames += 1;
        Ok(info)
    }
}
