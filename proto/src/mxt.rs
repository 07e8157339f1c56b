//! The MELFA real-time external control packet ("MXT") of the RV-1A's CR1
//! controller: one little-endian packet each way per controller cycle
//! (about 7.1 ms) over UDP, 196 bytes (64 bytes on pre-H7 firmware, which
//! lacks the three monitor slots).
//!
//! ```text
//! @0   u16 command       NULL 0, MOVE 1, END 255
//! @2   u16 send type     type of `data` in a command (POSE, JOINT, PULSE)
//! @4   u16 recv type     type the reply's `data` should carry
//! @6   u16 reserve       (the simulator reports its alarm number here)
//! @8   40 bytes data     POSE: 8 x f32 (x, y, z mm; a, b, c rad; l1, l2)
//!                              + sflg1 u32 + sflg2 u32
//!                        JOINT: 8 x f32 rad; PULSE / currents: 8 x i32
//! @48  u16 send I/O type, @50 u16 recv I/O type, @52 u16 bit top,
//! @54  u16 bit mask, @56 u16 I/O data, @58 u16 TCount, @60 u32 CCount
//! @64, @108, @152: monitor slots, each u16 type, u16 reserve, 40 bytes data
//! ```
//!
//! This is the vendor's format, so unlike vtp's own messages it carries no
//! vtp version: its length (196 or 64) is what identifies it.
//! [`MxtPacket::decode`] is strict about length, command and types.

/// Length of a packet with monitor slots (H7 firmware and later).
pub const PACKET_LEN: usize = 196;
/// Length of a packet of pre-H7 firmware (no monitor slots).
pub const LEGACY_PACKET_LEN: usize = 64;
/// The controller's UDP port.
pub const CONTROLLER_PORT: u16 = 10000;
/// Number of monitor slots in a full packet.
pub const MONITOR_SLOTS: usize = 3;

/// What a packet asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// No motion: read the current state.
    Null,
    /// Move to the absolute target in `data`.
    Move,
    /// End real-time control.
    End,
}

impl Command {
    fn code(self) -> u16 {
        match self {
            Command::Null => 0,
            Command::Move => 1,
            Command::End => 255,
        }
    }

    fn from_code(code: u16) -> Result<Command, MxtError> {
        match code {
            0 => Ok(Command::Null),
            1 => Ok(Command::Move),
            255 => Ok(Command::End),
            other => Err(MxtError::UnknownCommand(other)),
        }
    }
}

/// Kind of the 40 data bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataType {
    /// No data.
    Null,
    /// Cartesian command pose.
    Pose,
    /// Joint command angles.
    Joint,
    /// Motor pulse command.
    Pulse,
    /// Pose after the controller's filter.
    FilteredPose,
    /// Joints after the filter.
    FilteredJoint,
    /// Pulses after the filter.
    FilteredPulse,
    /// Encoder feedback pose.
    FeedbackPose,
    /// Encoder feedback joints.
    FeedbackJoint,
    /// Encoder feedback pulses.
    FeedbackPulse,
    /// Commanded motor currents.
    CommandCurrent,
    /// Feedback motor currents.
    FeedbackCurrent,
}

impl DataType {
    /// The wire code.
    pub fn code(self) -> u16 {
        self as u16
    }

    /// The type with this wire code.
    pub fn from_code(code: u16) -> Result<DataType, MxtError> {
        use DataType::*;
        const ALL: [DataType; 12] = [
            Null,
            Pose,
            Joint,
            Pulse,
            FilteredPose,
            FilteredJoint,
            FilteredPulse,
            FeedbackPose,
            FeedbackJoint,
            FeedbackPulse,
            CommandCurrent,
            FeedbackCurrent,
        ];
        ALL.get(code as usize)
            .copied()
            .ok_or(MxtError::UnknownType(code))
    }

    fn is_pose(self) -> bool {
        matches!(
            self,
            DataType::Pose | DataType::FilteredPose | DataType::FeedbackPose
        )
    }

    fn is_joint(self) -> bool {
        matches!(
            self,
            DataType::Joint | DataType::FilteredJoint | DataType::FeedbackJoint
        )
    }
}

/// A Cartesian pose as the controller states it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// Position in mm, robot base frame.
    pub x: f32,
    pub y: f32,
    pub z: f32,
    /// Orientation in rad.
    pub a: f32,
    pub b: f32,
    pub c: f32,
    /// Additional axes.
    pub l1: f32,
    pub l2: f32,
    /// Structure flags (arm configuration).
    pub sflg1: u32,
    pub sflg2: u32,
}

/// The 40 data bytes, interpreted by their type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Payload {
    /// Type NULL: all zero.
    None,
    /// POSE, FPOSE, FB_POSE.
    Pose(Pose),
    /// JOINT, FJOINT, FB_JOINT: rad.
    Joint([f32; 8]),
    /// PULSE, FPULSE, FB_PULSE, CMDCUR, FBKCUR.
    Counts([i32; 8]),
}

impl Payload {
    fn encode(&self, out: &mut [u8]) {
        out[..40].fill(0);
        match self {
            Payload::None => {}
            Payload::Pose(pose) => {
                let values = [
                    pose.x, pose.y, pose.z, pose.a, pose.b, pose.c, pose.l1, pose.l2,
                ];
                for (index, value) in values.iter().enumerate() {
                    out[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
                }
                out[32..36].copy_from_slice(&pose.sflg1.to_le_bytes());
                out[36..40].copy_from_slice(&pose.sflg2.to_le_bytes());
            }
            Payload::Joint(values) => {
                for (index, value) in values.iter().enumerate() {
                    out[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
                }
            }
            Payload::Counts(values) => {
                for (index, value) in values.iter().enumerate() {
                    out[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
                }
            }
        }
    }

    fn decode(kind: DataType, bytes: &[u8]) -> Payload {
        let word = |index: usize| {
            [
                bytes[index * 4],
                bytes[index * 4 + 1],
                bytes[index * 4 + 2],
                bytes[index * 4 + 3],
            ]
        };
        let float = |index| f32::from_le_bytes(word(index));
        if kind == DataType::Null {
            Payload::None
        } else if kind.is_pose() {
            Payload::Pose(Pose {
                x: float(0),
                y: float(1),
                z: float(2),
                a: float(3),
                b: float(4),
                c: float(5),
                l1: float(6),
                l2: float(7),
                sflg1: u32::from_le_bytes(word(8)),
                sflg2: u32::from_le_bytes(word(9)),
            })
        } else if kind.is_joint() {
            Payload::Joint(std::array::from_fn(float))
        } else {
            Payload::Counts(std::array::from_fn(|index| i32::from_le_bytes(word(index))))
        }
    }

    /// All-zero data of this type.
    pub fn zero(kind: DataType) -> Payload {
        Payload::decode(kind, &[0; 40])
    }

    /// The pose, if this payload is one.
    pub fn pose(&self) -> Option<Pose> {
        match self {
            Payload::Pose(pose) => Some(*pose),
            _ => None,
        }
    }
}

/// One monitor slot of a reply.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Monitor {
    /// What the slot holds (set by the client in a command, filled in by
    /// the controller in its reply).
    pub kind: DataType,
    /// Reserved word.
    pub reserve: u16,
    /// The data.
    pub payload: Payload,
}

impl Monitor {
    /// An unused slot.
    pub const EMPTY: Monitor = Monitor {
        kind: DataType::Null,
        reserve: 0,
        payload: Payload::None,
    };

    /// A slot asking the controller for this type (in a command).
    pub fn request(kind: DataType) -> Monitor {
        Monitor {
            kind,
            reserve: 0,
            payload: Payload::zero(kind),
        }
    }
}

/// One MXT packet, command or reply.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MxtPacket {
    /// NULL, MOVE or END.
    pub command: Command,
    /// Type of `payload` when sent by the client.
    pub send_type: DataType,
    /// Type the reply's `payload` carries.
    pub recv_type: DataType,
    /// Reserved; the simulator's alarm number in replies (0: none).
    pub reserve: u16,
    /// The 40 data bytes.
    pub payload: Payload,
    /// I/O fields, passed through unchanged by vtp.
    pub send_io_type: u16,
    pub recv_io_type: u16,
    pub bit_top: u16,
    pub bit_mask: u16,
    pub io_data: u16,
    /// Time-out counter (cycles a command may be reused).
    pub t_count: u16,
    /// Communication counter: the client counts up, the reply echoes it.
    pub c_count: u32,
    /// Monitor slots; `None` for a 64-byte packet.
    pub monitors: Option<[Monitor; MONITOR_SLOTS]>,
}

/// Which side sent a packet: the data bytes are typed differently.
#[derive(Clone, Copy)]
enum Direction {
    Command,
    Reply,
}

/// Why bytes are not an MXT packet.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MxtError {
    #[error("MXT packet of {0} bytes: expected {PACKET_LEN} or {LEGACY_PACKET_LEN}")]
    WrongSize(usize),
    #[error("unknown MXT command {0} (NULL 0, MOVE 1, END 255)")]
    UnknownCommand(u16),
    #[error("unknown MXT data type {0} (0 to 11)")]
    UnknownType(u16),
}

impl MxtPacket {
    /// A packet of this command with no data, full size, counter 0.
    pub fn new(command: Command) -> MxtPacket {
        MxtPacket {
            command,
            send_type: DataType::Null,
            recv_type: DataType::Null,
            reserve: 0,
            payload: Payload::None,
            send_io_type: 0,
            recv_io_type: 0,
            bit_top: 0,
            bit_mask: 0,
            io_data: 0,
            t_count: 0,
            c_count: 0,
            monitors: Some([Monitor::EMPTY; MONITOR_SLOTS]),
        }
    }

    /// Encoded length: 196, or 64 without monitor slots.
    pub fn len(&self) -> usize {
        if self.monitors.is_some() {
            PACKET_LEN
        } else {
            LEGACY_PACKET_LEN
        }
    }

    /// Never empty; present for symmetry with `len`.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Encodes into `out`, which must hold [`len`](Self::len) bytes;
    /// returns the bytes used.
    pub fn encode_into(&self, out: &mut [u8]) -> usize {
        let len = self.len();
        let out = &mut out[..len];
        out.fill(0);
        let put16 = |offset: usize, value: u16, out: &mut [u8]| {
            out[offset..offset + 2].copy_from_slice(&value.to_le_bytes())
        };
        put16(0, self.command.code(), out);
        put16(2, self.send_type.code(), out);
        put16(4, self.recv_type.code(), out);
        put16(6, self.reserve, out);
        self.payload.encode(&mut out[8..48]);
        put16(48, self.send_io_type, out);
        put16(50, self.recv_io_type, out);
        put16(52, self.bit_top, out);
        put16(54, self.bit_mask, out);
        put16(56, self.io_data, out);
        put16(58, self.t_count, out);
        out[60..64].copy_from_slice(&self.c_count.to_le_bytes());
        if let Some(monitors) = &self.monitors {
            for (slot, monitor) in monitors.iter().enumerate() {
                let base = 64 + slot * 44;
                put16(base, monitor.kind.code(), out);
                put16(base + 2, monitor.reserve, out);
                monitor.payload.encode(&mut out[base + 4..base + 44]);
            }
        }
        len
    }

    /// Encodes into a new buffer.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = vec![0; self.len()];
        self.encode_into(&mut out);
        out
    }

    /// Decodes a packet a client sent: its data is typed by `send_type`.
    pub fn decode_command(bytes: &[u8]) -> Result<MxtPacket, MxtError> {
        Self::decode(bytes, Direction::Command)
    }

    /// Decodes a packet a controller sent: its data is typed by
    /// `recv_type` (what the client asked to receive).
    pub fn decode_reply(bytes: &[u8]) -> Result<MxtPacket, MxtError> {
        Self::decode(bytes, Direction::Reply)
    }

    fn decode(bytes: &[u8], direction: Direction) -> Result<MxtPacket, MxtError> {
        if bytes.len() != PACKET_LEN && bytes.len() != LEGACY_PACKET_LEN {
            return Err(MxtError::WrongSize(bytes.len()));
        }
        let get16 = |offset: usize| u16::from_le_bytes([bytes[offset], bytes[offset + 1]]);
        let command = Command::from_code(get16(0))?;
        let send_type = DataType::from_code(get16(2))?;
        let recv_type = DataType::from_code(get16(4))?;
        let data_type = match direction {
            Direction::Command => send_type,
            Direction::Reply => recv_type,
        };
        let monitors = if bytes.len() == PACKET_LEN {
            let mut slots = [Monitor::EMPTY; MONITOR_SLOTS];
            for (slot, monitor) in slots.iter_mut().enumerate() {
                let base = 64 + slot * 44;
                let kind = DataType::from_code(get16(base))?;
                *monitor = Monitor {
                    kind,
                    reserve: get16(base + 2),
                    payload: Payload::decode(kind, &bytes[base + 4..base + 44]),
                };
            }
            Some(slots)
        } else {
            None
        };
        Ok(MxtPacket {
            command,
            send_type,
            recv_type,
            reserve: get16(6),
            payload: Payload::decode(data_type, &bytes[8..48]),
            send_io_type: get16(48),
            recv_io_type: get16(50),
            bit_top: get16(52),
            bit_mask: get16(54),
            io_data: get16(56),
            t_count: get16(58),
            c_count: u32::from_le_bytes([bytes[60], bytes[61], bytes[62], bytes[63]]),
            monitors,
        })
    }
}

#[cfg(test)]
mod tests;
