//! `vtp doctor` against the controller simulator and video files, on
//! health and on each failure it can tell: nothing at the address,
//! something else on the port, a missing camera, a wrong frame size, a
//! capped lens.

mod common;

use common::{interrupt, service_until, vtp};
use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::videoio;
use std::path::Path;

/// A lossless grey video of `frames` frames, each filled by `pixel(x, y)`.
fn video(path: &Path, size: (i32, i32), frames: usize, pixel: impl Fn(i32, i32) -> u8) {
    let fourcc = videoio::VideoWriter::fourcc('F', 'F', 'V', '1').unwrap();
    let mut writer = videoio::VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        30.0,
        Size::new(size.0, size.1),
        false,
    )
    .unwrap();
    assert!(
        writer.is_opened().unwrap(),
        "no FFV1 encoder in this OpenCV"
    );
    let mut frame =
        Mat::new_rows_cols_with_default(size.1, size.0, opencv::core::CV_8UC1, 0.into()).unwrap();
    for y in 0..size.1 {
        for x in 0..size.0 {
            *frame.at_2d_mut::<u8>(y, x).unwrap() = pixel(x, y);
        }
    }
    for _ in 0..frames {
        writer.write(&frame).unwrap();
    }
}

fn doctor(arguments: &[&str]) -> (bool, serde_json::Value) {
    let output = vtp(&[&["doctor", "--json"][..], arguments].concat());
    let report: serde_json::Value = serde_json::from_slice(&output.stdout)
        .unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&output.stderr)));
    (output.status.success(), report)
}

/// The verdict of `check` in `report`, and its fix.
fn finding(report: &serde_json::Value, check: &str) -> (String, String) {
    let found = report["findings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["check"] == check)
        .unwrap_or_else(|| panic!("no {check:?} in {report:#}"));
    (
        found["verdict"].as_str().unwrap().to_owned(),
        found["fix"].as_str().unwrap_or("").to_owned(),
    )
}

#[test]
fn a_healthy_cell_passes_and_each_broken_piece_is_named_with_its_fix() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let spool = spool.to_str().unwrap();
    let good = directory.path().join("good.avi");
    // A ramp of every grey level, as a lit scene spans them.
    video(&good, (640, 480), 40, |x, y| ((x + y) % 250) as u8 + 3);
    // Its stdout is exactly the bound address.
    let (controller, said) =
        service_until(&["sim", "controller", "--listen", "127.0.0.1:0"], |line| {
            line.starts_with("127.0.0.1:")
        });
    let address = said
        .lines()
        .find(|line| line.starts_with("127.0.0.1:"))
        .unwrap()
        .to_owned();

    let (passed, report) = doctor(&[
        "--controller",
        &address,
        "--camera",
        good.to_str().unwrap(),
        "--spool",
        spool,
    ]);
    assert!(passed, "{report:#}");
    assert_eq!(report["failed"], 0, "{report:#}");
    for check in [
        "controller reachable",
        "MXT packet size",
        "pose inside reach",
        "camera opens",
        "frame size",
        "grey levels",
        "frame rate",
        "clock",
    ] {
        assert_eq!(finding(&report, check).0, "ok", "{check}: {report:#}");
    }
    // The round trip is this machine's load, not the link's: a test
    // machine busy with other work may see a reply over half a cycle,
    // which warns (the thresholds are the unit tests' in
    // `vtp_edge::doctor`); it never fails on loopback.
    let (verdict, _) = finding(&report, "round trip");
    assert!(verdict == "ok" || verdict == "warn", "{report:#}");
    // The disk is this machine's, not the cell's: under an hour of
    // recording free it warns (the thresholds are the unit tests' in
    // `vtp_edge::doctor`); it never fails with gigabytes free, and it
    // says how much.
    let (verdict, _) = finding(&report, "disk for the spool");
    assert!(verdict == "ok" || verdict == "warn", "{report:#}");
    let disk = report["findings"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["check"] == "disk for the spool")
        .unwrap();
    let seen = disk["seen"].as_str().unwrap();
    assert!(
        seen.contains("GB free") && seen.contains("of 30 Hz VGA recording"),
        "{seen}"
    );
    // The table a person reads says the same, and what comes next.
    let table = vtp(&["doctor", "--controller", &address, "--spool", spool]);
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(text.contains("ok    controller reachable"), "{text}");
    assert!(text.contains("vtp teach"), "{text}");
    interrupt(controller);

    // Nothing at the address any more.
    let (passed, report) = doctor(&["--controller", &address, "--spool", spool]);
    assert!(!passed);
    let (verdict, fix) = finding(&report, "controller reachable");
    assert_eq!(verdict, "fail");
    assert!(fix.contains("Mxt") && fix.contains("ENET"), "{fix}");

    // Something else answers on the port.
    let stranger = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let stranger_address = stranger.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let mut buffer = [0u8; 512];
        while let Ok((_, from)) = stranger.recv_from(&mut buffer) {
            let _ = stranger.send_to(b"HELLO", from);
        }
    });
    let (passed, report) = doctor(&["--controller", &stranger_address, "--spool", spool]);
    assert!(!passed);
    let (verdict, fix) = finding(&report, "controller reachable");
    assert_eq!(verdict, "fail");
    assert!(fix.contains("something else listens"), "{fix}");

    // A camera that is not there, one of the wrong size, one capped.
    let missing = directory.path().join("missing.avi");
    let (passed, report) = doctor(&["--camera", missing.to_str().unwrap(), "--spool", spool]);
    assert!(!passed);
    assert_eq!(finding(&report, "camera opens").0, "fail");
    let small = directory.path().join("small.avi");
    video(&small, (320, 240), 5, |x, _| x as u8);
    let (passed, report) = doctor(&["--camera", small.to_str().unwrap(), "--spool", spool]);
    assert!(!passed);
    let (verdict, fix) = finding(&report, "frame size");
    assert_eq!(verdict, "fail");
    assert!(fix.contains("--resize"), "{fix}");
    let capped = directory.path().join("capped.avi");
    video(&capped, (640, 480), 10, |_, _| 4);
    let (passed, report) = doctor(&["--camera", capped.to_str().unwrap(), "--spool", spool]);
    assert!(!passed);
    let (verdict, fix) = finding(&report, "grey levels");
    assert_eq!(verdict, "fail");
    assert!(fix.contains("lens cap"), "{fix}");
}
