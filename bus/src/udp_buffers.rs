//! Room for bursts on the QUIC links' UDP sockets.
//!
//! A QUIC link is a UDP socket, and a router's is one socket for every
//! member. The kernel's default receive buffer (208 KiB on Linux) holds
//! about 150 datagrams: at a fleet's camera rate (16 cells at VGA, 147 MB/s
//! into the router) that is one millisecond, and a receive thread that
//! loses its core for longer makes the kernel drop datagrams. QUIC then
//! resends them and its congestion control halves the rate: measured with
//! `vtp bench ingest --cells 16`, 77,821 datagrams dropped (the kernel's
//! `RcvbufErrors`) and the fleet 4,843 records behind at the end, against
//! none dropped and 150 behind with 4 MiB buffers.
//!
//! Zenoh 1.10 sets no buffer size on its QUIC sockets (only on TCP ones)
//! and hands us none of them, so this module finds them: the process's
//! UDP sockets, listed in `/proc/self/fd`, each raised once to
//! [`WANTED_RECEIVE_BUFFER`] (past `net.core.rmem_max` when the process may,
//! as QUIC stacks do). A socket opened later (a link that comes back, a
//! router that reopens) is found at the next look, every [`SCAN_INTERVAL`].
//! Where the kernel grants less, a warning says the one `sysctl` that fixes
//! it. Other UDP sockets of the process (the MXT link to a robot) get the
//! same room: a bigger buffer only holds what the kernel would have
//! dropped.

use std::collections::BTreeSet;
use std::os::fd::BorrowedFd;
use std::sync::{Mutex, Once};
use std::time::Duration;

/// The receive buffer asked for: about 55 ms of a 16-cell fleet's frames
/// arriving at once, which is what quinn's and quic-go's authors advise
/// for bulk transfer.
pub const WANTED_RECEIVE_BUFFER: usize = 8 << 20;

/// How often the process's sockets are looked at again for new ones.
pub const SCAN_INTERVAL: Duration = Duration::from_secs(1);

static STARTED: Once = Once::new();

/// The inodes of the process's sockets already looked at (an fd number is
/// reused, a socket's inode is not): each is raised once, whoever looks.
static SEEN: Mutex<BTreeSet<u64>> = Mutex::new(BTreeSet::new());

/// Raises the UDP sockets open now, and starts (once per process) the
/// thread that raises those opened later. Called by [`crate::open`] for a
/// QUIC session.
pub fn keep_raised() {
    raise_new(&mut SEEN.lock().unwrap_or_else(|poisoned| poisoned.into_inner()));
    STARTED.call_once(|| {
        // A thread of its own, not a task: it is the process's, not one
        // runtime's, and sleeps nearly always. It holds nothing to release.
        let spawned = std::thread::Builder::new()
            .name("vtp-udp-buffers".into())
            .spawn(|| {
                loop {
                    std::thread::sleep(SCAN_INTERVAL);
                    raise_new(&mut SEEN.lock().unwrap_or_else(|poisoned| poisoned.into_inner()));
                }
            });
        if let Err(error) = spawned {
            tracing::warn!(%error, "no thread to raise later QUIC sockets' receive buffers");
        }
    });
}

/// Raises every UDP socket of the process whose inode `seen` does not hold.
fn raise_new(seen: &mut BTreeSet<u64>) {
    let Ok(entries) = std::fs::read_dir("/proc/self/fd") else {
        return;
    };
    for entry in entries.flatten() {
        let Some(fd) = entry.file_name().to_str().and_then(|n| n.parse().ok()) else {
            continue;
        };
        // `socket:[INODE]` for a socket.
        let Ok(target) = std::fs::read_link(entry.path()) else {
            continue;
        };
        let Some(inode) = target
            .to_str()
            .and_then(|t| t.strip_prefix("socket:["))
            .and_then(|t| t.strip_suffix(']'))
            .and_then(|t| t.parse::<u64>().ok())
        else {
            continue;
        };
        if !seen.insert(inode) {
            continue;
        }
        // SAFETY: the descriptor was open a moment ago. If another thread
        // closed it since, the calls fail (EBADF) or reach whatever took
        // its number; only a UDP socket is changed, and only its buffer.
        let fd = unsafe { BorrowedFd::borrow_raw(fd) };
        raise(fd);
    }
}

fn raise(fd: BorrowedFd<'_>) {
    use rustix::net::sockopt;
    if sockopt::socket_type(fd).ok() != Some(rustix::net::SocketType::DGRAM) {
        return;
    }
    let Ok(before) = sockopt::socket_recv_buffer_size(fd) else {
        return;
    };
    // The kernel reports twice what was set (its bookkeeping); what was
    // granted is compared with what a set of WANTED would report.
    if before >= 2 * WANTED_RECEIVE_BUFFER {
        return;
    }
    if sockopt::set_socket_recv_buffer_size_force(fd, WANTED_RECEIVE_BUFFER).is_err() {
        let _ = sockopt::set_socket_recv_buffer_size(fd, WANTED_RECEIVE_BUFFER);
    }
    let granted = sockopt::socket_recv_buffer_size(fd).unwrap_or(before);
    if granted < 2 * WANTED_RECEIVE_BUFFER {
        warn_small(granted);
    }
}

static WARNED: Once = Once::new();

fn warn_small(granted: usize) {
    WARNED.call_once(|| {
        tracing::warn!(
            granted_kib = granted / 2 / 1024,
            wanted_kib = WANTED_RECEIVE_BUFFER / 1024,
            "the kernel grants QUIC's UDP sockets a small receive buffer: at a fleet's camera rate it drops datagrams and links slow down; as root run `sysctl -w net.core.rmem_max={}` (keep it in /etc/sysctl.d/)",
            WANTED_RECEIVE_BUFFER
        );
    });
}

/// The kernel's count of UDP datagrams dropped for a full receive buffer,
/// machine-wide (`RcvbufErrors` in `/proc/net/snmp`), for a benchmark to
/// report what its run cost; `None` where the kernel does not say.
pub fn kernel_receive_drops() -> Option<u64> {
    let snmp = std::fs::read_to_string("/proc/net/snmp").ok()?;
    let mut udp = snmp.lines().filter(|line| line.starts_with("Udp:"));
    let names = udp.next()?;
    let values = udp.next()?;
    let column = names
        .split_whitespace()
        .position(|name| name == "RcvbufErrors")?;
    values.split_whitespace().nth(column)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_udp_socket_of_the_process_gets_the_wanted_room_or_what_the_kernel_allows() {
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let before = rustix::net::sockopt::socket_recv_buffer_size(&socket).unwrap();
        let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let tcp_before = rustix::net::sockopt::socket_recv_buffer_size(&tcp).unwrap();
        raise_new(&mut BTreeSet::new());
        let after = rustix::net::sockopt::socket_recv_buffer_size(&socket).unwrap();
        let max: usize = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        // Forced past rmem_max when the process may (root in CI), else up
        // to it; never left where it was unless already at the limit.
        assert!(
            after >= 2 * WANTED_RECEIVE_BUFFER.min(max),
            "{before} -> {after}"
        );
        assert!(after > before || before >= 2 * max, "{before} -> {after}");
        // A TCP socket is Zenoh's own business (it sets their sizes).
        assert_eq!(
            rustix::net::sockopt::socket_recv_buffer_size(&tcp).unwrap(),
            tcp_before
        );
    }

    #[test]
    fn the_kernels_drop_count_is_read() {
        assert!(kernel_receive_drops().is_some());
    }
}
