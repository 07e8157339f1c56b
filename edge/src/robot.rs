//! The RV-1A driver: MELFA real-time external control (MXT) over UDP.
//!
//! [`RobotDriver::connect`] reads the current pose with a NULL packet, then
//! a dedicated thread sends one MOVE per controller cycle (about 7.1 ms)
//! with an absolute target, and END when stopped. The 30 Hz loop only hands
//! it targets ([`RobotDriver::set_target`], which never blocks on the
//! network). Between targets the driver moves the commanded position with
//! bounded speed and acceleration, starting from the pose read back, so the
//! controller's overspeed alarm never trips from our side.
//!
//! It stops safely (END, no further motion) and keeps the reason when:
//! the controller reports an alarm, replies are lost or late
//! `max_lost_replies` cycles in a row, or the arm does not follow the
//! command (following error).

use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use vtp_proto::mxt::{Command, DataType, Monitor, MxtPacket, PACKET_LEN, Payload, Pose};

/// How the driver talks to the controller and moves the arm.
#[derive(Clone, Debug, PartialEq)]
pub struct DriverConfig {
    /// Controller cycle: one MOVE per cycle.
    pub cycle: Duration,
    /// Speed limit of the commanded position, mm/s.
    pub max_speed_mm_s: f32,
    /// Acceleration limit, mm/s^2.
    pub max_accel_mm_s2: f32,
    /// A reply later than this counts as lost.
    pub reply_timeout: Duration,
    /// This many lost replies in a row stop the driver.
    pub max_lost_replies: u32,
    /// Feedback farther than this from the command stops the driver, mm.
    pub max_following_error_mm: f32,
    /// Send 64-byte packets (pre-H7 firmware).
    pub legacy_packets: bool,
    /// One packet per `cycle` of wall-clock time, as a real controller
    /// needs. Off: the next packet as soon as the reply is in, for a
    /// simulated controller whose clock is the packet count (the whole
    /// simulated cell then runs faster than real time, consistently), with
    /// `max_accel_mm_s2` raised to [`LOCKSTEP_MAX_ACCEL_MM_S2`].
    pub real_time: bool,
}

impl Default for DriverConfig {
    fn default() -> Self {
        DriverConfig {
            cycle: Duration::from_micros(7100),
            max_speed_mm_s: 200.0,
            max_accel_mm_s2: 1000.0,
            reply_timeout: Duration::from_millis(20),
            max_lost_replies: 5,
            max_following_error_mm: 10.0,
            legacy_packets: false,
            real_time: true,
        }
    }
}

/// Acceleration limit of a driver that is not real-time (`real_time:
/// false`, a lockstep simulated cell): it settles on a taught step (1.5 mm,
/// 1.8 mm at most after the envelope clamp) within 4 cycles, fewer than a
/// frame's 4.7, so where the hand is in each frame does not depend on how
/// many cycles the driver managed between frames. With the real 1000 mm/s^2
/// a 1.5 mm step from rest takes 11 cycles, and lockstep runs differed
/// with the machine's load.
pub const LOCKSTEP_MAX_ACCEL_MM_S2: f32 = 20_000.0;

/// Why the driver stopped or could not start.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error("cannot use the UDP socket for {controller}: {reason}")]
    Socket { controller: String, reason: String },
    #[error(
        "no reply from the controller at {controller} to the first NULL packet within {timeout_ms} ms: is it on, in real-time external control mode, and reachable?"
    )]
    NoController { controller: String, timeout_ms: u64 },
    #[error(
        "the controller reports alarm {code}{}: the arm stopped; clear the alarm on the teach pendant before moving again",
        alarm_name(*code)
    )]
    Alarm { code: u16 },
    #[error(
        "lost contact with the controller: {lost} replies in a row missing or later than {timeout_ms} ms; the arm was stopped"
    )]
    LinkLost { lost: u32, timeout_ms: u64 },
    #[error(
        "the arm does not follow: feedback is {error_mm:.1} mm from the command (limit {limit_mm} mm); stopped"
    )]
    Following { error_mm: f32, limit_mm: f32 },
    #[error("target {target:?} is not a finite position")]
    BadTarget { target: [f32; 3] },
    #[error(
        "target x {:.1} y {:.1} z {:.1} mm is outside the RV-1A's reach: {:.0}-{:.0} mm from the base axis horizontally (this one is {:.1} mm) and {:.0}-{:.0} mm high; nothing was moved",
        target[0], target[1], target[2],
        RV1A_REACH.min_radius_mm, RV1A_REACH.max_radius_mm, target[0].hypot(target[1]),
        RV1A_REACH.min_z_mm, RV1A_REACH.max_z_mm
    )]
    OutOfReach { target: [f32; 3] },
}

/// The positions an arm can reach, in its base frame (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reach {
    /// Nearest horizontal distance from the base axis (the arm cannot fold
    /// closer).
    pub min_radius_mm: f32,
    /// Farthest horizontal distance from the base axis (the arm stretched).
    pub max_radius_mm: f32,
    /// Lowest hand height.
    pub min_z_mm: f32,
    /// Highest hand height.
    pub max_z_mm: f32,
}

/// The RV-1A's envelope as its controller enforces it (a target outside
/// trips the workspace alarm; the controller simulator uses the same
/// figures): 418 mm reach.
pub const RV1A_REACH: Reach = Reach {
    min_radius_mm: 120.0,
    max_radius_mm: 418.0,
    min_z_mm: 0.0,
    max_z_mm: 450.0,
};

impl Reach {
    /// Whether the hand can be at `target_mm` (x, y, z).
    pub fn contains(&self, target_mm: [f32; 3]) -> bool {
        let radius = target_mm[0].hypot(target_mm[1]);
        (self.min_radius_mm..=self.max_radius_mm).contains(&radius)
            && (self.min_z_mm..=self.max_z_mm).contains(&target_mm[2])
    }
}

fn alarm_name(code: u16) -> &'static str {
    match code {
        1 => " (overspeed)",
        2 => " (outside the workspace)",
        3 => " (communication timeout)",
        _ => "",
    }
}

/// What the driver knows now.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverStatus {
    /// Pose read back from the controller (feedback).
    pub feedback: Pose,
    /// Position the driver last commanded, mm.
    pub commanded_mm: [f32; 3],
    /// Position the driver is heading to, mm.
    pub target_mm: [f32; 3],
    /// Commanded speed, mm/s.
    pub speed_mm_s: f32,
    /// MOVE packets sent.
    pub cycles: u64,
    /// Replies missing or late (all time).
    pub lost_replies: u64,
    /// The driver has stopped (END sent).
    pub stopped: bool,
    /// Real-time cycles sent more than one full cycle after their deadline.
    pub missed_cycles: u64,
    /// Latest a packet left after its deadline, microseconds.
    pub max_lateness_us: u64,
}

struct Shared {
    /// Latest target from the control loop.
    target: Mutex<[f32; 3]>,
    status: Mutex<DriverStatus>,
    fault: Mutex<Option<DriverError>>,
    stop: AtomicBool,
    /// Emergency hold: from the next cycle on, only NULL packets.
    halted: AtomicBool,
    /// When `halt` was called and when the last MOVE left (for the
    /// emergency-stop latency).
    halt_timing: Mutex<(Option<Instant>, Option<Instant>)>,
    /// The cycle thread got real-time scheduling (see
    /// [`RobotDriver::runs_real_time`]).
    real_time_scheduling: AtomicBool,
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A connection to one controller, with its cycle thread.
pub struct RobotDriver {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    controller: SocketAddr,
}

impl RobotDriver {
    /// Reads the pose with NULL and starts the cycle thread holding it.
    pub fn connect(
        controller: impl ToSocketAddrs,
        config: DriverConfig,
    ) -> Result<RobotDriver, DriverError> {
        let socket_error = |controller: &str, error: std::io::Error| DriverError::Socket {
            controller: controller.to_owned(),
            reason: error.to_string(),
        };
        let controller = controller
            .to_socket_addrs()
            .map_err(|e| socket_error("?", e))?
            .next()
            .ok_or_else(|| DriverError::Socket {
                controller: "?".into(),
                reason: "address resolves to nothing".into(),
            })?;
        let name = controller.to_string();
        let local = if controller.is_ipv4() {
            "0.0.0.0:0"
        } else {
            "[::]:0"
        };
        let config = if config.real_time {
            config
        } else {
            DriverConfig {
                max_accel_mm_s2: config.max_accel_mm_s2.max(LOCKSTEP_MAX_ACCEL_MM_S2),
                ..config
            }
        };
        let socket = UdpSocket::bind(local).map_err(|e| socket_error(&name, e))?;
        socket
            .connect(controller)
            .map_err(|e| socket_error(&name, e))?;
        socket
            .set_read_timeout(Some(config.reply_timeout))
            .map_err(|e| socket_error(&name, e))?;

        let mut link = Link {
            socket,
            config: config.clone(),
            sent: 0,
        };
        // A few tries: the first datagram can be lost too.
        let attempts = 5;
        let mut first = None;
        for _ in 0..attempts {
            let packet = link.packet(Command::Null, None);
            if let Ok(Some(reply)) = link.exchange(&packet) {
                first = Some(reply);
                break;
            }
        }
        let Some(first) = first else {
            return Err(DriverError::NoController {
                controller: name,
                timeout_ms: config.reply_timeout.as_millis() as u64 * attempts,
            });
        };
        if first.reserve != 0 {
            return Err(DriverError::Alarm {
                code: first.reserve,
            });
        }
        let feedback = feedback_pose(&first).unwrap_or_default();
        let start = [feedback.x, feedback.y, feedback.z];
        let shared = Arc::new(Shared {
            target: Mutex::new(start),
            status: Mutex::new(DriverStatus {
                feedback,
                commanded_mm: start,
                target_mm: start,
                speed_mm_s: 0.0,
                cycles: 0,
                lost_replies: 0,
                stopped: false,
                missed_cycles: 0,
                max_lateness_us: 0,
            }),
            fault: Mutex::new(None),
            stop: AtomicBool::new(false),
            halted: AtomicBool::new(false),
            halt_timing: Mutex::new((None, None)),
            real_time_scheduling: AtomicBool::new(false),
        });
        let thread = std::thread::Builder::new()
            .name("rv1a-mxt-cycle".into())
            .spawn({
                let shared = Arc::clone(&shared);
                move || cycle_loop(link, shared, feedback)
            })
            .map_err(|e| socket_error(&name, e))?;
        Ok(RobotDriver {
            shared,
            thread: Some(thread),
            controller,
        })
    }

    /// The controller's address.
    pub fn controller(&self) -> SocketAddr {
        self.controller
    }

    /// Heads for this absolute position (mm); never blocks on the network.
    /// Fails if the driver has stopped, with the reason.
    pub fn set_target(&self, target_mm: [f32; 3]) -> Result<(), DriverError> {
        if let Some(fault) = self.fault() {
            return Err(fault);
        }
        if !target_mm.iter().all(|v| v.is_finite()) {
            return Err(DriverError::BadTarget { target: target_mm });
        }
        // Refused here, before the arm heads there: the controller would
        // only raise its workspace alarm once the arm reached the limit.
        if !RV1A_REACH.contains(target_mm) {
            return Err(DriverError::OutOfReach { target: target_mm });
        }
        *lock(&self.shared.target) = target_mm;
        Ok(())
    }

    /// Whether the cycle thread runs at real-time priority (`SCHED_FIFO`):
    /// a real-time driver asks for it as its thread starts and gets it as
    /// root or with `CAP_SYS_NICE`; a lockstep one never asks.
    pub fn runs_real_time(&self) -> bool {
        self.shared.real_time_scheduling.load(Ordering::SeqCst)
    }

    /// Current status.
    pub fn status(&self) -> DriverStatus {
        *lock(&self.shared.status)
    }

    /// Emergency stop: no MOVE leaves the driver after the cycle in
    /// progress; the arm holds where it was last commanded, the link stays
    /// up (NULL packets) until [`stop`](Self::stop). Targets are ignored
    /// from now on.
    pub fn halt(&self) {
        lock(&self.shared.halt_timing)
            .0
            .get_or_insert_with(Instant::now);
        self.shared.halted.store(true, Ordering::SeqCst);
    }

    /// Ends a halt on the operator's decision (a takeover of a playback
    /// that stopped): the arm stays where it held, and targets are
    /// followed again from there. The target is set to the held pose
    /// before the halt ends, so the arm never heads for a target given
    /// before the stop. Fails if the driver has stopped by itself.
    pub fn resume(&self) -> Result<(), DriverError> {
        if let Some(fault) = self.fault() {
            return Err(fault);
        }
        *lock(&self.shared.target) = self.status().commanded_mm;
        *lock(&self.shared.halt_timing) = (None, None);
        self.shared.halted.store(false, Ordering::SeqCst);
        Ok(())
    }

    /// Time from `halt` to the last MOVE that left after it (zero if none
    /// did); `None` before `halt`.
    pub fn halt_latency(&self) -> Option<Duration> {
        let (halted, last_move) = *lock(&self.shared.halt_timing);
        let halted = halted?;
        Some(last_move.map_or(Duration::ZERO, |sent| {
            sent.saturating_duration_since(halted)
        }))
    }

    /// Whether [`halt`](Self::halt) was called.
    pub fn is_halted(&self) -> bool {
        self.shared.halted.load(Ordering::SeqCst)
    }

    /// Why the driver stopped by itself, if it did.
    pub fn fault(&self) -> Option<DriverError> {
        lock(&self.shared.fault).clone()
    }

    /// Sends END and stops the cycle thread; returns the last status, or
    /// the fault that had already stopped the driver.
    pub fn stop(mut self) -> Result<DriverStatus, DriverError> {
        self.stop_thread();
        match self.fault() {
            Some(fault) => Err(fault),
            None => Ok(self.status()),
        }
    }

    fn stop_thread(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for RobotDriver {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

/// The socket side: builds packets, matches replies by their echoed
/// counter.
struct Link {
    socket: UdpSocket,
    config: DriverConfig,
    /// Command packets sent.
    sent: u32,
}

impl Link {
    fn packet(&mut self, command: Command, target: Option<Pose>) -> MxtPacket {
        let mut packet = MxtPacket::new(command);
        packet.recv_type = DataType::Pose;
        if let Some(pose) = target {
            packet.send_type = DataType::Pose;
            packet.payload = Payload::Pose(pose);
        }
        self.sent = self.sent.wrapping_add(1);
        packet.c_count = self.sent;
        packet.monitors = if self.config.legacy_packets {
            None
        } else {
            Some([
                Monitor::request(DataType::FeedbackPose),
                Monitor::EMPTY,
                Monitor::EMPTY,
            ])
        };
        packet
    }

    /// Sends and waits for a fresh reply (None: lost or late).
    fn exchange(&mut self, packet: &MxtPacket) -> std::io::Result<Option<MxtPacket>> {
        let mut bytes = [0u8; PACKET_LEN];
        let length = packet.encode_into(&mut bytes);
        self.socket.send(&bytes[..length])?;
        let deadline = Instant::now() + self.config.reply_timeout;
        let mut buffer = [0u8; PACKET_LEN + 1];
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.socket.set_read_timeout(Some(deadline - now))?;
            match self.socket.recv(&mut buffer) {
                Ok(length) => match MxtPacket::decode_reply(&buffer[..length]) {
                    Ok(reply) => {
                        if reply.c_count != packet.c_count {
                            continue; // a late reply to an earlier packet
                        }
                        return Ok(Some(reply));
                    }
                    Err(_) => continue, // malformed: keep waiting for a good one
                },
                Err(error)
                    if matches!(
                        error.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    return Ok(None);
                }
                // ICMP "port unreachable" surfaces as a receive error:
                // the same as no reply.
                Err(_) => return Ok(None),
            }
        }
    }
}

fn feedback_pose(reply: &MxtPacket) -> Option<Pose> {
    reply
        .monitors
        .and_then(|monitors| {
            monitors
                .iter()
                .find(|m| m.kind == DataType::FeedbackPose)
                .and_then(|m| m.payload.pose())
        })
        .or_else(|| reply.payload.pose())
}

/// Speed- and acceleration-limited motion of the commanded point: the
/// speed never exceeds the limit, the velocity changes by at most
/// `max_accel * dt` per cycle (at most twice that in the cycle that lands
/// on the target), and the target is never overshot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionLimiter {
    /// Commanded position, mm.
    pub position: [f32; 3],
    /// Commanded velocity, mm/s.
    pub velocity: [f32; 3],
}

impl MotionLimiter {
    /// One cycle of `dt` seconds towards `target`.
    pub fn step(&mut self, target: [f32; 3], dt: f32, max_speed: f32, max_accel: f32) {
        let remaining = sub(target, self.position);
        let distance = norm(remaining);
        let speed_now = norm(self.velocity);
        if distance < 1e-4 && speed_now < max_accel * dt {
            self.position = target;
            self.velocity = [0.0; 3];
            return;
        }
        // Fastest speed from which decelerating by `max_accel * dt` per
        // cycle stops exactly at the target: n cycles of braking cover
        // a dt^2 n (n + 1) / 2.
        let braking = max_accel * dt * dt;
        let cycles_to_stop = (0.25 + 2.0 * distance / braking).sqrt() - 0.5;
        let stopping_speed = cycles_to_stop * max_accel * dt;
        let desired_speed = max_speed.min(stopping_speed);
        let direction = if distance > 0.0 {
            scale(remaining, 1.0 / distance)
        } else {
            [0.0; 3]
        };
        let desired = scale(direction, desired_speed);
        let change = sub(desired, self.velocity);
        let change_norm = norm(change);
        let allowed = max_accel * dt;
        let change = if change_norm > allowed {
            scale(change, allowed / change_norm)
        } else {
            change
        };
        self.velocity = add(self.velocity, change);
        let step = scale(self.velocity, dt);
        if norm(step) >= distance || distance <= braking {
            // The last step: the braking schedule leaves at most two
            // quanta of speed (2 * max_accel * dt), dropped here at once.
            self.position = target;
            self.velocity = [0.0; 3];
        } else {
            self.position = add(self.position, step);
        }
    }
}

fn cycle_loop(mut link: Link, shared: Arc<Shared>, start: Pose) {
    let config = link.config.clone();
    if config.real_time && raise_to_real_time() {
        shared.real_time_scheduling.store(true, Ordering::SeqCst);
    }
    let dt = config.cycle.as_secs_f32();
    let mut limiter = MotionLimiter {
        position: [start.x, start.y, start.z],
        velocity: [0.0; 3],
    };
    let mut lost_in_a_row = 0u32;
    let mut next = Instant::now();
    let fault = loop {
        if shared.stop.load(Ordering::SeqCst) {
            break None;
        }
        next += config.cycle;
        let target = *lock(&shared.target);
        let lateness = Instant::now().saturating_duration_since(next - config.cycle);
        let packet = if shared.halted.load(Ordering::SeqCst) {
            // Hold: the controller keeps the last commanded pose.
            limiter.velocity = [0.0; 3];
            link.packet(Command::Null, None)
        } else {
            limiter.step(target, dt, config.max_speed_mm_s, config.max_accel_mm_s2);
            let command = Pose {
                x: limiter.position[0],
                y: limiter.position[1],
                z: limiter.position[2],
                ..start
            };
            link.packet(Command::Move, Some(command))
        };
        if packet.command == Command::Move {
            lock(&shared.halt_timing).1 = Some(Instant::now());
        }
        let reply = link.exchange(&packet).ok().flatten();
        let mut status = lock(&shared.status);
        status.cycles += 1;
        if config.real_time {
            status.max_lateness_us = status.max_lateness_us.max(lateness.as_micros() as u64);
            if lateness > config.cycle {
                status.missed_cycles += 1;
            }
        }
        status.commanded_mm = limiter.position;
        status.target_mm = target;
        status.speed_mm_s = norm(limiter.velocity);
        match reply {
            None => {
                status.lost_replies += 1;
                lost_in_a_row += 1;
                if lost_in_a_row >= config.max_lost_replies {
                    break Some(DriverError::LinkLost {
                        lost: lost_in_a_row,
                        timeout_ms: config.reply_timeout.as_millis() as u64,
                    });
                }
            }
            Some(reply) => {
                lost_in_a_row = 0;
                if let Some(pose) = feedback_pose(&reply) {
                    status.feedback = pose;
                }
                if reply.reserve != 0 {
                    break Some(DriverError::Alarm {
                        code: reply.reserve,
                    });
                }
                let feedback = [status.feedback.x, status.feedback.y, status.feedback.z];
                let error_mm = norm(sub(feedback, limiter.position));
                if error_mm > config.max_following_error_mm {
                    break Some(DriverError::Following {
                        error_mm,
                        limit_mm: config.max_following_error_mm,
                    });
                }
            }
        }
        drop(status);
        let now = Instant::now();
        if !config.real_time {
            next = now;
        } else if next > now {
            std::thread::sleep(next - now);
        } else {
            // Fell behind (a slow reply): do not try to catch up in a burst.
            next = now;
        }
    };
    // Stop: tell the controller, whatever happened.
    let end = link.packet(Command::End, None);
    let _ = link.exchange(&end);
    lock(&shared.status).stopped = true;
    if let Some(fault) = fault {
        *lock(&shared.fault) = Some(fault);
    }
}

/// Real-time priority of the MXT cycle thread (`SCHED_FIFO`, 1-99): above
/// every ordinary thread (the policy step's, the camera's, the
/// simulator's), below the kernel's own real-time work. The thread sleeps
/// between cycles and blocks on the controller's reply, so it never holds
/// a core for long.
const CYCLE_THREAD_PRIORITY: i32 = 50;

/// Moves the calling thread (the MXT cycle) to real-time scheduling, so
/// that the policy step's threads and anything else on the machine cannot
/// delay a cycle (the controller alarms on a missing one). Without the
/// right to (not root, no `CAP_SYS_NICE`), it says so once and the cycle
/// runs at normal priority. Returns whether it got it.
fn raise_to_real_time() -> bool {
    let parameters = libc::sched_param {
        sched_priority: CYCLE_THREAD_PRIORITY,
    };
    // SAFETY: pthread_self is the calling thread, and the parameters
    // outlive the call.
    let error =
        unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &parameters) };
    if error == 0 {
        tracing::info!(
            priority = CYCLE_THREAD_PRIORITY,
            "the MXT cycle thread runs at real-time priority (SCHED_FIFO)"
        );
        true
    } else {
        tracing::warn!(
            error = %std::io::Error::from_raw_os_error(error),
            "the MXT cycle thread runs at normal priority, so a busy machine can delay its \
             cycles: run as root, or give the binary the right to real-time scheduling \
             (sudo setcap cap_sys_nice+ep \"$(command -v vtp)\")"
        );
        false
    }
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn norm(a: [f32; 3]) -> f32 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

#[cfg(test)]
mod tests;
