//! What the `vtp` binary's tests share: running it as a person does, and
//! starting it as a service that is awaited until it says it is ready.

#![allow(dead_code)] // Each test file uses its own part.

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
