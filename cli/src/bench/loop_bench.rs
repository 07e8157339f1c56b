//! The edge loop's timing on the simulated cell in real time: the 30 Hz
//! loop's period error, the driver's missed controller cycles, and the
//! emergency-stop latency (from `halt` to the last MOVE on the wire).

use super::report::LoopTiming;
use anyhow::Result;
use std::time::{Duration, Instant};
use vtp_edge::camera::CameraSource;
use vtp_edge::robot::{DriverConfig, RobotDriver};
use vtp_edge::simulated::{DriverClock, SimulatedCell, SimulatedCellConfig};
use vtp_policy::{ComponentPrecision, Policy};
use vtp_proto::Model;
use vtp_sim::camera::CameraConfig;
use vtp_sim::lamps::Lamps;
use vtp_sim::world::BlockPose;

use vtp_edge::playback::percentile;

/// A simulated cell with the product's driver at the controller's real
/// 7.1 ms cycle, as on a real cell (the loop is timed in wall-clock time).
fn start_cell() -> Result<(SimulatedCell, RobotDriver)> {
    Ok(SimulatedCell::start_with_driver(
        &SimulatedCellConfig {
            block: BlockPose {
                x_mm: 330.0,
                y_mm: 60.0,
                theta_rad: 0.0,
            },
            hand_mm: [250.0, -20.0],
            lamps: Lamps::original(),
            camera: CameraConfig::default(),
            variation: None,
        },
        DriverClock::RealTime,
    )?)
}

/// Runs the loop for `seconds` of wall-clock time. Each tick computes the
/// model's step on the frame (the real compute of playback) but drives the
/// hand on a fixed 20 mm circle, so the timing does not depend on what the
/// model would do on this scene.
pub fn run(model: &Model, seconds: f64, on_progress: &dyn Fn(f64)) -> Result<LoopTiming> {
    let (cell, driver) = start_cell()?;
    let mut camera = cell.camera().wall_clock();
    // A model of another frame size (the --quick bench) cannot run on the
    // simulated camera's frames: the loop then runs without it, and says so.
    let mut policy = if model.image == camera.image() {
        Some(Policy::new(model, ComponentPrecision::Int8)?)
    } else {
        None
    };
    let mut frame = vec![0u8; camera.image().pixels()];
    let ticks = (seconds * 30.0).max(2.0) as u64;
    let mut periods = Vec::with_capacity(ticks as usize);
    let mut computes = Vec::with_capacity(ticks as usize);
    let mut last: Option<Instant> = None;
    let started = Instant::now();
    for tick in 0..ticks {
        camera.capture(&mut frame)?;
        let now = Instant::now();
        if let Some(previous) = last {
            periods.push((now - previous).as_secs_f64() * 1e3);
        }
        last = Some(now);
        let hand = driver.status().feedback;
        if let Some(policy) = policy.as_mut() {
            std::hint::black_box(policy.step(&frame, [0.0, 0.0], [hand.x, hand.y])?);
        }
        let angle = tick as f32 / 30.0 * 0.5;
        driver.set_target([
            250.0 + 20.0 * angle.cos(),
            -20.0 + 20.0 * angle.sin(),
            hand.z,
        ])?;
        computes.push(now.elapsed().as_secs_f64() * 1e3);
        if tick % 30 == 0 {
            on_progress(started.elapsed().as_secs_f64());
        }
    }
    let cycle_thread_real_time = driver.runs_real_time();
    let status = driver.stop()?;
    let period_ms = 1e3 / 30.0;
    let mut errors: Vec<f64> = periods.iter().map(|p| (p - period_ms).abs()).collect();
    errors.sort_by(f64::total_cmp);
    computes.sort_by(f64::total_cmp);

    // Emergency-stop latency: halt at scattered moments of the cycle.
    let mut latencies = Vec::new();
    for trial in 0..20u32 {
        let (_cell, driver) = start_cell()?;
        driver.set_target([330.0, -40.0, 24.0])?;
        std::thread::sleep(Duration::from_micros(20_000 + (trial as u64 * 370) % 7_100));
        driver.halt();
        std::thread::sleep(Duration::from_millis(30));
        latencies.push(driver.halt_latency().expect("halted").as_secs_f64() * 1e3);
        driver.stop()?;
    }
    latencies.sort_by(f64::total_cmp);
    Ok(LoopTiming {
        seconds: started.elapsed().as_secs_f64(),
        with_policy_step: policy.is_some(),
        cycle_thread_real_time,
        ticks,
        loop_period_error_ms_p99: percentile(&errors, 0.99),
        loop_period_error_ms_max: errors.last().copied().unwrap_or(0.0),
        loop_compute_ms_median: percentile(&computes, 0.5),
        loop_compute_ms_p99: percentile(&computes, 0.99),
        controller_cycles: status.cycles,
        missed_controller_cycles: status.missed_cycles,
        max_cycle_lateness_ms: status.max_lateness_us as f64 / 1e3,
        lost_replies: status.lost_replies,
        estop_latency_ms_median: percentile(&latencies, 0.5),
        estop_latency_ms_max: latencies.last().copied().unwrap_or(0.0),
        controller_cycle_ms: DriverConfig::default().cycle.as_secs_f64() * 1e3,
    })
}
