//! The `vtp` binary, run as a user runs it.

use ndarray::{Array2, Array3, ArrayD};
use std::path::Path;
use std::process::{Command, Output};

fn vtp(arguments: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vtp"))
        .args(arguments)
        .output()
        .expect("vtp runs")
}

fn pca_fit(frames: &Path, components: usize, out: &Path) -> Output {
    vtp(&[
        "pca",
        "fit",
        "--frames",
        frames.to_str().unwrap(),
        "--components",
        &components.to_string(),
        "--out",
        out.to_str().unwrap(),
    ])
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// 40 frames of 12 x 10: a bright square moving over a gradient, + noise.
fn frames() -> Array3<u8> {
    Array3::from_shape_fn((40, 10, 12), |(i, y, x)| {
        let square = (x as i64 - (i as i64 % 10)).abs() < 3 && (y as i64 - 5).abs() < 3;
        let base = if square {
            220
        } else {
            40 + 10 * x as u8 + y as u8
        };
        base.wrapping_add(((i * 7 + x * 3 + y) % 5) as u8)
    })
}

#[test]
fn pca_fit_writes_arrays_and_one_json_line() {
    let directory = tempfile::tempdir().unwrap();
    let input = directory.path().join("frames.npy");
    let output = directory.path().join("pca.npz");
    ndarray_npy::write_npy(&input, &frames()).unwrap();
    let run = pca_fit(&input, 5, &output);
    assert!(run.status.success(), "{}", stderr(&run));
    let stdout = String::from_utf8(run.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    let summary: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(summary["frames"], 40);
    assert_eq!(summary["pixels"], 120);
    assert_eq!(summary["components"], 5);
    assert!(summary["fit_seconds"].as_f64().unwrap() > 0.0);
    assert!(summary["peak_rss_bytes"].as_u64().unwrap() > 1_000_000);

    let mut npz = ndarray_npy::NpzReader::new(std::fs::File::open(&output).unwrap()).unwrap();
    let mean: ArrayD<f32> = npz.by_name("mean").unwrap();
    let components: Array2<f32> = npz.by_name("components").unwrap();
    let eigenvalues: ArrayD<f32> = npz.by_name("eigenvalues").unwrap();
    let scores: Array2<f32> = npz.by_name("scores").unwrap();
    assert_eq!(mean.shape(), [120]);
    assert_eq!(components.shape(), [5, 120]);
    assert_eq!(eigenvalues.shape(), [5]);
    assert_eq!(scores.shape(), [40, 5]);

    // The file holds what the library computes.
    let data = frames();
    let rows: Vec<&[u8]> = data.as_slice().unwrap().chunks(120).collect();
    let fit = vtp_trainer::pca::fit(&rows, 5).unwrap();
    assert_eq!(components.as_slice().unwrap(), fit.components.as_slice());
    assert_eq!(scores.as_slice().unwrap(), fit.scores.as_slice());
}

#[test]
fn pca_fit_accepts_flat_frames() {
    let directory = tempfile::tempdir().unwrap();
    let input = directory.path().join("flat.npy");
    let flat = frames().into_shape_with_order((40, 120)).unwrap();
    ndarray_npy::write_npy(&input, &flat).unwrap();
    let output = directory.path().join("pca.npz");
    let run = pca_fit(&input, 3, &output);
    assert!(run.status.success(), "{}", stderr(&run));
}

#[test]
fn pca_fit_explains_bad_input() {
    let directory = tempfile::tempdir().unwrap();
    let out = directory.path().join("never.npz");
    let out = out.to_str().unwrap();

    let missing = pca_fit(Path::new("/nonexistent/frames.npy"), 50, Path::new(out));
    assert!(!missing.status.success());
    assert!(
        stderr(&missing).contains("/nonexistent/frames.npy"),
        "{}",
        stderr(&missing)
    );

    let floats = directory.path().join("floats.npy");
    ndarray_npy::write_npy(&floats, &Array2::<f32>::zeros((4, 4))).unwrap();
    let wrong_type = pca_fit(&floats, 50, Path::new(out));
    assert!(!wrong_type.status.success());
    assert!(
        stderr(&wrong_type).contains("uint8"),
        "{}",
        stderr(&wrong_type)
    );

    let few = directory.path().join("few.npy");
    ndarray_npy::write_npy(&few, &frames()).unwrap();
    let too_many = pca_fit(&few, 40, Path::new(out));
    assert!(!too_many.status.success());
    assert!(
        stderr(&too_many).contains("record more frames"),
        "{}",
        stderr(&too_many)
    );
    assert!(!Path::new(out).exists(), "a failed fit left an output file");
}

#[test]
fn quick_bench_reports_every_figure_and_its_model_is_usable() {
    let directory = tempfile::tempdir().unwrap();
    let model = directory.path().join("bench.vtpm");
    let run = vtp(&[
        "bench",
        "--quick",
        "--json",
        "--save-model",
        model.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    for key in [
        "pca_fit_seconds",
        "pca_peak_rss_bytes",
        "frame_compute_ms_median",
        "frame_compute_ms_p99",
        "bpm_seconds",
        "bpm_final_residual",
    ] {
        let value = report[key].as_f64().unwrap_or(-1.0);
        assert!(value > 0.0, "{key} = {}", report[key]);
    }
    assert_eq!(report["data"]["frames"], 817);

    let show = vtp(&["model", "show", "--json", model.to_str().unwrap()]);
    assert!(show.status.success(), "{}", stderr(&show));
    let summary: serde_json::Value = serde_json::from_slice(&show.stdout).unwrap();
    assert_eq!(summary["components"], 20);
    assert_eq!(summary["network"], serde_json::json!([22, 50, 2]));
    assert_eq!(summary["training"]["frames"], 817);

    let npz = directory.path().join("model.npz");
    let export = vtp(&[
        "model",
        "export",
        model.to_str().unwrap(),
        "--npz",
        npz.to_str().unwrap(),
    ]);
    assert!(export.status.success(), "{}", stderr(&export));
    let mut reader = ndarray_npy::NpzReader::new(std::fs::File::open(&npz).unwrap()).unwrap();
    let components: Array2<f32> = reader.by_name("components").unwrap();
    assert_eq!(components.shape(), [20, 160 * 120]);
    let goals: Array2<f32> = reader.by_name("goal_scores").unwrap();
    assert_eq!(goals.shape(), [2, 20]);

    // A corrupted model is refused with a reason, not played.
    let mut bytes = std::fs::read(&model).unwrap();
    bytes.truncate(bytes.len() - 10);
    let corrupt = directory.path().join("corrupt.vtpm");
    std::fs::write(&corrupt, &bytes).unwrap();
    let refused = vtp(&["model", "show", corrupt.to_str().unwrap()]);
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("not a usable vtp model"),
        "{}",
        stderr(&refused)
    );
}

#[test]
fn help_teaches_the_commands() {
    let help = vtp(&["--help"]);
    let text = String::from_utf8(help.stdout).unwrap();
    for word in ["pca", "bench", "model", "vtp bench"] {
        assert!(text.contains(word), "--help lacks {word}: {text}");
    }
    let fit_help = String::from_utf8(vtp(&["pca", "fit", "--help"]).stdout).unwrap();
    assert!(fit_help.contains("(M, H, W)"), "{fit_help}");
}

#[test]
fn sim_snapshot_writes_a_png_to_look_at() {
    let directory = tempfile::tempdir().unwrap();
    let out = directory.path().join("frame.png");
    let run = vtp(&[
        "sim",
        "snapshot",
        "--block",
        "300,-10,15",
        "--hand",
        "240,-20",
        "--lamps",
        "darker",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    assert_eq!(
        (info.width, info.height, info.color_type),
        (640, 480, png::ColorType::Grayscale)
    );
    // Darker lamps: a little darker than all six (the table near gray 120;
    // daylight keeps it as mild as the paper's darker condition), not black.
    let mean = pixels.iter().map(|&v| v as f64).sum::<f64>() / pixels.len() as f64;
    assert!((70.0..115.0).contains(&mean), "mean gray {mean}");

    let bad = vtp(&[
        "sim",
        "snapshot",
        "--block",
        "300,0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("must be 3"), "{}", stderr(&bad));
    let bad_lamps = vtp(&[
        "sim",
        "snapshot",
        "--block",
        "300,0,0",
        "--lamps",
        "7",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        stderr(&bad_lamps).contains("original, darker"),
        "{}",
        stderr(&bad_lamps)
    );
}

#[test]
fn sim_controller_serves_mxt_and_stops_on_ctrl_c() {
    use std::io::BufRead;
    use vtp_proto::mxt::{Command as MxtCommand, DataType, MxtPacket};
    let mut child = Command::new(env!("CARGO_BIN_EXE_vtp"))
        .args(["sim", "controller", "--listen", "127.0.0.1:0"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let address: std::net::SocketAddr = line.trim().parse().expect("the bound address on stdout");
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    socket
        .set_read_timeout(Some(std::time::Duration::from_secs(2)))
        .unwrap();
    let mut packet = MxtPacket::new(MxtCommand::Null);
    packet.recv_type = DataType::Pose;
    socket.send_to(&packet.encode(), address).unwrap();
    let mut buffer = [0u8; 256];
    let (length, _) = socket.recv_from(&mut buffer).unwrap();
    let reply = MxtPacket::decode_reply(&buffer[..length]).unwrap();
    assert!(reply.payload.pose().is_some());
    // Ctrl-C: a graceful stop with exit status 0.
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "{:?}", output.status);
    assert!(String::from_utf8_lossy(&output.stderr).contains("controller stopped"));
}

#[test]
fn robot_status_and_move_drive_a_controller() {
    use vtp_sim::controller::{ControllerConfig, ControllerSim, alarm};
    // The controller's link watchdog raised at 5 s instead of 200 ms: the
    // driver in the `vtp` child and the controller in this test share a
    // loaded 2-core machine, where either can be descheduled for more than
    // 200 ms (a timeout alarm seen once under a parallel build). What this
    // test checks is that status and move drive a controller to the target
    // without an alarm and that an out-of-reach target is refused before
    // moving; the watchdog itself is tested in vtp-sim's controller tests.
    let controller = ControllerSim::spawn(
        "127.0.0.1:0",
        ControllerConfig {
            timeout: std::time::Duration::from_secs(5),
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    let address = controller.local_addr().to_string();
    let status = vtp(&["robot", "status", "--controller", &address, "--json"]);
    assert!(status.status.success(), "{}", stderr(&status));
    let pose: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
    assert_eq!(pose["x_mm"], 200.0);

    let moved = vtp(&[
        "robot",
        "move",
        "--controller",
        &address,
        "--to",
        "230,-80",
        "--speed",
        "200",
    ]);
    assert!(moved.status.success(), "{}", stderr(&moved));
    assert_eq!(controller.hand_mm(), [230.0, -80.0]);
    assert_eq!(controller.status().alarm, alarm::NONE);

    // Out of reach: refused with the RV-1A's limit before the arm moves
    // (the controller raises no alarm).
    let refused = vtp(&[
        "robot",
        "move",
        "--controller",
        &address,
        "--to",
        "600,0",
        "--speed",
        "300",
    ]);
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("outside the RV-1A's reach: 120-418 mm"),
        "{}",
        stderr(&refused)
    );
    assert_eq!(controller.hand_mm(), [230.0, -80.0]);
    assert_eq!(controller.status().alarm, alarm::NONE);

    let silent = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let nobody = vtp(&[
        "robot",
        "status",
        "--controller",
        &silent.local_addr().unwrap().to_string(),
    ]);
    assert!(!nobody.status.success());
    assert!(
        stderr(&nobody).contains("real-time external control"),
        "{}",
        stderr(&nobody)
    );
}

#[test]
fn fit_makes_a_model_from_spooled_episodes_and_refuses_incomplete_ones() {
    use vtp_edge::spool::Spool;
    use vtp_proto::ImageSize;
    use vtp_proto::episode::{EpisodeStart, Step};
    let image = ImageSize {
        width: 160,
        height: 120,
    };
    let demos =
        vtp_trainer::synthetic::demonstrations(image, &vtp_trainer::synthetic::paper_plans(), 5);
    let directory = tempfile::tempdir().unwrap();
    let spool = Spool::open(directory.path().join("spool")).unwrap();
    let cell: vtp_proto::ids::CellId = "cell-1".parse().unwrap();
    let mut paths = Vec::new();
    for (episode, demo) in demos.iter().enumerate() {
        let mut writer = spool
            .begin(EpisodeStart {
                cell: cell.clone(),
                task: "push".parse().unwrap(),
                episode: episode as u64,
                image,
                operator: "test".into(),
                started_unix_ms: 0,
                kind: vtp_proto::episode::EpisodeKind::Demonstration,
            })
            .unwrap();
        for (sequence, frame) in demo.frames.iter().enumerate() {
            let hand = demo.hand_mm[sequence];
            writer
                .append(&Step {
                    sequence: sequence as u64,
                    capture_ns: sequence as u64 * 33_333_333,
                    frame: frame.clone(),
                    movement_mm: demo.movements[sequence],
                    hand_mm: [hand[0], hand[1], 24.0],
                })
                .unwrap();
        }
        paths.push(writer.finish().unwrap().path);
    }
    let model = directory.path().join("model.vtpm");
    let mut arguments = vec!["fit".to_string(), "--episodes".into()];
    arguments.extend(paths.iter().map(|p| p.display().to_string()));
    arguments.extend(
        [
            "--out",
            model.to_str().unwrap(),
            "--components",
            "10",
            "--lighting",
            "normalize",
        ]
        .map(String::from),
    );
    let arguments: Vec<&str> = arguments.iter().map(String::as_str).collect();
    let run = vtp(&arguments);
    assert!(run.status.success(), "{}", stderr(&run));
    let show = vtp(&["model", "show", "--json", model.to_str().unwrap()]);
    let summary: serde_json::Value = serde_json::from_slice(&show.stdout).unwrap();
    assert_eq!(summary["training"]["frames"], 817);
    assert_eq!(summary["preprocessing"], "Normalize");

    // An interrupted episode is refused with the reason.
    let mut writer = spool
        .begin(EpisodeStart {
            cell: cell.clone(),
            task: "push".parse().unwrap(),
            episode: 9,
            image,
            operator: "test".into(),
            started_unix_ms: 0,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .unwrap();
    writer
        .append(&Step {
            sequence: 0,
            capture_ns: 0,
            frame: demos[0].frames[0].clone(),
            movement_mm: [0.0, 0.0],
            hand_mm: [0.0; 3],
        })
        .unwrap();
    drop(writer);
    let broken = directory.path().join("spool/cell-1/00000009");
    let refused = vtp(&[
        "fit",
        "--episodes",
        broken.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("incomplete"),
        "{}",
        stderr(&refused)
    );
}

#[test]
fn teach_fit_and_play_on_the_simulated_cell() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let outcomes = directory.path().join("outcomes");
    let taught = vtp(&["teach", "--sim", "--spool", spool.to_str().unwrap()]);
    assert!(taught.status.success(), "{}", stderr(&taught));
    let episode = spool.join("cell-1/00000000");
    let model = directory.path().join("m.vtpm");
    let fitted = vtp(&[
        "fit",
        "--episodes",
        episode.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
        "--components",
        "10",
    ]);
    assert!(fitted.status.success(), "{}", stderr(&fitted));

    // Conventional playback from the demonstration's own start.
    let goal = vtp_edge::scenario::goal_argument(false);
    let replayed = vtp(&[
        "play",
        "--sim",
        "--replay",
        episode.to_str().unwrap(),
        "--goal",
        &goal,
        "--json",
        "--outcomes",
        outcomes.to_str().unwrap(),
    ]);
    assert!(replayed.status.success(), "{}", stderr(&replayed));
    let record: serde_json::Value = serde_json::from_slice(&replayed.stdout).unwrap();
    assert_eq!(record["outcome"]["cause"]["kind"], "replay_ended");
    let error = record["ground_truth"]["positional_error_mm"]
        .as_f64()
        .unwrap();
    assert!(error < 2.0, "replay error {error}");

    // The model, with a short time limit: stopped short, kept on disk,
    // and taken over by the scripted operator from where the arm held;
    // the takeover is a correction in the corrections spool.
    let corrections = directory.path().join("corrections");
    let played = vtp(&[
        "play",
        "--sim",
        "--model",
        model.to_str().unwrap(),
        "--max-seconds",
        "1",
        "--goal",
        &goal,
        "--take-over",
        corrections.to_str().unwrap(),
        "--as",
        "ana",
        "--json",
        "--outcomes",
        outcomes.to_str().unwrap(),
    ]);
    assert!(played.status.success(), "{}", stderr(&played));
    let record: serde_json::Value = serde_json::from_slice(&played.stdout).unwrap();
    assert_eq!(record["outcome"]["cause"]["kind"], "time_limit");
    assert!(record["outcome"]["steps"].as_u64().unwrap() >= 1);
    let kept = std::fs::read_dir(outcomes.join("cell-1")).unwrap().count();
    assert_eq!(kept, 2, "both outcomes kept");
    let steps = record["correction"]["steps"].as_u64().unwrap();
    let error = record["ground_truth"]["positional_error_mm"]
        .as_f64()
        .unwrap();
    assert!(
        error < 2.0,
        "after the takeover the block is {error} mm off"
    );
    let correction = vtp_edge::spool::Spool::open(&corrections)
        .unwrap()
        .read(&"cell-1".parse().unwrap(), 0)
        .unwrap();
    assert!(correction.complete);
    assert_eq!(correction.steps(), steps);
    assert_eq!(correction.start.operator, "ana");
    let vtp_proto::episode::EpisodeKind::Correction(takeover) = &correction.start.kind else {
        panic!("recorded as a {}", correction.start.kind.name());
    };
    assert_eq!(takeover.model, None, "played from a file");
    assert_eq!(takeover.stop_kind, "time limit");
    assert_eq!(takeover.policy_steps, 30);

    // The same stop retaken: the hand back at the playback's start, the
    // block put back, the start taught again into the same spool.
    let retaken = vtp(&[
        "play",
        "--sim",
        "--model",
        model.to_str().unwrap(),
        "--max-seconds",
        "1",
        "--goal",
        &goal,
        "--take-over",
        corrections.to_str().unwrap(),
        "--retake",
        "--json",
        "--outcomes",
        outcomes.to_str().unwrap(),
    ]);
    assert!(retaken.status.success(), "{}", stderr(&retaken));
    let record: serde_json::Value = serde_json::from_slice(&retaken.stdout).unwrap();
    assert_eq!(record["correction"]["kind"], "retake", "{record}");
    let error = record["ground_truth"]["positional_error_mm"]
        .as_f64()
        .unwrap();
    assert!(error < 2.0, "after the retake the block is {error} mm off");
    let retake = vtp_edge::spool::Spool::open(&corrections)
        .unwrap()
        .read(&"cell-1".parse().unwrap(), 1)
        .unwrap();
    assert!(retake.complete);
    let vtp_proto::episode::EpisodeKind::Retake(retaken) = &retake.start.kind else {
        panic!("recorded as a {}", retake.start.kind.name());
    };
    assert_eq!(retaken.stop_kind, "time limit");
    // Taught from where the playback started the hand (--hand's default,
    // 200, -30), where the takeover did not begin.
    let from_start =
        |step: &vtp_proto::episode::Step| (step.hand_mm[0] - 200.0).hypot(step.hand_mm[1] + 30.0);
    let retake_began = retake.step(0).unwrap();
    let takeover_began = correction.step(0).unwrap();
    assert!(
        from_start(&retake_began) < 1.0,
        "the retake began at {:?}",
        retake_began.hand_mm
    );
    assert!(
        from_start(&takeover_began) > 1.0,
        "the takeover began at {:?}",
        takeover_began.hand_mm
    );

    // Started where the demonstration ended (block at the goal, hand
    // where it left it), eq. 3 ends the playback at once; against a goal
    // 8 mm further on, the part is off. The inspecting operator rejects
    // that end and retakes it; without --inspect nothing is corrected.
    let demonstration = vtp_edge::spool::EpisodeReader::open_complete(&episode).unwrap();
    let end_hand = demonstration
        .step(demonstration.steps() - 1)
        .unwrap()
        .hand_mm;
    let [goal_x, goal_y] = vtp_edge::scenario::GOAL_MM;
    let block_at_goal = format!("{goal_x},{goal_y},0");
    let hand_at_end = format!("{},{}", end_hand[0], end_hand[1]);
    let further_goal = format!("{},{goal_y}", goal_x + 8.0);
    let rejected_spool = directory.path().join("rejected");
    for inspect in [false, true] {
        let mut arguments = vec![
            "play",
            "--sim",
            "--model",
            model.to_str().unwrap(),
            "--block",
            &block_at_goal,
            "--hand",
            &hand_at_end,
            "--goal",
            &further_goal,
            "--max-seconds",
            "5",
            "--take-over",
            rejected_spool.to_str().unwrap(),
            "--retake",
            "--json",
            "--outcomes",
            outcomes.to_str().unwrap(),
        ];
        if inspect {
            arguments.push("--inspect");
        }
        let played = vtp(&arguments);
        assert!(played.status.success(), "{}", stderr(&played));
        let record: serde_json::Value = serde_json::from_slice(&played.stdout).unwrap();
        assert_eq!(record["outcome"]["cause"]["kind"], "terminated", "{record}");
        if !inspect {
            assert!(record["correction"].is_null(), "{record}");
            continue;
        }
        assert_eq!(record["correction"]["kind"], "retake", "{record}");
        let retake = vtp_edge::spool::Spool::open(&rejected_spool)
            .unwrap()
            .read(&"cell-1".parse().unwrap(), 0)
            .unwrap();
        let vtp_proto::episode::EpisodeKind::Retake(rejected) = &retake.start.kind else {
            panic!("recorded as a {}", retake.start.kind.name());
        };
        assert_eq!(rejected.stop_kind, vtp_edge::takeover::REJECTED_KIND);
        let error = record["ground_truth"]["positional_error_mm"]
            .as_f64()
            .unwrap();
        assert!(error < 2.0, "after the retake the block is {error} mm off");
    }

    // The model evaluated from two starts on fresh cells, as JSON.
    let evaluated = vtp(&[
        "eval",
        "--model",
        model.to_str().unwrap(),
        "--starts",
        "265,-10,0;265,15,0@200,10",
        "--max-seconds",
        "1",
        "--json",
    ]);
    assert!(evaluated.status.success(), "{}", stderr(&evaluated));
    let report: serde_json::Value = serde_json::from_slice(&evaluated.stdout).unwrap();
    let results = report["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    for result in results {
        assert!(result["positional_error_mm"].as_f64().unwrap().is_finite());
        assert!(result["steps"].as_u64().unwrap() >= 1);
    }

    // The other demonstration's start puts the hand 50 mm beyond what this
    // one demonstration taught (y -30 to about 19 mm): refused before
    // moving, with the taught workspace in words.
    let beyond = vtp(&[
        "eval",
        "--model",
        model.to_str().unwrap(),
        "--starts",
        "265,40,0@200,50",
        "--max-seconds",
        "1",
    ]);
    assert!(!beyond.status.success());
    let said = stderr(&beyond);
    assert!(
        said.contains("the hand starts at (200.0, 50.0) mm, outside the taught workspace")
            && said.contains("20 mm margin")
            && said.contains("refused before moving"),
        "{said}"
    );

    let neither = vtp(&["play", "--sim"]);
    assert!(
        stderr(&neither).contains("exactly one of --model"),
        "{}",
        stderr(&neither)
    );
}

#[test]
fn play_with_a_camera_source_and_a_controller() {
    use vtp_sim::controller::{ControllerConfig, ControllerSim};
    let directory = tempfile::tempdir().unwrap();
    let model = directory.path().join("quick.vtpm");
    let bench = vtp(&[
        "bench",
        "--quick",
        "--json",
        "--save-model",
        model.to_str().unwrap(),
    ]);
    assert!(bench.status.success(), "{}", stderr(&bench));
    for index in 0..8 {
        let frame = directory.path().join(format!("f_{index:04}.png"));
        let block = format!("{},-10,0", 270 + index);
        let snapshot = vtp(&[
            "sim",
            "snapshot",
            "--block",
            &block,
            "--out",
            frame.to_str().unwrap(),
        ]);
        assert!(snapshot.status.success(), "{}", stderr(&snapshot));
    }
    let pattern = directory.path().join("f_%04d.png");
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let address = controller.local_addr().to_string();
    let outcomes = directory.path().join("outcomes");
    let arguments = |address: &str, resize: bool| {
        let mut list = vec![
            "play",
            "--camera",
            pattern.to_str().unwrap(),
            "--controller",
            address,
            "--model",
            model.to_str().unwrap(),
            "--json",
            "--outcomes",
            outcomes.to_str().unwrap(),
        ];
        if resize {
            list.push("--resize");
        }
        list.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    // The controller's home (200, -100) lies outside what the quick
    // model's demonstrations covered: refused, the arm not moved.
    let home = controller.hand_mm();
    let outside = vtp(&arguments(&address, true)
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    assert!(!outside.status.success());
    assert!(
        stderr(&outside).contains("outside the taught workspace"),
        "{}",
        stderr(&outside)
    );
    assert_eq!(controller.hand_mm(), home);
    // From a hand inside it: unresized, refused; resized, the model plays
    // until some stop or the sequence's end.
    let controller = ControllerSim::spawn(
        "127.0.0.1:0",
        ControllerConfig {
            home: vtp_proto::mxt::Pose {
                y: 50.0,
                ..ControllerConfig::default().home
            },
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    let address = controller.local_addr().to_string();
    // The quick model is 160 x 120; the frames are 640 x 480.
    let refused = vtp(&arguments(&address, false)
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("--resize"),
        "{}",
        stderr(&refused)
    );
    let played = vtp(&arguments(&address, true)
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>());
    let text = stderr(&played);
    if played.status.success() {
        let record: serde_json::Value = serde_json::from_slice(&played.stdout).unwrap();
        assert!(record["outcome"]["steps"].as_u64().unwrap() >= 1);
        assert!(
            record["ground_truth"].is_null(),
            "no ground truth outside the simulator"
        );
    } else {
        assert!(text.contains("has no more frames"), "{text}");
    }
    assert!(
        controller.status().cycles > 0,
        "the driver talked to the controller"
    );
}

#[test]
fn teaching_on_hardware_needs_a_camera_a_controller_and_a_terminal() {
    let missing = vtp(&["teach", "--spool", "/tmp/never"]);
    assert!(!missing.status.success());
    assert!(
        stderr(&missing).contains("--camera SOURCE and --controller ADDR"),
        "{}",
        stderr(&missing)
    );
    // A camera that exists, but no terminal to read keys from (stdin is
    // not a TTY under the test harness): a clear refusal, before the robot
    // is touched.
    let directory = tempfile::tempdir().unwrap();
    let frame = directory.path().join("f_0000.png");
    assert!(
        vtp(&[
            "sim",
            "snapshot",
            "--block",
            "300,0,0",
            "--out",
            frame.to_str().unwrap()
        ])
        .status
        .success()
    );
    let pattern = directory.path().join("f_%04d.png");
    let no_terminal = Command::new(env!("CARGO_BIN_EXE_vtp"))
        .args([
            "teach",
            "--camera",
            pattern.to_str().unwrap(),
            "--controller",
            "127.0.0.1:9",
            "--spool",
        ])
        .arg(directory.path().join("spool"))
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    assert!(!no_terminal.status.success());
    // Where the harness does have a controlling terminal, the keyboard
    // opens and the (absent) controller is the clear refusal instead.
    let text = stderr(&no_terminal);
    assert!(
        text.contains("interactive terminal") || text.contains("cannot take control of the robot"),
        "{text}"
    );
}

#[test]
fn the_quick_demo_runs_the_whole_loop_and_checks_itself() {
    let directory = tempfile::tempdir().unwrap();
    let data = directory.path().join("data");
    let report = directory.path().join("report");
    let demo = vtp(&[
        "demo",
        "--quick",
        "--json",
        "--data",
        data.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(demo.status.success(), "{}", stderr(&demo));
    let summary: serde_json::Value = serde_json::from_slice(&demo.stdout).unwrap();
    // Five models came back from the trainer over Zenoh (four from cell
    // 1's demonstrations, one retrained on cell 2's), as files `vtp play`
    // takes.
    let models = summary["models"].as_array().unwrap();
    assert_eq!(models.len(), 5);
    assert_eq!(models[0]["version"], "push@1");
    assert_eq!(models[4]["version"], "push@2");
    for model in models {
        let file = std::path::PathBuf::from(model["file"].as_str().unwrap());
        let shown = vtp(&["model", "show", file.to_str().unwrap(), "--json"]);
        assert!(shown.status.success(), "{}", stderr(&shown));
    }
    // Both demonstrations reached the trainer, every record once.
    assert!(summary["ingest"]["records_committed"].as_u64().unwrap() > 200);
    // Every playback was measured.
    for table in ["demonstration_starts", "spread", "lighting", "trust"] {
        for row in summary[table].as_array().unwrap() {
            assert!(row["positional_error_mm"].as_f64().unwrap().is_finite());
        }
    }
    assert_eq!(summary["lighting"].as_array().unwrap().len(), 6);
    // The targets that hold today (the simulated cell runs in lockstep, so
    // the same run comes out every time): from the demonstrations' starts
    // within 1 mm; starts inside their range end within 2 mm; in darker
    // light the model without a measure fails, as in the paper, and
    // normalization and diversification end within 1 mm; no false
    // success, every failing playback stopped within 3 s of its closest
    // view, no false stop. (The block pushed past the goal before a stop
    // is not yet within 5 mm everywhere.)
    let targets = summary["targets"].as_array().unwrap();
    for part in [
        "from the demonstrations' starts",
        "inside the demonstrations' range",
        "no measure",
        "normalization",
        "diversification",
        "false successes",
        "stopped within 3 s",
        "false stops",
    ] {
        let target = targets
            .iter()
            .find(|t| t["what"].as_str().unwrap().contains(part))
            .unwrap();
        assert_eq!(target["met"], true, "{target}");
    }
    // A target not met says how the playbacks it counts ended.
    for target in targets.iter().filter(|t| t["met"] == false) {
        assert!(
            target["why_not"]
                .as_str()
                .is_some_and(|why| why.contains(" x")),
            "{target}"
        );
    }
    // The fleet story: push@1 by canary to both cells, push@2 to cell 2,
    // rolled back; each step succeeded and says who asked; the history
    // has every activation, and both cells end on push@1.
    let fleet = &summary["fleet"];
    let steps = fleet["steps"].as_array().unwrap();
    let outcomes: Vec<(&str, &str)> = steps
        .iter()
        .map(|s| {
            (
                s["version"].as_str().unwrap(),
                s["outcome"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        outcomes,
        [
            ("push@1", "registered"),
            ("push@1", "succeeded"),
            ("push@2", "registered"),
            ("push@2", "succeeded"),
            ("push@1", "succeeded"),
        ],
        "{fleet}"
    );
    assert!(
        steps
            .iter()
            .all(|s| !s["asked_by"].as_str().unwrap().is_empty())
    );
    let activations: Vec<(&str, &str)> = fleet["history"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|h| h["state"] == "activated")
        .map(|h| (h["cell"].as_str().unwrap(), h["version"].as_str().unwrap()))
        .collect();
    assert_eq!(
        activations,
        [
            ("cell-1", "push@1"),
            ("cell-2", "push@1"),
            ("cell-2", "push@2"),
            ("cell-2", "push@1"),
        ],
        "{fleet}"
    );
    for cell in fleet["cells"].as_array().unwrap() {
        assert_eq!(cell[1], "push@1", "{cell}");
    }
    assert!(fleet["rollback_seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(summary["fleet_playback"].as_array().unwrap().len(), 1);
    for figure in [
        "index.html",
        "starts.svg",
        "paths.svg",
        "pca.png",
        "residual.svg",
        "loop.svg",
        "fig4.svg",
    ] {
        assert!(report.join(figure).exists(), "{figure}");
    }
    look_at_the_report(
        &report.join("index.html"),
        &directory.path().join("page.png"),
    );
}

/// Opens the report in headless Chromium (installed by scripts/setup.sh)
/// and checks the screenshot shows a page: the requested size, and more
/// than a blank or a single colour (text, tables and figures).
fn look_at_the_report(page: &std::path::Path, screenshot: &std::path::Path) {
    let shot = Command::new("chromium-headless-shell")
        .args([
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--window-size=1100,2400",
        ])
        .arg(format!("--screenshot={}", screenshot.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("chromium-headless-shell runs (scripts/setup.sh installs it)");
    assert!(
        shot.status.success(),
        "{}",
        String::from_utf8_lossy(&shot.stderr)
    );
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(screenshot).unwrap(),
    ));
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    assert_eq!((info.width, info.height), (1100, 2400));
    let channels = info.color_type.samples();
    let pixels = &pixels[..info.buffer_size()];
    let dark = pixels
        .chunks(channels)
        .filter(|pixel| pixel[..3].iter().map(|&v| v as u32).sum::<u32>() < 3 * 128)
        .count();
    let coloured = pixels
        .chunks(channels)
        .filter(|pixel| pixel[0].abs_diff(pixel[1]) > 40 || pixel[1].abs_diff(pixel[2]) > 40)
        .count();
    let total = pixels.len() / channels;
    // Text and table lines are dark; the targets (red, green) and figures
    // are coloured. A blank or failed page has neither.
    assert!(dark * 200 > total, "only {dark} of {total} pixels are dark");
    assert!(
        coloured * 2000 > total,
        "only {coloured} of {total} pixels are coloured"
    );
}

#[test]
fn an_edge_refuses_a_registry_key_that_is_not_one_and_says_what_it_expects() {
    let spool = tempfile::tempdir().unwrap();
    let edge = vtp(&[
        "edge",
        "--cell",
        "cell-1",
        "--spool",
        spool.path().to_str().unwrap(),
        "--registry-key",
        "abc123",
    ]);
    assert!(!edge.status.success());
    let text = stderr(&edge);
    assert!(text.contains("--registry-key"), "{text}");
    assert!(text.contains("64 hex digits"), "{text}");
    let sized = vtp(&["edge", "--cell", "cell-1", "--camera-size", "640-480"]);
    assert!(!sized.status.success());
    assert!(
        stderr(&sized).contains("WIDTHxHEIGHT"),
        "{}",
        stderr(&sized)
    );
}
