use super::*;
use ::opencv::core::{Mat, Vector};
use ::opencv::{imgcodecs, videoio};
use vtp_sim::camera::CameraConfig;
use vtp_sim::cell::{Pacing, SimCell};
use vtp_sim::lamps::Lamps;
use vtp_sim::world::{BlockPose, WorldConfig};

/// Five frames of the simulated cell, the block moving.
fn simulated_frames() -> Vec<Vec<u8>> {
    let mut cell = SimCell::new(
        &WorldConfig::default(),
        CameraConfig::default(),
        Lamps::original(),
        BlockPose {
            x_mm: 300.0,
            y_mm: 0.0,
            theta_rad: 0.2,
        },
        [240.0, 0.0],
        Pacing::AsFastAsPossible,
    );
    (0..5)
        .map(|step| {
            let mut frame = vec![0u8; 640 * 480];
            cell.capture(&mut frame);
            cell.advance([240.0 + 2.0 * step as f32, 0.0]);
            frame
        })
        .collect()
}

fn as_mat(frame: &[u8]) -> Mat {
    Mat::new_rows_cols_with_data(480, 640, frame)
        .unwrap()
        .try_clone()
        .unwrap()
}

fn read_all(camera: &mut OpenCvCamera) -> Vec<Vec<u8>> {
    let mut frames = Vec::new();
    loop {
        let mut frame = vec![0u8; 640 * 480];
        match camera.capture(&mut frame) {
            Ok(info) => {
                assert_eq!(info.sequence, frames.len() as u64);
                frames.push(frame);
            }
            Err(CameraError::Ended { .. }) => return frames,
            Err(error) => panic!("{error}"),
        }
    }
}

#[test]
fn an_image_sequence_reads_back_exactly() {
    let directory = tempfile::tempdir().unwrap();
    let frames = simulated_frames();
    for (index, frame) in frames.iter().enumerate() {
        let path = directory.path().join(format!("frame_{index:04}.png"));
        assert!(
            imgcodecs::imwrite(path.to_str().unwrap(), &as_mat(frame), &Vector::new()).unwrap()
        );
    }
    let pattern = directory.path().join("frame_%04d.png");
    let mut camera = OpenCvCamera::open(pattern.to_str().unwrap(), ImageSize::VGA, false).unwrap();
    assert_eq!(read_all(&mut camera), frames);
}

#[test]
fn a_lossless_video_file_reads_back_exactly_as_grey() {
    let directory = tempfile::tempdir().unwrap();
    let frames = simulated_frames();
    let path = directory.path().join("teaching.avi");
    let fourcc = videoio::VideoWriter::fourcc('F', 'F', 'V', '1').unwrap();
    let mut writer = videoio::VideoWriter::new(
        path.to_str().unwrap(),
        fourcc,
        30.0,
        Size::new(640, 480),
        false,
    )
    .unwrap();
    assert!(
        writer.is_opened().unwrap(),
        "no FFV1 encoder in this OpenCV"
    );
    for frame in &frames {
        writer.write(&as_mat(frame)).unwrap();
    }
    drop(writer);
    // OpenCV decodes to BGR; the source turns it back into the same grey.
    let mut camera = OpenCvCamera::open(path.to_str().unwrap(), ImageSize::VGA, false).unwrap();
    assert_eq!(read_all(&mut camera), frames);
}

#[test]
fn wrong_sizes_and_missing_sources_are_clear_errors() {
    let directory = tempfile::tempdir().unwrap();
    let small = Mat::new_rows_cols_with_default(
        120,
        160,
        ::opencv::core::CV_8UC1,
        ::opencv::core::Scalar::all(90.0),
    )
    .unwrap();
    let path = directory.path().join("small_%04d.png");
    assert!(
        imgcodecs::imwrite(
            directory.path().join("small_0000.png").to_str().unwrap(),
            &small,
            &Vector::new()
        )
        .unwrap()
    );
    let mut camera = OpenCvCamera::open(path.to_str().unwrap(), ImageSize::VGA, false).unwrap();
    let mut frame = vec![0u8; 640 * 480];
    let error = camera.capture(&mut frame).unwrap_err();
    assert!(
        error.to_string().contains("160x120") && error.to_string().contains("--resize"),
        "{error}"
    );
    // Asked to resize, it scales.
    let mut camera = OpenCvCamera::open(path.to_str().unwrap(), ImageSize::VGA, true).unwrap();
    camera.capture(&mut frame).unwrap();
    assert!(frame.iter().all(|&v| v == 90));

    let missing = OpenCvCamera::open("/nonexistent/video.avi", ImageSize::VGA, false)
        .err()
        .unwrap();
    assert!(
        missing.to_string().contains("/nonexistent/video.avi"),
        "{missing}"
    );
}
