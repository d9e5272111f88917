//! `riskcert gate`: ask a riskcert server whether a certificate (or a job's certificate)
//! meets a target, and answer with an exit code (0 pass, 1 fail, 2 inconclusive or error).
//!
//! The client speaks plain HTTP only (no TLS stack is compiled in).

use std::time::{Duration, Instant};

use crate::certify::gate::{GateVerdict, Target, Verdict};

use super::CliError;

/// Seconds between two polls of a job's gate while `--wait` lasts.
const POLL_EVERY: Duration = Duration::from_secs(2);

/// Arguments of `riskcert gate`.
#[derive(Debug, clap::Args)]
#[command(
    group(clap::ArgGroup::new("subject").required(true).args(["certificate", "job"])),
    group(clap::ArgGroup::new("bound").required(true).args(["max", "min"])),
    after_help = "Exit codes: 0 pass, 1 fail, 2 inconclusive (missing metric, unfinished or failed job, \
                  --wait ran out) or any error (server unreachable, 4xx/5xx: the problem's detail is printed).\n\
                  Plain HTTP only: for https, put a TLS-terminating proxy in front or use curl on the \
                  /gate routes."
)]
pub struct GateArgs {
    /// Base URL of the riskcert server, e.g. http://riskcert:8080 (plain HTTP only).
    #[arg(long)]
    pub url: String,
    /// Gate a stored certificate by its id.
    #[arg(long)]
    pub certificate: Option<String>,
    /// Gate the certificate a job produces (inconclusive while the job has not succeeded).
    #[arg(long)]
    pub job: Option<String>,
    /// The metric's dot path in the certificate, e.g. value_risk.bound or
    /// policy.failure_rate_upper_bound.
    #[arg(long)]
    pub metric: String,
    /// Pass when the metric is at most this.
    #[arg(long, allow_hyphen_values = true)]
    pub max: Option<String>,
    /// Pass when the metric is at least this.
    #[arg(long, allow_hyphen_values = true)]
    pub min: Option<String>,
    /// With --job: poll every 2 s while the job is queued or running, up to this long
    /// (e.g. 90s, 10m); when it runs out the verdict is inconclusive.
    #[arg(long, requires = "job", value_parser = humantime::parse_duration)]
    pub wait: Option<Duration>,
    /// Bearer token, when the server requires one [default: $RISKCERT_TOKEN].
    #[arg(long)]
    pub token: Option<String>,
    /// Print the Verdict JSON instead of the one-line answer.
    #[arg(long)]
    pub json: bool,
}

/// What a gate is asked about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Subject {
    /// A stored certificate: `GET /certificates/{id}/gate`.
    Certificate(String),
    /// A job's certificate: `GET /jobs/{id}/gate`.
    Job(String),
}

/// One gate question for a server.
#[derive(Debug, Clone)]
pub struct GateQuery {
    /// A certificate or a job.
    pub subject: Subject,
    /// The metric's dot path.
    pub metric: String,
    /// The target.
    pub target: Target,
    /// Bearer token, if any.
    pub token: Option<String>,
}

impl GateQuery {
    /// The query from the command line (the token from `--token` or `$RISKCERT_TOKEN`).
    pub fn from_args(args: &GateArgs) -> Result<Self, CliError> {
        let subject = match (&args.certificate, &args.job) {
            (Some(c), None) => Subject::Certificate(c.clone()),
            (None, Some(j)) => Subject::Job(j.clone()),
            _ => {
                return Err(CliError::input(
                    "give exactly one of --certificate and --job",
                ));
            }
        };
        let target = Target::parse_query(args.max.as_deref(), args.min.as_deref())
            .map_err(CliError::input)?;
        if args.metric.trim().is_empty() {
            return Err(CliError::input("--metric is empty"));
        }
        let token = args
            .token
            .clone()
            .or_else(|| std::env::var("RISKCERT_TOKEN").ok())
            .filter(|t| !t.is_empty());
        Ok(GateQuery {
            subject,
            metric: args.metric.clone(),
            target,
            token,
        })
    }

    /// The gate route's URL under `base_url`, every value percent-encoded.
    pub fn url(&self, base_url: &str) -> String {
        let (collection, id) = match &self.subject {
            Subject::Certificate(id) => ("certificates", id),
            Subject::Job(id) => ("jobs", id),
        };
        format!(
            "{}/{collection}/{}/gate?metric={}&{}={}",
            base_url.trim_end_matches('/'),
            percent_encode(id),
            percent_encode(&self.metric),
            self.target.comparison(),
            percent_encode(&self.target.value().to_string()),
        )
    }
}

/// Percent-encode everything but RFC 3986's unreserved characters.
pub fn percent_encode(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'.' | b'_' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// Run `riskcert gate`: the verdict (printed by the caller) or an error (exit 2).
pub fn run(args: &GateArgs) -> Result<GateVerdict, CliError> {
    let query = GateQuery::from_args(args)?;
    ask(&args.url, &query, args.wait)
}

/// Ask the server at `base_url` for `query`'s verdict. With `wait` and a job, poll every 2 s
/// (never past the deadline) while the verdict is inconclusive and the job queued or
/// running; 503 answers are retried too while time is left. When the wait runs out the last
/// verdict is returned, still inconclusive, its reason saying so.
///
/// Every failure (no connection, a 4xx/5xx answer, a body that is not a Verdict) is a
/// [`CliError`] with code 2.
pub fn ask(
    base_url: &str,
    query: &GateQuery,
    wait: Option<Duration>,
) -> Result<GateVerdict, CliError> {
    check_base_url(base_url)?;
    let agent = agent();
    let url = query.url(base_url);
    let deadline = match (&query.subject, wait) {
        (Subject::Job(_), Some(w)) => Some(Instant::now() + w),
        _ => None,
    };
    loop {
        let remaining = deadline.map(|d| d.saturating_duration_since(Instant::now()));
        let verdict = match fetch(&agent, &url, query.token.as_deref()) {
            Ok(v) => v,
            Err(Fetch::Unavailable(e)) => match remaining {
                Some(left) if !left.is_zero() => {
                    std::thread::sleep(left.min(POLL_EVERY));
                    continue;
                }
                _ => return Err(e),
            },
            Err(Fetch::Failed(e)) => return Err(e),
        };
        let pending = verdict.verdict == Verdict::Inconclusive
            && matches!(verdict.job_status.as_deref(), Some("queued" | "running"));
        match remaining {
            Some(left) if pending && !left.is_zero() => std::thread::sleep(left.min(POLL_EVERY)),
            Some(_) if pending => {
                let mut verdict = verdict;
                if let Some(w) = wait {
                    verdict.reason.push_str(&format!(
                        " (still {} after waiting {})",
                        verdict.job_status.as_deref().unwrap_or("pending"),
                        humantime::format_duration(w)
                    ));
                }
                return Ok(verdict);
            }
            _ => return Ok(verdict),
        }
    }
}

/// Plain `http://` only: say so up front rather than fail obscurely.
fn check_base_url(base_url: &str) -> Result<(), CliError> {
    let lower = base_url.to_ascii_lowercase();
    if lower.starts_with("https://") {
        return Err(CliError::input(format!(
            "--url {base_url}: https is not supported (this client has no TLS); put a \
             TLS-terminating proxy in front of the server, or use curl on the /gate route"
        )));
    }
    if !lower.starts_with("http://") || lower.len() == "http://".len() {
        return Err(CliError::input(format!(
            "--url {base_url:?}: expected http://HOST[:PORT][/PREFIX], e.g. http://riskcert:8080"
        )));
    }
    Ok(())
}

/// Why one request gave no verdict.
enum Fetch {
    /// 503: the server is draining or its queue is full; worth retrying while waiting.
    Unavailable(CliError),
    /// Anything else.
    Failed(CliError),
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_connect(Some(Duration::from_secs(10)))
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .new_agent()
}

fn fetch(agent: &ureq::Agent, url: &str, token: Option<&str>) -> Result<GateVerdict, Fetch> {
    let fail = |m: String| Fetch::Failed(CliError::input(m));
    let mut request = agent.get(url).header("Accept", "application/json");
    if let Some(t) = token {
        request = request.header("Authorization", format!("Bearer {t}"));
    }
    let response = request
        .call()
        .map_err(|e| fail(format!("GET {url}: {e}")))?;
    let status = response.status();
    let body = response
        .into_body()
        .read_to_string()
        .map_err(|e| fail(format!("GET {url}: {status}: cannot read the body: {e}")))?;
    // 412 carries a Verdict too (strict mode); every other non-2xx a problem+json.
    if status.is_success() || status.as_u16() == 412 {
        return serde_json::from_str::<GateVerdict>(&body).map_err(|e| {
            fail(format!(
                "GET {url}: {status}: the answer is not a Verdict ({e}): {}",
                excerpt(&body)
            ))
        });
    }
    let mut message = format!("GET {url}: {status}: {}", problem_detail(&body));
    if status.as_u16() == 401 && token.is_none() {
        message.push_str(" (give --token or set RISKCERT_TOKEN)");
    }
    if status.as_u16() == 503 {
        Err(Fetch::Unavailable(CliError::input(message)))
    } else {
        Err(fail(message))
    }
}

/// The problem+json `detail` (or `title`), else the body's start.
fn problem_detail(body: &str) -> String {
    let v: Option<serde_json::Value> = serde_json::from_str(body).ok();
    v.as_ref()
        .and_then(|v| {
            ["detail", "title"]
                .iter()
                .find_map(|k| v.get(*k).and_then(|d| d.as_str()))
        })
        .map(str::to_string)
        .unwrap_or_else(|| excerpt(body))
}

fn excerpt(body: &str) -> String {
    let body = body.trim();
    match body.char_indices().nth(300) {
        Some((i, _)) => format!("{}…", &body[..i]),
        None if body.is_empty() => "(empty body)".to_string(),
        None => body.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_is_encoded() {
        let q = GateQuery {
            subject: Subject::Job("a b/c".into()),
            metric: "value_risk.bound".into(),
            target: Target::Max(0.05),
            token: None,
        };
        assert_eq!(
            q.url("http://h:8080/"),
            "http://h:8080/jobs/a%20b%2Fc/gate?metric=value_risk.bound&max=0.05"
        );
        let q = GateQuery {
            subject: Subject::Certificate("x".into()),
            metric: "a&b=c".into(),
            target: Target::Min(-1e-6),
            token: None,
        };
        assert_eq!(
            q.url("http://h"),
            "http://h/certificates/x/gate?metric=a%26b%3Dc&min=-0.000001"
        );
    }

    #[test]
    fn problem_detail_is_found() {
        assert_eq!(
            problem_detail(
                r#"{"type":"urn:riskcert:problem:not-found","title":"Not Found","status":404,"detail":"no certificate abc"}"#
            ),
            "no certificate abc"
        );
        assert_eq!(problem_detail("oops"), "oops");
        assert_eq!(problem_detail(""), "(empty body)");
    }
}
