//! Cameras and recordings through OpenCV's `VideoCapture`.
//!
//! One source string names what to open:
//! - a number (`0`): a camera device;
//! - a pattern with `%` (`frames/f_%04d.png`): an image sequence;
//! - a string with `!` (`v4l2src ! videoconvert ! appsink`): a GStreamer
//!   pipeline;
//! - anything else: a video file.
//!
//! Frames become 640 x 480 grey: colour is converted to grey; another size
//! is refused with a clear error, or resized when asked to.

use super::{CameraError, CameraSource, CaptureInfo};
use ::opencv::core::{Mat, Size};
use ::opencv::prelude::*;
use ::opencv::{imgproc, videoio};
use std::time::Instant;
use vtp_proto::ImageSize;

/// What [`OpenCvCamera::open`] could not do.
#[derive(Debug, thiserror::Error)]
pub enum OpenCvError {
    #[error(
        "OpenCV cannot open {source_name:?}: check the device number, path or pipeline ({detail})"
    )]
    Open { source_name: String, detail: String },
    #[error("OpenCV: {0}")]
    OpenCv(#[from] ::opencv::Error),
}

/// A `VideoCapture` delivering grey frames of one size.
pub struct OpenCvCamera {
    name: String,
    capture: videoio::VideoCapture,
    image: ImageSize,
    resize: bool,
    raw: Mat,
    grey: Mat,
    sized: Mat,
    frames: u64,
    started: Instant,
}

impl OpenCvCamera {
    /// Opens `source` (see the module docs) for frames of `image`; with
    /// `resize`, frames of another size are scaled, else refused.
    pub fn open(source: &str, image: ImageSize, resize: bool) -> Result<OpenCvCamera, OpenCvError> {
        let open_error = |detail: String| OpenCvError::Open {
            source_name: source.to_owned(),
            detail,
        };
        let capture = if let Ok(index) = source.parse::<i32>() {
            videoio::VideoCapture::new(index, videoio::CAP_ANY)
        } else if source.contains('!') {
            videoio::VideoCapture::from_file(source, videoio::CAP_GSTREAMER)
        } else if source.contains('%') {
            videoio::VideoCapture::from_file(source, videoio::CAP_IMAGES)
        } else {
            if !std::path::Path::new(source).exists() {
                return Err(open_error("no such file".into()));
            }
            videoio::VideoCapture::from_file(source, videoio::CAP_ANY)
        }
        .map_err(|error| open_error(error.to_string()))?;
        if !capture.is_opened()? {
            return Err(open_error("VideoCapture reports it is not opened".into()));
        }
        Ok(OpenCvCamera {
            name: source.to_owned(),
            capture,
            image,
            resize,
            raw: Mat::default(),
            grey: Mat::default(),
            sized: Mat::default(),
            frames: 0,
            started: Instant::now(),
        })
    }

    fn next_grey(&mut self) -> Result<bool, ::opencv::Error> {
        if !self.capture.read(&mut self.raw)? || self.raw.empty() {
            return Ok(false);
        }
        match self.raw.channels() {
            1 => self.raw.copy_to(&mut self.grey)?,
            3 => imgproc::cvt_color_def(&self.raw, &mut self.grey, imgproc::COLOR_BGR2GRAY)?,
            4 => imgproc::cvt_color_def(&self.raw, &mut self.grey, imgproc::COLOR_BGRA2GRAY)?,
            channels => {
                return Err(::opencv::Error::new(
                    ::opencv::core::StsBadArg,
                    format!("frames with {channels} channels are not supported"),
                ));
            }
        }
        Ok(true)
    }
}

impl CameraSource for OpenCvCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn image(&self) -> ImageSize {
        self.image
    }

    fn capture(&mut self, frame: &mut [u8]) -> Result<CaptureInfo, CameraError> {
        let failed = |detail: String, name: &str| CameraError::Source {
            source_name: name.to_owned(),
            detail,
        };
        if frame.len() != self.image.pixels() {
            return Err(CameraError::BufferSize {
                source_name: self.name.clone(),
                found: frame.len(),
                expected: self.image.pixels(),
            });
        }
        match self.next_grey() {
            Ok(true) => {}
            Ok(false) => {
                return Err(CameraError::Ended {
                    source_name: self.name.clone(),
                });
            }
            Err(error) => return Err(failed(error.to_string(), &self.name)),
        }
        let (width, height) = (self.grey.cols(), self.grey.rows());
        let wanted = Size::new(self.image.width as i32, self.image.height as i32);
        let grey = if (width, height) == (wanted.width, wanted.height) {
            &self.grey
        } else if self.resize {
            imgproc::resize(
                &self.grey,
                &mut self.sized,
                wanted,
                0.0,
                0.0,
                imgproc::INTER_AREA,
            )
            .map_err(|error| failed(error.to_string(), &self.name))?;
            &self.sized
        } else {
            return Err(CameraError::FrameSize {
                source_name: self.name.clone(),
                found: ImageSize {
                    width: width.max(0) as u32,
                    height: height.max(0) as u32,
                },
                expected: self.image,
            });
        };
        let bytes = grey
            .data_bytes()
            .map_err(|error| failed(error.to_string(), &self.name))?;
        if !grey.is_continuous() || bytes.len() != frame.len() {
            return Err(failed(
                format!("frame of {} bytes is not a plain grey image", bytes.len()),
                &self.name,
            ));
        }
        frame.copy_from_slice(bytes);
        let info = CaptureInfo {
            sequence: self.frames,
            capture_ns: self.started.elapsed().as_nanos() as u64,
        };
        self.frames += 1;
        Ok(info)
    }
}

#[cfg(test)]
mod tests;
