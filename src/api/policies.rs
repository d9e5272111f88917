//! `GET /policies`: every `policy_id` the stored certificates were made for, with how many
//! certificates it has, the environments they name and its latest certificate (id, time,
//! headline bound) — the index of the dashboard's policy histories. The store groups the
//! certificates by policy ([`crate::store::Store::policies`]), so the counts are exact
//! however many there are; the answer lists at most [`MAX_POLICIES`] policies and says
//! `truncated` when there were more.

use axum::Json;
use axum::extract::State;
use serde_json::{Value, json};

use super::query::Params;
use super::{ApiError, AppState};
use crate::store::PolicySummary;

/// The most policies one answer lists (those with the newest certificates).
pub const MAX_POLICIES: usize = 10_000;

/// `GET /policies`: `{"items": [{policy_id, certificates, env_ids, latest: {id, created_at,
/// method, bound, bound_raw}}], "truncated"}`, the policy with the newest certificate first.
/// Certificates without a `policy_id` are not listed.
pub(super) async fn list_policies(
    State(st): State<AppState>,
    p: Params,
) -> Result<Json<Value>, ApiError> {
    p.finish()?;
    let policies = st.inner.store.policies().await?;
    let truncated = policies.len() > MAX_POLICIES;
    let items: Vec<Value> = policies
        .iter()
        .take(MAX_POLICIES)
        .map(policy_json)
        .collect();
    Ok(Json(json!({"items": items, "truncated": truncated})))
}

fn policy_json(p: &PolicySummary) -> Value {
    let l = &p.latest;
    json!({
        "policy_id": p.policy_id,
        "certificates": p.certificates,
        "env_ids": p.env_ids,
        "latest": {
            "id": l.id,
            "created_at": l.created_at,
            "method": l.method,
            "bound": l.bound,
            "bound_raw": l.bound_raw,
        },
    })
}
