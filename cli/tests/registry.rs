//! The `vtp` binary on a secure fleet, as the README's multi-machine
//! walk-through runs it on one machine: an authority and a bundle per
//! member (`vtp pki`), a router with the fleet's access control, a registry
//! and an edge that learns the registry's key from its credential. A model
//! registered with `vtp register` is evaluated and played as NAME@VERSION
//! (its signature checked against the registry's key), and rolled out to
//! the cell by a fleet manager, whose role is the only one that may.

mod common;

use common::{
    Fleet, interrupt, json, refused, service, service_until, stderr, taught_and_fitted, vtp,
};
use std::path::Path;

fn path(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn a_registered_version_is_evaluated_played_and_rolled_out_on_a_secure_fleet() {
    let directory = tempfile::tempdir().unwrap();
    let (_, model) = taught_and_fitted(directory.path(), "spool");
    let file_hash = json(&vtp(&["model", "show", path(&model), "--json"]))["hash"]
        .as_str()
        .unwrap()
        .to_owned();

    // Enrolment, and the router, on the fleet's access control.
    let fleet = Fleet::start(
        directory.path(),
        &[
            ("registry", "registry"),
            ("operator", "ada"),
            ("fleet-manager", "bob"),
            ("cell", "cell-1"),
        ],
    );

    // The registry and the cell, each on its own certificate.
    let registry_data = directory.path().join("registry");
    // Ready when its public key is out, on a line of its own on stdout.
    let is_key = |line: &str| line.len() == 64 && line.chars().all(|c| c.is_ascii_hexdigit());
    let (registry, said) = service_until(
        &[
            &["registry", "--data", path(&registry_data)][..],
            &fleet.member("registry"),
        ]
        .concat(),
        is_key,
    );
    let registry_key = said.lines().find(|line| is_key(line)).unwrap().to_owned();
    let (edge, said) = service(
        &[
            &["edge", "--cell", "cell-1"][..],
            &["--spool", path(&directory.path().join("edge-spool"))],
            &["--models", path(&directory.path().join("cell"))],
            &fleet.member("cell-1"),
        ]
        .concat(),
        "takes deployment orders",
    );
    assert!(
        said.contains(&registry_key[..16]) && said.contains("from the registry's credential"),
        "the edge learnt another key: {said}"
    );
    let ada = fleet.member("ada");
    let bob = fleet.member("bob");
    let with = |arguments: &[&str], member: &[&str; 4]| vtp(&[arguments, &member[..]].concat());

    // Without a bundle the command refuses the secure link, saying how to
    // enrol; with ada's the version is registered in her name.
    refused(
        &vtp(&[
            "register",
            "--model",
            "push",
            "--cell",
            "cell-1",
            "--file",
            path(&model),
            "--connect",
            &fleet.dial,
        ]),
        &["vtp pki issue"],
    );
    let registered = json(&with(
        &[
            "register",
            "--model",
            "push",
            "--cell",
            "cell-1",
            "--file",
            path(&model),
            "--as",
            "mallory",
            "--json",
        ],
        &ada,
    ));
    assert_eq!(registered["model"]["version"], 1, "{registered}");

    // The version evaluates as the file does: the same bytes, checked
    // against the registry's signature.
    let evaluated = json(&with(
        &[
            "eval",
            "--model",
            "push@1",
            "--starts",
            "265,-10,0",
            "--max-seconds",
            "1",
            "--json",
        ],
        &ada,
    ));
    assert_eq!(evaluated["model"], "push@1");
    assert_eq!(evaluated["model_hash"], file_hash.as_str());
    assert_eq!(evaluated["results"].as_array().unwrap().len(), 1);
    let outcomes = directory.path().join("outcomes");
    // A second of push@1 on the simulated cell, as `member`.
    let play_as = |member: &[&str; 4]| {
        json(&with(
            &[
                "play",
                "--sim",
                "--model",
                "push@1",
                "--max-seconds",
                "1",
                "--json",
                "--outcomes",
                path(&outcomes),
            ],
            member,
        ))
    };
    let played = play_as(&ada);
    assert!(
        played["outcome"]["steps"].as_u64().unwrap() >= 1,
        "{played}"
    );
    assert!(
        played["reported"]["not_reported"]
            .as_str()
            .is_some_and(|why| why.contains("a cell's own reports")),
        "an operator's playback is not the cell's report: {played}"
    );
    refused(
        &with(
            &["eval", "--model", "push@2", "--starts", "265,-10,0"],
            &ada,
        ),
        &["push@2"],
    );

    // An operator may not roll out; the fleet manager may, and the cell
    // activates the version (its signature checked with the learnt key).
    refused(
        &with(&["rollout", "push@1", "--cells", "cell-1"], &ada),
        &["may not"],
    );
    let rolled = with(&["rollout", "push@1", "--cells", "cell-1", "--wait"], &bob);
    let text = String::from_utf8_lossy(&rolled.stdout).into_owned();
    assert!(rolled.status.success(), "{text}{}", stderr(&rolled));
    assert!(text.contains("cell-1: activated push@1"), "{text}");
    assert!(text.contains("succeeded after"), "{text}");
    let cells = json(&with(&["cells", "--json"], &bob));
    assert_eq!(cells[0]["running"]["version"], 1, "{cells}");
    let history = json(&with(&["history", "--json"], &bob));
    assert_eq!(history[0]["requested_by"], "bob", "{history}");
    // For a person: local ISO times, the rollout named.
    let table = String::from_utf8(with(&["history"], &bob).stdout).unwrap();
    assert!(
        table.contains("since (local time)") && table.contains("rollout 1"),
        "{table}"
    );
    assert!(
        table
            .lines()
            .skip(1)
            .all(|line| line.contains("T") && !line.contains("179")),
        "times as ISO dates, not unix milliseconds: {table}"
    );
    // Narrowed by time, in the forms a person writes.
    let recent = json(&with(&["history", "--since", "1h", "--json"], &bob));
    assert_eq!(recent.as_array().unwrap().len(), 1, "{recent}");
    let old = json(&with(&["history", "--until", "1d", "--json"], &bob));
    assert_eq!(old, serde_json::json!([]), "nothing ran a day ago: {old}");
    refused(
        &with(&["history", "--since", "yesterday"], &bob),
        &["is not a time", "2h"],
    );
    let models = json(&with(&["model", "show", "push@1", "--json"], &bob));
    assert_eq!(
        models["created_by"], "ada",
        "the signer, not --as: {models}"
    );
    assert_eq!(
        models["field_results"],
        serde_json::json!([]),
        "no playback reported yet: {models}"
    );
    let listed = json(&with(&["models", "--json"], &bob));
    assert_eq!(listed[0]["name"], "push", "{listed}");
    assert_eq!(
        listed[0]["field_results"],
        serde_json::json!([]),
        "{listed}"
    );

    // Played as the cell itself, the playback counts in the version's
    // field results (ada's above did not: a cell reports for itself only).
    let as_cell = play_as(&fleet.member("cell-1"));
    assert!(as_cell["reported"]["recorded"].is_string(), "{as_cell}");
    let shown = json(&with(&["model", "show", "push@1", "--json"], &bob));
    assert_eq!(shown["field_results"][0]["cell"], "cell-1", "{shown}");
    assert_eq!(shown["field_results"][0]["playbacks"], 1, "{shown}");

    // Ada's key is withdrawn: `vtp pki revoke` says where the list is and
    // how it reaches the fleet; the running registry refuses her once its
    // router serves the list.
    let pki = fleet.pki.to_str().unwrap();
    let revoked = vtp(&["pki", "revoke", "--pki", pki, "--name", "ada"]);
    assert!(revoked.status.success(), "{}", stderr(&revoked));
    let list = String::from_utf8(revoked.stdout.clone()).unwrap();
    let told = stderr(&revoked);
    assert!(
        told.contains("revoked ada's key") && told.contains("shuts its certificate out"),
        "{told}"
    );
    refused(
        &vtp(&["pki", "revoke", "--pki", pki, "--name", "ada"]),
        &["not on the roster"],
    );
    let listed = String::from_utf8(vtp(&["pki", "list", "--pki", pki]).stdout).unwrap();
    let (roster, revoked) = listed
        .split_once("revoked keys")
        .unwrap_or_else(|| panic!("no revoked keys in: {listed}"));
    assert!(!roster.contains("ada"), "{listed}");
    assert!(
        revoked.starts_with(" (revocation list 1)") && revoked.contains("ada"),
        "{listed}"
    );
    // Nothing is copied by hand: the router serves the new list, and the
    // registry and the cell each take it and keep it in their identity
    // directory (for a restart while the router is down).
    let authority_list = std::fs::read(list.trim()).unwrap();
    for member in ["registry", "cell-1"] {
        let kept = Path::new(fleet.bundle(member)).join("revocations.bin");
        let started = std::time::Instant::now();
        while std::fs::read(&kept).ok().as_ref() != Some(&authority_list) {
            assert!(
                started.elapsed() < std::time::Duration::from_secs(60),
                "{member} did not take the revocation list from the router within a minute"
            );
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
    }
    let register_as_ada = || {
        with(
            &[
                "register",
                "--model",
                "push",
                "--cell",
                "cell-1",
                "--file",
                path(&model),
            ],
            &ada,
        )
    };
    // Two layers shut her out, whichever is first: the registry's list
    // ("ada's key was revoked"), or the running router, which re-read the
    // roster and no longer routes her requests at all. While the router
    // reopens with the new roster, a request can also find no link at all
    // for a moment (seen in CI): that is no refusal yet, so ask again.
    let started = std::time::Instant::now();
    let mut last = String::new();
    loop {
        let tried = register_as_ada();
        if !tried.status.success() {
            last = stderr(&tried);
            if last.contains("ada's key was revoked")
                || last.contains("does not let this identity reach it")
            {
                break;
            }
            assert!(
                last.contains("connected to no Zenoh router")
                    || last.contains("the link to the fleet dropped"),
                "not a refusal of a revoked key: {last}"
            );
        }
        assert!(
            started.elapsed() < std::time::Duration::from_secs(60),
            "the fleet still takes ada's requests a minute after her key was revoked (last: {last})"
        );
    }

    for child in [edge, registry] {
        interrupt(child);
    }
    fleet.stop();
}
