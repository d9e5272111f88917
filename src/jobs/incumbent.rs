//! The incumbent of a comparison job (`POST /jobs?incumbent=CERTIFICATE_ID`): a stored
//! certificate whose job's validation upload is still kept. Resolved at submission (so a
//! request naming an unknown certificate or a deleted upload is refused before the 202) and
//! again when the job runs (retention may have deleted the upload in between).

use std::path::PathBuf;

use serde_json::Value;

use crate::store::{Store, StoreError, rfc3339};

/// Where an incumbent certificate's validation rollouts are.
#[derive(Debug, Clone, PartialEq)]
pub struct IncumbentUpload {
    /// The incumbent's certificate id.
    pub certificate_id: String,
    /// The job that produced it.
    pub job_id: String,
    /// SHA-256 of its validation upload (the file name under `uploads/`).
    pub sha256: String,
    /// The stored file.
    pub path: PathBuf,
    /// `input.obs_dim` and `input.act_dim` of the certificate, when recorded.
    pub dims: Option<(u64, u64)>,
    /// `input.metadata` of the certificate (what its rollouts declared), empty when absent.
    pub metadata: serde_json::Map<String, Value>,
}

/// Why an incumbent cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum IncumbentError {
    /// No certificate has this id.
    #[error("incumbent certificate {0} does not exist")]
    UnknownCertificate(String),
    /// The certificate exists but the rollouts it was computed on are no longer stored.
    #[error(
        "the incumbent certificate {certificate_id} can no longer be compared with: {reason}; certify the incumbent's rollouts again and name the new certificate"
    )]
    UploadGone {
        /// The incumbent's certificate id.
        certificate_id: String,
        /// What happened to the upload.
        reason: String,
    },
    /// The store could not be read.
    #[error("cannot look up the incumbent certificate: {0}")]
    Store(#[from] StoreError),
}

/// Find the validation upload of certificate `certificate_id`, refusing a certificate whose
/// job gave its upload up (`upload_deleted_at`: retention or `DELETE /jobs/{id}`) or whose
/// file is missing.
pub async fn resolve(
    store: &Store,
    certificate_id: &str,
) -> Result<IncumbentUpload, IncumbentError> {
    let body = match store.certificate(certificate_id).await {
        Ok(b) => b,
        Err(StoreError::NotFound { .. }) => {
            return Err(IncumbentError::UnknownCertificate(
                certificate_id.to_string(),
            ));
        }
        Err(e) => return Err(e.into()),
    };
    let corrupt = |reason: String| StoreError::Corrupt {
        what: format!("certificate {certificate_id}"),
        reason,
    };
    let cert: Value = serde_json::from_str(&body).map_err(|e| corrupt(e.to_string()))?;
    let job_id = cert["job_id"]
        .as_str()
        .ok_or_else(|| corrupt("no job_id".into()))?
        .to_string();
    let job = store.job(&job_id).await?;
    let gone = |reason: String| IncumbentError::UploadGone {
        certificate_id: certificate_id.to_string(),
        reason,
    };
    if let Some(at) = job.upload_deleted_at {
        return Err(gone(format!(
            "the validation upload of its job {job_id} was deleted at {} (upload retention or DELETE /jobs/{job_id})",
            rfc3339(at)
        )));
    }
    let dim = |k: &str| cert["input"][k].as_u64();
    let path = store.upload_path(&job.validation.sha256);
    if !path.is_file() {
        return Err(gone(format!(
            "the validation upload {} of its job {job_id} is missing from the data directory",
            job.validation.sha256
        )));
    }
    Ok(IncumbentUpload {
        certificate_id: certificate_id.to_string(),
        job_id,
        sha256: job.validation.sha256,
        path,
        dims: dim("obs_dim").zip(dim("act_dim")),
        metadata: cert["input"]["metadata"]
            .as_object()
            .cloned()
            .unwrap_or_default(),
    })
}
