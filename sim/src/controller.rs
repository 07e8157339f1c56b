//! A simulated CR1 controller in real-time external control (MXT over UDP).
//!
//! It answers each command packet with a reply, as the controller does once
//! per cycle (about 7.1 ms; pacing is the client's job). Behaviour:
//!
//! - NULL: no motion; the reply carries the current pose (or whatever
//!   `recv_type` asks for). MOVE: the absolute target in the packet
//!   (POSE, JOINT or PULSE) becomes the commanded pose. END: the real-time
//!   session ends; the arm holds its pose.
//! - A MOVE target farther from the last commanded pose than
//!   `max_speed_mm_s` allows in one cycle (with 50 % tolerance) trips the
//!   overspeed alarm; a target outside the RV-1A's reach trips the
//!   workspace alarm. In alarm the arm stops, every reply carries the alarm
//!   number in its `reserve` word, and MOVEs are refused until the alarm is
//!   reset (the teach pendant's reset: [`ControllerSim::reset_alarm`]).
//! - No packet for `timeout` during a session stops the servo
//!   (communication-timeout alarm).
//! - Malformed packets are counted by kind and otherwise ignored.
//! - Reply `c_count` echoes the command's, so a client can match each
//!   reply to its command and recognise late ones; `received` in the
//!   status counts what arrived, so lost commands show as a gap.
//!
//! Joint space is that of a simplified RV-1A: J1 turns the base, J2 and J3
//! are shoulder and elbow in the vertical plane, J5 keeps the tool pointing
//! down, J4 = J6 = 0. The real arm's joint conventions are not modelled;
//! the product commands POSE.

use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use vtp_proto::mxt::{Command, DataType, Monitor, MxtPacket, PACKET_LEN, Payload, Pose};

/// Alarm numbers reported in the reply's `reserve` word.
pub mod alarm {
    /// No alarm.
    pub const NONE: u16 = 0;
    /// A MOVE target jumped farther than the speed limit allows.
    pub const OVERSPEED: u16 = 1;
    /// A MOVE target lies outside the arm's reach.
    pub const WORKSPACE: u16 = 2;
    /// No packet arrived for the timeout period: servo stopped.
    pub const TIMEOUT: u16 = 3;
}

/// Shoulder height of the simplified arm above the table, mm.
const SHOULDER_HEIGHT_MM: f32 = 300.0;
/// Upper arm length, mm.
const UPPER_ARM_MM: f32 = 250.0;
/// Forearm plus wrist to tool tip, projected, mm.
const FOREARM_MM: f32 = 232.0;
/// Motor pulses per joint radian (encoder resolution x gear).
const PULSES_PER_RAD: f32 = 100_000.0;

/// How the simulated controller behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerConfig {
    /// Nominal cycle, for the speed limit per packet.
    pub cycle: Duration,
    /// Speed above which a MOVE trips the overspeed alarm, mm/s.
    pub max_speed_mm_s: f32,
    /// Silence after which the servo stops.
    pub timeout: Duration,
    /// Largest horizontal distance from the base axis, mm (RV-1A: 418).
    pub reach_mm: f32,
    /// Smallest horizontal distance from the base axis, mm.
    pub min_reach_mm: f32,
    /// Pose at power-on.
    pub home: Pose,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            cycle: Duration::from_micros(7100),
            max_speed_mm_s: 500.0,
            timeout: Duration::from_millis(200),
            reach_mm: 418.0,
            min_reach_mm: 120.0,
            home: Pose {
                x: 200.0,
                y: -100.0,
                z: 24.0,
                a: std::f32::consts::PI,
                b: 0.0,
                c: std::f32::consts::PI,
                ..Pose::default()
            },
        }
    }
}

/// Counts of malformed packets, by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PacketErrors {
    /// Not 196 or 64 bytes.
    pub wrong_size: u64,
    /// Unknown command word.
    pub unknown_command: u64,
    /// Unknown data type.
    pub unknown_type: u64,
}

/// What the controller is doing, for tests and for the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControllerStatus {
    /// Commanded pose.
    pub pose: Pose,
    /// Current alarm (see [`alarm`]).
    pub alarm: u16,
    /// Inside a real-time session (first packet seen, no END yet).
    pub in_session: bool,
    /// Command packets received this session.
    pub received: u32,
    /// MOVE packets accepted (all sessions).
    pub moves: u64,
    /// Command packets handled since power-on: the controller's servo
    /// cycles, and so the simulated cell's clock (one cycle = `cycle`).
    pub cycles: u64,
    /// Malformed packets.
    pub errors: PacketErrors,
}

/// The controller's state machine, without sockets.
#[derive(Debug)]
pub struct ControllerState {
    config: ControllerConfig,
    status: ControllerStatus,
    last_packet: Option<Instant>,
}

impl ControllerState {
    /// Powered on at the home pose.
    pub fn new(config: ControllerConfig) -> ControllerState {
        ControllerState {
            status: ControllerStatus {
                pose: config.home,
                alarm: alarm::NONE,
                in_session: false,
                received: 0,
                moves: 0,
                cycles: 0,
                errors: PacketErrors::default(),
            },
            config,
            last_packet: None,
        }
    }

    /// Current status.
    pub fn status(&self) -> ControllerStatus {
        self.status
    }

    /// The teach pendant's reset: clears the alarm.
    pub fn reset_alarm(&mut self) {
        self.status.alarm = alarm::NONE;
    }

    /// Checks the communication timeout; call now and then.
    pub fn tick(&mut self, now: Instant) {
        if let Some(last) = self.last_packet
            && self.status.in_session
            && now.duration_since(last) > self.config.timeout
        {
            self.status.in_session = false;
            self.status.alarm = alarm::TIMEOUT;
        }
    }

    /// Handles received bytes; returns the reply to send, if any.
    pub fn receive(&mut self, bytes: &[u8], now: Instant) -> Option<Vec<u8>> {
        match MxtPacket::decode_command(bytes) {
            Ok(packet) => Some(self.handle(&packet, now).encode()),
            Err(error) => {
                use vtp_proto::mxt::MxtError;
                let errors = &mut self.status.errors;
                match error {
                    MxtError::WrongSize(_) => errors.wrong_size += 1,
                    MxtError::UnknownCommand(_) => errors.unknown_command += 1,
                    MxtError::UnknownType(_) => errors.unknown_type += 1,
                }
                None
            }
        }
    }

    /// Handles one decoded command and builds its reply.
    pub fn handle(&mut self, packet: &MxtPacket, now: Instant) -> MxtPacket {
        self.tick(now);
        if !self.status.in_session {
            self.status.in_session = true;
            self.status.received = 0;
        }
        self.status.received = self.status.received.wrapping_add(1);
        self.status.cycles += 1;
        self.last_packet = Some(now);
        match packet.command {
            Command::Null => {}
            Command::Move => self.apply_move(packet),
            Command::End => self.status.in_session = false,
        }
        let mut reply = *packet;
        reply.reserve = self.status.alarm;
        reply.payload = self.payload(packet.recv_type);
        if let Some(monitors) = &mut reply.monitors {
            for monitor in monitors.iter_mut() {
                *monitor = Monitor {
                    kind: monitor.kind,
                    reserve: 0,
                    payload: self.payload(monitor.kind),
                };
            }
        }
        reply
    }

    fn apply_move(&mut self, packet: &MxtPacket) {
        if self.status.alarm != alarm::NONE {
            return;
        }
        let target = match (packet.send_type, packet.payload) {
            (DataType::Pose, Payload::Pose(pose)) => Some(pose),
            (DataType::Joint, Payload::Joint(joints)) => Some(forward_kinematics(joints)),
            (DataType::Pulse, Payload::Counts(pulses)) => Some(forward_kinematics(
                pulses.map(|p| p as f32 / PULSES_PER_RAD),
            )),
            _ => None,
        };
        let Some(target) = target else { return };
        let current = self.status.pose;
        let jump = ((target.x - current.x).powi(2)
            + (target.y - current.y).powi(2)
            + (target.z - current.z).powi(2))
        .sqrt();
        let allowed = self.config.max_speed_mm_s * self.config.cycle.as_secs_f32() * 1.5;
        let radius = target.x.hypot(target.y);
        if !(jump.is_finite() && jump <= allowed) {
            self.status.alarm = alarm::OVERSPEED;
        } else if !(self.config.min_reach_mm..=self.config.reach_mm).contains(&radius)
            || !(0.0..=450.0).contains(&target.z)
        {
            self.status.alarm = alarm::WORKSPACE;
        } else {
            self.status.pose = target;
            self.status.moves += 1;
        }
    }

    fn payload(&self, kind: DataType) -> Payload {
        let pose = self.status.pose;
        match kind {
            DataType::Null => Payload::None,
            DataType::Pose | DataType::FilteredPose | DataType::FeedbackPose => Payload::Pose(pose),
            DataType::Joint | DataType::FilteredJoint | DataType::FeedbackJoint => {
                Payload::Joint(inverse_kinematics(pose))
            }
            DataType::Pulse | DataType::FilteredPulse | DataType::FeedbackPulse => Payload::Counts(
                inverse_kinematics(pose).map(|j| (j * PULSES_PER_RAD).round() as i32),
            ),
            // A servo at rest draws no current worth modelling.
            DataType::CommandCurrent | DataType::FeedbackCurrent => Payload::Counts([0; 8]),
        }
    }
}

/// Joints of the simplified arm for a tool-down pose (elbow up).
fn inverse_kinematics(pose: Pose) -> [f32; 8] {
    let j1 = pose.y.atan2(pose.x);
    let radius = pose.x.hypot(pose.y);
    let height = pose.z - SHOULDER_HEIGHT_MM;
    let reach = radius.hypot(height).clamp(1e-3, UPPER_ARM_MM + FOREARM_MM);
    let cos_elbow = ((reach * reach - UPPER_ARM_MM * UPPER_ARM_MM - FOREARM_MM * FOREARM_MM)
        / (2.0 * UPPER_ARM_MM * FOREARM_MM))
        .clamp(-1.0, 1.0);
    let j3 = -cos_elbow.acos();
    let j2 =
        height.atan2(radius) - (FOREARM_MM * j3.sin()).atan2(UPPER_ARM_MM + FOREARM_MM * j3.cos());
    let j5 = -std::f32::consts::FRAC_PI_2 - j2 - j3;
    [j1, j2, j3, 0.0, j5, 0.0, 0.0, 0.0]
}

/// Tool-down pose of the simplified arm for these joints.
fn forward_kinematics(joints: [f32; 8]) -> Pose {
    let [j1, j2, j3, ..] = joints;
    let radius = UPPER_ARM_MM * j2.cos() + FOREARM_MM * (j2 + j3).cos();
    let height = UPPER_ARM_MM * j2.sin() + FOREARM_MM * (j2 + j3).sin();
    Pose {
        x: radius * j1.cos(),
        y: radius * j1.sin(),
        z: SHOULDER_HEIGHT_MM + height,
        a: std::f32::consts::PI,
        b: 0.0,
        c: std::f32::consts::PI,
        ..Pose::default()
    }
}

/// The controller on a UDP socket, served by its own thread.
pub struct ControllerSim {
    state: Arc<Mutex<ControllerState>>,
    /// Notified after every handled packet (see `wait_for_cycles`).
    cycle_signal: Arc<Condvar>,
    /// The cycles a lockstep cell's camera has asked for (see
    /// [`ControllerSim::demand_cycles`]).
    demand: Arc<Demand>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    local_addr: SocketAddr,
}

/// How often the server thread wakes up to check the timeout and stop flag.
const POLL: Duration = Duration::from_millis(5);

/// How long a reply is held, at most, once the cycles a lockstep camera
/// asked for are done: the driver's next packet then waits for the next
/// frame's demand instead of spinning. Far below the driver's reply
/// timeout (20 ms), so a driver that is not waiting for a camera (homing,
/// a stop) still moves, one cycle per hold.
pub const LOCKSTEP_REPLY_HOLD: Duration = Duration::from_millis(1);

/// The cycles asked for by the camera of a lockstep cell, which is its
/// clock. `None` until the first demand: a real-time cell never holds.
#[derive(Default)]
struct Demand {
    cycles: Mutex<Option<u64>>,
    raised: Condvar,
}

impl ControllerSim {
    /// Binds `address` (port 0 picks a free port) and starts serving.
    pub fn spawn(
        address: impl ToSocketAddrs,
        config: ControllerConfig,
    ) -> std::io::Result<ControllerSim> {
        let socket = UdpSocket::bind(address)?;
        socket.set_read_timeout(Some(POLL))?;
        let local_addr = socket.local_addr()?;
        let state = Arc::new(Mutex::new(ControllerState::new(config)));
        let cycle_signal = Arc::new(Condvar::new());
        let demand = Arc::new(Demand::default());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = std::thread::Builder::new()
            .name("mxt-controller-sim".into())
            .spawn({
                let state = Arc::clone(&state);
                let signal = Arc::clone(&cycle_signal);
                let demand = Arc::clone(&demand);
                let stop = Arc::clone(&stop);
                move || serve(socket, state, signal, &demand, stop)
            })?;
        Ok(ControllerSim {
            state,
            cycle_signal,
            demand,
            stop,
            thread: Some(thread),
            local_addr,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Current status.
    pub fn status(&self) -> ControllerStatus {
        self.lock().status()
    }

    /// The commanded hand position (x, y mm): what the world follows.
    pub fn hand_mm(&self) -> [f32; 2] {
        let pose = self.status().pose;
        [pose.x, pose.y]
    }

    /// Waits until the controller has handled `cycles` packets in all, or
    /// `timeout` passed; returns the count reached. The simulated cell uses
    /// this as its clock, so it runs as fast as the client drives it.
    pub fn wait_for_cycles(&self, cycles: u64, timeout: Duration) -> u64 {
        let deadline = Instant::now() + timeout;
        let mut state = self.lock();
        while state.status.cycles < cycles {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            state = self
                .cycle_signal
                .wait_timeout(state, deadline - now)
                .unwrap_or_else(PoisonError::into_inner)
                .0;
        }
        state.status.cycles
    }

    /// A lockstep cell's camera needs `cycles` handled packets in all
    /// before its next frame. From the first demand on, a reply to a
    /// packet beyond what was asked for is held (up to
    /// [`LOCKSTEP_REPLY_HOLD`]) until more is asked: a lockstep driver
    /// sends its next packet as soon as a reply is in, and without this
    /// the driver and this thread passed packets back and forth for the
    /// whole of every policy step, a core's worth of work for nothing.
    /// Where the hand is at a frame does not change: the driver settles on
    /// a target within the cycles a frame asks for
    /// (`LOCKSTEP_MAX_ACCEL_MM_S2` in the edge's driver).
    pub fn demand_cycles(&self, cycles: u64) {
        let mut demanded = self
            .demand
            .cycles
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        *demanded = Some(demanded.map_or(cycles, |earlier| earlier.max(cycles)));
        drop(demanded);
        self.demand.raised.notify_all();
    }

    /// The controller's cycle.
    pub fn cycle(&self) -> Duration {
        self.lock().config.cycle
    }

    /// The teach pendant's alarm reset.
    pub fn reset_alarm(&self) {
        self.lock().reset_alarm();
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, ControllerState> {
        // The state stays consistent even if a holder panicked.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Stops the server thread and waits for it.
    pub fn shutdown(mut self) {
        self.stop_thread();
    }

    fn stop_thread(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for ControllerSim {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

fn serve(
    socket: UdpSocket,
    state: Arc<Mutex<ControllerState>>,
    signal: Arc<Condvar>,
    demand: &Demand,
    stop: Arc<AtomicBool>,
) {
    // One byte more than a packet, so an over-long datagram shows as such.
    let mut buffer = [0u8; PACKET_LEN + 1];
    while !stop.load(Ordering::SeqCst) {
        let received = socket.recv_from(&mut buffer);
        let now = Instant::now();
        let mut state = state.lock().unwrap_or_else(PoisonError::into_inner);
        match received {
            Ok((length, peer)) => {
                if let Some(reply) = state.receive(&buffer[..length], now) {
                    let cycles = state.status.cycles;
                    drop(state);
                    signal.notify_all();
                    hold_while_ahead(demand, cycles);
                    // A lost reply is the client's to notice, as on the wire.
                    let _ = socket.send_to(&reply, peer);
                }
            }
            Err(_) => state.tick(now),
        }
    }
}

/// Holds the reply to packet `cycles` while a lockstep camera has asked
/// for no more than that, up to [`LOCKSTEP_REPLY_HOLD`].
fn hold_while_ahead(demand: &Demand, cycles: u64) {
    let demanded = demand.cycles.lock().unwrap_or_else(PoisonError::into_inner);
    if demanded.is_some_and(|asked| cycles >= asked) {
        let _ = demand
            .raised
            .wait_timeout_while(demanded, LOCKSTEP_REPLY_HOLD, |asked| {
                asked.is_some_and(|asked| cycles >= asked)
            });
    }
}

#[cfg(test)]
mod tests;
