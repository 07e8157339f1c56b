//! Writing named arrays to .npz, atomically: the file appears complete
//! under its name or not at all.

use anyhow::{Context, Result};
use ndarray::{ArrayView, IxDyn};
use ndarray_npy::NpzWriter;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use vtp_files::{Access, AtomicFile};

/// An .npz being written (to a temporary file beside its destination).
pub struct Npz {
    writer: NpzWriter<BufWriter<AtomicFile>>,
    path: PathBuf,
}

impl Npz {
    pub fn create(path: &Path) -> Result<Npz> {
        let file = AtomicFile::create(path, Access::Shared)?;
        Ok(Npz {
            writer: NpzWriter::new(BufWriter::new(file)),
            path: path.to_owned(),
        })
    }

    /// Adds `values` with `shape` under `name`.
    pub fn add<T: ndarray_npy::WritableElement>(
        &mut self,
        name: &str,
        shape: &[usize],
        values: &[T],
    ) -> Result<()> {
        let view = ArrayView::from_shape(IxDyn(shape), values)
            .with_context(|| format!("array {name} does not have shape {shape:?}"))?;
        self.writer
            .add_array(name, &view)
            .with_context(|| format!("cannot write {name} to {}", self.path.display()))
    }

    /// Flushes, syncs and moves the file into place.
    pub fn finish(self) -> Result<()> {
        let context = || format!("cannot write {}", self.path.display());
        let buffered = self.writer.finish().with_context(context)?;
        let file = buffered
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(context)?;
        Ok(file.commit()?)
    }
}
