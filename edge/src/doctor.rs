//! `vtp doctor`: each piece a cell needs, checked before the first
//! demonstration, each finding with what to fix. Nothing here moves the
//! arm: the controller is asked with NULL packets only (the packet a
//! client sends first to read the pose).
//!
//! The judgements (`judge_*`) are pure and tested on their own; the probes
//! around them do the I/O.

use crate::camera::CameraSource;
use crate::camera::opencv::OpenCvCamera;
use crate::robot::RV1A_REACH;
use serde::Serialize;
use std::net::UdpSocket;
use std::path::Path;
use std::time::{Duration, Instant};
use vtp_proto::ImageSize;
use vtp_proto::mxt::{Command, DataType, LEGACY_PACKET_LEN, Monitor, MxtPacket, PACKET_LEN, Pose};

/// NULL exchanges timed for the round trip.
pub const ROUND_TRIPS: usize = 50;
/// A reply later than this counts as lost (the controller answers within
/// its 7.1 ms cycle).
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(50);
/// Round trip above which the 7.1 ms cycle is at risk: half a cycle.
pub const SLOW_ROUND_TRIP: Duration = Duration::from_micros(3550);
/// Frames read to judge the camera.
pub const CAMERA_FRAMES: usize = 60;
/// Frame rate the 30 Hz loop needs from a live camera.
pub const NEEDED_FPS: f64 = 29.0;
/// Bytes a 30 Hz VGA recording takes per second in the spool (frame plus
/// record framing).
pub const SPOOL_BYTES_PER_SECOND: u64 = 30 * (640 * 480 + 64);
/// Recording time below which the spool's disk fails the check, s.
pub const MIN_RECORDING_SECONDS: u64 = 10 * 60;
/// Recording time below which it warns, s.
pub const WARN_RECORDING_SECONDS: u64 = 60 * 60;

/// How a check came out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Fine.
    Ok,
    /// Works, but something should be looked at.
    Warn,
    /// Must be fixed before teaching.
    Fail,
}

/// One finding.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Finding {
    /// What was checked (`controller reachable`, `frame rate`...).
    pub check: &'static str,
    /// How it came out.
    pub verdict: Verdict,
    /// What was seen, with its numbers.
    pub seen: String,
    /// What to do, when it is not fine.
    pub fix: Option<String>,
}

impl Finding {
    fn ok(check: &'static str, seen: String) -> Finding {
        Finding {
            check,
            verdict: Verdict::Ok,
            seen,
            fix: None,
        }
    }

    fn warn(check: &'static str, seen: String, fix: impl Into<String>) -> Finding {
        Finding {
            check,
            verdict: Verdict::Warn,
            seen,
            fix: Some(fix.into()),
        }
    }

    fn fail(check: &'static str, seen: String, fix: impl Into<String>) -> Finding {
        Finding {
            check,
            verdict: Verdict::Fail,
            seen,
            fix: Some(fix.into()),
        }
    }
}

/// What the controller answered to the NULL packets.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ControllerProbe {
    /// Replies received (of `sent`).
    pub replies: usize,
    /// NULL packets sent.
    pub sent: usize,
    /// Sizes of the datagrams that came back, one per distinct size.
    pub sizes: Vec<usize>,
    /// Datagrams that were not MXT replies.
    pub undecodable: usize,
    /// The alarm word of the last reply (0: none).
    pub alarm: u16,
    /// The pose it reported, if any.
    pub pose: Option<Pose>,
    /// Round trips of the replies, sorted.
    pub round_trips: Vec<Duration>,
}

/// Sends NULL packets to `controller` and records what comes back.
pub fn probe_controller(controller: &str) -> Result<ControllerProbe, String> {
    use std::net::ToSocketAddrs;
    let address = controller
        .to_socket_addrs()
        .map_err(|error| format!("{controller} is not an address: {error}"))?
        .next()
        .ok_or_else(|| format!("{controller} resolves to nothing"))?;
    let socket = UdpSocket::bind(if address.is_ipv4() {
        "0.0.0.0:0"
    } else {
        "[::]:0"
    })
    .and_then(|socket| socket.connect(address).map(|()| socket))
    .map_err(|error| format!("no UDP socket to {address}: {error}"))?;
    let mut probe = ControllerProbe::default();
    let mut buffer = [0u8; PACKET_LEN + 64];
    for count in 1..=ROUND_TRIPS as u32 {
        let mut packet = MxtPacket::new(Command::Null);
        packet.recv_type = DataType::Pose;
        packet.c_count = count;
        packet.monitors = Some([
            Monitor::request(DataType::FeedbackPose),
            Monitor::EMPTY,
            Monitor::EMPTY,
        ]);
        let sent_at = Instant::now();
        probe.sent += 1;
        if socket.send(&packet.encode()).is_err() {
            continue;
        }
        let deadline = sent_at + REPLY_TIMEOUT;
        loop {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            if socket.set_read_timeout(Some(deadline - now)).is_err() {
                break;
            }
            let Ok(length) = socket.recv(&mut buffer) else {
                break; // timed out, or refused (nothing on the port)
            };
            if !probe.sizes.contains(&length) {
                probe.sizes.push(length);
            }
            match MxtPacket::decode_reply(&buffer[..length]) {
                Ok(reply) if reply.c_count == count => {
                    probe.replies += 1;
                    probe.round_trips.push(sent_at.elapsed());
                    probe.alarm = reply.reserve;
                    probe.pose = reply
                        .monitors
                        .and_then(|m| {
                            m.iter()
                                .find(|m| m.kind == DataType::FeedbackPose)
                                .and_then(|m| m.payload.pose())
                        })
                        .or_else(|| reply.payload.pose())
                        .or(probe.pose);
                    break;
                }
                Ok(_) => {} // a late reply to an earlier packet
                Err(_) => probe.undecodable += 1,
            }
        }
    }
    probe.round_trips.sort();
    // End the session the NULLs opened, as a client does.
    let _ = socket.send(&MxtPacket::new(Command::End).encode());
    Ok(probe)
}

/// The controller's findings from its probe.
pub fn judge_controller(controller: &str, probe: &ControllerProbe) -> Vec<Finding> {
    let mut findings = Vec::new();
    if probe.replies == 0 {
        let seen = if probe.undecodable > 0 {
            format!(
                "{} datagrams came back from {controller}, none an MXT reply ({} bytes; MXT is {PACKET_LEN} or {LEGACY_PACKET_LEN})",
                probe.undecodable,
                vtp_bus::words::list(&probe.sizes)
            )
        } else {
            format!("no reply from {controller} to {} NULL packets", probe.sent)
        };
        findings.push(Finding::fail(
            "controller reachable",
            seen,
            if probe.undecodable > 0 {
                "something else listens on that port: check the controller's address and that real-time external control uses UDP port 10000"
            } else {
                "check that the controller is on and on this network (ping it), that the robot program with the Mxt instruction is running (docs/BRINGUP.md), and that its Open \"ENET:...\" line names this PC's address"
            },
        ));
        return findings;
    }
    let lost = probe.sent - probe.replies;
    findings.push(if lost * 10 > probe.sent {
        Finding::warn(
            "controller reachable",
            format!("{} of {} NULL packets answered", probe.replies, probe.sent),
            "replies are lost: use a direct cable or a switch without other traffic between this PC and the controller",
        )
    } else {
        Finding::ok(
            "controller reachable",
            format!("{} of {} NULL packets answered", probe.replies, probe.sent),
        )
    });
    let mxt_sizes: Vec<usize> = probe
        .sizes
        .iter()
        .copied()
        .filter(|&s| s == PACKET_LEN || s == LEGACY_PACKET_LEN)
        .collect();
    findings.push(match mxt_sizes.as_slice() {
        [PACKET_LEN] => Finding::ok(
            "MXT packet size",
            format!("{PACKET_LEN}-byte replies (firmware with monitor slots)"),
        ),
        [LEGACY_PACKET_LEN] => Finding::warn(
            "MXT packet size",
            format!("{LEGACY_PACKET_LEN}-byte replies (firmware before H7)"),
            "older firmware: vtp works with it, without the feedback monitor slots; the pose read is the commanded one",
        ),
        _ => Finding::warn(
            "MXT packet size",
            format!("replies of {} bytes", vtp_bus::words::list(&probe.sizes)),
            "mixed sizes: check that only one program answers on the controller's port",
        ),
    });
    if probe.alarm != 0 {
        findings.push(Finding::fail(
            "controller alarm",
            format!("alarm {} is raised", probe.alarm),
            "read the alarm on the teach pendant, remove its cause, reset it (RESET key), and start the robot program again",
        ));
    }
    findings.push(judge_pose(probe.pose));
    findings.push(judge_round_trip(&probe.round_trips));
    findings
}

/// Whether the pose the controller reports is plausible and inside the
/// RV-1A's reach.
pub fn judge_pose(pose: Option<Pose>) -> Finding {
    const CHECK: &str = "pose inside reach";
    let Some(pose) = pose else {
        return Finding::fail(
            CHECK,
            "the replies carry no pose".into(),
            "the robot program must use Mxt with XYZ data (Mxt 1,1): see docs/BRINGUP.md",
        );
    };
    let values = [pose.x, pose.y, pose.z, pose.a, pose.b, pose.c];
    if values.iter().any(|v| !v.is_finite()) {
        return Finding::fail(
            CHECK,
            "the pose holds values that are not numbers".into(),
            "the controller's replies are not the RV-1A's: check its model and firmware",
        );
    }
    let radius = pose.x.hypot(pose.y);
    let seen = format!(
        "hand at x {:.1} y {:.1} z {:.1} mm ({radius:.1} mm from the base axis)",
        pose.x, pose.y, pose.z
    );
    if RV1A_REACH.contains([pose.x, pose.y, pose.z]) {
        Finding::ok(CHECK, seen)
    } else {
        Finding::fail(
            CHECK,
            seen,
            format!(
                "the RV-1A reaches {:.0}-{:.0} mm from its base axis and {:.0}-{:.0} mm high: jog the hand into that range with the teach pendant, or check that this is an RV-1A and its tool frame is the hand's",
                RV1A_REACH.min_radius_mm,
                RV1A_REACH.max_radius_mm,
                RV1A_REACH.min_z_mm,
                RV1A_REACH.max_z_mm
            ),
        )
    }
}

/// Whether the round trip leaves the 7.1 ms cycle room.
pub fn judge_round_trip(sorted: &[Duration]) -> Finding {
    const CHECK: &str = "round trip";
    let Some(&worst) = sorted.last() else {
        return Finding::fail(
            CHECK,
            "no reply was timed".into(),
            "see the reachability check",
        );
    };
    let median = sorted[sorted.len() / 2];
    let seen = format!(
        "median {:.2} ms, worst {:.2} ms over {} replies",
        median.as_secs_f64() * 1e3,
        worst.as_secs_f64() * 1e3,
        sorted.len()
    );
    if median > SLOW_ROUND_TRIP {
        Finding::fail(
            CHECK,
            seen,
            "the link is too slow for the 7.1 ms cycle: connect the PC to the controller directly, not through Wi-Fi or a routed network",
        )
    } else if worst > SLOW_ROUND_TRIP {
        Finding::warn(
            CHECK,
            seen,
            "some replies take over half a cycle: keep other traffic off this link and other load off this PC while the arm moves",
        )
    } else {
        Finding::ok(CHECK, seen)
    }
}

/// What the camera gave.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraProbe {
    /// Frame size it delivers.
    pub size: Option<ImageSize>,
    /// Frames read.
    pub frames: usize,
    /// Darkest and brightest grey level over the frames.
    pub grey_range: (u8, u8),
    /// Mean grey level.
    pub mean_grey: f64,
    /// Share of pixels at 255 (clipped highlights).
    pub saturated: f64,
    /// Frames per second read.
    pub fps: f64,
    /// It is a file (its rate is the decoder's, not a camera's).
    pub is_file: bool,
}

/// Reads up to [`CAMERA_FRAMES`] frames of `source`, expecting `image`.
pub fn probe_camera(source: &str, image: ImageSize) -> Result<CameraProbe, String> {
    let is_file = Path::new(source).exists() || source.contains('%');
    let mut camera = OpenCvCamera::open(source, image, false).map_err(|e| e.to_string())?;
    let mut frame = vec![0u8; image.pixels()];
    let mut histogram = [0u64; 256];
    let mut probe = CameraProbe {
        is_file,
        ..CameraProbe::default()
    };
    let started = Instant::now();
    for _ in 0..CAMERA_FRAMES {
        match camera.capture(&mut frame) {
            Ok(_) => {
                probe.frames += 1;
                for &pixel in &frame {
                    histogram[pixel as usize] += 1;
                }
            }
            Err(crate::camera::CameraError::Ended { .. }) => break,
            Err(crate::camera::CameraError::FrameSize { found, .. }) => {
                probe.size = Some(found);
                return Ok(probe);
            }
            Err(error) => return Err(error.to_string()),
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    probe.size = Some(image);
    let total: u64 = histogram.iter().sum();
    if total > 0 {
        let darkest = histogram.iter().position(|&n| n > 0).unwrap_or(0);
        let brightest = histogram.iter().rposition(|&n| n > 0).unwrap_or(0);
        probe.grey_range = (darkest as u8, brightest as u8);
        probe.mean_grey = histogram
            .iter()
            .enumerate()
            .map(|(level, &n)| level as f64 * n as f64)
            .sum::<f64>()
            / total as f64;
        probe.saturated = histogram[255] as f64 / total as f64;
    }
    probe.fps = if elapsed > 0.0 {
        probe.frames as f64 / elapsed
    } else {
        0.0
    };
    Ok(probe)
}

/// The camera's findings.
pub fn judge_camera(
    source: &str,
    image: ImageSize,
    probe: &Result<CameraProbe, String>,
) -> Vec<Finding> {
    let probe = match probe {
        Ok(probe) => probe,
        Err(error) => {
            return vec![Finding::fail(
                "camera opens",
                error.clone(),
                "check the device number (ls /dev/video*), the file's path, or the pipeline; a camera in use by another program cannot open",
            )];
        }
    };
    let mut findings = vec![Finding::ok("camera opens", format!("{source} opened"))];
    match probe.size {
        Some(size) if size != image => {
            findings.push(Finding::fail(
                "frame size",
                format!("{}x{} frames, {}x{} expected", size.width, size.height, image.width, image.height),
                "set the camera to the model's size, or pass --resize to vtp teach and vtp play to scale its frames",
            ));
            return findings;
        }
        _ => findings.push(Finding::ok(
            "frame size",
            format!("{}x{}", image.width, image.height),
        )),
    }
    if probe.frames == 0 {
        findings.push(Finding::fail(
            "frames",
            "no frame came".into(),
            "the source opened but delivers nothing: check the cable, or that the file holds video",
        ));
        return findings;
    }
    findings.push(judge_grey(probe));
    findings.push(if probe.is_file {
        Finding::ok(
            "frame rate",
            format!("{:.0} frames/s decoded (a file: played at 30 Hz)", probe.fps),
        )
    } else if probe.fps < NEEDED_FPS {
        Finding::fail(
            "frame rate",
            format!("{:.1} frames/s", probe.fps),
            "the 30 Hz loop needs 30 frames/s: shorten the exposure (more light instead), lower the resolution in the camera's settings, or use a USB 3 port",
        )
    } else {
        Finding::ok("frame rate", format!("{:.1} frames/s", probe.fps))
    });
    findings
}

/// Whether the grey levels leave the views something to tell apart.
pub fn judge_grey(probe: &CameraProbe) -> Finding {
    const CHECK: &str = "grey levels";
    let (darkest, brightest) = probe.grey_range;
    let seen = format!(
        "{darkest}-{brightest}, mean {:.0}, {:.1} % clipped at 255",
        probe.mean_grey,
        probe.saturated * 100.0
    );
    if brightest.saturating_sub(darkest) < 40 {
        Finding::fail(
            CHECK,
            seen,
            "almost no contrast: is the lens cap on, the lamp off, or the camera pointing at a wall? The views must show the hand and the part",
        )
    } else if probe.saturated > 0.02 {
        Finding::warn(
            CHECK,
            seen,
            "highlights are clipped: shorten the exposure or move the lamp so that nothing in view is pure white",
        )
    } else if probe.mean_grey < 40.0 {
        Finding::warn(
            CHECK,
            seen,
            "the image is dark: more light, a longer exposure or a wider aperture (eq. 5 normalises, but noise stays)",
        )
    } else {
        Finding::ok(CHECK, seen)
    }
}

/// No correct clock reads earlier than this (2025-01-01T00:00:00Z): the
/// software did not exist before.
pub const CLOCK_FLOOR_UNIX_MS: u64 = 1_735_689_600_000;

/// Whether this machine's clock can be trusted to name episodes and sign
/// messages (a signed request more than 120 s off is refused).
pub fn judge_clock(now_unix_ms: u64, floor_unix_ms: u64) -> Finding {
    const CHECK: &str = "clock";
    if now_unix_ms < floor_unix_ms {
        Finding::fail(
            CHECK,
            format!("{now_unix_ms} ms since the Unix epoch, before 2025"),
            "set the clock (timedatectl set-ntp true, or date -s): episodes are named by it and the fleet refuses signed requests more than 120 s off",
        )
    } else {
        Finding::ok(
            CHECK,
            "plausible; keep it synchronised (timedatectl set-ntp true): the fleet refuses signed requests more than 120 s off".into(),
        )
    }
}

/// Whether the spool's disk holds enough recording.
pub fn judge_disk(spool: &Path, free_bytes: Option<u64>) -> Finding {
    const CHECK: &str = "disk for the spool";
    let Some(free) = free_bytes else {
        return Finding::fail(
            CHECK,
            format!("cannot read the free space of {}", spool.display()),
            "create the spool directory (or its parent) on a local disk",
        );
    };
    let seconds = free / SPOOL_BYTES_PER_SECOND;
    let seen = format!(
        "{:.1} GB free at {}: {} min of 30 Hz VGA recording",
        free as f64 / 1e9,
        spool.display(),
        seconds / 60
    );
    if seconds < MIN_RECORDING_SECONDS {
        Finding::fail(
            CHECK,
            seen,
            "free space on that disk (the trainer keeps what it received: `vtp demos` lists it) or give --spool another disk",
        )
    } else if seconds < WARN_RECORDING_SECONDS {
        Finding::warn(
            CHECK,
            seen,
            "less than an hour of recording: free some space soon",
        )
    } else {
        Finding::ok(CHECK, seen)
    }
}

/// Free bytes on the file system holding `path` (or its nearest existing
/// parent).
pub fn free_bytes(path: &Path) -> Option<u64> {
    let mut at = path;
    // A relative path's last parent is "": the working directory.
    while !at.as_os_str().is_empty() && !at.exists() {
        at = at.parent()?;
    }
    fs_free(if at.as_os_str().is_empty() {
        Path::new(".")
    } else {
        at
    })
}

fn fs_free(path: &Path) -> Option<u64> {
    let stats = rustix::fs::statvfs(path).ok()?;
    Some(stats.f_bavail.saturating_mul(stats.f_frsize))
}

#[cfg(test)]
mod tests;
