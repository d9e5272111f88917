//! Certificates and their per-portion rows: written with the job's `succeeded` state,
//! read back whole, listed newest first (keyset pages, one indexed query per filter).

use super::engine::{Cols, Engine, on_pool};

use std::collections::{BTreeSet, HashMap};

use super::{
    CertificateRecord, CertificateSummary, Page, PolicySummary, PortionRow, Result, Store,
    StoreError, rfc3339,
};

impl CertificateRecord {
    /// [`StoreError::NonFinite`] for the first NaN or infinite number (SQLite would store a
    /// bound NaN as NULL, and the `NOT NULL` columns would turn it into a constraint error
    /// that repeats on every run).
    pub fn check_finite(&self) -> Result<()> {
        let mut values = vec![
            ("value_risk.bound".to_string(), Some(self.bound)),
            ("value_risk.bound_raw".to_string(), Some(self.bound_raw)),
        ];
        for p in &self.portions {
            let at = |f: &str| format!("portions[{} {}].{f}", p.chain, p.index);
            values.extend([
                (at("kl"), Some(p.kl)),
                (at("epsilon"), Some(p.epsilon)),
                (at("b_t"), Some(p.b_t)),
                (at("e_t"), p.e_t),
                (at("train_loss"), p.train_loss),
                (at("seconds"), p.seconds),
            ]);
        }
        match values
            .into_iter()
            .find_map(|(f, v)| v.filter(|v| !v.is_finite()).map(|v| (f, v)))
        {
            Some((field, value)) => Err(StoreError::NonFinite { field, value }),
            None => Ok(()),
        }
    }
}

/// Insert a certificate and its portion rows inside the caller's transaction `$tx` (of
/// either engine).
macro_rules! insert_certificate {
    ($tx:expr, $cert:expr) => {{
        let cert: &$crate::store::CertificateRecord = $cert;
        sqlx::query(
            "INSERT INTO certificates (id, job_id, created_at, policy_id, env_id, method, bound, bound_raw, body) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
        )
        .bind(&cert.id)
        .bind(&cert.job_id)
        .bind(cert.created_at)
        .bind(&cert.policy_id)
        .bind(&cert.env_id)
        .bind(&cert.method)
        .bind(cert.bound)
        .bind(cert.bound_raw)
        .bind(&cert.body)
        .execute(&mut *$tx)
        .await?;
        for p in &cert.portions {
            sqlx::query(
                "INSERT INTO portion_metrics (certificate_id, chain, idx, episode_from, episode_to, n_train, n_bound, \
                 kl, epsilon, e_t, b_t, train_loss, seconds) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13)",
            )
            .bind(&cert.id)
            .bind(&p.chain)
            .bind(p.index)
            .bind(p.episodes[0])
            .bind(p.episodes[1])
            .bind(p.n_train)
            .bind(p.n_bound)
            .bind(p.kl)
            .bind(p.epsilon)
            .bind(p.e_t)
            .bind(p.b_t)
            .bind(p.train_loss)
            .bind(p.seconds)
            .execute(&mut *$tx)
            .await?;
        }
    }};
}
pub(super) use insert_certificate;

fn summary(r: &impl Cols) -> Result<CertificateSummary> {
    Ok(CertificateSummary {
        id: r.col("id")?,
        job_id: r.col("job_id")?,
        created_at: rfc3339(r.col("created_at")?),
        policy_id: r.col("policy_id")?,
        env_id: r.col("env_id")?,
        method: r.col("method")?,
        bound: r.col("bound")?,
        bound_raw: r.col("bound_raw")?,
    })
}

macro_rules! cert_select {
    ($tail:literal) => {
        concat!(
            "SELECT id, job_id, created_at, policy_id, env_id, method, bound, bound_raw FROM certificates ",
            $tail
        )
    };
}

impl Store {
    /// A certificate's JSON, as issued; when its job's upload has since been deleted, one
    /// top-level field is appended: `"upload_deleted_at": "<RFC 3339>"` (the stored text is
    /// not re-serialized, so every number reads back bit for bit).
    pub async fn certificate(&self, id: &str) -> Result<String> {
        let row: Option<(String, Option<i64>)> = on_pool!(&self.pool, |p| {
            sqlx::query_as(
                "SELECT c.body, j.upload_deleted_at FROM certificates c JOIN jobs j ON j.id = c.job_id WHERE c.id = $1",
            )
            .bind(id)
            .fetch_optional(p)
            .await?
        });
        let (body, deleted) = row.ok_or_else(|| StoreError::NotFound {
            what: "certificate",
            id: id.to_string(),
        })?;
        // Served as it is stored: a damaged body (a corrupt or hand-edited database) is an
        // error, not a 200 of bytes that are no JSON.
        if let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(&body) {
            return Err(StoreError::Corrupt {
                what: format!("certificate {id}"),
                reason: e.to_string(),
            });
        }
        Ok(match deleted {
            Some(at) => with_upload_deleted(&body, &rfc3339(at)),
            None => body,
        })
    }

    /// Certificates, newest first, optionally of one policy and/or environment: one query
    /// per filter, each walking its `(…, created_at, id)` index.
    pub async fn certificates(
        &self,
        policy_id: Option<&str>,
        env_id: Option<&str>,
        page: Page,
    ) -> Result<Vec<CertificateSummary>> {
        let (t, id) = page
            .cursor
            .as_ref()
            .map_or((i64::MAX, String::new()), |c| (c.created_at, c.id.clone()));
        let offset = if page.cursor.is_some() {
            0
        } else {
            page.offset
        };
        let after = page.cursor.is_some();
        let key = (policy_id.is_some(), env_id.is_some(), after);
        on_pool!(&self.pool, |p| {
            let q = match key {
            (false, false, false) => cert_select!(
                "ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            (false, false, true) => cert_select!(
                "WHERE (created_at, id) < ($1, $2) ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            (true, false, false) => cert_select!(
                "WHERE policy_id = $5 ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            (true, false, true) => cert_select!(
                "WHERE policy_id = $5 AND (created_at, id) < ($1, $2) ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            (false, true, false) => cert_select!(
                "WHERE env_id = $6 ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            (false, true, true) => cert_select!(
                "WHERE env_id = $6 AND (created_at, id) < ($1, $2) ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
            ),
            // SQLite would pick the env index and sort; PostgreSQL has no index hints.
            (true, true, false) => p.pick(
                cert_select!(
                    "INDEXED BY certificates_policy_created_id WHERE policy_id = $5 AND env_id = $6 \
                     ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
                ),
                cert_select!(
                    "WHERE policy_id = $5 AND env_id = $6 ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
                ),
            ),
            (true, true, true) => p.pick(
                cert_select!(
                    "INDEXED BY certificates_policy_created_id WHERE policy_id = $5 AND env_id = $6 \
                     AND (created_at, id) < ($1, $2) ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
                ),
                cert_select!(
                    "WHERE policy_id = $5 AND env_id = $6 AND (created_at, id) < ($1, $2) \
                     ORDER BY created_at DESC, id DESC LIMIT $3 OFFSET $4"
                ),
            ),
        };
            let rows = sqlx::query(q)
                .bind(t)
                .bind(&id)
                .bind(page.limit)
                .bind(offset)
                .bind(policy_id)
                .bind(env_id)
                .fetch_all(p)
                .await?;
            rows.iter().map(summary).collect()
        })
    }

    /// Every `policy_id` of the stored certificates with its certificate count, its `env_id`s
    /// and its newest certificate, the policy with the newest certificate first. Three
    /// grouped queries over the `(policy_id, …)` indexes, so the cost does not grow with the
    /// certificates read into this process (walking the listing read every certificate's
    /// summary: 0.4–0.5 s at 100,000, which was also where it stopped counting).
    pub async fn policies(&self) -> Result<Vec<PolicySummary>> {
        on_pool!(&self.pool, |p| {
            let counts = sqlx::query(
                "SELECT policy_id, COUNT(*) AS n FROM certificates \
                 WHERE policy_id IS NOT NULL GROUP BY policy_id",
            )
            .fetch_all(p)
            .await?;
            // The newest certificate of each policy: those at its latest created_at (ties
            // within a millisecond are settled by id below).
            let newest = sqlx::query(cert_select!(
                "c JOIN (SELECT policy_id AS latest_of, MAX(created_at) AS latest_at FROM certificates \
                 WHERE policy_id IS NOT NULL GROUP BY policy_id) m \
                 ON c.policy_id = m.latest_of AND c.created_at = m.latest_at"
            ))
            .fetch_all(p)
            .await?;
            let envs = sqlx::query(
                "SELECT DISTINCT policy_id, env_id FROM certificates \
                 WHERE policy_id IS NOT NULL AND env_id IS NOT NULL",
            )
            .fetch_all(p)
            .await?;
            let mut by: HashMap<String, (i64, BTreeSet<String>)> = HashMap::new();
            for r in &counts {
                by.insert(r.col("policy_id")?, (r.col("n")?, BTreeSet::new()));
            }
            for r in &envs {
                if let Some(e) = by.get_mut(&r.col::<String>("policy_id")?) {
                    e.1.insert(r.col("env_id")?);
                }
            }
            let mut latest: HashMap<String, (i64, CertificateSummary)> = HashMap::new();
            for r in &newest {
                let (at, c): (i64, CertificateSummary) = (r.col("created_at")?, summary(r)?);
                let Some(policy) = c.policy_id.clone() else {
                    continue;
                };
                match latest.get(&policy) {
                    Some((t, kept)) if (*t, kept.id.as_str()) >= (at, c.id.as_str()) => {}
                    _ => {
                        latest.insert(policy, (at, c));
                    }
                }
            }
            let mut out: Vec<(i64, PolicySummary)> = latest
                .into_iter()
                .filter_map(|(policy_id, (at, latest))| {
                    let (certificates, envs) = by.remove(&policy_id)?;
                    Some((
                        at,
                        PolicySummary {
                            policy_id,
                            certificates,
                            env_ids: envs.into_iter().collect(),
                            latest,
                        },
                    ))
                })
                .collect();
            out.sort_by(|a, b| (b.0, &b.1.latest.id).cmp(&(a.0, &a.1.latest.id)));
            Ok(out.into_iter().map(|(_, p)| p).collect())
        })
    }

    /// How many certificates a job has (0 or 1 by the schema's `UNIQUE (job_id)`).
    pub async fn certificates_of_job(&self, job_id: &str) -> Result<i64> {
        Ok(on_pool!(&self.pool, |p| {
            sqlx::query_scalar("SELECT COUNT(*) FROM certificates WHERE job_id = $1")
                .bind(job_id)
                .fetch_one(p)
                .await?
        }))
    }

    /// A certificate's per-portion rows (chain, then index order); `NotFound` for an unknown
    /// certificate.
    pub async fn portions(&self, certificate_id: &str) -> Result<Vec<PortionRow>> {
        on_pool!(&self.pool, |p| {
            let exists = sqlx::query("SELECT 1 FROM certificates WHERE id = $1")
                .bind(certificate_id)
                .fetch_optional(p)
                .await?;
            if exists.is_none() {
                return Err(StoreError::NotFound {
                    what: "certificate",
                    id: certificate_id.to_string(),
                });
            }
            let rows = sqlx::query(
                "SELECT chain, idx, episode_from, episode_to, n_train, n_bound, kl, epsilon, e_t, b_t, train_loss, seconds \
                 FROM portion_metrics WHERE certificate_id = $1 ORDER BY chain, idx",
            )
            .bind(certificate_id)
            .fetch_all(p)
            .await?;
            rows.iter().map(portion).collect()
        })
    }
}

/// A `portion_metrics` row.
fn portion(r: &impl Cols) -> Result<PortionRow> {
    Ok(PortionRow {
        chain: r.col("chain")?,
        index: r.col("idx")?,
        episodes: [r.col("episode_from")?, r.col("episode_to")?],
        n_train: r.col("n_train")?,
        n_bound: r.col("n_bound")?,
        kl: r.col("kl")?,
        epsilon: r.col("epsilon")?,
        e_t: r.col("e_t")?,
        b_t: r.col("b_t")?,
        train_loss: r.col("train_loss")?,
        seconds: r.col("seconds")?,
    })
}

/// `body` (a JSON object) with `"upload_deleted_at": at` appended as its last member.
fn with_upload_deleted(body: &str, at: &str) -> String {
    let trimmed = body.trim_end();
    match trimmed.strip_suffix('}') {
        Some(head) => {
            let sep = if head.trim_end().ends_with('{') {
                ""
            } else {
                ","
            };
            format!("{head}{sep}\"upload_deleted_at\":\"{at}\"}}")
        }
        None => body.to_string(),
    }
}

#[cfg(test)]
mod tests {
    /// The appended field keeps the object valid JSON and the other members as they were.
    #[test]
    fn upload_deleted_is_appended() {
        let at = "2026-01-01T00:00:00.000Z";
        let v: serde_json::Value =
            serde_json::from_str(&super::with_upload_deleted(r#"{"a":0.1,"b":[1]}"#, at)).unwrap();
        assert_eq!(
            v,
            serde_json::json!({"a": 0.1, "b": [1], "upload_deleted_at": at})
        );
        let e: serde_json::Value =
            serde_json::from_str(&super::with_upload_deleted("{}", at)).unwrap();
        assert_eq!(e["upload_deleted_at"], at);
    }
}
