use super::*;

fn pose(x: f32, y: f32, z: f32) -> Pose {
    Pose {
        x,
        y,
        z,
        ..Pose::default()
    }
}

fn healthy() -> ControllerProbe {
    ControllerProbe {
        replies: 50,
        sent: 50,
        sizes: vec![PACKET_LEN],
        undecodable: 0,
        alarm: 0,
        pose: Some(pose(200.0, 10.0, 24.0)),
        round_trips: vec![Duration::from_micros(300); 50],
    }
}

fn verdicts(findings: &[Finding]) -> Vec<(&'static str, Verdict)> {
    findings.iter().map(|f| (f.check, f.verdict)).collect()
}

#[test]
fn a_healthy_controller_passes_every_check() {
    let findings = judge_controller("10.0.0.2:10000", &healthy());
    assert!(
        findings.iter().all(|f| f.verdict == Verdict::Ok),
        "{findings:#?}"
    );
    assert_eq!(findings.len(), 4);
}

#[test]
fn silence_and_a_stranger_on_the_port_are_told_apart() {
    let silent = ControllerProbe {
        sent: 50,
        ..ControllerProbe::default()
    };
    let findings = judge_controller("10.0.0.2:10000", &silent);
    assert_eq!(
        verdicts(&findings),
        [("controller reachable", Verdict::Fail)]
    );
    assert!(findings[0].fix.as_ref().unwrap().contains("Mxt"));
    let stranger = ControllerProbe {
        sent: 50,
        undecodable: 50,
        sizes: vec![12],
        ..ControllerProbe::default()
    };
    let findings = judge_controller("10.0.0.2:10000", &stranger);
    assert!(
        findings[0].seen.contains("none an MXT reply"),
        "{findings:#?}"
    );
    assert!(findings[0].fix.as_ref().unwrap().contains("something else"));
}

#[test]
fn lost_replies_old_firmware_and_an_alarm_are_named() {
    let probe = ControllerProbe {
        replies: 30,
        sizes: vec![LEGACY_PACKET_LEN],
        alarm: 1,
        ..healthy()
    };
    let findings = judge_controller("c", &probe);
    assert_eq!(
        verdicts(&findings),
        [
            ("controller reachable", Verdict::Warn),
            ("MXT packet size", Verdict::Warn),
            ("controller alarm", Verdict::Fail),
            ("pose inside reach", Verdict::Ok),
            ("round trip", Verdict::Ok),
        ]
    );
}

#[test]
fn a_pose_out_of_reach_or_not_a_number_fails() {
    assert_eq!(
        judge_pose(Some(pose(200.0, 10.0, 24.0))).verdict,
        Verdict::Ok
    );
    let far = judge_pose(Some(pose(500.0, 0.0, 24.0)));
    assert_eq!(far.verdict, Verdict::Fail);
    assert!(far.fix.unwrap().contains("418"), "names the reach");
    assert_eq!(
        judge_pose(Some(pose(f32::NAN, 0.0, 0.0))).verdict,
        Verdict::Fail
    );
    assert_eq!(judge_pose(None).verdict, Verdict::Fail);
}

#[test]
fn a_slow_link_fails_and_an_occasional_late_reply_warns() {
    let ms = |m: u64| Duration::from_millis(m);
    assert_eq!(
        judge_round_trip(&[ms(1), ms(1), ms(2)]).verdict,
        Verdict::Ok
    );
    assert_eq!(
        judge_round_trip(&[ms(1), ms(1), ms(9)]).verdict,
        Verdict::Warn
    );
    assert_eq!(
        judge_round_trip(&[ms(5), ms(5), ms(9)]).verdict,
        Verdict::Fail
    );
    assert_eq!(judge_round_trip(&[]).verdict, Verdict::Fail);
}

fn camera(range: (u8, u8), mean: f64, saturated: f64) -> CameraProbe {
    CameraProbe {
        size: Some(ImageSize::VGA),
        frames: 60,
        grey_range: range,
        mean_grey: mean,
        saturated,
        fps: 30.0,
        is_file: false,
    }
}

#[test]
fn grey_levels_catch_a_capped_lens_clipped_highlights_and_dark_rooms() {
    assert_eq!(
        judge_grey(&camera((10, 240), 120.0, 0.0)).verdict,
        Verdict::Ok
    );
    assert_eq!(
        judge_grey(&camera((0, 20), 5.0, 0.0)).verdict,
        Verdict::Fail
    );
    assert_eq!(
        judge_grey(&camera((10, 255), 180.0, 0.1)).verdict,
        Verdict::Warn
    );
    assert_eq!(
        judge_grey(&camera((0, 90), 25.0, 0.0)).verdict,
        Verdict::Warn
    );
}

#[test]
fn the_camera_fails_on_size_no_frames_and_a_slow_rate_but_a_file_has_no_rate() {
    let image = ImageSize::VGA;
    let wrong = Ok(CameraProbe {
        size: Some(ImageSize {
            width: 320,
            height: 240,
        }),
        ..CameraProbe::default()
    });
    let findings = judge_camera("0", image, &wrong);
    assert_eq!(findings.last().unwrap().verdict, Verdict::Fail);
    assert!(findings.last().unwrap().seen.contains("320x240"));
    let slow = Ok(CameraProbe {
        fps: 12.0,
        ..camera((10, 240), 120.0, 0.0)
    });
    assert_eq!(
        judge_camera("0", image, &slow).last().unwrap().verdict,
        Verdict::Fail
    );
    let file = Ok(CameraProbe {
        fps: 12.0,
        is_file: true,
        ..camera((10, 240), 120.0, 0.0)
    });
    assert_eq!(
        judge_camera("a.avi", image, &file).last().unwrap().verdict,
        Verdict::Ok
    );
    let missing = judge_camera("7", image, &Err("cannot open 7".into()));
    assert_eq!(verdicts(&missing), [("camera opens", Verdict::Fail)]);
}

#[test]
fn the_clock_and_the_disk_are_judged_by_their_margins() {
    assert_eq!(judge_clock(2_000, 1_000).verdict, Verdict::Ok);
    assert_eq!(judge_clock(1_000, 2_000).verdict, Verdict::Fail);
    let spool = Path::new("/spool");
    let minutes = |m: u64| Some(m * 60 * SPOOL_BYTES_PER_SECOND);
    assert_eq!(judge_disk(spool, minutes(5)).verdict, Verdict::Fail);
    assert_eq!(judge_disk(spool, minutes(30)).verdict, Verdict::Warn);
    assert_eq!(judge_disk(spool, minutes(120)).verdict, Verdict::Ok);
    assert_eq!(judge_disk(spool, None).verdict, Verdict::Fail);
}

#[test]
fn free_space_is_read_from_the_nearest_existing_directory() {
    let directory = tempfile::tempdir().unwrap();
    let free = free_bytes(&directory.path().join("not/yet/made")).unwrap();
    assert!(free > 0);
    // Relative, as the default vtp-data/spool is, before it exists.
    assert!(free_bytes(Path::new("no-such-dir-here/spool")).is_some());
}
