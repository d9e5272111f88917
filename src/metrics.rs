//! The service's Prometheus metrics: counters and a histogram kept in memory and rendered in
//! the Prometheus text exposition format (version 0.0.4). Labels are bounded sets (route
//! templates, a fixed set of methods, status codes, job states), never ids.
//!
//! Hand-written rather than a metrics crate: six series, no global registry, no extra
//! dependency tree to compile on 2-core builders.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Upper bounds (seconds) of the job-duration histogram buckets.
pub const JOB_DURATION_BUCKETS: [f64; 12] = [
    0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0,
];

#[derive(Debug, Default)]
struct Histogram {
    /// Cumulative counts per bucket of [`JOB_DURATION_BUCKETS`].
    buckets: [u64; JOB_DURATION_BUCKETS.len()],
    count: u64,
    sum: f64,
}

/// In-process metrics shared by the API and the worker pool.
#[derive(Debug, Default)]
pub struct Metrics {
    /// `(route template, method label, status) → requests`.
    http: Mutex<BTreeMap<(String, &'static str, u16), u64>>,
    /// `terminal state → histogram of run seconds`.
    job_durations: Mutex<BTreeMap<&'static str, Histogram>>,
    upload_bytes: AtomicU64,
    uploads_rejected: AtomicU64,
    uploads_refused_out_of_space: AtomicU64,
    connections_refused: AtomicU64,
    /// Job life-cycle counters (lease losses, releases, write retries, …).
    pub lifecycle: crate::jobs::LifecycleCounters,
    /// HTTP connections open now.
    connections: Arc<AtomicU64>,
    /// `POST /jobs` requests between their first byte and their answer.
    uploads_in_flight: Arc<AtomicU64>,
}

/// The `method` label of a request: one of [`METHODS`], anything else is `OTHER` (hyper
/// accepts any token as a method, and a label per token would let any client add series).
pub fn method_label(method: &str) -> &'static str {
    METHODS
        .iter()
        .find(|m| **m == method)
        .copied()
        .unwrap_or("OTHER")
}

/// The methods counted under their own name.
pub const METHODS: [&str; 7] = ["GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"];

/// Counts one open connection in `riskcert_http_connections` while alive.
#[derive(Debug)]
pub struct OpenConnection(Arc<AtomicU64>);

impl Drop for OpenConnection {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Values read from the store at scrape time.
#[derive(Debug, Clone, Default)]
pub struct StoreGauges {
    /// Jobs per state.
    pub jobs: Vec<(&'static str, i64)>,
    /// Queued jobs.
    pub queue_depth: i64,
}

impl Metrics {
    /// Count one HTTP request (route is the matched template, e.g. `/jobs/{id}`; the method
    /// is counted under [`method_label`]).
    pub fn http_request(&self, route: &str, method: &str, status: u16) {
        if let Ok(mut m) = self.http.lock() {
            *m.entry((route.to_string(), method_label(method), status))
                .or_default() += 1;
        }
    }

    /// Count an upload (`POST /jobs`) as in flight until the returned guard drops.
    pub fn upload_started(&self) -> OpenConnection {
        self.uploads_in_flight.fetch_add(1, Ordering::Relaxed);
        OpenConnection(self.uploads_in_flight.clone())
    }

    /// Counts one open connection until the returned guard drops.
    pub fn connection_opened(&self) -> OpenConnection {
        self.connections.fetch_add(1, Ordering::Relaxed);
        OpenConnection(self.connections.clone())
    }

    /// Count a connection answered `429` at once: its client had
    /// `--max-connections-per-client` open.
    pub fn connection_refused(&self) {
        self.connections_refused.fetch_add(1, Ordering::Relaxed);
    }

    /// Count the bytes of an accepted upload.
    pub fn upload(&self, bytes: u64) {
        self.upload_bytes.fetch_add(bytes, Ordering::Relaxed);
    }

    /// Count a rejected upload (invalid, too large, cut off).
    pub fn upload_rejected(&self) {
        self.uploads_rejected.fetch_add(1, Ordering::Relaxed);
    }

    /// Count an upload refused because the data directory or the database had no space.
    pub fn upload_refused_out_of_space(&self) {
        self.uploads_refused_out_of_space
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Record a job run that ended in `state` after `seconds` on a worker.
    pub fn job_finished(&self, state: &'static str, seconds: f64) {
        if let Ok(mut m) = self.job_durations.lock() {
            let h = m.entry(state).or_default();
            for (i, le) in JOB_DURATION_BUCKETS.iter().enumerate() {
                if seconds <= *le {
                    h.buckets[i] += 1;
                }
            }
            h.count += 1;
            h.sum += seconds;
        }
    }

    /// The exposition text. Without `gauges` (the store did not answer in time) the
    /// store's series are left out and `riskcert_store_up` is 0; this process's own
    /// counters are always there, since an outage is when they matter.
    pub fn render(&self, gauges: Option<&StoreGauges>) -> String {
        let mut out = String::new();
        out.push_str(
            "# HELP riskcert_store_up Whether the store answered this scrape's job counts.\n\
             # TYPE riskcert_store_up gauge\n",
        );
        let _ = writeln!(out, "riskcert_store_up {}", u8::from(gauges.is_some()));
        if let Some(gauges) = gauges {
            out.push_str(
                "# HELP riskcert_jobs Jobs in the store by state.\n# TYPE riskcert_jobs gauge\n",
            );
            for (state, n) in &gauges.jobs {
                let _ = writeln!(out, "riskcert_jobs{{state=\"{state}\"}} {n}");
            }
            out.push_str(
                "# HELP riskcert_queue_depth Jobs waiting for a worker.\n\
                 # TYPE riskcert_queue_depth gauge\n",
            );
            let _ = writeln!(out, "riskcert_queue_depth {}", gauges.queue_depth);
        }
        self.render_job_durations(&mut out);
        let scalars: [(&str, &str, &str, &AtomicU64); 6] = [
            (
                "riskcert_upload_bytes_total",
                "counter",
                "Bytes of accepted uploads.",
                &self.upload_bytes,
            ),
            (
                "riskcert_uploads_rejected_total",
                "counter",
                "Uploads refused (invalid, of a media type not read, naming an incumbent that is not there, too large, cut off).",
                &self.uploads_rejected,
            ),
            (
                "riskcert_uploads_refused_out_of_space_total",
                "counter",
                "Uploads refused with a 503 because the data directory or the database had no space.",
                &self.uploads_refused_out_of_space,
            ),
            (
                "riskcert_http_connections",
                "gauge",
                "HTTP connections open now.",
                &self.connections,
            ),
            (
                "riskcert_http_connections_refused_total",
                "counter",
                "Connections answered 429 at once because their client address had --max-connections-per-client open.",
                &self.connections_refused,
            ),
            (
                "riskcert_uploads_in_flight",
                "gauge",
                "Uploads (POST /jobs) being received or validated now.",
                &self.uploads_in_flight,
            ),
        ];
        for (name, kind, help, value) in scalars {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
            let _ = writeln!(out, "{name} {}", value.load(Ordering::Relaxed));
        }
        self.lifecycle.render(&mut out);
        self.render_http(&mut out);
        out
    }

    /// The job-duration histogram by final state, in the exposition format.
    fn render_job_durations(&self, out: &mut String) {
        out.push_str("# HELP riskcert_job_duration_seconds Wall-clock seconds of job runs on a worker, by final state.\n# TYPE riskcert_job_duration_seconds histogram\n");
        if let Ok(m) = self.job_durations.lock() {
            for (state, h) in m.iter() {
                for (i, le) in JOB_DURATION_BUCKETS.iter().enumerate() {
                    let _ = writeln!(
                        out,
                        "riskcert_job_duration_seconds_bucket{{state=\"{state}\",le=\"{le}\"}} {}",
                        h.buckets[i]
                    );
                }
                let _ = writeln!(
                    out,
                    "riskcert_job_duration_seconds_bucket{{state=\"{state}\",le=\"+Inf\"}} {}",
                    h.count
                );
                let _ = writeln!(
                    out,
                    "riskcert_job_duration_seconds_sum{{state=\"{state}\"}} {}",
                    h.sum
                );
                let _ = writeln!(
                    out,
                    "riskcert_job_duration_seconds_count{{state=\"{state}\"}} {}",
                    h.count
                );
            }
        }
    }

    /// HTTP requests by route template, method and status, in the exposition format.
    fn render_http(&self, out: &mut String) {
        out.push_str("# HELP riskcert_http_requests_total HTTP requests by route template, method and status.\n# TYPE riskcert_http_requests_total counter\n");
        if let Ok(m) = self.http.lock() {
            for ((route, method, status), n) in m.iter() {
                let _ = writeln!(
                    out,
                    "riskcert_http_requests_total{{route=\"{}\",method=\"{method}\",status=\"{status}\"}} {n}",
                    route.replace('\\', "\\\\").replace('"', "\\\"")
                );
            }
        }
    }
}
