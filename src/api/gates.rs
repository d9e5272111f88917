//! The gate routes: `GET /certificates/{id}/gate`, `GET /jobs/{id}/gate` and Flagger's
//! webhook `POST /gate/flagger`. They read the gate from the query (or the webhook's
//! metadata) into a [`GateRequest`], resolve it against the server's named gate policies, and
//! let `certify::gate` decide the verdict. A metric that is not a gateable statement, a bad
//! requirement or an unknown policy is a 400 naming it.

use std::collections::BTreeMap;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde_json::Value;

use super::query::Params;
use super::{ApiError, AppState};
use crate::certify::gate::{GateRequest, GateSpec, GateVerdict, Verdict};
use crate::store::JobStatus;

/// The gate of a `/gate` route's query (`policy`, or `metric`, `max` | `min`,
/// `min_confidence`, `allow`…, `require`…, `incumbent`…) and `strict`.
/// Every parameter but the repeatable `allow`, `require` and `incumbent` is given at most once.
fn gate_query(st: &AppState, mut p: Params) -> Result<(GateSpec, bool), ApiError> {
    let request = GateRequest {
        policy: p.take("policy")?,
        metric: p.take("metric")?,
        max: p.take("max")?,
        min: p.take("min")?,
        min_confidence: p.take("min_confidence")?,
        allow: p.take_all("allow"),
        require: p.take_all("require"),
        incumbent: p.take_all("incumbent"),
    };
    let strict = p.bool("strict")?.unwrap_or(false);
    p.finish()?;
    let spec = request
        .resolve(st.gate_policies())
        .map_err(ApiError::BadRequest)?;
    Ok((spec, strict))
}

fn verdict_response(v: GateVerdict, strict: bool) -> (StatusCode, Json<GateVerdict>) {
    let status = if strict && v.verdict != Verdict::Pass {
        StatusCode::PRECONDITION_FAILED
    } else {
        StatusCode::OK
    };
    (status, Json(v))
}

async fn certificate_verdict(
    st: &AppState,
    id: &str,
    spec: &GateSpec,
) -> Result<GateVerdict, ApiError> {
    let body = match st.inner.store.certificate(id).await {
        Ok(body) => body,
        Err(e) => return Err(super::unless_a_job(st, id, e).await),
    };
    let cert: Value = serde_json::from_str(&body)
        .map_err(|e| ApiError::Internal(format!("stored certificate {id} is not JSON: {e}")))?;
    Ok(spec.for_certificate(&cert).evaluate(&cert))
}

async fn job_verdict(
    st: &AppState,
    job_id: &str,
    spec: &GateSpec,
) -> Result<GateVerdict, ApiError> {
    let job = st.inner.store.job(job_id).await?;
    let mut v = match (&job.status, &job.certificate_id) {
        (JobStatus::Succeeded, Some(cid)) => certificate_verdict(st, cid, spec).await?,
        // The error as `GET /jobs/{id}` shows it: redacted (the raw one named the server's
        // data directory in gate answers and so in CI logs: secrets probe).
        _ => spec.for_env(job.env_id.as_deref()).not_finished(
            &job.id,
            job.status.as_str(),
            super::job_error(&job).as_deref(),
        ),
    };
    v.job_id = Some(job.id.clone());
    v.job_status = Some(job.status.as_str().to_string());
    Ok(v)
}

pub(super) async fn certificate_gate(
    State(st): State<AppState>,
    Path(id): Path<String>,
    p: Params,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    let (spec, strict) = gate_query(&st, p)?;
    let v = certificate_verdict(&st, &id, &spec).await?;
    Ok(verdict_response(v, strict))
}

pub(super) async fn job_gate(
    State(st): State<AppState>,
    Path(id): Path<String>,
    p: Params,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    let (spec, strict) = gate_query(&st, p)?;
    let v = job_verdict(&st, &id, &spec).await?;
    Ok(verdict_response(v, strict))
}

/// The body Flagger posts to a webhook (its metadata values are always strings; other
/// top-level fields, such as `checksum`, are ignored).
#[derive(Debug, serde::Deserialize)]
struct FlaggerHook {
    name: Option<String>,
    namespace: Option<String>,
    phase: Option<String>,
    metadata: Metadata,
}

/// The keys a webhook's metadata may hold.
const METADATA_KEYS: [&str; 10] = [
    "certificate_id",
    "job_id",
    "policy",
    "metric",
    "max",
    "min",
    "min_confidence",
    "allow",
    "require",
    "incumbent",
];

/// A webhook's metadata: string values under [`METADATA_KEYS`], each key once (an unknown
/// key is a typo that would drop a requirement; a repeated one would decide silently).
#[derive(Debug)]
struct Metadata(BTreeMap<String, String>);

impl<'de> serde::Deserialize<'de> for Metadata {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Keys;
        impl<'de> serde::de::Visitor<'de> for Keys {
            type Value = Metadata;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an object of strings")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> Result<Metadata, A::Error> {
                use serde::de::Error;
                let mut out = BTreeMap::new();
                while let Some((k, v)) = m.next_entry::<String, String>()? {
                    if !METADATA_KEYS.contains(&k.as_str()) {
                        return Err(A::Error::custom(format!(
                            "metadata key `{k}` is not a gate field (known: {})",
                            METADATA_KEYS.join(", ")
                        )));
                    }
                    if out.insert(k.clone(), v).is_some() {
                        return Err(A::Error::custom(format!(
                            "metadata key `{k}` is given more than once; give it once"
                        )));
                    }
                }
                Ok(Metadata(out))
            }
        }
        d.deserialize_map(Keys)
    }
}

/// The most JSON values a Flagger webhook body may hold (a hook holds a dozen).
const MAX_HOOK_VALUES: usize = 1_024;

/// Flagger's webhook: `{"name", "namespace", "phase", "metadata": {"certificate_id" |
/// "job_id", and "policy" or "metric", "max" | "min", "min_confidence"?, "allow"?,
/// "require"?, "incumbent"?}}`; 200 lets the rollout proceed, 412 halts it.
pub(super) async fn flagger(
    _: super::query::NoQuery,
    State(st): State<AppState>,
    headers: axum::http::HeaderMap,
    body: axum::body::Body,
) -> Result<(StatusCode, Json<GateVerdict>), ApiError> {
    // Flagger sends JSON; anything else (a form, text) is someone else's request.
    let media = super::submit::media_type(&headers).unwrap_or_default();
    if media != "application/json" {
        return Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type `{}` is not accepted; the webhook body is application/json",
            if media.is_empty() { "(none)" } else { &media }
        )));
    }
    // Bounded by `limits::bodies` (SMALL_BODY_LIMIT, --idle-timeout); an error here is a
    // cut connection or one of those limits, whose 413/408 replaces this answer.
    let body = axum::body::to_bytes(body, usize::MAX)
        .await
        .map_err(|e| ApiError::BadRequest(format!("the webhook body could not be read: {e}")))?;
    let not_a_hook = |why: &dyn std::fmt::Display| {
        ApiError::BadRequest(format!(
            "the webhook body is not a Flagger webhook ({{\"name\", \"namespace\", \"phase\", \"metadata\": {{string: string}}}}): {why}"
        ))
    };
    // An object with each key once (a repeated key would let a reader and this server see
    // different gates); serde alone would also read a JSON array as the struct's fields.
    // Counted while it parses (a hook holds a dozen values; 64 KiB of nested objects cost
    // 7 MB as a tree).
    let value = crate::strict_json::from_slice_within(&body, MAX_HOOK_VALUES)
        .map_err(|e| not_a_hook(&e))?;
    if !value.is_object() {
        return Err(not_a_hook(&"the body must be a JSON object"));
    }
    let hook: FlaggerHook = serde_json::from_value(value).map_err(|e| not_a_hook(&e))?;
    // Flagger's names, clipped: the body is the client's (64 KiB of it).
    let shown = |s: &Option<String>| s.as_deref().map(|s| super::audit::printable(s, 256));
    let (canary, namespace, phase) = (
        shown(&hook.name),
        shown(&hook.namespace),
        shown(&hook.phase),
    );
    tracing::info!(
        canary = canary.as_deref(),
        namespace = namespace.as_deref(),
        phase = phase.as_deref(),
        "flagger webhook"
    );
    let field = |k: &str| hook.metadata.0.get(k).cloned();
    let request = GateRequest {
        policy: field("policy"),
        metric: field("metric"),
        max: field("max"),
        min: field("min"),
        min_confidence: field("min_confidence"),
        allow: field("allow").into_iter().collect(),
        require: field("require").into_iter().collect(),
        incumbent: field("incumbent").into_iter().collect(),
    };
    let spec = request
        .resolve(st.gate_policies())
        .map_err(|e| ApiError::BadRequest(format!("metadata: {e}")))?;
    let v = match (field("certificate_id"), field("job_id")) {
        (Some(c), None) => certificate_verdict(&st, &c, &spec).await,
        (None, Some(j)) => job_verdict(&st, &j, &spec).await,
        _ => Err(ApiError::BadRequest(
            "metadata needs exactly one of certificate_id and job_id".into(),
        )),
    };
    // An unknown certificate must halt the rollout, not error it out ambiguously.
    let v = match v {
        Err(ApiError::NotFound(detail)) => spec.for_env(None).blank(detail),
        other => other?,
    };
    Ok(verdict_response(v, true))
}
