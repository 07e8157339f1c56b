//! The `vtp` binary under bad input and faults (issue 16): what it must
//! refuse, up front and saying why, instead of running into trouble.

use std::path::Path;
use std::process::{Child, Command};

mod common;

use common::{Fleet, refused, stderr, vtp};

/// A `vtp` service, awaited until a line holds `ready`.
fn service(arguments: &[&str], ready: &str) -> Child {
    common::service(arguments, ready).0
}

#[test]
fn two_services_never_share_a_data_directory() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(
        directory.path(),
        &[("registry", "registry"), ("trainer", "trainer")],
    );
    for (service_name, ready) in [
        ("registry", "registry started"),
        ("trainer", "trainer started"),
    ] {
        let data = directory.path().join(service_name);
        let data = data.to_str().unwrap();
        let arguments = [
            &[service_name, "--data", data][..],
            &fleet.member(service_name),
        ]
        .concat();
        let mut first = service(&arguments, ready);
        let second = vtp(&arguments);
        let pid = format!("vtp {service_name} (PID {})", first.id());
        refused(&second, &["in use by", &pid]);
        // kill -9 leaves the lock file behind, but not the lock: the next
        // one starts.
        first.kill().unwrap();
        first.wait().unwrap();
        let mut third = service(&arguments, ready);
        third.kill().unwrap();
        third.wait().unwrap();
    }
}

#[test]
fn a_data_directory_that_is_a_file_is_named_as_one() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(
        directory.path(),
        &[
            ("registry", "registry"),
            ("trainer", "trainer"),
            ("cell", "cell-1"),
        ],
    );
    let file = directory.path().join("plain-file");
    std::fs::write(&file, b"not a directory").unwrap();
    let file = file.to_str().unwrap();
    for service_name in ["registry", "trainer"] {
        let run = vtp(&[
            &[service_name, "--data", file][..],
            &fleet.member(service_name),
        ]
        .concat());
        refused(&run, &[file, "is a file, not a directory"]);
    }
    refused(
        &vtp(&["demos", "--data", file]),
        &[file, "is a file, not a directory"],
    );
    refused(
        &vtp(&[
            &["edge", "--cell", "cell-1", "--spool", file][..],
            &fleet.member("cell-1"),
        ]
        .concat()),
        &[file, "is a file, not a directory"],
    );
}

/// Makes `directory` and what is in it unwritable, for root too (root
/// ignores permission bits, not the immutable attribute), until dropped.
struct ReadOnly(Vec<std::path::PathBuf>);

impl ReadOnly {
    fn make(directory: &Path) -> ReadOnly {
        use std::os::unix::fs::PermissionsExt;
        let mut paths: Vec<_> = std::fs::read_dir(directory)
            .unwrap()
            .map(|entry| entry.unwrap().path())
            .filter(|path| path.is_file())
            .collect();
        paths.push(directory.to_owned());
        for path in &paths {
            let mode = if path.is_dir() { 0o555 } else { 0o444 };
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
        }
        let root = Command::new("id").arg("-u").output().unwrap().stdout == b"0\n";
        if root {
            let set = Command::new("chattr").arg("+i").args(&paths).status();
            assert!(
                set.is_ok_and(|status| status.success()),
                "as root, the test needs chattr +i to make {} read-only",
                directory.display()
            );
            return ReadOnly(paths);
        }
        ReadOnly(Vec::new())
    }
}

impl Drop for ReadOnly {
    fn drop(&mut self) {
        if !self.0.is_empty() {
            let _ = Command::new("chattr").arg("-i").args(&self.0).status();
        }
        for path in &self.0 {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755));
        }
    }
}

/// Every file in `directory` and its bytes.
fn contents(directory: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<_> = std::fs::read_dir(directory)
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.is_file())
        .map(|path| {
            let bytes = std::fs::read(&path).unwrap();
            (
                path.file_name().unwrap().to_string_lossy().into_owned(),
                bytes,
            )
        })
        .collect();
    files.sort();
    files
}

#[test]
fn demos_reads_a_trainer_directory_it_may_not_write() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(directory.path(), &[("trainer", "trainer")]);
    // One trainer stopped cleanly (no -wal left), one killed (-wal and
    // -shm left, as after a crash or while one runs).
    for (name, signal) in [("stopped", "-TERM"), ("killed", "-KILL")] {
        let data = directory.path().join(name);
        let mut trainer = service(
            &[
                &["trainer", "--data", data.to_str().unwrap()][..],
                &fleet.member("trainer"),
            ]
            .concat(),
            "trainer started",
        );
        let sent = Command::new("kill")
            .args([signal, &trainer.id().to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
        trainer.wait().unwrap();
        let before = contents(&data);
        let guard = ReadOnly::make(&data);
        let listed = vtp(&["demos", "--data", data.to_str().unwrap()]);
        assert!(listed.status.success(), "{name}: {}", stderr(&listed));
        assert!(
            String::from_utf8_lossy(&listed.stdout).contains("no demonstrations yet"),
            "{name}: {}",
            String::from_utf8_lossy(&listed.stdout)
        );
        drop(guard);
        assert_eq!(
            contents(&data),
            before,
            "{name}: vtp demos changed the directory"
        );
    }
}

#[test]
fn an_edge_refuses_a_bad_registry_key_before_creating_anything() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let models = directory.path().join("models");
    let run = vtp(&[
        "edge",
        "--cell",
        "cell-1",
        "--spool",
        spool.to_str().unwrap(),
        "--models",
        models.to_str().unwrap(),
        "--registry-key",
        "abc",
    ]);
    refused(&run, &["--registry-key", "64 hex digits"]);
    assert!(!spool.exists(), "the spool directory was created");
    assert!(!models.exists(), "the models directory was created");
}

/// A complete episode of `steps` small steps in `spool` (cell-1, number
/// `episode`); its directory.
fn small_episode(spool: &Path, episode: u64, steps: u64) -> std::path::PathBuf {
    use vtp_proto::episode::{EpisodeStart, Step};
    let image = vtp_proto::ImageSize {
        width: 16,
        height: 12,
    };
    let spool = vtp_edge::spool::Spool::open(spool).unwrap();
    let mut writer = spool
        .begin(EpisodeStart {
            cell: "cell-1".parse().unwrap(),
            task: "push".parse().unwrap(),
            episode,
            image,
            operator: "test".into(),
            started_unix_ms: 0,
            kind: vtp_proto::episode::EpisodeKind::Demonstration,
        })
        .unwrap();
    for sequence in 0..steps {
        writer
            .append(&Step {
                sequence,
                capture_ns: sequence * 33_333_333,
                frame: vec![sequence as u8; image.pixels()],
                movement_mm: [1.0, 0.0],
                hand_mm: [200.0 + sequence as f32, -30.0, 24.0],
            })
            .unwrap();
    }
    writer.finish().unwrap().path
}

#[test]
fn fit_and_replay_refuse_the_same_broken_episodes_the_same_way() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let model = directory.path().join("m.vtpm");
    let outcomes = directory.path().join("outcomes");
    let broken = |episode: u64, damage: &dyn Fn(&Path)| {
        let path = small_episode(&spool, episode, 10);
        damage(&path);
        path
    };
    let cases: [(&str, std::path::PathBuf, &[&str]); 3] = [
        (
            "a flipped bit in step 4",
            broken(0, &|path| {
                let records = path.join("records");
                let mut bytes = std::fs::read(&records).unwrap();
                // Inside record 5 (step 4), past its 16-byte header.
                let offset = record_offsets(&bytes)[5] + 16 + 20;
                bytes[offset] ^= 0x04;
                std::fs::write(&records, bytes).unwrap();
            }),
            &["record 5 is damaged (checksum); 4 steps readable"],
        ),
        (
            "half the records cut off",
            broken(1, &|path| {
                let records = path.join("records");
                let bytes = std::fs::read(&records).unwrap();
                std::fs::write(&records, &bytes[..bytes.len() / 2]).unwrap();
            }),
            &["is damaged", "steps readable"],
        ),
        (
            "no COMPLETE marker",
            broken(2, &|path| {
                std::fs::remove_file(path.join("COMPLETE")).unwrap()
            }),
            &["incomplete", "never marked complete"],
        ),
    ];
    for (what, episode, needles) in &cases {
        let episode = episode.to_str().unwrap();
        let fit = vtp(&[
            "fit",
            "--episodes",
            episode,
            "--out",
            model.to_str().unwrap(),
        ]);
        let fit_text = refused(&fit, needles);
        let play = vtp(&[
            "play",
            "--sim",
            "--replay",
            episode,
            "--outcomes",
            outcomes.to_str().unwrap(),
        ]);
        let play_text = refused(&play, needles);
        // One rule: the same reason, word for word, after the command's
        // own first line.
        let reason = |text: &str| text.lines().skip(1).collect::<Vec<_>>().join("\n");
        assert_eq!(reason(&fit_text), reason(&play_text), "{what}");
        assert!(
            !model.exists() && !outcomes.exists(),
            "{what}: something was written"
        );
    }
}

/// Where each framed record of a records file starts (16-byte header:
/// magic, body length, checksum).
fn record_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut offsets = Vec::new();
    let mut offset = 0;
    while offset + 16 <= bytes.len() {
        offsets.push(offset);
        offset +=
            16 + u32::from_le_bytes(bytes[offset + 4..offset + 8].try_into().unwrap()) as usize;
    }
    offsets
}

#[test]
fn fit_counts_each_demonstration_once() {
    let directory = tempfile::tempdir().unwrap();
    let episode = small_episode(&directory.path().join("spool"), 0, 3);
    let model = directory.path().join("m.vtpm");
    let same = format!("{}/", episode.display());
    let run = vtp(&[
        "fit",
        "--episodes",
        episode.to_str().unwrap(),
        &same,
        "--out",
        model.to_str().unwrap(),
    ]);
    refused(&run, &["is given twice", "counts once"]);
    assert!(!model.exists());
}

/// A .npy file of uint8 whose header claims `shape` and which holds
/// `data` bytes after it.
fn npy_claiming(path: &Path, shape: &str, data: usize) {
    let mut header = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': {shape}, }}");
    // Magic (6) + version (2) + length (2) + header + '\n', padded to 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend((0..data).map(|i| (i * 37 % 251) as u8));
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn pca_fit_checks_a_header_against_the_file_before_allocating() {
    let directory = tempfile::tempdir().unwrap();
    let out = directory.path().join("never.npz");
    let frames = directory.path().join("frames.npy");
    let fit = |frames: &Path| {
        vtp(&[
            "pca",
            "fit",
            "--frames",
            frames.to_str().unwrap(),
            "--components",
            "2",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    // The probe's file: 1e11 frames of VGA claimed, 4 KiB present. Before,
    // an allocation failure aborted the process (exit 134).
    npy_claiming(&frames, "(100000000000, 640, 480)", 4096);
    let run = fit(&frames);
    refused(&run, &["its header claims", "4224 bytes hold", "cut short"]);
    assert_eq!(run.status.code(), Some(1), "{}", stderr(&run));
    // More elements than a usize holds.
    npy_claiming(&frames, "(18446744073709551615, 18446744073709551615)", 16);
    refused(&fit(&frames), &["more elements than any file can hold"]);
    // A header that is right still fits.
    npy_claiming(&frames, "(8, 4, 4)", 8 * 16);
    let good = fit(&frames);
    assert!(good.status.success(), "{}", stderr(&good));
    assert!(out.exists());
}

#[test]
fn robot_move_refuses_a_target_out_of_reach_before_moving() {
    use vtp_sim::controller::{ControllerConfig, ControllerSim, alarm};
    let controller = ControllerSim::spawn("127.0.0.1:0", ControllerConfig::default()).unwrap();
    let address = controller.local_addr().to_string();
    let home = controller.hand_mm();
    let started = std::time::Instant::now();
    let run = vtp(&[
        "robot",
        "move",
        "--controller",
        &address,
        "--to",
        "1000,1000",
    ]);
    refused(
        &run,
        &[
            "outside the RV-1A's reach: 120-418 mm",
            "1414.2 mm",
            "nothing was moved",
        ],
    );
    // Before, the arm drove for 5 s until the controller's alarm.
    assert!(started.elapsed() < std::time::Duration::from_secs(3));
    assert_eq!(controller.hand_mm(), home);
    assert_eq!(controller.status().alarm, alarm::NONE);
    refused(
        &vtp(&["robot", "move", "--controller", &address, "--to", "335"]),
        &["--to \"335\" must be 2 or 3 finite numbers"],
    );
}

#[test]
fn a_start_off_the_simulated_table_is_refused_up_front() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let snapshot = directory.path().join("s.png");
    let snapshot = snapshot.to_str().unwrap();
    // vtp eval checks its starts before it even loads the model.
    let missing_model = directory.path().join("none.vtpm");
    let missing_model = missing_model.to_str().unwrap();
    for (arguments, needles) in [
        (
            vec!["eval", "--model", missing_model, "--starts", "1,2,3"],
            vec!["--starts \"1,2,3\"", "the arm reaches 120-418 mm"],
        ),
        (
            vec![
                "eval",
                "--model",
                missing_model,
                "--starts",
                "265,-10,0;5000,0,0",
            ],
            vec![
                "not on the simulated table",
                "x -200 to 800 mm and y -500 to 500 mm",
            ],
        ),
        (
            vec!["eval", "--model", missing_model, "--starts", "265,-10,1e30"],
            vec!["not a sane angle"],
        ),
        (
            vec!["sim", "snapshot", "--block", "1,2,3", "--out", snapshot],
            vec!["--block", "the arm reaches 120-418 mm"],
        ),
        (
            vec!["sim", "snapshot", "--block", "2000,0,0", "--out", snapshot],
            vec!["not on the simulated table", "x -200 to 800 mm"],
        ),
        (
            vec![
                "teach",
                "--sim",
                "--block",
                "1,2,3",
                "--spool",
                spool.to_str().unwrap(),
            ],
            vec!["--block", "the arm reaches 120-418 mm"],
        ),
        (
            vec!["teach", "--sim", "--block", "700,0,0", "--hand", "600,-30"],
            vec!["the arm reaches 120-418 mm"],
        ),
    ] {
        let started = std::time::Instant::now();
        refused(&vtp(&arguments), &needles);
        assert!(
            started.elapsed() < std::time::Duration::from_secs(5),
            "{arguments:?} was not refused up front"
        );
    }
    // Teaching left nothing behind (it used to leave a 25 MB incomplete
    // episode), and no snapshot was written.
    assert!(!spool.exists(), "the spool was created");
    assert!(!Path::new(snapshot).exists());
}

#[test]
fn small_arguments_are_refused_saying_what_is_wanted() {
    // A benchmark of nothing is refused, not a panic on an empty sample.
    for flag in ["--steps=0", "--repeat=0"] {
        refused(
            &vtp(&["bench", "--quick", flag]),
            &["is not a count of at least 1"],
        );
    }
    let directory = tempfile::tempdir().unwrap();
    let missing_model = directory.path().join("none.vtpm");
    let missing_model = missing_model.to_str().unwrap();
    let outcomes = directory.path().join("outcomes");
    let outcomes = outcomes.to_str().unwrap();
    for limit in ["nan", "-1", "0", "inf", "1e30"] {
        let flag = format!("--max-seconds={limit}");
        refused(
            &vtp(&[
                "eval",
                "--model",
                missing_model,
                "--starts",
                "265,-10,0",
                &flag,
            ]),
            &["is not a time limit", "more than 0"],
        );
        refused(
            &vtp(&[
                "play",
                "--sim",
                "--model",
                missing_model,
                &flag,
                "--outcomes",
                outcomes,
            ]),
            &["is not a time limit"],
        );
    }
    for patience in ["nan", "-1", "0", "inf"] {
        refused(
            &vtp(&[
                "edge",
                "--cell",
                "cell-1",
                &format!("--fetch-patience={patience}"),
            ]),
            &["is not a patience", "more than 0"],
        );
    }
    refused(
        &vtp(&[
            "eval",
            "--model",
            missing_model,
            "--starts",
            "265,-10,0",
            "--goal",
            "335",
        ]),
        &["--goal \"335\" must be 2 or 3 finite numbers"],
    );
    refused(
        &vtp(&[
            "eval",
            "--model",
            missing_model,
            "--starts",
            "265,-10,0",
            "--lamps",
            "1,1,1",
        ]),
        &["names lamp 1 more than once"],
    );
    let jpeg = directory.path().join("s.jpg");
    refused(
        &vtp(&[
            "sim",
            "snapshot",
            "--block",
            "300,-10,15",
            "--out",
            jpeg.to_str().unwrap(),
        ]),
        &["writes PNG images", "ending in .png"],
    );
    assert!(!jpeg.exists());
    // The same in PNG is written, and is a PNG.
    let png = directory.path().join("s.PNG");
    let run = vtp(&[
        "sim",
        "snapshot",
        "--block",
        "300,-10,15",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", stderr(&run));
    assert_eq!(&std::fs::read(&png).unwrap()[..8], b"\x89PNG\r\n\x1a\n");
    assert!(!Path::new(outcomes).exists());
}

#[test]
fn training_a_cell_with_no_demonstrations_is_refused_at_submit() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(
        directory.path(),
        &[("trainer", "trainer"), ("operator", "ana")],
    );
    let data = directory.path().join("trainer");
    let mut trainer = service(
        &[
            &["trainer", "--data", data.to_str().unwrap()][..],
            &fleet.member("trainer"),
        ]
        .concat(),
        "trainer started",
    );
    let ana = fleet.member("ana");
    let train = vtp(&[&["train", "--cell", "cell-9", "--wait"][..], &ana].concat());
    refused(
        &train,
        &[
            "cell cell-9 has no complete demonstration of task push",
            "nothing was queued",
        ],
    );
    let jobs = vtp(&[&["jobs", "--all", "--json"][..], &ana].concat());
    assert!(jobs.status.success(), "{}", stderr(&jobs));
    let jobs: serde_json::Value = serde_json::from_slice(&jobs.stdout).unwrap();
    assert_eq!(jobs, serde_json::json!([]), "a job was queued");
    trainer.kill().unwrap();
    trainer.wait().unwrap();
}

#[test]
fn a_request_nobody_answers_says_what_happened() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(
        directory.path(),
        &[("registry", "registry"), ("operator", "ana")],
    );
    // Nothing listens at the address: a client cannot even open.
    let nowhere = format!("quic/localhost:{}", common::free_udp_port());
    let text = refused(
        &vtp(&[
            "jobs",
            "--identity",
            fleet.bundle("ana"),
            "--connect",
            &nowhere,
        ]),
        &[
            "cannot open a Zenoh session",
            "nothing answers at",
            "is running there",
        ],
    );
    assert!(!text.contains("within 30"), "{text}");
    // One sentence, not Zenoh's types and source files.
    assert!(
        !text.contains("Single(") && !text.contains(".rs:"),
        "{text}"
    );
    // A registry there, but no trainer: nothing serves the jobs key.
    let registry_data = directory.path().join("registry");
    let mut registry = service(
        &[
            &["registry", "--data", registry_data.to_str().unwrap()][..],
            &fleet.member("registry"),
        ]
        .concat(),
        "registry started",
    );
    let text = refused(
        &vtp(&[&["jobs"][..], &fleet.member("ana")].concat()),
        &[
            "no trainer answered",
            "serves vtp/trainer/jobs (no route: the service is down",
            "gave up after 0.",
        ],
    );
    assert!(!text.contains("within 30"), "{text}");
    registry.kill().unwrap();
    registry.wait().unwrap();
}

#[test]
fn a_person_reattaches_to_a_job_and_fetches_its_model_later() {
    let directory = tempfile::tempdir().unwrap();
    let fleet = Fleet::start(
        directory.path(),
        &[
            ("trainer", "trainer"),
            ("operator", "ana"),
            ("cell", "cell-1"),
        ],
    );
    let spool = directory.path().join("spool");
    let spool = spool.to_str().unwrap();
    let taught = vtp(&["teach", "--sim", "--spool", spool]);
    assert!(taught.status.success(), "{}", stderr(&taught));
    let data = directory.path().join("trainer");
    let data = data.to_str().unwrap();
    let mut trainer = service(
        &[&["trainer", "--data", data][..], &fleet.member("trainer")].concat(),
        "trainer started",
    );
    let mut edge = service(
        &[
            &["edge", "--cell", "cell-1", "--spool", spool][..],
            &fleet.member("cell-1"),
        ]
        .concat(),
        "streaming",
    );
    // The demonstration is in once the trainer lists it complete.
    let mut rows = serde_json::Value::Null;
    let complete = vtp_bus::wait::until_blocking(
        std::time::Duration::from_secs(60),
        std::time::Duration::from_millis(200),
        || {
            let listed = vtp(&["demos", "--data", data, "--json"]);
            assert!(listed.status.success(), "{}", stderr(&listed));
            rows = serde_json::from_slice(&listed.stdout).unwrap();
            rows[0]["complete"] == true
        },
    );
    assert!(complete.is_ok(), "never complete: {rows}");
    let connect = fleet.member("ana");
    let queued = vtp(&[
        &[
            "train",
            "--cell",
            "cell-1",
            "--components",
            "5",
            "--time-budget",
            "1",
            "--json",
        ][..],
        &connect,
    ]
    .concat());
    assert!(queued.status.success(), "{}", stderr(&queued));
    let job: serde_json::Value = serde_json::from_slice(&queued.stdout).unwrap();
    let job = job["job"].to_string();
    // Re-attached: followed to its end.
    let watched = vtp(&[&["jobs", "--watch", &job, "--json"][..], &connect].concat());
    assert!(watched.status.success(), "{}", stderr(&watched));
    let watched: serde_json::Value = serde_json::from_slice(&watched.stdout).unwrap();
    assert_eq!(watched["state"], "succeeded", "{watched}");
    // And its model fetched, later again.
    let out = directory.path().join("later.vtpm");
    let fetched = vtp(&[
        &[
            "jobs",
            "--fetch",
            &job,
            "--out",
            out.to_str().unwrap(),
            "--json",
        ][..],
        &connect,
    ]
    .concat());
    assert!(fetched.status.success(), "{}", stderr(&fetched));
    let fetched: serde_json::Value = serde_json::from_slice(&fetched.stdout).unwrap();
    assert_eq!(fetched["model_hash"], watched["model_hash"]);
    let shown = vtp(&["model", "show", out.to_str().unwrap(), "--json"]);
    assert!(shown.status.success(), "{}", stderr(&shown));
    let shown: serde_json::Value = serde_json::from_slice(&shown.stdout).unwrap();
    assert_eq!(shown["hash"], watched["model_hash"]);
    refused(
        &vtp(&[
            &["jobs", "--fetch", "999", "--out", out.to_str().unwrap()][..],
            &connect,
        ]
        .concat()),
        &["999"],
    );
    edge.kill().unwrap();
    edge.wait().unwrap();
    trainer.kill().unwrap();
    trainer.wait().unwrap();
}
