//! The comparison a submission naming an incumbent (`POST /jobs?incumbent=CERTIFICATE_ID`)
//! will get, checked before its `202`: the incumbent resolved (404, 409), the candidate not
//! its own upload, what the incumbent's certificate recorded (dimensions, task, horizon:
//! cheap, before any read), then the comparison itself on the incumbent's stored rollouts,
//! those of the incumbents in use kept so that many candidates against one read it once.

use std::sync::{Arc, Mutex};

use super::{ApiError, AppState};
use crate::certify::{self, config::ConfigSources};
use crate::ingest::{self, IngestLimits};
use crate::jobs::incumbent::{self, IncumbentError, IncumbentUpload};
use crate::rollout::RolloutSet;

/// The incumbent a submission names: 404 for an unknown certificate, 409 when its
/// validation upload is no longer stored.
pub(super) async fn incumbent_of(st: &AppState, id: &str) -> Result<IncumbentUpload, ApiError> {
    match incumbent::resolve(&st.inner.store, id).await {
        Ok(inc) => Ok(inc),
        // A job's id given for its certificate's says so (the two look alike).
        Err(e @ IncumbentError::UnknownCertificate(_)) => {
            Err(ApiError::NotFound(match super::job_instead(st, id).await {
                Some(hint) => format!("{e}: {hint}"),
                None => e.to_string(),
            }))
        }
        Err(e @ IncumbentError::UploadGone { .. }) => Err(ApiError::Conflict(e.to_string())),
        Err(IncumbentError::Store(e)) => Err(e.into()),
    }
}

/// 422 when the candidate's upload is the incumbent's own: the comparison would set a
/// policy against itself as if it were another.
pub(super) fn check_not_own_upload(
    inc: &IncumbentUpload,
    candidate_sha256: &str,
) -> Result<(), ApiError> {
    if inc.sha256 == candidate_sha256 {
        return Err(ApiError::Unprocessable(format!(
            "the candidate's rollouts are the incumbent certificate's own upload (sha256 {}): \
             compare the candidate's own rollouts with {}",
            inc.sha256, inc.certificate_id
        )));
    }
    Ok(())
}

/// The most steps of incumbent rollouts kept between submissions, all incumbents together
/// (about 8 bytes a step: 32 MiB); a larger incumbent is read for each submission.
const MAX_KEPT_STEPS: usize = 4 << 20;

/// The incumbent rollouts (read without their step columns) of the last comparisons
/// checked, most recent first, by upload SHA-256, at most [`MAX_KEPT_STEPS`] together: one
/// read for any number of candidates against the incumbents in use (which a burst of small
/// submissions naming large incumbents would otherwise each pay for, holding a validation
/// slot).
#[derive(Debug, Clone, Default)]
pub(crate) struct LastIncumbent(Arc<Mutex<Vec<Kept>>>);

/// An incumbent upload's SHA-256, the size and modification time its file had when read,
/// and its rollouts.
type Kept = (String, Stamp, Arc<RolloutSet>);

/// A file's size and modification time: a kept read is used only while both are unchanged.
type Stamp = Option<(u64, Option<std::time::SystemTime>)>;

fn stamp(path: &std::path::Path) -> Stamp {
    std::fs::metadata(path)
        .ok()
        .map(|m| (m.len(), m.modified().ok()))
}

impl LastIncumbent {
    /// The rollouts of `inc`, kept from an earlier read of this upload while its file's size
    /// and time are unchanged, or read now (and refused if its bytes changed).
    fn rollouts(&self, inc: &IncumbentUpload) -> Result<Arc<RolloutSet>, ApiError> {
        let now = stamp(&inc.path);
        if let Ok(mut kept) = self.0.lock()
            && let Some(at) = kept.iter().position(|(sha, _, _)| *sha == inc.sha256)
        {
            let hit = kept.remove(at);
            if now.is_some() && hit.1 == now {
                let set = hit.2.clone();
                kept.insert(0, hit);
                return Ok(set);
            }
        }
        // Read as the job will read it (under no limit of today's settings: it was accepted
        // under its own), and refused as the job would refuse it when its bytes changed.
        let gone = |reason: String| {
            ApiError::Conflict(
                IncumbentError::UploadGone {
                    certificate_id: inc.certificate_id.clone(),
                    reason,
                }
                .to_string(),
            )
        };
        let read = |p: &std::path::Path| ingest::check_path(p, &IngestLimits::default());
        let set = ingest::stored(&inc.path, &inc.sha256, read).map_err(|e| match e {
            ingest::IngestError::Changed { now } => gone(format!(
                "its validation upload {} has changed on disk since it was certified (its bytes \
                 now hash to {now}); sending the same bytes again, in any job, replaces it",
                inc.sha256
            )),
            e => gone(format!(
                "its validation upload {} cannot be read: {e}",
                inc.sha256
            )),
        })?;
        let set = Arc::new(set);
        if set.steps() <= MAX_KEPT_STEPS
            && let Ok(mut kept) = self.0.lock()
        {
            kept.insert(0, (inc.sha256.clone(), now, set.clone()));
            // The least recently used go first, until the rest fit.
            while kept.iter().map(|(_, _, s)| s.steps()).sum::<usize>() > MAX_KEPT_STEPS {
                kept.pop();
            }
        }
        Ok(set)
    }
}

/// 422 unless the comparison the job will add can be made: first what the incumbent's
/// certificate recorded (its rollouts' dimensions, declared `env_id` and
/// `max_episode_steps`), then the comparison itself on its rollouts (an episode over the
/// time limit, a declared range outside the candidate's, a repeated episode, a return
/// outside the applied range), so that none of these fails the job after its `202`. An
/// incumbent upload that cannot be read any more is a 409, as at resolution.
pub(super) fn check_comparison(
    candidate: &RolloutSet,
    inc: &IncumbentUpload,
    config: &certify::config::Config,
    sources: &ConfigSources,
    last: &LastIncumbent,
) -> Result<(), ApiError> {
    let refused = |e: certify::CertifyError| {
        ApiError::Unprocessable(format!("incumbent certificate {}: {e}", inc.certificate_id))
    };
    if let Some((obs, act)) = inc.dims {
        let recorded = (obs as usize, act as usize);
        certify::comparison::check_same_dimensions(
            (candidate.obs_dim, candidate.act_dim),
            recorded,
        )
        .map_err(refused)?;
    }
    certify::comparison::check_same_task(&candidate.metadata, &inc.metadata).map_err(refused)?;
    let rollouts = last.rollouts(inc)?;
    certify::comparison::certify_comparison_under(candidate, &rollouts, config, sources)
        .map(drop)
        .map_err(refused)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An incumbent's rollouts are read once for any number of comparison checks, also
    /// when two incumbents take turns: a later check finds them kept while the file's size
    /// and time are unchanged (here its bytes are swapped under them, to show that it is
    /// not read again); a file changed since (another size, or gone) is read again, and its
    /// changed bytes refused (it was served from the kept read, re-probe).
    #[test]
    fn the_last_incumbents_are_read_once() {
        let dir =
            std::env::temp_dir().join(format!("riskcert-last-incumbent-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let episode = |r: f64| {
            format!(
                "{{\"observations\": [[0.0], [1.0]], \"actions\": [[0.0], [1.0]], \"rewards\": [{r}, 1.0], \"terminated\": false, \"truncated\": true}}\n"
            )
        };
        let upload = |name: &str, text: String| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            IncumbentUpload {
                certificate_id: format!("cert-{name}"),
                job_id: "job".into(),
                sha256: ingest::file_sha256(&path).unwrap(),
                path,
                dims: Some((1, 1)),
                metadata: Default::default(),
            }
        };
        // Other bytes of the same length under the same time: a read would see them.
        let swap = |inc: &IncumbentUpload, text: String| {
            let time = std::fs::metadata(&inc.path).unwrap().modified().unwrap();
            std::fs::write(&inc.path, text).unwrap();
            let f = std::fs::File::options()
                .write(true)
                .open(&inc.path)
                .unwrap();
            f.set_modified(time).unwrap();
        };
        let a = upload("a", episode(1.0) + &episode(2.0));
        let last = LastIncumbent::default();
        assert_eq!(last.rollouts(&a).unwrap().episodes(), 2);
        swap(&a, episode(7.0) + &episode(8.0));
        assert_eq!(last.rollouts(&a).unwrap().episodes(), 2, "read again");
        let b = upload("b", episode(3.0));
        assert_eq!(last.rollouts(&b).unwrap().episodes(), 1);
        swap(&b, episode(9.0));
        for _ in 0..3 {
            assert_eq!(last.rollouts(&a).unwrap().episodes(), 2);
            assert_eq!(last.rollouts(&b).unwrap().episodes(), 1);
        }
        std::fs::write(&a.path, episode(1.0) + &episode(2.0) + &episode(3.0)).unwrap();
        assert!(
            matches!(last.rollouts(&a), Err(ApiError::Conflict(e)) if e.contains("changed on disk"))
        );
        std::fs::remove_file(&b.path).unwrap();
        assert!(matches!(last.rollouts(&b), Err(ApiError::Conflict(_))));
        // One never read and missing is a 409; so is one whose bytes no longer hash to its
        // name.
        let c = upload("c", episode(4.0));
        std::fs::remove_file(&c.path).unwrap();
        assert!(matches!(last.rollouts(&c), Err(ApiError::Conflict(_))));
        let d = upload("d", episode(5.0));
        std::fs::write(&d.path, episode(6.0)).unwrap();
        assert!(
            matches!(last.rollouts(&d), Err(ApiError::Conflict(e)) if e.contains("changed on disk"))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
