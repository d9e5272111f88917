//! How much memory this process may still take: what `riskcert certify` checks its run's
//! estimated peak against before the fit.
//!
//! Three things bound it, and the least one is the headroom:
//! - the machine's available memory (`MemAvailable` of /proc/meminfo);
//! - the process's address-space limit (`RLIMIT_AS`: `ulimit -v`, `prlimit --as`), less the
//!   address space it maps already (`VmSize` of /proc/self/status): under it an allocation
//!   fails where the machine has plenty (settings probe: an abort with a backtrace);
//! - its memory cgroup's limit less its usage (a container's `--memory`, a systemd unit's
//!   `MemoryMax`; cgroup v2 `memory.max` − `memory.current`, or v1 `memory.limit_in_bytes` −
//!   `memory.usage_in_bytes`): over it the kernel kills the process. The usage counts the
//!   page cache, which the kernel reclaims before it kills, so its inactive file pages
//!   (`inactive_file` of `memory.stat`, v1 `total_inactive_file`) are not counted: a
//!   container that had read large files would otherwise be refused runs it can hold.
//!
//! Each is read from /proc and /sys; one that cannot be read, or says "unlimited", bounds
//! nothing.
//!
//! Before any of that, a run maps address space of its own: glibc's allocator reserves an
//! arena of 64 MiB for each thread that allocates (the pool's, the readers', the main one).
//! Under an address-space limit too tight for those, an allocation failed while the input
//! was read, before the estimate was checked (memory probe: exit 134 under `prlimit
//! --as=172000000` on 2 threads, a panic spawning a thread at 30 MB on one), so
//! [`address_space_floor`] is checked first.

use std::path::{Path, PathBuf};

/// The least of the bounds above, in bytes, with what it is in words for a message; `None`
/// when none can be read.
pub(super) fn headroom() -> Option<(f64, String)> {
    let show = crate::certify::cost::show_bytes;
    [
        available().map(|b| (b, "the memory this machine has available".to_string())),
        address_space().map(|(limit, mapped)| {
            (
                (limit - mapped).max(0.0),
                format!(
                    "what this process's address-space limit leaves: ulimit -v {}, of which it maps {} already",
                    show(limit),
                    show(mapped)
                ),
            )
        }),
        cgroup().map(|b| (b, "what this process's memory cgroup limit leaves".to_string())),
    ]
    .into_iter()
    .flatten()
    .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// Address space reserved per allocating thread by glibc's allocator (its arena).
const ARENA_BYTES: f64 = (64u64 << 20) as f64;

/// Why the address-space limit cannot hold a run on `threads` pool threads at all: less
/// left than the arenas of those, the main thread and a reader (64 MiB each) reserve before
/// any data is read; `None` when it can (or there is no limit).
pub(super) fn address_space_floor(threads: usize) -> Option<String> {
    let (limit, mapped) = address_space()?;
    let need = ARENA_BYTES * (threads + 2) as f64;
    let show = crate::certify::cost::show_bytes;
    (limit - mapped < need).then(|| {
        format!(
            "this process's address-space limit (ulimit -v {}) leaves {} beyond what it maps at its start, under the {} that the allocator reserves before any data is read (an arena of 64 MiB for each of the {threads} fit thread(s), the main thread and a reader): raise the limit, or lower --threads",
            show(limit),
            show((limit - mapped).max(0.0)),
            show(need)
        )
    })
}

/// `MemAvailable` of /proc/meminfo, in bytes.
fn available() -> Option<f64> {
    kib_field(
        &std::fs::read_to_string("/proc/meminfo").ok()?,
        "MemAvailable:",
    )
}

/// The soft `RLIMIT_AS` and `VmSize`, in bytes; `None` when unlimited.
fn address_space() -> Option<(f64, f64)> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits
        .lines()
        .find(|l| l.starts_with("Max address space"))?;
    let soft: f64 = line.split_whitespace().nth(3)?.parse().ok()?;
    let mapped = kib_field(
        &std::fs::read_to_string("/proc/self/status").ok()?,
        "VmSize:",
    )?;
    Some((soft, mapped))
}

/// The memory cgroup's limit less its usage, in bytes; `None` when unlimited.
fn cgroup() -> Option<f64> {
    let membership = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    for line in membership.lines() {
        let mut parts = line.splitn(3, ':');
        let (id, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
        let files = if id == "0" && controllers.is_empty() {
            CgroupFiles {
                root: "/sys/fs/cgroup",
                limit: "memory.max",
                usage: "memory.current",
                inactive_file: "inactive_file",
            }
        } else if controllers.split(',').any(|c| c == "memory") {
            CgroupFiles {
                root: "/sys/fs/cgroup/memory",
                limit: "memory.limit_in_bytes",
                usage: "memory.usage_in_bytes",
                inactive_file: "total_inactive_file",
            }
        } else {
            continue;
        };
        // Inside a container the cgroup is often mounted at the root rather than its path.
        let root = Path::new(files.root);
        for dir in [root.join(path.trim_start_matches('/')), PathBuf::from(root)] {
            if let Some(left) = limit_less_usage(&dir, &files) {
                return Some(left);
            }
        }
    }
    None
}

/// The files of one cgroup version's memory controller.
struct CgroupFiles {
    root: &'static str,
    limit: &'static str,
    usage: &'static str,
    /// The field of `memory.stat` with the reclaimable file pages.
    inactive_file: &'static str,
}

/// The limit less the usage less the inactive file pages, in `dir`; `None` where the limit
/// is not a number below 2⁶² (larger, or `max`, is no limit).
fn limit_less_usage(dir: &Path, files: &CgroupFiles) -> Option<f64> {
    let read = |name: &str| -> Option<f64> {
        std::fs::read_to_string(dir.join(name))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    let limit = read(files.limit).filter(|&l| l < 2f64.powi(62))?;
    let usage = read(files.usage).unwrap_or(0.0);
    let reclaimable = std::fs::read_to_string(dir.join("memory.stat"))
        .ok()
        .and_then(|stat| {
            stat.lines()
                .find_map(|l| l.strip_prefix(files.inactive_file)?.strip_prefix(' '))
                .and_then(|v| v.trim().parse::<f64>().ok())
        })
        .unwrap_or(0.0);
    Some((limit - (usage - reclaimable).max(0.0)).max(0.0))
}

/// The `name` field of a /proc file in kB (`MemAvailable:   123 kB`), in bytes.
fn kib_field(text: &str, name: &str) -> Option<f64> {
    let line = text.lines().find(|l| l.starts_with(name))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}
