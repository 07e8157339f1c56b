//! Writing key material: whole or not at all, secrets readable by the
//! owner only.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file in the same directory
/// (fsync, rename, directory fsync), created with `mode` so a secret is
/// never readable by others, not even for a moment.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8], mode: u32) -> io::Result<()> {
    let directory = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::other("no file name"))?
        .to_string_lossy();
    let suffix = crate::hex(&crate::random_bytes::<6>().map_err(io::Error::other)?);
    let temporary = directory.join(format!(".{name}.{suffix}.partial"));
    let result = (|| {
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(mode)
            .open(&temporary)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        fs::rename(&temporary, path)?;
        File::open(directory)?.sync_all()
    })();
    if result.is_err() {
        let _ = fs::remove_file(&temporary);
    }
    result
}

/// Owner read/write only: private keys.
pub(crate) const SECRET_MODE: u32 = 0o600;

/// Readable by all: certificates, credentials, public keys.
pub(crate) const PUBLIC_MODE: u32 = 0o644;
