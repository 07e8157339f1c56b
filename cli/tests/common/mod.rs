//! What the `vtp` binary's tests share: running it as a person does, and
//! starting it as a service that is awaited until it says it is ready.

#![allow(dead_code)] // Each test file uses its own part.

pub mod browser;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Output, Stdio};

/// `vtp` as a person runs it (no backtraces asked for in the environment).
pub fn command() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_vtp"));
    command
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .env_remove("VTP_IDENTITY");
    command
}

pub fn vtp(arguments: &[&str]) -> Output {
    command().args(arguments).output().expect("vtp runs")
}

pub fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// The one JSON value a successful command printed.
#[track_caller]
pub fn json(output: &Output) -> serde_json::Value {
    assert!(output.status.success(), "{}", stderr(output));
    serde_json::from_slice(&output.stdout).expect("one JSON value on stdout")
}

/// Asserts `output` failed and its stderr holds every one of `needles`.
#[track_caller]
pub fn refused(output: &Output, needles: &[&str]) -> String {
    let text = stderr(output);
    assert!(
        !output.status.success(),
        "accepted: {text}\n{}",
        String::from_utf8_lossy(&output.stdout)
    );
    for needle in needles {
        assert!(text.contains(needle), "{needle:?} not in: {text}");
    }
    assert!(!text.contains("panicked"), "{text}");
    text
}

/// A `vtp` service, started and read until a line on stdout or stderr
/// holds `ready`; the lines up to it are returned, the rest of its output
/// is drained so it never blocks.
pub fn service(arguments: &[&str], ready: &str) -> (Child, String) {
    service_until(arguments, |line| line.contains(ready))
}

/// [`service`], ready at the first line `ready` accepts (stdout and stderr
/// are read apart, so their lines interleave in no set order).
pub fn service_until(arguments: &[&str], ready: impl Fn(&str) -> bool) -> (Child, String) {
    let mut child = command()
        .args(arguments)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("vtp runs");
    let (lines_tx, lines) = std::sync::mpsc::channel::<String>();
    for stream in [
        Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
        Box::new(child.stderr.take().unwrap()),
    ] {
        let lines_tx = lines_tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                let _ = lines_tx.send(line);
            }
        });
    }
    drop(lines_tx);
    let mut seen = String::new();
    for line in lines.iter() {
        seen.push_str(&line);
        seen.push('\n');
        if ready(&line) {
            // Output to a pipe is plain text: no colour codes in logs.
            assert!(!seen.contains('\u{1b}'), "escape codes in {seen}");
            std::thread::spawn(move || for _ in lines {});
            return (child, seen);
        }
    }
    let _ = child.wait();
    panic!("{arguments:?} ended before it was ready: {seen}");
}

/// A demonstration taught on the simulated cell into `dir/SPOOL` and a
/// small model (10 components) fitted from it into `dir/m.vtpm`: what a
/// test of the fleet registers and rolls out.
pub fn taught_and_fitted(
    dir: &std::path::Path,
    spool: &str,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let spool = dir.join(spool);
    let taught = vtp(&["teach", "--sim", "--spool", spool.to_str().unwrap()]);
    assert!(taught.status.success(), "{}", stderr(&taught));
    let model = dir.join("m.vtpm");
    let fitted = vtp(&[
        "fit",
        "--episodes",
        spool.join("cell-1/00000000").to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--components",
        "10",
    ]);
    assert!(fitted.status.success(), "{}", stderr(&fitted));
    (spool, model)
}

/// A service that is killed if the test fails before it stops it.
pub struct Running(pub Option<Child>);

impl Running {
    /// Stops it as Ctrl-C does and checks it ended cleanly.
    pub fn stop(mut self) {
        interrupt(self.0.take().unwrap());
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Stops a service as Ctrl-C does and checks it ended cleanly.
pub fn interrupt(mut child: Child) {
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let ended = child.wait().unwrap();
    assert!(ended.success(), "{ended}");
}

/// A UDP port on loopback that was free a moment ago (QUIC is UDP).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A throwaway fleet set up as the README's walk-through does it, with
/// the binary: an authority (`vtp pki init`), a bundle per member (`vtp pki
/// issue`) and `vtp router` with the roster's access control, listening on
/// a free loopback port. Every networked test of the binary runs on one,
/// so they all go through mutual TLS, the router's access control and
/// signed requests. The router is killed when the fleet is dropped (a
/// failed test leaves no process behind); [`Fleet::stop`] checks it ends
/// cleanly on Ctrl-C.
pub struct Fleet {
    /// The authority's directory; the bundles are in `PKI/NAME`.
    pub pki: std::path::PathBuf,
    /// Each member's bundle directory, by name.
    bundles: std::collections::HashMap<String, String>,
    /// Where members dial the router (`quic/localhost:PORT`: the router's
    /// certificate names localhost, which a client checks).
    pub dial: String,
    router: Option<Child>,
}

impl Fleet {
    /// The authority in `dir/pki`, the router and every `(role, name)` of
    /// `members` issued (the router reads the roster when it starts, so
    /// every member is issued first), and the router running.
    pub fn start(dir: &std::path::Path, members: &[(&str, &str)]) -> Fleet {
        let pki = dir.join("pki");
        let pki_arg = pki.to_str().unwrap();
        let init = vtp(&["pki", "init", "--pki", pki_arg]);
        assert!(init.status.success(), "{}", stderr(&init));
        let mut bundles = std::collections::HashMap::new();
        for (role, name) in std::iter::once(&("router", "router")).chain(members) {
            let issued = vtp(&[
                "pki", "issue", "--pki", pki_arg, "--role", role, "--name", name,
            ]);
            assert!(issued.status.success(), "{name}: {}", stderr(&issued));
            bundles.insert(
                name.to_string(),
                pki.join(name).to_str().unwrap().to_owned(),
            );
        }
        let port = free_udp_port();
        let listen = format!("quic/127.0.0.1:{port}");
        let (router, _) = service(
            &[
                "router",
                "--identity",
                &bundles["router"],
                "--pki",
                pki_arg,
                "--listen",
                &listen,
            ],
            "listening on",
        );
        Fleet {
            pki,
            bundles,
            dial: format!("quic/localhost:{port}"),
            router: Some(router),
        }
    }

    /// The directory of `name`'s bundle.
    #[track_caller]
    pub fn bundle(&self, name: &str) -> &str {
        self.bundles
            .get(name)
            .unwrap_or_else(|| panic!("{name} is not a member of the fleet"))
    }

    /// What a networked command run as `name` is given: its bundle and the
    /// router.
    #[track_caller]
    pub fn member(&self, name: &str) -> [&str; 4] {
        ["--identity", self.bundle(name), "--connect", &self.dial]
    }

    /// Stops the router as Ctrl-C does and checks it ended cleanly.
    pub fn stop(mut self) {
        interrupt(self.router.take().unwrap());
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        if let Some(mut router) = self.router.take() {
            let _ = router.kill();
            let _ = router.wait();
        }
    }
}
