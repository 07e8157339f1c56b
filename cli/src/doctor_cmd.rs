//! `vtp doctor`: the cell's pieces checked before a first demonstration.

use anyhow::Result;
use std::path::PathBuf;
use vtp_edge::doctor::{self, Finding, Verdict};

/// `vtp doctor`.
#[derive(clap::Args)]
pub struct DoctorArgs {
    /// The controller's MXT address (IP:PORT; port 10000 on a CR1): is it
    /// reachable, what packets does it send, where is the hand, how fast is
    /// the link. Only NULL packets are sent: the arm does not move.
    #[arg(long, value_name = "ADDR")]
    controller: Option<String>,
    /// The camera: a device number, a video file, an image pattern or a
    /// GStreamer pipeline, as `vtp teach --camera` takes it.
    #[arg(long, value_name = "SOURCE")]
    camera: Option<String>,
    /// Frame size the models use.
    #[arg(long, default_value = "640x480", value_parser = crate::service_cmd::parse_image_size)]
    image: vtp_proto::ImageSize,
    /// The spool directory `vtp teach` will record into (its disk is
    /// checked).
    #[arg(long, default_value = "vtp-data/spool")]
    spool: PathBuf,
    /// One JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn doctor(args: &DoctorArgs) -> Result<()> {
    let mut findings: Vec<Finding> = Vec::new();
    if let Some(controller) = &args.controller {
        match doctor::probe_controller(controller) {
            Ok(probe) => findings.extend(doctor::judge_controller(controller, &probe)),
            Err(error) => findings.push(Finding {
                check: "controller reachable",
                verdict: Verdict::Fail,
                seen: error,
                fix: Some("give --controller as IP:PORT, e.g. 192.168.0.20:10000".into()),
            }),
        }
    }
    if let Some(camera) = &args.camera {
        let probe = doctor::probe_camera(camera, args.image);
        findings.extend(doctor::judge_camera(camera, args.image, &probe));
    }
    findings.push(doctor::judge_clock(
        vtp_auth::now_unix_ms(),
        doctor::CLOCK_FLOOR_UNIX_MS,
    ));
    findings.push(doctor::judge_disk(
        &args.spool,
        doctor::free_bytes(&args.spool),
    ));
    let failed = findings
        .iter()
        .filter(|f| f.verdict == Verdict::Fail)
        .count();
    let warned = findings
        .iter()
        .filter(|f| f.verdict == Verdict::Warn)
        .count();
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "findings": findings,
                "failed": failed,
                "warnings": warned,
            }))?
        );
    } else {
        for finding in &findings {
            let mark = match finding.verdict {
                Verdict::Ok => "ok  ",
                Verdict::Warn => "WARN",
                Verdict::Fail => "FAIL",
            };
            println!("{mark}  {:<22} {}", finding.check, finding.seen);
            if let Some(fix) = &finding.fix {
                println!("      {:<22} -> {fix}", "");
            }
        }
        if args.controller.is_none() || args.camera.is_none() {
            println!(
                "(give --controller ADDR and --camera SOURCE to check {})",
                match (&args.controller, &args.camera) {
                    (None, None) => "the robot and the camera",
                    (None, Some(_)) => "the robot",
                    _ => "the camera",
                }
            );
        }
        println!(
            "{}",
            match (failed, warned) {
                (0, 0) => "every check passed: teach with `vtp teach` (docs/BRINGUP.md has the first-run sequence)".to_owned(),
                (0, w) => format!(
                    "{w} {}; nothing stops teaching: teach with `vtp teach`, and see to {} when you can",
                    if w == 1 { "warning" } else { "warnings" },
                    if w == 1 { "it" } else { "them" }
                ),
                (f, _) => format!(
                    "{f} {} failed: fix {} before teaching",
                    if f == 1 { "check" } else { "checks" },
                    if f == 1 { "it" } else { "them" }
                ),
            }
        );
    }
    if failed > 0 {
        std::process::exit(1);
    }
    Ok(())
}
