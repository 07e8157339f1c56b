//! `kill -9` of a real `vtp` service in the middle of its work, with the
//! other parties real `vtp` processes on loopback too: nothing recorded is
//! lost, and whoever was waiting or answering carries on when the service
//! is back on the same data directory and router.
//!
//! Each on a secure fleet (`common::Fleet`): every process a client of
//! `vtp router` on its own bundle, every state change signed.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How long one step may take before the test fails.
const STEP_TIMEOUT: Duration = Duration::from_secs(120);

mod common;

use common::{Fleet, json, stderr};

/// `vtp` with plain logs (the tests read them).
fn command() -> Command {
    let mut command = common::command();
    command.env("NO_COLOR", "1");
    command
}

fn vtp(arguments: &[&str]) -> Output {
    command().args(arguments).output().expect("vtp runs")
}

/// Polls `done` (another process's state: there is no event to await
/// across processes but its output) until it holds.
#[track_caller]
fn until(what: &str, done: impl FnMut() -> bool) {
    vtp_bus::wait::until_blocking(STEP_TIMEOUT, Duration::from_millis(50), done)
        .unwrap_or_else(|timed_out| panic!("waiting for {what}: {timed_out}"));
}

/// A running `vtp` process whose stdout and stderr lines are collected
/// (so it never blocks on a full pipe) and can be waited for.
struct Process {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Process {
    fn start(arguments: &[&str]) -> Process {
        let mut child = command()
            .args(arguments)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("vtp runs");
        let lines = Arc::new(Mutex::new(Vec::new()));
        for stream in [
            Box::new(child.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(child.stderr.take().unwrap()),
        ] {
            let lines = lines.clone();
            std::thread::spawn(move || {
                use std::io::BufRead;
                for line in std::io::BufReader::new(stream)
                    .lines()
                    .map_while(Result::ok)
                {
                    lines.lock().unwrap().push(line);
                }
            });
        }
        Process { child, lines }
    }

    /// Starts it and waits for a line containing `ready`.
    fn ready(arguments: &[&str], ready: &str) -> Process {
        let process = Process::start(arguments);
        process.wait_for(ready);
        process
    }

    fn lines(&self) -> Vec<String> {
        self.lines.lock().unwrap().clone()
    }

    fn count(&self, needle: &str) -> usize {
        self.lines().iter().filter(|l| l.contains(needle)).count()
    }

    #[track_caller]
    fn wait_for(&self, needle: &str) {
        let said = vtp_bus::wait::until_blocking(STEP_TIMEOUT, Duration::from_millis(20), || {
            self.count(needle) > 0
        });
        assert!(
            said.is_ok(),
            "no {needle:?} in: {}",
            self.lines().join("\n")
        );
    }

    /// The first line `matches` accepts, once it has come in.
    #[track_caller]
    fn wait_for_line(&self, matches: impl Fn(&str) -> bool) -> String {
        let mut found = None;
        let said = vtp_bus::wait::until_blocking(STEP_TIMEOUT, Duration::from_millis(20), || {
            found = self.lines().into_iter().find(|line| matches(line));
            found.is_some()
        });
        assert!(said.is_ok(), "no such line in: {}", self.lines().join("\n"));
        found.expect("found when the wait succeeded")
    }

    /// `kill -9`.
    fn kill(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

/// `vtp train --wait` keeps waiting through a trainer killed with SIGKILL
/// mid-job and restarted; the job runs again (its killed attempt counted),
/// the waiter gets its model, and the demonstration it was fitted on is
/// still there, complete.
#[test]
fn train_wait_outlives_a_trainer_killed_mid_job() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let spool = spool.to_str().unwrap();
    let taught = vtp(&["teach", "--sim", "--spool", spool]);
    assert!(taught.status.success(), "{}", stderr(&taught));
    let fleet = Fleet::start(
        directory.path(),
        &[
            ("trainer", "trainer"),
            ("operator", "ana"),
            ("cell", "cell-1"),
        ],
    );
    let data = directory.path().join("trainer");
    let data = data.to_str().unwrap();
    let trainer_arguments = [&["trainer", "--data", data][..], &fleet.member("trainer")].concat();
    let trainer = Process::ready(&trainer_arguments, "trainer started");
    let edge = Process::ready(
        &[
            &["edge", "--cell", "cell-1", "--spool", spool][..],
            &fleet.member("cell-1"),
        ]
        .concat(),
        "streaming",
    );
    let demos = || json(&vtp(&["demos", "--data", data, "--json"]));
    until("the demonstration complete", || {
        demos()[0]["complete"] == true
    });
    let before = demos();
    edge.kill();

    // Five images per frame (diversified) and 50 components: the job runs
    // for seconds, long enough to be caught running.
    let connect = fleet.member("ana");
    let out = directory.path().join("model.vtpm");
    let waiter = Process::start(
        &[
            &["train", "--cell", "cell-1", "--lighting", "diversify"][..],
            &["--time-budget", "5", "--wait", "--json"],
            &["--out", out.to_str().unwrap()],
            &connect,
        ]
        .concat(),
    );
    let jobs = || json(&vtp(&[&["jobs", "--all", "--json"][..], &connect].concat()));
    until("the job running", || jobs()[0]["state"] == "running");
    trainer.kill();
    waiter.wait_for("the trainer does not answer");

    let trainer = Process::ready(&trainer_arguments, "trainer started");
    let mut waiter = waiter;
    let status =
        vtp_bus::wait::until_some_blocking(STEP_TIMEOUT, Duration::from_millis(50), || {
            waiter.child.try_wait().unwrap()
        })
        .unwrap_or_else(|timed_out| panic!("{timed_out}: {}", waiter.lines().join("\n")));
    let said = waiter.lines();
    assert!(status.success(), "{}", said.join("\n"));
    let ended: serde_json::Value = said
        .iter()
        .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
        .find(serde_json::Value::is_object)
        .unwrap_or_else(|| panic!("no JSON in {said:?}"));
    assert_eq!(ended["state"], "succeeded", "{ended}");
    assert!(
        said.iter().any(|l| l.contains("the trainer answers again")),
        "{said:?}"
    );
    // The killed attempt counts (a kill hands nothing back), and it ran once
    // more.
    let job = &jobs()[0];
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    // The model it wrote is the job's.
    let shown = json(&vtp(&["model", "show", out.to_str().unwrap(), "--json"]));
    assert_eq!(shown["hash"], ended["model_hash"]);
    // The demonstration is as it was.
    assert_eq!(demos(), before);
    trainer.kill();
}

/// One row of `vtp history --json`, as (cell, model, state), the state's
/// spelling normalised (`health_check_failed` and `HealthCheckFailed`).
fn history_rows(member: &[&str]) -> Vec<(String, String, String)> {
    let rows = json(&vtp(&[&["history", "--json"][..], member].concat()));
    rows.as_array()
        .unwrap()
        .iter()
        .map(|row| {
            (
                row["cell"].as_str().unwrap().to_owned(),
                format!(
                    "{}@{}",
                    row["model"]["name"].as_str().unwrap(),
                    row["model"]["version"]
                ),
                row["state"]
                    .as_str()
                    .unwrap()
                    .replace('_', "")
                    .to_lowercase(),
            )
        })
        .collect()
}

/// Each answer an edge's log says it gave: (model, outcome kind).
fn answers(edge: &Process) -> Vec<(String, String)> {
    edge.lines()
        .iter()
        .filter(|line| line.contains("deployment order") && line.contains("outcome="))
        .map(|line| {
            let field = |name: &str| {
                let start = line.find(name).unwrap() + name.len();
                line[start..]
                    .split([' ', '('])
                    .next()
                    .unwrap()
                    .to_lowercase()
            };
            (field("model="), field("outcome="))
        })
        .collect()
}

fn write_model(path: &Path, seed: u64) {
    let image = vtp_proto::ImageSize {
        width: 64,
        height: 48,
    };
    let bytes = vtp_trainer::synthetic_model::probed_model(image, 4, seed)
        .unwrap()
        .encode();
    std::fs::write(path, bytes).unwrap();
}

/// A registry killed with SIGKILL right after it started a canary rollout
/// (the canary activates, the next cell fails its health check, the
/// rollout aborts and reverts the canary), restarted on the same data
/// directory and router: every answer each cell gave is in the history,
/// each failure on its own row, and every version registered is still
/// there.
#[test]
fn a_registry_killed_mid_rollout_keeps_every_answer_in_its_history() {
    let directory = tempfile::tempdir().unwrap();
    let path = |name: &str| directory.path().join(name).to_str().unwrap().to_owned();
    let fleet = Fleet::start(
        directory.path(),
        &[
            ("registry", "registry"),
            ("operator", "ana"),
            ("fleet-manager", "bob"),
            ("cell", "cell-a"),
            ("cell", "cell-b"),
        ],
    );
    let registry_data = path("registry");
    let registry_arguments = [
        &["registry", "--data", &registry_data][..],
        &fleet.member("registry"),
    ]
    .concat();
    let registry = Process::ready(&registry_arguments, "registry started");
    // The key is on stdout and "started" in the log on stderr: two pipes,
    // read by two threads, so the key may come in after the log line.
    let key = registry
        .wait_for_line(|line| line.len() == 64 && line.chars().all(|c| c.is_ascii_hexdigit()));
    // The operator registers; the fleet manager rolls out and reads.
    let ana = fleet.member("ana");
    let manager = fleet.member("bob");
    for (version, seed) in [(1, 1), (2, 2)] {
        let file = path(&format!("v{version}.vtpm"));
        write_model(Path::new(&file), seed);
        let registered = json(&vtp(&[
            &["register", "--model", "push", "--cell", "cell-b"][..],
            &["--file", &file, "--json"],
            &ana,
        ]
        .concat()));
        assert_eq!(registered["model"]["version"], version, "{registered}");
    }
    // cell-b's camera fits the models, cell-a's does not.
    let edge = |cell: &str, camera: &str| {
        Process::ready(
            &[
                &[
                    "edge",
                    "--cell",
                    cell,
                    "--spool",
                    &path(&format!("spool-{cell}")),
                ][..],
                &[
                    "--models",
                    &path(&format!("models-{cell}")),
                    "--registry-key",
                    &key,
                ],
                &["--camera-size", camera],
                &fleet.member(cell),
            ]
            .concat(),
            "takes deployment orders",
        )
    };
    let cell_b = edge("cell-b", "64x48");
    let cell_a = edge("cell-a", "32x32");
    let cells_online = || {
        json(&vtp(&[&["cells", "--json"][..], &manager].concat()))
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["online"] == true)
            .count()
            == 2
    };
    until("both cells online", cells_online);
    let rollout = |target: &str, cells: &str, canary: Option<&str>| {
        let mut arguments = vec!["rollout", target, "--cells", cells, "--json"];
        if let Some(canary) = canary {
            arguments.extend(["--canary", canary]);
        }
        json(&vtp(&[&arguments[..], &manager].concat()))["rollout"]
            .as_u64()
            .unwrap()
    };
    rollout("push@1", "cell-b", None);
    until("cell-b on push@1", || {
        history_rows(&manager).contains(&("cell-b".into(), "push@1".into(), "activated".into()))
    });

    // The canary rollout of push@2, and the registry killed at once.
    rollout("push@2", "cell-b,cell-a", Some("cell-b"));
    registry.kill();
    let registry = Process::ready(&registry_arguments, "registry started");
    until("cell-a's failure and cell-b's revert recorded", || {
        let rows = history_rows(&manager);
        rows.contains(&("cell-a".into(), "push@2".into(), "healthcheckfailed".into()))
            && rows
                .iter()
                .filter(|row| **row == ("cell-b".into(), "push@1".into(), "activated".into()))
                .count()
                >= 2
    });
    // Every report acknowledged: nothing still on its way.
    for edge in [&cell_a, &cell_b] {
        until("every report acknowledged", || {
            edge.count("report acknowledged") >= answers(edge).len()
        });
    }
    let rows = history_rows(&manager);
    eprintln!("history: {rows:?}");
    for (cell, edge) in [("cell-a", &cell_a), ("cell-b", &cell_b)] {
        let answered = answers(edge);
        eprintln!("{cell} answered {answered:?}");
        assert!(!answered.is_empty(), "{cell} answered nothing");
        for (model, outcome) in &answered {
            let recorded = rows
                .iter()
                .filter(|(c, m, s)| c == cell && m == model && s == outcome)
                .count();
            if outcome == "activated" {
                // An activation answers every copy of its order: one row.
                assert!(recorded >= 1, "{cell} {model} {outcome}: {rows:?}");
            } else {
                // A failure answers only its copy: one row each.
                let given = answered
                    .iter()
                    .filter(|a| a.0 == *model && a.1 == *outcome)
                    .count();
                assert_eq!(
                    recorded, given,
                    "{cell} {model} {outcome}: {answered:?} {rows:?}"
                );
            }
        }
    }
    let models = json(&vtp(&[&["models", "--json"][..], &manager].concat()));
    assert_eq!(models[0]["latest_version"], 2, "{models}");
    cell_a.kill();
    cell_b.kill();
    registry.kill();
}
