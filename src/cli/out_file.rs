//! `certify --out`: where the certificate goes, checked before the fit, and written so that
//! a reader never sees half a certificate and a run that fails or is killed leaves nothing.
//!
//! - A regular file (new or existing, also behind a symlink, which is kept) is replaced:
//!   the JSON goes to a temporary file beside it, `.NAME.PID.N.partial`, created new (so two
//!   runs writing beside each other never share one), synced, then renamed over it.
//! - Anything else that exists (`/dev/full`, `/dev/stdout`, a FIFO) is written through, as
//!   a shell redirection would; it is never replaced by a file.
//! - A directory, or one of the run's own inputs (it would be destroyed), is refused.
//!
//! Before the fit only a probe is made (a temporary file created and removed at once), so a
//! run killed during the fit leaves no file behind.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use super::CliError;

/// Temporary files made by this process, to keep their names apart.
static TEMPORARY: AtomicU32 = AtomicU32::new(0);

/// A checked `--out` destination.
#[derive(Debug)]
pub(super) struct OutFile {
    /// As given, for messages.
    shown: PathBuf,
    target: Target,
}

#[derive(Debug)]
enum Target {
    /// A regular file or none yet: replaced through a temporary file in its directory.
    Replace(PathBuf),
    /// An existing file that is not a regular one: written through.
    Through(PathBuf),
}

/// The certificate written beside its destination, waiting for [`Prepared::commit`]; dropped
/// uncommitted, its temporary file is removed.
#[derive(Debug)]
pub(super) struct Prepared {
    shown: PathBuf,
    json: Vec<u8>,
    target: Target,
    /// The temporary file of a [`Target::Replace`], once created.
    partial: Option<PathBuf>,
    done: bool,
}

impl OutFile {
    /// Checks `path` before anything is fitted: not a directory, not the same file as one
    /// of `inputs`, and, when it is to be replaced, in a directory where a file can be
    /// created.
    pub(super) fn check(path: &Path, inputs: &[&Path]) -> Result<OutFile, CliError> {
        let cannot = |e: &dyn std::fmt::Display| {
            CliError::input(format!("--out {}: cannot write there: {e}", path.display()))
        };
        if path.as_os_str() == "-" {
            return Err(CliError::input(
                "--out -: to print the certificate on standard output, use --json (a file named - is ./-)",
            ));
        }
        if let Some(input) = inputs.iter().find(|i| same_file(path, i)) {
            return Err(CliError::input(format!(
                "--out {} is the run's input {}; writing the certificate there would destroy \
                 it: give another file name",
                path.display(),
                input.display()
            )));
        }
        let target = match std::fs::metadata(path) {
            Ok(m) if m.is_dir() => return Err(cannot(&"it is a directory; give a file name")),
            Ok(m) if !m.is_file() => Target::Through(path.to_path_buf()),
            // A regular file, or none yet: the file a link points to is replaced, not the link.
            _ => Target::Replace(link_target(path)),
        };
        if let Target::Replace(p) = &target {
            let probe = temporary(p);
            std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&probe)
                .map_err(|e| cannot(&e))?;
            let _ = std::fs::remove_file(&probe);
        }
        Ok(OutFile {
            shown: path.to_path_buf(),
            target,
        })
    }

    /// Writes `json` to a temporary file beside a file to replace (synced), or keeps it for
    /// a destination written through.
    pub(super) fn prepare(self, json: Vec<u8>) -> Result<Prepared, CliError> {
        let mut prepared = Prepared {
            shown: self.shown,
            json,
            target: self.target,
            partial: None,
            done: false,
        };
        if let Target::Replace(p) = &prepared.target {
            let partial = temporary(p);
            let mut file = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&partial)
                .map_err(|e| prepared.fail(e))?;
            // Recorded before writing, so that a failed write removes what it left.
            prepared.partial = Some(partial);
            file.write_all(&prepared.json)
                .and_then(|()| file.sync_all())
                .map_err(|e| prepared.fail(e))?;
        }
        Ok(prepared)
    }
}

impl Prepared {
    fn fail(&self, e: std::io::Error) -> CliError {
        CliError::other(format!("cannot write {}: {e}", self.shown.display()))
    }

    /// Puts the certificate in place: the rename over the file it replaces, or the write
    /// through.
    pub(super) fn commit(mut self) -> Result<(), CliError> {
        match (&self.target, &self.partial) {
            (Target::Replace(target), Some(partial)) => {
                std::fs::rename(partial, target).map_err(|e| self.fail(e))?;
            }
            (Target::Through(path), _) => std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .and_then(|mut f| f.write_all(&self.json).and_then(|()| f.flush()))
                .map_err(|e| self.fail(e))?,
            (Target::Replace(_), None) => unreachable!("prepare wrote the temporary file"),
        }
        self.done = true;
        Ok(())
    }
}

impl Drop for Prepared {
    /// A run that ends before [`Prepared::commit`] leaves no temporary file behind.
    fn drop(&mut self) {
        if let (false, Some(partial)) = (self.done, &self.partial) {
            let _ = std::fs::remove_file(partial);
        }
    }
}

/// The file `path` names once its symlinks are followed (also to a file that does not
/// exist yet); `path` itself after 40 links, as the system gives up there too.
fn link_target(path: &Path) -> PathBuf {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        let Ok(to) = std::fs::read_link(&p) else {
            return p;
        };
        p = match p.parent() {
            Some(dir) if to.is_relative() => dir.join(to),
            _ => to,
        };
    }
    path.to_path_buf()
}

/// A temporary file's name beside `target`, unique to this process and call:
/// `dir/.NAME.PID.N.partial`.
fn temporary(target: &Path) -> PathBuf {
    let name = target.file_name().map_or_else(
        || "certificate".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let n = TEMPORARY.fetch_add(1, Ordering::Relaxed);
    target.with_file_name(format!(".{name}.{}.{n}.partial", std::process::id()))
}

/// Whether `a` and `b` name the same existing regular file (the same inode, whatever the
/// path: also through links).
fn same_file(a: &Path, b: &Path) -> bool {
    let (Ok(ma), Ok(mb)) = (std::fs::metadata(a), std::fs::metadata(b)) else {
        return false;
    };
    // Devices are not inputs to destroy (`--out /dev/stdout` with a terminal as input).
    if !ma.is_file() {
        return false;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        ma.dev() == mb.dev() && ma.ino() == mb.ino()
    }
    #[cfg(not(unix))]
    {
        let _ = (ma, mb);
        std::fs::canonicalize(a).ok() == std::fs::canonicalize(b).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two destinations that differ only after a dot (`cert.seed0`, `cert.seed1`) get
    /// different temporary files, and so do two calls for one destination; each is in the
    /// destination's directory.
    #[test]
    fn temporary_files_are_never_shared() {
        let a = temporary(Path::new("d/cert.seed0"));
        let b = temporary(Path::new("d/cert.seed1"));
        let c = temporary(Path::new("d/cert.seed0"));
        assert_ne!(a, b);
        assert_ne!(a, c);
        for t in [&a, &b, &c] {
            assert_eq!(t.parent(), Some(Path::new("d")), "{t:?}");
        }
    }
}
