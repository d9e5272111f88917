//! Upload files: streamed into `tmp/` with their SHA-256, fsync'd, then renamed into the
//! content-addressed `uploads/<sha256>` with the directory fsync'd. A partial or rejected
//! upload is deleted when its handle drops, so a cut-off body leaves no file behind.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::{Result, StoreError};

/// An upload being written into `tmp/`.
#[derive(Debug)]
pub struct UploadSink {
    file: tokio::io::BufWriter<tokio::fs::File>,
    guard: TempGuard,
    hasher: Sha256,
    bytes: u64,
}

/// A complete, fsync'd upload in `tmp/`, not yet part of the store.
#[derive(Debug)]
pub struct PendingUpload {
    guard: TempGuard,
    /// Hex SHA-256 of the bytes.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// Deletes its file on drop unless disarmed.
#[derive(Debug)]
struct TempGuard {
    path: PathBuf,
    armed: bool,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if self.armed {
            match std::fs::remove_file(&self.path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    tracing::warn!(path = %self.path.display(), error = %e, "cannot remove a partial upload")
                }
            }
        }
    }
}

fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> StoreError + 'a {
    move |source| StoreError::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

impl UploadSink {
    pub(super) async fn create(data_dir: &Path) -> Result<UploadSink> {
        let path = data_dir
            .join("tmp")
            .join(format!("{}.partial", super::new_id()));
        // Readable by this user only (0600); the rename into uploads/ keeps the mode.
        let mut options = tokio::fs::OpenOptions::new();
        options.write(true).create(true).truncate(true);
        #[cfg(unix)]
        options.mode(0o600);
        let file = options
            .open(&path)
            .await
            .map_err(io("cannot create", &path))?;
        Ok(UploadSink {
            file: tokio::io::BufWriter::with_capacity(1 << 16, file),
            guard: TempGuard { path, armed: true },
            hasher: Sha256::new(),
            bytes: 0,
        })
    }

    /// Bytes written so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// The file being written (for validation after [`UploadSink::finish`]).
    pub fn path(&self) -> &Path {
        &self.guard.path
    }

    /// Append bytes.
    pub async fn write(&mut self, chunk: &[u8]) -> Result<()> {
        self.hasher.update(chunk);
        self.bytes += chunk.len() as u64;
        self.file
            .write_all(chunk)
            .await
            .map_err(io("cannot write", &self.guard.path))
    }

    /// Flush and fsync: the bytes are on disk under `tmp/`.
    pub async fn finish(mut self) -> Result<PendingUpload> {
        let path = self.guard.path.clone();
        self.file.flush().await.map_err(io("cannot write", &path))?;
        self.file
            .get_mut()
            .sync_all()
            .await
            .map_err(io("cannot fsync", &path))?;
        let sha256 = crate::ingest::hex(&self.hasher.finalize());
        Ok(PendingUpload {
            guard: TempGuard {
                path,
                armed: std::mem::replace(&mut self.guard.armed, false),
            },
            sha256,
            bytes: self.bytes,
        })
    }
}

impl PendingUpload {
    /// The fsync'd file in `tmp/`.
    pub fn path(&self) -> &Path {
        &self.guard.path
    }

    /// Rename into `target` (an existing file there has the same hash, hence the same
    /// bytes, and is kept) and fsync the directory so the rename itself is durable.
    pub(super) async fn commit(mut self, target: &Path) -> Result<()> {
        if tokio::fs::try_exists(target).await.unwrap_or(false) {
            return Ok(()); // the guard deletes the duplicate temp file
        }
        tokio::fs::rename(&self.guard.path, target)
            .await
            .map_err(io("cannot rename into", target))?;
        self.guard.armed = false;
        if let Some(dir) = target.parent() {
            let dir = dir.to_path_buf();
            tokio::task::spawn_blocking(move || std::fs::File::open(&dir)?.sync_all())
                .await
                .map_err(|e| StoreError::Io {
                    action: "cannot fsync",
                    path: target.to_path_buf(),
                    source: std::io::Error::other(e),
                })?
                .map_err(io("cannot fsync directory of", target))?;
        }
        Ok(())
    }
}
