//! `vtp robot status` and `vtp robot move`: the RV-1A driver by hand.

use crate::sim_cmd::two_or_three;
use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use vtp_edge::robot::{DriverConfig, RobotDriver};

fn connect(controller: &str, config: DriverConfig) -> Result<RobotDriver> {
    RobotDriver::connect(controller, config)
        .with_context(|| format!("cannot take control of the robot at {controller}"))
}

pub fn status(controller: &str, json: bool) -> Result<()> {
    let driver = connect(controller, DriverConfig::default())?;
    let status = driver
        .stop()
        .context("the controller stopped the connection")?;
    let pose = status.feedback;
    if json {
        println!(
            "{}",
            serde_json::json!({
                "controller": controller,
                "x_mm": pose.x, "y_mm": pose.y, "z_mm": pose.z,
                "a_rad": pose.a, "b_rad": pose.b, "c_rad": pose.c,
                "structure_flags": [pose.sflg1, pose.sflg2],
            })
        );
    } else {
        println!("controller  {controller}");
        println!(
            "position    x {:.2}  y {:.2}  z {:.2} mm",
            pose.x, pose.y, pose.z
        );
        println!(
            "orientation a {:.4}  b {:.4}  c {:.4} rad",
            pose.a, pose.b, pose.c
        );
    }
    Ok(())
}

pub fn move_to(controller: &str, to: &str, speed_mm_s: f32) -> Result<()> {
    if !(speed_mm_s.is_finite() && speed_mm_s > 0.0 && speed_mm_s <= 1000.0) {
        bail!("--speed {speed_mm_s} must be between 0 and 1000 mm/s");
    }
    let (horizontal, height) = two_or_three(to, "--to")?;
    let config = DriverConfig {
        max_speed_mm_s: speed_mm_s,
        ..DriverConfig::default()
    };
    let driver = connect(controller, config)?;
    let start = driver.status().commanded_mm;
    let target = [horizontal[0], horizontal[1], height.unwrap_or(start[2])];
    // A target out of reach is refused before the arm moves at all.
    if let Err(error) = driver.set_target(target) {
        driver.stop().ok();
        return Err(error.into());
    }
    let (stop_sender, stop) = mpsc::channel();
    ctrlc::set_handler(move || {
        let _ = stop_sender.send(());
    })
    .context("cannot install the Ctrl-C handler")?;
    let distance = ((target[0] - start[0]).powi(2)
        + (target[1] - start[1]).powi(2)
        + (target[2] - start[2]).powi(2))
    .sqrt();
    let bar = ProgressBar::new((distance * 10.0).ceil() as u64)
        .with_style(ProgressStyle::with_template("moving {bar:30} {msg}").expect("valid template"));
    // Generous: the ramp-up and the ramp-down, plus a second.
    let deadline = Instant::now() + Duration::from_secs_f32(distance / speed_mm_s * 1.5 + 1.0);
    let interrupted = loop {
        if let Some(fault) = driver.fault() {
            bar.abandon();
            return Err(fault).context("the move stopped");
        }
        let status = driver.status();
        let left = ((target[0] - status.feedback.x).powi(2)
            + (target[1] - status.feedback.y).powi(2)
            + (target[2] - status.feedback.z).powi(2))
        .sqrt();
        bar.set_position(((distance - left).max(0.0) * 10.0) as u64);
        bar.set_message(format!(
            "{left:.1} mm to go at {:.0} mm/s",
            status.speed_mm_s
        ));
        if status.commanded_mm == target && left < 0.05 {
            break false;
        }
        if Instant::now() > deadline {
            bar.abandon();
            driver.stop().ok();
            bail!("the arm did not reach {target:?} in time ({left:.1} mm left); stopped");
        }
        if stop.recv_timeout(Duration::from_millis(20)).is_ok() {
            break true;
        }
    };
    bar.finish_and_clear();
    let status = driver
        .stop()
        .context("the controller stopped the connection")?;
    let pose = status.feedback;
    if interrupted {
        eprintln!(
            "interrupted: stopped at x {:.2} y {:.2} z {:.2} mm",
            pose.x, pose.y, pose.z
        );
    } else {
        println!("at x {:.2} y {:.2} z {:.2} mm", pose.x, pose.y, pose.z);
    }
    Ok(())
}
