//! The fleet page in a real browser: a secure fleet (router, registry,
//! trainer, two cell agents) and `vtp dashboard` on its viewer's identity,
//! the page open in headless Chromium while a fleet manager rolls a model
//! out. The page must show the cells, the demonstration the trainer
//! received, the new version arriving on each cell and the history rows,
//! without being reloaded.

mod common;

use common::browser::Browser;
use common::{Fleet, Running, json, service, stderr, taught_and_fitted, vtp};
use std::io::{Read, Write};
use std::path::Path;
use std::time::Duration;

fn path(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// One plain HTTP/1.1 request to the page's server; status line and body.
fn http(address: &str, method: &str, target: &str) -> (String, String) {
    let mut stream = std::net::TcpStream::connect(address).unwrap();
    write!(
        stream,
        "{method} {target} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
    )
    .unwrap();
    let mut answer = String::new();
    stream.read_to_string(&mut answer).unwrap();
    let (head, body) = answer.split_once("\r\n\r\n").unwrap_or((&answer, ""));
    (
        head.lines().next().unwrap_or("").to_owned(),
        body.to_owned(),
    )
}

#[test]
fn the_fleet_page_shows_a_rollout_arriving_on_each_cell_live() {
    let directory = tempfile::tempdir().unwrap();
    let (spool, model) = taught_and_fitted(directory.path(), "spool-1");

    let fleet = Fleet::start(
        directory.path(),
        &[
            ("registry", "registry"),
            ("trainer", "trainer"),
            ("operator", "ada"),
            ("fleet-manager", "bob"),
            ("cell", "cell-1"),
            ("cell", "cell-2"),
            ("viewer", "wall-screen"),
        ],
    );
    let started = |arguments: &[&str], member: &str, ready: &str| {
        Running(Some(
            service(&[arguments, &fleet.member(member)[..]].concat(), ready).0,
        ))
    };
    let registry = started(
        &[
            "registry",
            "--data",
            path(&directory.path().join("registry")),
        ],
        "registry",
        "registry started",
    );
    let trainer = started(
        &["trainer", "--data", path(&directory.path().join("trainer"))],
        "trainer",
        "trainer started",
    );
    let mut edges = Vec::new();
    for (cell, spool) in [
        ("cell-1", spool.clone()),
        ("cell-2", directory.path().join("spool-2")),
    ] {
        edges.push(started(
            &[
                "edge",
                "--cell",
                cell,
                "--spool",
                path(&spool),
                "--models",
                path(&directory.path().join(format!("models-{cell}"))),
            ],
            cell,
            "takes deployment orders",
        ));
    }
    // Port 0: the page says where it is.
    let (dashboard, said) = service(
        &[
            &["dashboard", "--listen", "127.0.0.1:0"][..],
            &fleet.member("wall-screen"),
        ]
        .concat(),
        "dashboard: http://",
    );
    let dashboard = Running(Some(dashboard));
    let url = said
        .lines()
        .find_map(|line| line.split_whitespace().find(|w| w.starts_with("http://")))
        .unwrap()
        .to_owned();
    let address = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_owned();

    let mut page = Browser::open(&url);
    let cell_row = |cell: &str, column: &str| {
        format!(
            "(document.querySelector('#cells tr[data-cell=\"{cell}\"] {column}') || {{}}).textContent"
        )
    };
    page.wait_for(
        "both cells online",
        &format!(
            "{} === 'online' && {} === 'online'",
            cell_row("cell-1", "td:nth-child(2)"),
            cell_row("cell-2", "td:nth-child(2)")
        ),
        Duration::from_secs(60),
    );
    page.wait_for(
        "cell-1's demonstration, complete",
        "[...document.querySelectorAll('#demonstrations tr[data-cell=\"cell-1\"] td:last-child')].some(td => td.textContent === 'yes')",
        Duration::from_secs(60),
    );
    assert_eq!(page.evaluate(&cell_row("cell-1", ".running")), "—");
    // How many views the page has rendered since it loaded.
    let views = |page: &mut Browser| -> u64 {
        let shown = page.evaluate("document.body.dataset.views");
        shown.as_str().unwrap().parse().unwrap()
    };
    let views_before = views(&mut page);

    // The operator registers, the fleet manager rolls out; the page is
    // not touched meanwhile.
    let registered = vtp(&[
        &[
            "register",
            "--model",
            "push",
            "--cell",
            "cell-1",
            "--file",
            path(&model),
        ][..],
        &fleet.member("ada"),
    ]
    .concat());
    assert!(registered.status.success(), "{}", stderr(&registered));
    let rolled = vtp(&[
        &[
            "rollout", "push@1", "--cells", "cell-1", "--cells", "cell-2", "--wait",
        ][..],
        &fleet.member("bob"),
    ]
    .concat());
    assert!(rolled.status.success(), "{}", stderr(&rolled));

    page.wait_for(
        "push@1 running on both cells",
        &format!(
            "{} === 'push@1' && {} === 'push@1'",
            cell_row("cell-1", ".running"),
            cell_row("cell-2", ".running")
        ),
        Duration::from_secs(30),
    );
    page.wait_for(
        "the rollout succeeded",
        "/rollout 1: push@1 — succeeded/.test(document.querySelector('#rollouts').textContent)",
        Duration::from_secs(30),
    );
    page.wait_for(
        "a history row per cell naming rollout 1",
        "[...document.querySelectorAll('#history tbody tr')].filter(r => r.textContent.includes('rollout 1') && r.textContent.includes('activated')).length === 2",
        Duration::from_secs(30),
    );
    // The history narrows by cell and by time, in the page.
    let rows_with = |page: &mut Browser, cell: &str, since: &str| {
        let shown = page.evaluate(&format!(
            "document.getElementById('history-cell').value = '{cell}';
             document.getElementById('history-since').value = '{since}';
             document.getElementById('history-since').dispatchEvent(new Event('change'));
             document.querySelectorAll('#history tbody tr').length"
        ));
        shown.as_u64().unwrap()
    };
    assert_eq!(rows_with(&mut page, "cell-2", ""), 1);
    assert_eq!(rows_with(&mut page, "", "3600000"), 2);
    assert_eq!(rows_with(&mut page, "", ""), 2);
    // cell-1 plays the version as itself: its last playback and the
    // version's success rate on it arrive on the page.
    let played = vtp(&[
        &[
            "play",
            "--sim",
            "--model",
            "push@1",
            "--max-seconds",
            "1",
            "--json",
        ][..],
        &["--outcomes", path(&directory.path().join("outcomes"))],
        &fleet.member("cell-1"),
    ]
    .concat());
    assert!(played.status.success(), "{}", stderr(&played));
    page.wait_for(
        "cell-1's playback and its success rate",
        &format!(
            "/push@1, \\d+ steps/.test({}) && /push@1: \\d of 1 reached the goal/.test({})",
            cell_row("cell-1", "td:nth-child(5)"),
            cell_row("cell-1", "td:nth-child(6)")
        ),
        Duration::from_secs(30),
    );
    let views_after = views(&mut page);
    assert!(
        views_after > views_before,
        "the page changed by events, not a reload ({views_before} -> {views_after})"
    );
    assert_eq!(
        page.evaluate("document.getElementById('link').textContent"),
        "live"
    );
    let text = page.evaluate("document.body.innerText");
    let text = text.as_str().unwrap();
    assert!(
        text.contains("registry answers") && text.contains("trainer answers"),
        "{text}"
    );
    // Times as a person reads them, not unix milliseconds.
    assert!(!text.contains("unix"), "{text}");

    let shot = page.screenshot();
    let saved = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    std::fs::write(&saved, &shot).unwrap();
    let decoder = png::Decoder::new(std::io::Cursor::new(&shot));
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let frame = reader.next_frame(&mut pixels).unwrap();
    assert_eq!(frame.width, 1280, "screenshot {}", saved.display());
    let colours: std::collections::HashSet<&[u8]> = pixels[..frame.buffer_size()]
        .chunks(frame.color_type.samples())
        .collect();
    assert!(
        colours.len() > 20,
        "a page, not a blank: {} colours in {}",
        colours.len(),
        saved.display()
    );

    // The page's data is the CLI's: the same cells, the same fields.
    let (status, body) = http(&address, "GET", "/api/fleet");
    assert!(status.contains("200"), "{status}");
    let served: serde_json::Value = serde_json::from_str(&body).unwrap();
    let cells = json(&vtp(
        &[&["cells", "--json"][..], &fleet.member("bob")].concat()
    ));
    assert_eq!(served["cells"].as_array().unwrap().len(), 2, "{served}");
    for listed in cells.as_array().unwrap() {
        let shown = served["cells"]
            .as_array()
            .unwrap()
            .iter()
            .find(|shown| shown["cell"] == listed["cell"])
            .unwrap_or_else(|| panic!("{listed} not on the page: {served}"));
        assert_eq!(shown["running"], listed["running"]);
        assert_eq!(shown["online"], listed["online"]);
    }
    // Read-only: nothing but GET is served.
    let (status, _) = http(&address, "POST", "/api/fleet");
    assert!(status.contains("405"), "{status}");

    // Ctrl-C ends it cleanly with the page's event stream still open.
    dashboard.stop();
    drop(page);
    for edge in edges {
        edge.stop();
    }
    trainer.stop();
    registry.stop();
    fleet.stop();
}
