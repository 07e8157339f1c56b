//! The `vtp` binary with a registry: a model registered with `vtp
//! register`, then evaluated and played as NAME@VERSION, fetched from
//! `vtp registry` over Zenoh on an ephemeral loopback port.

use std::io::BufRead;
use std::process::{Command, Output, Stdio};

fn vtp(arguments: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vtp"))
        .args(arguments)
        .output()
        .expect("vtp runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

fn json(output: &Output) -> serde_json::Value {
    assert!(output.status.success(), "{}", stderr(output));
    serde_json::from_slice(&output.stdout).expect("one JSON value on stdout")
}

#[test]
fn eval_and_play_take_a_registered_version() {
    let directory = tempfile::tempdir().unwrap();
    let spool = directory.path().join("spool");
    let taught = vtp(&["teach", "--sim", "--spool", spool.to_str().unwrap()]);
    assert!(taught.status.success(), "{}", stderr(&taught));
    let model = directory.path().join("m.vtpm");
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
    let file_hash = json(&vtp(&["model", "show", model.to_str().unwrap(), "--json"]))["hash"]
        .as_str()
        .unwrap()
        .to_owned();

    let endpoint = vtp_bus::free_loopback_endpoint().unwrap();
    let registry_data = directory.path().join("registry");
    let mut registry = Command::new(env!("CARGO_BIN_EXE_vtp"))
        .args(["registry", "--data", registry_data.to_str().unwrap()])
        .args(["--listen", &endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The public key on stdout: the registry serves.
    let mut key = String::new();
    std::io::BufReader::new(registry.stdout.take().unwrap())
        .read_line(&mut key)
        .unwrap();
    assert_eq!(key.trim().len(), 64, "{key:?}");

    let connect = ["--connect", endpoint.as_str()];
    let registered = json(&vtp(&[
        &["register", "--model", "push", "--cell", "cell-1"][..],
        &["--file", model.to_str().unwrap(), "--as", "ada", "--json"],
        &connect,
    ]
    .concat()));
    assert_eq!(registered["model"]["version"], 1, "{registered}");

    // The version evaluates as the file does: the same bytes.
    let evaluated = json(&vtp(&[
        &["eval", "--model", "push@1", "--starts", "265,-10,0"][..],
        &["--max-seconds", "1", "--json"],
        &connect,
    ]
    .concat()));
    assert_eq!(evaluated["model"], "push@1");
    assert_eq!(evaluated["model_hash"], file_hash.as_str());
    assert_eq!(evaluated["results"].as_array().unwrap().len(), 1);

    // `vtp play` takes it too.
    let outcomes = directory.path().join("outcomes");
    let played = json(&vtp(&[
        &["play", "--sim", "--model", "push@1", "--max-seconds", "1"][..],
        &["--json", "--outcomes", outcomes.to_str().unwrap()],
        &connect,
    ]
    .concat()));
    assert!(
        played["outcome"]["steps"].as_u64().unwrap() >= 1,
        "{played}"
    );

    // A version that does not exist is refused, saying which.
    let missing = vtp(&[
        &["eval", "--model", "push@2", "--starts", "265,-10,0"][..],
        &connect,
    ]
    .concat());
    assert!(!missing.status.success());
    assert!(stderr(&missing).contains("push@2"), "{}", stderr(&missing));

    let status = Command::new("kill")
        .args(["-INT", &registry.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = registry.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
}
