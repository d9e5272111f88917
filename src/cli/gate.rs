//! `riskcert gate`: ask a riskcert server whether a certificate (or a job's certificate)
//! meets a target, and answer with an exit code (0 pass, 1 fail, 2 inconclusive or error).
//!
//! The client speaks plain HTTP only (no TLS stack is compiled in).

use std::time::{Duration, Instant};

use crate::certify::gate::trust::{self, About, Asked};
use crate::certify::gate::{GatePolicies, GateRequest, GateSpec, GateVerdict, Verdict, printable};

use super::CliError;

/// Seconds between two polls of a job's gate while `--wait` lasts.
const POLL_EVERY: Duration = Duration::from_secs(2);

/// The longest one request may take, whatever `--wait` says.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(60);

/// Arguments of `riskcert gate`.
#[derive(Debug, clap::Args)]
#[command(
    group(clap::ArgGroup::new("subject").required(true).args(["certificate", "job"])),
    group(clap::ArgGroup::new("bound").args(["max", "min"])),
    after_help = "Either --policy NAME (a gate policy of the server's --gate-policies file) or --metric with \
                  --max/--min and optional requirements (--min-confidence, --allow, --require).\n\
                  Exit codes: 0 pass, 1 fail, 2 inconclusive (a statement absent, a requirement not met, \
                  unfinished or failed job, --wait ran out) or any error (server unreachable, 4xx/5xx: the \
                  problem's detail is printed).\n\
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
    /// A named gate policy of the server (its metric, target and requirements; the server
    /// resolves the name).
    #[arg(long, conflicts_with_all = ["metric", "max", "min", "min_confidence", "allow", "require"])]
    pub policy: Option<String>,
    /// The statement's dot path in the certificate: an upper bound (value_risk.bound,
    /// policy.failure_rate_upper_bound, …) with --max, a lower bound
    /// (policy.return_lower_bound, …) with --min.
    #[arg(long, required_unless_present = "policy")]
    pub metric: Option<String>,
    /// Pass when the statement is at most this.
    #[arg(long, allow_hyphen_values = true)]
    pub max: Option<String>,
    /// Pass when the statement is at least this.
    #[arg(long, allow_hyphen_values = true)]
    pub min: Option<String>,
    /// The statement's confidence must be at least this [server default: 0.95].
    #[arg(long)]
    pub min_confidence: Option<String>,
    /// Accept a certificate that makes this assumption besides iid_episodes, e.g.
    /// iid_transitions (repeatable, or comma-separated).
    #[arg(long, value_name = "ASSUMPTION")]
    pub allow: Vec<String>,
    /// The certificate's resolved config must have this setting, e.g. loss.clip:500000
    /// (repeatable, or comma-separated; numbers compared as numbers).
    #[arg(long, value_name = "KEY:VALUE")]
    pub require: Vec<String>,
    /// For a comparison statement: the certificate id of an incumbent the gate trusts (the
    /// policy deployed now; repeatable, or comma-separated). Required for one, since a job's
    /// incumbent is the submitter's choice; with --policy, only when the policy names none.
    #[arg(long, value_name = "CERTIFICATE_ID")]
    pub incumbent: Vec<String>,
    /// With --job: poll every 2 s while the job is queued or running, up to this long
    /// (e.g. 90s, 10m), also through 503s and refused connections (a server restarting);
    /// when it runs out the verdict is inconclusive.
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
    /// The gate: a policy name, or metric, target and requirements.
    pub gate: GateRequest,
    /// Bearer token, if any.
    pub token: Option<String>,
}

impl GateQuery {
    /// The query from the command line (the token from `--token` or `$RISKCERT_TOKEN`). A
    /// gate given in full is checked here (a metric that is not a statement, a bad number or
    /// requirement is an error before any request); a policy name is the server's to resolve.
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
        let gate = GateRequest {
            policy: args.policy.clone(),
            metric: args.metric.clone(),
            max: args.max.clone(),
            min: args.min.clone(),
            min_confidence: args.min_confidence.clone(),
            allow: args.allow.clone(),
            require: args.require.clone(),
            incumbent: args.incumbent.clone(),
        };
        match &gate.policy {
            Some(p) if p.trim().is_empty() => {
                return Err(CliError::input("--policy is empty"));
            }
            Some(_) => {}
            None => {
                gate.resolve(&GatePolicies::default())
                    .map_err(|e| CliError::input(cli_words(&e)))?;
            }
        }
        let token = args
            .token
            .clone()
            .or_else(|| std::env::var("RISKCERT_TOKEN").ok())
            .filter(|t| !t.is_empty());
        Ok(GateQuery {
            subject,
            gate,
            token,
        })
    }

    /// The gate route's URL under `base_url`, every value percent-encoded.
    pub fn url(&self, base_url: &str) -> String {
        let (collection, id) = match &self.subject {
            Subject::Certificate(id) => ("certificates", id),
            Subject::Job(id) => ("jobs", id),
        };
        let query: Vec<String> = self
            .gate
            .query_pairs()
            .iter()
            .map(|(k, v)| format!("{k}={}", percent_encode(v)))
            .collect();
        format!(
            "{}/{collection}/{}/gate?{}",
            base_url.trim_end_matches('/'),
            percent_encode(id),
            query.join("&")
        )
    }
}

/// A resolver message in flag words: `` `max` `` → `--max`, `` `min_confidence` `` →
/// `--min-confidence`.
fn cli_words(message: &str) -> String {
    let mut out = message.to_string();
    for (param, flag) in [
        ("`min_confidence`", "--min-confidence"),
        ("`metric`", "--metric"),
        ("`max`", "--max"),
        ("`min`", "--min"),
        ("`allow`", "--allow"),
        ("`require`", "--require"),
        ("`policy`", "--policy"),
        ("`incumbent`", "--incumbent"),
    ] {
        out = out.replace(param, flag);
    }
    out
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
    super::warn_secrets_in_args(&["--token"], &[]);
    let query = GateQuery::from_args(args)?;
    ask(&args.url, &query, args.wait)
}

/// Ask the server at `base_url` for `query`'s verdict. With `wait` and a job, poll every 2 s
/// (never past the deadline) while the verdict is inconclusive and the job queued or
/// running; 503 answers and refused or dropped connections (a restarting server) are
/// retried too while time is left. When the wait runs out the last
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
    // What was asked, resolved once: the gate given in full, or the policy's name.
    let explicit = match &query.gate.policy {
        Some(_) => None,
        None => match query
            .gate
            .resolve(&GatePolicies::default())
            .map_err(|e| CliError::input(cli_words(&e)))?
        {
            GateSpec::Explicit(gate) => Some(gate),
            GateSpec::Named(_) => None,
        },
    };
    let asked = match (&explicit, &query.gate.policy) {
        (Some(gate), _) => Asked::Gate(gate),
        (None, name) => Asked::Policy(name.as_deref().unwrap_or_default()),
    };
    let about = match &query.subject {
        Subject::Certificate(id) => About::Certificate(id),
        Subject::Job(id) => About::Job(id),
    };
    let agent = agent();
    let url = query.url(base_url);
    let deadline = match (&query.subject, wait) {
        (Subject::Job(_), Some(w)) => Some(Instant::now() + w),
        _ => None,
    };
    loop {
        let remaining = deadline.map(|d| d.saturating_duration_since(Instant::now()));
        // A request outlasts the wait by a second at most (whole seconds), and no request
        // takes over 60 s.
        let timeout = remaining.map_or(REQUEST_TIMEOUT, |r| {
            Duration::from_secs(r.as_secs_f64().ceil() as u64 + 1).min(REQUEST_TIMEOUT)
        });
        let verdict = match fetch(&agent, &url, query.token.as_deref(), timeout) {
            Ok(v) => trusted(v, asked, about, &url)?,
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

/// `verdict` if it is not a pass, or a pass consistent with itself and with what was
/// `asked` ([`trust::pass_doubts`]); a pass with doubts is an error that lists them.
fn trusted(
    verdict: GateVerdict,
    asked: Asked,
    about: About,
    url: &str,
) -> Result<GateVerdict, CliError> {
    let doubts = trust::pass_doubts(&verdict, asked, about);
    if doubts.is_empty() {
        return Ok(verdict);
    }
    Err(CliError::input(format!(
        "GET {url}: the server answered pass, not trusted: {}",
        printable(&doubts.join("; "))
    )))
}

/// Plain `http://` only: say so up front rather than fail obscurely. A URL with user info
/// (`http://user:secret@host`) is refused without being echoed: it would not be sent, yet
/// every error line names the URL, and CI logs would show the secret.
fn check_base_url(base_url: &str) -> Result<(), CliError> {
    let authority = base_url
        .split_once("://")
        .map_or(base_url, |(_, rest)| rest)
        .split(['/', '?', '#'])
        .next()
        .unwrap_or("");
    if authority.contains('@') {
        return Err(CliError::input(
            "--url carries credentials (user:password@), which riskcert gate does not send and \
             would print in its messages; give the server's token with --token or \
             $RISKCERT_TOKEN instead",
        ));
    }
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
    /// 503 (the server is draining or its queue is full) or no connection (restarting):
    /// worth retrying while waiting.
    Unavailable(CliError),
    /// Anything else.
    Failed(CliError),
}

/// The client: HTTP errors are answers to read, and redirects are not followed (the gate
/// asks only the server it was given; a redirect is an error that says where it pointed).
fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(0)
        .timeout_connect(Some(Duration::from_secs(10)))
        .build()
        .new_agent()
}

fn fetch(
    agent: &ureq::Agent,
    url: &str,
    token: Option<&str>,
    timeout: Duration,
) -> Result<GateVerdict, Fetch> {
    let fail = |m: String| Fetch::Failed(CliError::input(m));
    let mut request = agent
        .get(url)
        .config()
        .timeout_global(Some(timeout))
        .build()
        .header("Accept", "application/json");
    if let Some(t) = token {
        request = request.header("Authorization", format!("Bearer {t}"));
    }
    let response = request.call().map_err(|e| match e {
        ureq::Error::Timeout(_) => fail(format!(
            "GET {url}: no answer within {}",
            humantime::format_duration(timeout)
        )),
        // A server restarting (a rolling deploy) refuses or drops connections for a while.
        e if unreachable_for_now(&e) => {
            Fetch::Unavailable(CliError::input(format!("GET {url}: {e}")))
        }
        e => fail(format!("GET {url}: {e}")),
    })?;
    let status = response.status();
    if status.is_redirection() {
        let to = response
            .headers()
            .get("location")
            .and_then(|l| l.to_str().ok())
            .unwrap_or("(no Location)");
        return Err(fail(format!(
            "GET {url}: {status}: a redirect to {}; riskcert gate follows no redirects (give the \
             server's own address as --url)",
            printable(to)
        )));
    }
    let media = response
        .headers()
        .get("content-type")
        .and_then(|c| c.to_str().ok())
        .and_then(|c| c.split(';').next())
        .map(|c| c.trim().to_ascii_lowercase());
    let body = response
        .into_body()
        .read_to_string()
        .map_err(|e| fail(format!("GET {url}: {status}: cannot read the body: {e}")))?;
    // A gate route answers a Verdict with 200 (or 412, strict mode); every other answer a
    // problem+json. Another 2xx (203 from a rewriting proxy, 206) is no gate's answer.
    if status.is_success() && status.as_u16() != 200 {
        return Err(fail(format!(
            "GET {url}: {status}: a gate route answers 200 or 412, so this is no gate's \
             answer: {}",
            excerpt(&body)
        )));
    }
    if status.as_u16() == 200 || status.as_u16() == 412 {
        if media.as_deref() != Some("application/json") {
            return Err(fail(format!(
                "GET {url}: {status}: the answer's Content-Type is {}, not the \
                 application/json of a Verdict: {}",
                media
                    .as_deref()
                    .map_or("missing".into(), |m| format!("`{}`", printable(m))),
                excerpt(&body)
            )));
        }
        let verdict = serde_json::from_str::<GateVerdict>(&body).map_err(|e| {
            fail(format!(
                "GET {url}: {status}: the answer is not a Verdict ({e}): {}",
                excerpt(&body)
            ))
        })?;
        if status.as_u16() == 412 && verdict.verdict == Verdict::Pass {
            return Err(fail(format!(
                "GET {url}: {status} with a pass, not trusted: 412 is the answer of a gate \
                 that did not pass"
            )));
        }
        return Ok(verdict);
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

/// Whether a request failed the way a restarting server makes it fail: the connection
/// refused, reset or cut before an answer. (An unknown host is not: more likely a typo.)
fn unreachable_for_now(e: &ureq::Error) -> bool {
    use std::io::ErrorKind;
    match e {
        ureq::Error::ConnectionFailed => true,
        ureq::Error::Io(io) => matches!(
            io.kind(),
            ErrorKind::ConnectionRefused
                | ErrorKind::ConnectionReset
                | ErrorKind::ConnectionAborted
                | ErrorKind::BrokenPipe
                | ErrorKind::UnexpectedEof
                | ErrorKind::NotConnected
        ),
        _ => false,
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
        .map(printable)
        .unwrap_or_else(|| excerpt(body))
}

/// The first 300 characters of a body, printable.
fn excerpt(body: &str) -> String {
    let body = body.trim();
    match body.char_indices().nth(300) {
        Some((i, _)) => format!("{}…", printable(&body[..i])),
        None if body.is_empty() => "(empty body)".to_string(),
        None => printable(body),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_is_encoded() {
        let q = GateQuery {
            subject: Subject::Job("a b/c".into()),
            gate: GateRequest {
                metric: Some("value_risk.bound".into()),
                max: Some("0.05".into()),
                ..GateRequest::default()
            },
            token: None,
        };
        assert_eq!(
            q.url("http://h:8080/"),
            "http://h:8080/jobs/a%20b%2Fc/gate?metric=value_risk.bound&max=0.05"
        );
        let q = GateQuery {
            subject: Subject::Certificate("x".into()),
            gate: GateRequest {
                metric: Some("a&b=c".into()),
                min: Some("-1e-6".into()),
                min_confidence: Some("0.99".into()),
                allow: vec!["iid_transitions".into()],
                require: vec!["loss.clip:500000".into(), "return_range:[0,1]".into()],
                ..GateRequest::default()
            },
            token: None,
        };
        assert_eq!(
            q.url("http://h"),
            "http://h/certificates/x/gate?metric=a%26b%3Dc&min=-1e-6&min_confidence=0.99\
             &allow=iid_transitions&require=loss.clip%3A500000&require=return_range%3A%5B0%2C1%5D"
        );
        let q = GateQuery {
            subject: Subject::Job("j".into()),
            gate: GateRequest {
                policy: Some("prod".into()),
                ..GateRequest::default()
            },
            token: None,
        };
        assert_eq!(q.url("http://h"), "http://h/jobs/j/gate?policy=prod");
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
