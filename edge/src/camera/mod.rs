//! Camera sources behind one trait.
//!
//! A source delivers grey frames of one size, each with a capture time;
//! [`CameraSource::capture`] waits for the next frame, which is what paces
//! the 30 Hz loops. Sources: OpenCV's `VideoCapture`
//! ([`opencv::OpenCvCamera`]: devices, video files, image sequences,
//! GStreamer pipelines) and, with the `sim` feature, the simulated cell's
//! camera (`SimCamera`).

pub mod opencv;

#[cfg(feature = "sim")]
mod simulated;

#[cfg(feature = "sim")]
pub use simulated::{LOCKSTEP_FRAME_TIMEOUT, SimCamera};
use vtp_proto::ImageSize;

/// When a frame was taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CaptureInfo {
    /// Frames delivered by this source before this one.
    pub sequence: u64,
    /// Capture time, ns since the source started (the source's clock).
    pub capture_ns: u64,
}

/// Why no frame came.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error(
        "{source_name} gives {found} frames, {expected} are needed: pass --resize to scale them, or use a {expected} camera"
    )]
    FrameSize {
        source_name: String,
        found: ImageSize,
        expected: ImageSize,
    },
    #[error("{source_name} has no more frames")]
    Ended { source_name: String },
    #[error("{source_name}: {detail}")]
    Source { source_name: String, detail: String },
    #[error("no frame from {source_name} within {waited_ms} ms")]
    Timeout { source_name: String, waited_ms: u64 },
    #[error("frame buffer holds {found} bytes, {source_name} delivers {expected}")]
    BufferSize {
        source_name: String,
        found: usize,
        expected: usize,
    },
}

/// A camera.
pub trait CameraSource: Send {
    /// A short name for logs and errors.
    fn name(&self) -> &str;
    /// Size of every frame.
    fn image(&self) -> ImageSize;
    /// Waits for the next frame and writes it into `frame`
    /// (`image().pixels()` bytes).
    fn capture(&mut self, frame: &mut [u8]) -> Result<CaptureInfo, CameraError>;
}
