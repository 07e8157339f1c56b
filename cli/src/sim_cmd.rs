//! `vtp sim ...`: the simulated cell.

use anyhow::{Context, Result, bail};
use std::path::Path;
use vtp_sim::camera::{Camera, CameraConfig, HEIGHT, WIDTH};
use vtp_sim::lamps::Lamps;
use vtp_sim::world::{BlockPose, World, WorldConfig};

/// Parses "A,B" or "A,B,C" into numbers.
pub fn numbers<const N: usize>(text: &str, what: &str) -> Result<[f32; N]> {
    let values: Vec<f32> = text
        .split(',')
        .map(|part| part.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what} {text:?} must be {N} numbers separated by commas"))?;
    match <[f32; N]>::try_from(values) {
        Ok(array) if array.iter().all(|v| v.is_finite()) => Ok(array),
        _ => bail!("{what} {text:?} must be {N} finite numbers separated by commas"),
    }
}

/// Parses "A,B" or "A,B,C": the first two, and the third if given.
pub fn two_or_three(text: &str, what: &str) -> Result<([f32; 2], Option<f32>)> {
    let message = || format!("{what} {text:?} must be 2 or 3 finite numbers separated by commas");
    let values: Vec<f32> = text
        .split(',')
        .map(|part| part.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(message)?;
    if !values.iter().all(|v| v.is_finite()) {
        bail!(message());
    }
    match values.as_slice() {
        [a, b] => Ok(([*a, *b], None)),
        [a, b, c] => Ok(([*a, *b], Some(*c))),
        _ => bail!(message()),
    }
}

pub fn snapshot(block: &str, hand: &str, lamps: &str, seed: u64, out: &Path) -> Result<()> {
    // PNG is all this writes: a name that says otherwise is refused, not
    // filled with PNG bytes.
    if !out
        .extension()
        .is_some_and(|extension| extension.eq_ignore_ascii_case("png"))
    {
        bail!(
            "--out {}: vtp sim snapshot writes PNG images; give a name ending in .png",
            out.display()
        );
    }
    let [x, y, theta] = numbers::<3>(block, "--block")?;
    let hand = numbers::<2>(hand, "--hand")?;
    let lamps: Lamps = lamps.parse()?;
    let block = BlockPose {
        x_mm: x,
        y_mm: y,
        theta_rad: theta.to_radians(),
    };
    vtp_sim::placement::check_start(block, hand).context("--block and --hand")?;
    let world = World::new(&WorldConfig::default(), block, hand);
    let mut camera = Camera::new(
        CameraConfig {
            seed,
            ..CameraConfig::default()
        },
        lamps,
    );
    let frame = camera.render(&world, 0);
    write_png(out, &frame, WIDTH, HEIGHT)?;
    eprintln!(
        "wrote {} ({WIDTH}x{HEIGHT} grey, block at {x}, {y} mm, {theta} deg, hand at {}, {} mm, lamps {lamps})",
        out.display(),
        hand[0],
        hand[1]
    );
    Ok(())
}

/// Writes a grey u8 image as PNG, atomically.
pub fn write_png(path: &Path, pixels: &[u8], width: usize, height: usize) -> Result<()> {
    let mut file = vtp_files::AtomicFile::create(path, vtp_files::Access::Shared)?;
    {
        let mut encoder = png::Encoder::new(
            std::io::BufWriter::new(file.file()),
            width as u32,
            height as u32,
        );
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().context("cannot write PNG header")?;
        writer
            .write_image_data(pixels)
            .context("cannot write PNG data")?;
    }
    Ok(file.commit()?)
}

/// `vtp sim controller`: serves MXT until Ctrl-C, reporting changes.
pub fn controller(listen: &str, max_speed_mm_s: f32, timeout_ms: u64) -> Result<()> {
    use std::sync::mpsc;
    use std::time::Duration;
    use vtp_sim::controller::{ControllerConfig, ControllerSim};

    let config = ControllerConfig {
        max_speed_mm_s,
        timeout: Duration::from_millis(timeout_ms),
        ..ControllerConfig::default()
    };
    let controller = ControllerSim::spawn(listen, config).with_context(|| {
        format!("cannot listen on {listen} (UDP): is the address valid and free?")
    })?;
    // Ready for Ctrl-C before telling anyone where we are.
    let (stop_sender, stop) = mpsc::channel();
    ctrlc::set_handler(move || {
        let _ = stop_sender.send(());
    })
    .context("cannot install the Ctrl-C handler")?;
    // The teach pendant: a line "reset" on stdin clears an alarm.
    let (pendant_sender, pendant) = mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::stdin().lines() {
            let Ok(line) = line else { break };
            if pendant_sender.send(line.trim().to_owned()).is_err() {
                break;
            }
        }
    });
    // Stdout gets exactly the address, so scripts can read the bound port.
    println!("{}", controller.local_addr());
    eprintln!(
        "simulated CR1 controller on udp://{}; type `reset` to clear an alarm, Ctrl-C stops it",
        controller.local_addr()
    );
    let mut last = None;
    loop {
        match stop.recv_timeout(Duration::from_millis(250)) {
            Ok(()) | Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        while let Ok(line) = pendant.try_recv() {
            match line.as_str() {
                "reset" => {
                    controller.reset_alarm();
                    eprintln!("alarm reset");
                }
                "" => {}
                other => eprintln!("unknown pendant command {other:?}: the only one is `reset`"),
            }
        }
        let status = controller.status();
        let summary = (
            status.alarm,
            status.in_session,
            (status.pose.x * 10.0).round() as i64,
            (status.pose.y * 10.0).round() as i64,
            status.errors,
        );
        if last != Some(summary) {
            eprintln!(
                "pose x {:.1} y {:.1} z {:.1} mm | session {} | alarm {} | packets {} | malformed {:?}",
                status.pose.x,
                status.pose.y,
                status.pose.z,
                status.in_session,
                status.alarm,
                status.received,
                status.errors
            );
            last = Some(summary);
        }
    }
    controller.shutdown();
    eprintln!("controller stopped");
    Ok(())
}
