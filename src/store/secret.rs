//! The service's order secret: 32 random bytes in `DATA_DIR/order.key` (mode 0600) that
//! key every upload's episode order (`certify::order::OrderSecret`), so that a submitter
//! cannot compute, before submitting, the order an edited upload would get.
//!
//! Made once, by the first process that opens the data directory: written to a file of its
//! own, synced, then linked into place, which fails if another process linked one first
//! (the key read back is then that one). Every process of a deployment shares the data
//! directory, so the API's check before its `202` and the worker's run draw the same order.
//! Every use reads the file again (32 bytes, beside a job's fit or an upload's checks), so
//! the processes of a deployment never hold different keys: a key deleted while they run was
//! kept by those that had read it and replaced by the next to start, and one upload got two
//! orders, a free second try (re-probe). A lost key costs nothing stored (each certificate
//! records the key its order was drawn under); a new one only gives new uploads other
//! orders. A damaged one (not 32 bytes, or all zeros as a `truncate -s 32` leaves it) stops
//! the start, and fails the checks that need it, naming the file.

use std::io::{Read, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use super::{Result, StoreError};
use crate::certify::order::OrderSecret;

/// The file's name in the data directory.
pub const ORDER_KEY_FILE: &str = "order.key";

/// The data directory's order secret, made if there is none; at a process's start
/// (`at_open`) a key others may read is warned about, and at a use a key made is.
pub(super) fn load_or_create(data_dir: &Path, at_open: bool) -> Result<OrderSecret> {
    let path = data_dir.join(ORDER_KEY_FILE);
    let io = |action: &'static str, source: std::io::Error| StoreError::Io {
        action,
        path: path.clone(),
        source,
    };
    if !path.exists() {
        // A name no other opener uses, in this process or another.
        static OPENERS: AtomicU64 = AtomicU64::new(0);
        let fresh = data_dir.join(format!(
            "{ORDER_KEY_FILE}.{}.{}.new",
            std::process::id(),
            OPENERS.fetch_add(1, Ordering::Relaxed)
        ));
        let written = write_random(&fresh);
        let linked = written
            .map_err(|e| io("cannot create the order key", e))
            .map(|()| std::fs::hard_link(&fresh, &path));
        let _ = std::fs::remove_file(&fresh);
        match linked? {
            Ok(()) => {
                sync_dir(data_dir);
                if !at_open {
                    warn_made_while_running(&path);
                }
            }
            // Another opener linked its key first: that one is read below.
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(io("cannot create the order key", e)),
        }
    }
    let mut bytes = Vec::new();
    std::fs::File::open(&path)
        .and_then(|f| f.take(64).read_to_end(&mut bytes))
        .map_err(|e| io("cannot read the order key", e))?;
    if at_open {
        warn_if_readable(&path);
    }
    let key: [u8; 32] = bytes.as_slice().try_into().map_err(|_| {
        io(
            "the order key is damaged:",
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "it holds {} bytes, not 32; restore it from a backup, or delete it to have \
                     a new one made (stored certificates keep the keys they were drawn under; \
                     new uploads get other orders)",
                    bytes.len()
                ),
            ),
        )
    })?;
    if key == [0; 32] {
        return Err(io(
            "the order key is damaged:",
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "it is 32 zero bytes, a key anyone can compute orders with; delete it to have \
                 a new one made",
            ),
        ));
    }
    Ok(OrderSecret(key))
}

/// A key made at a use, not at the start: the file was deleted while the process ran (the
/// start makes one), so an upload submitted again gets another order than its certificate
/// records (re-probe: made without a word); said in the log, with what to do.
fn warn_made_while_running(path: &Path) {
    tracing::warn!(
        path = %path.display(),
        "made a new order key: the key was missing while this process ran (deleted?), so an upload submitted again gets another episode order than its certificate records. If it was deleted by mistake, stop every process, restore order.key from a backup (cp -p) and start again"
    );
}

/// A key others may read (restored with `cp` without `-p`, say) lets them compute orders:
/// said in the log, as for a token file (secrets probe: it was used without a word).
fn warn_if_readable(path: &Path) {
    #[cfg(unix)]
    if let Ok(meta) = std::fs::metadata(path) {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            tracing::warn!(
                path = %path.display(),
                mode = format!("{mode:o}"),
                "the order key is readable by other users, who could compute uploads' orders before submitting them: chmod 600 it"
            );
        }
    }
}

/// 32 bytes of the kernel's randomness into the new file `path` (0600), synced.
fn write_random(path: &Path) -> std::io::Result<()> {
    let mut key = [0u8; 32];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut key)?;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut file = options.open(path)?;
    file.write_all(&key)?;
    file.sync_all()
}

/// The directory entry made durable (best effort: a lost link only makes a new key).
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fresh_dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("riskcert-secret-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Processes opening one data directory at once all read the one key that was linked
    /// first (none sees a half-written file), the key is kept across opens, and nothing but
    /// `order.key` is left behind.
    #[test]
    fn racing_openers_share_one_key() {
        let dir = fresh_dir("race");
        let keys: Vec<OrderSecret> = std::thread::scope(|s| {
            let openers: Vec<_> = (0..8)
                .map(|_| s.spawn(|| load_or_create(&dir, true).unwrap()))
                .collect();
            openers.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(keys.windows(2).all(|w| w[0] == w[1]));
        assert_eq!(load_or_create(&dir, true).unwrap(), keys[0]);
        assert_ne!(keys[0].0, [0u8; 32]);
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, [ORDER_KEY_FILE]);
    }

    /// A key file that is not 32 bytes stops the open, naming the file and what to do;
    /// deleting it has a new one made.
    #[test]
    fn a_damaged_key_is_refused_naming_it() {
        let dir = fresh_dir("damaged");
        std::fs::write(dir.join(ORDER_KEY_FILE), b"short").unwrap();
        let e = load_or_create(&dir, true).unwrap_err().to_string();
        assert!(
            e.contains("order.key")
                && e.contains("holds 5 bytes, not 32")
                && e.contains("delete it"),
            "{e}"
        );
        std::fs::write(dir.join(ORDER_KEY_FILE), [0u8; 32]).unwrap();
        let e = load_or_create(&dir, true).unwrap_err().to_string();
        assert!(e.contains("32 zero bytes"), "{e}");
        std::fs::remove_file(dir.join(ORDER_KEY_FILE)).unwrap();
        assert!(load_or_create(&dir, true).is_ok());
    }
}
