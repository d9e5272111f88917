//! Upload files: streamed into `tmp/` with their SHA-256, fsync'd, then renamed into the
//! content-addressed `uploads/<sha256>` with the directory fsync'd. A partial or rejected
//! upload is deleted when its handle drops, so a cut-off body leaves no file behind.
//!
//! A file in `tmp/` is created as `<id>.creating`, locked with an exclusive `flock`, then
//! renamed to `<id>.partial`, and held under that lock until it is committed or dropped, so
//! the sweeper of partial files (in this or any other process on the data directory) can
//! tell a live upload from a crash's leftover: an unlocked `.partial` is a dead writer's.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::{Result, StoreError};

/// The extension of an upload being received in `tmp/` (`<id>.partial`), always under its
/// writer's lock.
pub(super) const PARTIAL: &str = "partial";

/// The extension of a file in `tmp/` between its creation and its lock (`<id>.creating`,
/// for microseconds; renamed to [`PARTIAL`] once locked).
pub(super) const CREATING: &str = "creating";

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

/// Deletes its file on drop unless disarmed; holds the file's `flock` while it lives.
#[derive(Debug)]
struct TempGuard {
    path: PathBuf,
    armed: bool,
    /// An open handle holding the exclusive lock (released when dropped).
    _lock: Option<std::fs::File>,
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
        let id = super::new_id();
        let path = data_dir.join("tmp").join(format!("{id}.{PARTIAL}"));
        let (staging, partial) = (
            data_dir.join("tmp").join(format!("{id}.{CREATING}")),
            path.clone(),
        );
        let (file, lock) = tokio::task::spawn_blocking(move || -> std::io::Result<_> {
            // Readable by this user only (0600); the rename into uploads/ keeps the mode.
            let mut options = std::fs::OpenOptions::new();
            options.write(true).create(true).truncate(true);
            #[cfg(unix)]
            std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
            // Created under the `CREATING` name, locked, then renamed: a `PARTIAL` file is
            // locked from the moment it has that name, so the sweeper may take an unlocked
            // one for a dead writer's at once (the lock follows the open file, not the name).
            let file = options.open(&staging)?;
            file.try_lock()
                .map_err(|e| std::io::Error::other(format!("cannot lock: {e}")))?;
            std::fs::rename(&staging, &partial)?;
            let lock = file.try_clone()?;
            Ok((file, lock))
        })
        .await
        .map_err(|e| StoreError::Io {
            action: "cannot create",
            path: path.clone(),
            source: std::io::Error::other(e),
        })?
        .map_err(io("cannot create", &path))?;
        Ok(UploadSink {
            file: tokio::io::BufWriter::with_capacity(1 << 16, tokio::fs::File::from_std(file)),
            guard: TempGuard {
                path,
                armed: true,
                _lock: Some(lock),
            },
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
                _lock: self.guard._lock.take(),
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

    /// Rename into `target` and fsync the directory so the rename itself is durable. An
    /// existing file there should hold the same bytes (its name is their hash) and is
    /// replaced all the same, atomically: if it was changed on disk since (a bit flip, an
    /// edit), which a worker finds when the hash of what it reads is not the name, sending
    /// the bytes again repairs it instead of keeping the damaged copy. A reader that has
    /// the old file open keeps reading it. `syncs` counts directory fsyncs.
    pub(super) async fn commit(mut self, target: &Path, syncs: &AtomicU64) -> Result<()> {
        tokio::fs::rename(&self.guard.path, target)
            .await
            .map_err(io("cannot rename into", target))?;
        self.guard.armed = false;
        if let Some(dir) = target.parent() {
            let dir = dir.to_path_buf();
            blocking(target, move || std::fs::File::open(&dir)?.sync_all()).await?;
            syncs.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }
}

/// Run a file operation on a blocking thread; errors name `path`.
async fn blocking(
    path: &Path,
    f: impl FnOnce() -> std::io::Result<()> + Send + 'static,
) -> Result<()> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| StoreError::Io {
            action: "cannot fsync",
            path: path.to_path_buf(),
            source: std::io::Error::other(e),
        })?
        .map_err(io("cannot fsync", path))
}

/// Whether `path` is an upload still being received (its writer holds the lock), in this
/// process or another one.
pub(super) fn is_live(path: &Path) -> bool {
    match std::fs::File::open(path) {
        Ok(f) => match f.try_lock() {
            Ok(()) => false,
            Err(std::fs::TryLockError::WouldBlock) => true,
            Err(std::fs::TryLockError::Error(_)) => false,
        },
        Err(_) => false,
    }
}
