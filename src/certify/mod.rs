//! Portions, targets, losses, the stage loop and the `Certificate` value.
//!
//! [`certify`] turns validated rollouts and configuration sources into a [`Certificate`]:
//! it resolves every setting ([`config`]), makes the policy-level statements ([`policy`]) and
//! records what each number assumes.

mod arriving;
pub mod comparison;
pub mod config;
pub mod cost;
mod distinct;
pub mod gate;
pub mod order;
pub mod policy;
pub mod problem;
pub mod show;
pub mod value;

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::Serialize;
use serde_json::{Map, Value};
use thiserror::Error;

use crate::bounds::BoundError;
pub use crate::fit::Control;
/// The pool a run's threads come from (see `fit::with_threads`).
pub use crate::fit::{available_threads, with_threads};
use crate::rollout::{Compression, Format, LARGEST_OBSERVATION, OBSERVATION_TOO_LARGE, RolloutSet};
use arriving::TestProblem;
use config::{Config, ConfigError, ConfigSources, EpisodeOrder, RepeatedEpisodes, SampleUnit};
use policy::PolicyCertificate;
use problem::Problem;
pub use value::Progress;
use value::{Baselines, ValueRisk};

/// Schema identifier of the certificate JSON.
pub const SCHEMA: &str = "riskcert.certificate/v1";

/// What can go wrong while certifying; every variant tells the user what to change.
#[derive(Debug, Error)]
pub enum CertifyError {
    /// A configuration key or value is wrong.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A setting does not fit the data (too few episodes for the portions, …).
    #[error("setting `{key}`: {reason}")]
    Setting {
        /// The setting's dot path.
        key: String,
        /// What does not fit, with the numbers involved.
        reason: String,
    },
    /// The data cannot be certified as given (e.g. test and validation dimensions differ).
    #[error("{0}")]
    Data(String),
    /// A fit produced a non-finite objective, loss or gradient (`fit::FitError::NonFinite`),
    /// with what it saw, and the likely cause when the inputs are large
    /// (`with_input_diagnosis`).
    #[error("fit: training diverged: {0}")]
    Diverged(String),
    /// A bound's arguments were out of range (an internal inconsistency or degenerate data).
    #[error("bound arithmetic: {0}")]
    Bound(#[from] BoundError),
    /// The job's estimated cost is over the budget it is checked against.
    #[error("{0}")]
    OverBudget(cost::OverBudget),
    /// The run was cancelled through the progress callback.
    #[error("cancelled")]
    Cancelled,
    /// The machine lacks a resource the run needs for now (the process is out of file
    /// descriptors): nothing to do with the job, which can run once the resource is back.
    #[error("{0}")]
    Unavailable(String),
}

/// The test rollouts' identity in `input.test`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TestInput {
    /// SHA-256 of the test upload's bytes.
    pub sha256: String,
    /// Episodes.
    pub episodes: usize,
    /// Steps.
    pub steps: usize,
}

/// The certificate's `input` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InputInfo {
    /// SHA-256 of the uploaded bytes.
    pub sha256: String,
    /// SHA-256 of the decoded columns (`ingest::content_sha256`): equal for the same
    /// episodes in any container (JSON, JSONL, MCAP; any compression).
    pub content_sha256: String,
    /// Container format.
    pub format: Format,
    /// Compression.
    pub compression: Compression,
    /// Bytes uploaded.
    pub bytes: u64,
    /// Episodes.
    pub episodes: usize,
    /// Steps.
    pub steps: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// The upload's run metadata.
    pub metadata: Map<String, Value>,
    /// The test rollouts, when given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub test: Option<TestInput>,
    /// What the reader found in the upload but did not use, and why (e.g. MCAP episode
    /// summaries in another shape).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// Wall-clock time of each phase.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timing {
    /// Whole run, parsing included.
    pub total_seconds: f64,
    /// Reading and validating the uploads.
    pub parse_seconds: f64,
    /// Training posteriors (wall-clock; while chains are fitted concurrently, their wall
    /// time is shared between this and `bound_seconds` in proportion to the chains' summed
    /// time in each phase).
    pub fit_seconds: f64,
    /// Bound passes and arithmetic (wall-clock, as `fit_seconds`).
    pub bound_seconds: f64,
}

/// A risk certificate (schema `riskcert.certificate/v1`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Certificate {
    /// Always [`SCHEMA`].
    pub schema: &'static str,
    /// Set when stored by the service.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    /// Set when produced by a service job.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub job_id: Option<String>,
    /// Version of riskcert that computed it.
    pub riskcert_version: &'static str,
    /// RFC 3339 time of creation.
    pub created_at: String,
    /// What was certified.
    pub input: InputInfo,
    /// Every resolved setting.
    pub config: Config,
    /// The i.i.d. assumptions the statements rest on.
    pub assumes: Vec<&'static str>,
    /// The value-network risk certificate.
    pub value_risk: ValueRisk,
    /// What learning is compared against.
    pub baselines: Baselines,
    /// Policy-level statements.
    pub policy: PolicyCertificate,
    /// The certificate of the incumbent this candidate was compared with (set by the
    /// service from `incumbent=`, by the CLI from `--incumbent-id`; null otherwise), so a
    /// chain of promotions can be followed.
    pub incumbent_id: Option<String>,
    /// Candidate-vs-incumbent statements, when an incumbent was given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub comparison: Option<comparison::ComparisonCertificate>,
    /// Time spent.
    pub timing: Timing,
    /// Plain-language remarks a reader needs (what is absent and why, what each number assumes).
    pub notes: Vec<String>,
}

/// Validated inputs of one certification run.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// Rollouts that the bounds are computed on.
    pub validation: &'a RolloutSet,
    /// Optional held-out rollouts, only ever used to report test risks.
    pub test: Option<&'a RolloutSet>,
    /// Seconds spent reading and validating them (recorded in `timing`).
    pub parse_seconds: f64,
}

/// Certify `inputs` under the settings resolved from `sources` and the upload's metadata.
pub fn certify(inputs: Inputs<'_>, sources: &ConfigSources) -> Result<Certificate, CertifyError> {
    certify_with_progress(inputs, sources, &mut |_| Control::Continue)
}

/// [`certify`] with a progress callback, called between minibatches; returning
/// [`Control::Cancel`] stops the run with [`CertifyError::Cancelled`].
pub fn certify_with_progress(
    inputs: Inputs<'_>,
    sources: &ConfigSources,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<Certificate, CertifyError> {
    let started = Instant::now();
    let v = inputs.validation;
    let (checked, test_repeats) = checked_submission(v, inputs.test, sources)?;
    let arrived = inputs
        .test
        .map(|t| arriving::Arrived::of(t, &checked.config, test_repeats))
        .transpose()?;
    let test = arrived
        .as_ref()
        .map_or(TestProblem::Absent, TestProblem::Ready);
    let Checked {
        config,
        policy,
        repeats,
        order,
        key_chosen,
        ..
    } = checked;
    let read = Read {
        repeats,
        order,
        key_chosen,
    };
    let run = Run::prepare(v, &config, read, inputs.parse_seconds, started)?;
    run.certify(config, policy, test, progress)
}

/// [`certify_with_progress`] of a validation set the run owns, without test rollouts. The
/// set's step columns (its observations and actions: most of its memory) are dropped as
/// soon as the network's inputs are built from them, so the fits do not run beside them
/// (issue 15). The certificate is the one [`certify_with_progress`] makes, except `timing`.
pub fn certify_validation(
    validation: RolloutSet,
    parse_seconds: f64,
    sources: &ConfigSources,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<Certificate, CertifyError> {
    certify_owned(validation, parse_seconds, None, sources, progress)
}

/// [`certify_validation`] with the test rollouts read beside the fits (issue 15): the test
/// set only ever gives test risks, so the chains start on the validation set while
/// `read_test` reads it on a thread of its own. There it is checked against the validation
/// set as [`check_submission`] checks it (dimensions, distinct episodes and seeds, the time
/// limit); the first evaluation that needs it waits for it. A test set that cannot be read
/// or is refused fails the run with its own error, and no certificate is made without it.
/// The certificate is the one [`certify_with_progress`] makes from the same sets, except
/// `timing` (`parse_seconds` is the validation set's only: `validation_parse_seconds`).
pub fn certify_reading_test(
    validation: RolloutSet,
    validation_parse_seconds: f64,
    read_test: impl FnOnce() -> Result<RolloutSet, CertifyError> + Send,
    sources: &ConfigSources,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<Certificate, CertifyError> {
    let read_test: ReadTest<'_> = Box::new(read_test);
    certify_owned(
        validation,
        validation_parse_seconds,
        Some(read_test),
        sources,
        progress,
    )
}

/// Reads a run's test rollouts (on the thread [`arriving::read_beside`] runs on).
type ReadTest<'a> = Box<dyn FnOnce() -> Result<RolloutSet, CertifyError> + Send + 'a>;

/// [`certify_validation`] and [`certify_reading_test`]: the validation set is checked, the
/// run's inputs are built from it, and it is dropped before the fits; when a test set is
/// read beside them, its checks get the validation set's copy without step columns
/// ([`RolloutSet::without_step_columns`]).
fn certify_owned(
    validation: RolloutSet,
    parse_seconds: f64,
    read_test: Option<ReadTest<'_>>,
    sources: &ConfigSources,
    progress: &mut (dyn FnMut(&Progress) -> Control + Send),
) -> Result<Certificate, CertifyError> {
    let started = Instant::now();
    let Checked {
        config,
        policy,
        seen,
        repeats,
        digests,
        order,
        key_chosen,
    } = checked_validation(&validation, sources)?;
    // The test set's checks need the validation set's episodes, not its step columns.
    let reader = read_test.map(|read| (read, validation.without_step_columns_digested(&digests)));
    drop(digests);
    let cell = OnceLock::new();
    let stopped_by_test = AtomicBool::new(false);
    // A refused test set stops the fits at their next report instead of after them.
    let progress = &mut |p: &Progress| match cell.get() {
        Some(Err(_)) => {
            stopped_by_test.store(true, Ordering::Relaxed);
            Control::Cancel
        }
        _ => progress(p),
    };
    let outcome = std::thread::scope(|s| {
        let test = match reader {
            Some((read, header)) => {
                let (cell, config) = (&cell, &config);
                s.spawn(move || arriving::read_beside(cell, read, (&header, seen), config));
                TestProblem::Arriving(cell)
            }
            None => TestProblem::Absent,
        };
        let read = Read {
            repeats,
            order,
            key_chosen,
        };
        let run = Run::prepare(&validation, &config, read, parse_seconds, started)?;
        drop(validation);
        run.certify(config.clone(), policy, test, progress)
    });
    arriving::settle(outcome, cell, stopped_by_test.into_inner())
}

/// How a checked run reads its validation episodes (from [`Checked`]).
struct Read {
    /// Validation episodes kept that repeat an earlier one (`repeated_episodes=independent`).
    repeats: usize,
    /// The file's index of each of the problem's episodes ([`order::drawn_order`]).
    order: Vec<usize>,
    /// Whether the order's key was given in the settings (the certificate then assumes
    /// `chosen_order_key`).
    key_chosen: bool,
}

/// One checked run: the network's inputs and the identity of the validation set, how its
/// episodes are read, and when the run started.
struct Run {
    problem: Problem,
    /// `input.test` is filled in when the certificate is made.
    input: InputInfo,
    read: Read,
    parse_seconds: f64,
    started: Instant,
}

impl Run {
    /// The problem of the checked validation set `v` under `config`, its episodes read in
    /// `read.order` ([`Checked::order`]), and its identity (the content digest is taken
    /// beside the problem's build, on the current rayon pool).
    fn prepare(
        v: &RolloutSet,
        config: &Config,
        read: Read,
        parse_seconds: f64,
        started: Instant,
    ) -> Result<Run, CertifyError> {
        let (problem, content_sha256) = rayon::join(
            || {
                Problem::build(
                    v,
                    config.discount,
                    config.stride,
                    time_limit(config),
                    &read.order,
                )
            },
            || crate::ingest::content_sha256(v),
        );
        let input = InputInfo {
            sha256: v.source.sha256.clone(),
            content_sha256,
            format: v.source.format,
            compression: v.source.compression,
            bytes: v.source.bytes,
            episodes: v.episodes(),
            steps: v.steps(),
            obs_dim: v.obs_dim,
            act_dim: v.act_dim,
            metadata: v.metadata.clone(),
            test: None,
            notes: v.notes.clone(),
        };
        Ok(Run {
            problem: problem?,
            input,
            read,
            parse_seconds,
            started,
        })
    }

    /// The value-risk fits and the certificate, from settings and policy statements that
    /// [`checked_submission`] resolved.
    fn certify(
        self,
        config: Config,
        policy: PolicyCertificate,
        test: TestProblem<'_>,
        progress: &mut (dyn FnMut(&Progress) -> Control + Send),
    ) -> Result<Certificate, CertifyError> {
        // What the headline rests on (design.md): i.i.d. episodes, or i.i.d. transitions at
        // the transition unit (a stronger premise that replaces it).
        let [episodes, transitions, repeats, given_order, chosen_key] =
            gate::requirements::ASSUMPTIONS;
        let mut assumes = match config.sample_unit {
            SampleUnit::Episode => vec![episodes],
            SampleUnit::Transition => vec![transitions],
        };
        if config.repeated_episodes == RepeatedEpisodes::Independent {
            assumes.push(repeats);
        }
        if config.episode_order == EpisodeOrder::Given {
            assumes.push(given_order);
        }
        if self.read.key_chosen {
            assumes.push(chosen_key);
        }
        let portions = cut_used_portions(self.problem.episodes(), &config)?;
        let outcome = value::value_risk(&config, &self.problem, test, &portions, progress)
            .map_err(|e| with_input_diagnosis(e, &self.problem, &self.read.order))?;
        let mut notes = outcome.notes;
        match config.sample_unit {
            SampleUnit::Transition => notes.push(
                "sample_unit=transition treats every kept step as an i.i.d. draw (as the paper does); steps of one episode are dependent, so value_risk.bound rests on that assumption — value_risk.by_unit.episode is the bound under i.i.d. episodes only".into(),
            ),
            // The one number of an episode-unit certificate that assumes more than it does.
            SampleUnit::Episode => notes.push(
                "by_unit.transition assumes i.i.d. steps (iid_transitions), unlike the rest of this certificate: a comparison with the paper's unit, not a guarantee".into(),
            ),
        }
        if config.repeated_episodes == RepeatedEpisodes::Independent {
            let kept = match (self.read.repeats, test.repeats()?) {
                (0, 0) => "no episode repeats another".to_string(),
                (v, t) => format!(
                    "{v} validation and {t} test episode(s) repeat an earlier one step for step and were kept as independent draws that coincided"
                ),
            };
            notes.push(format!(
                "repeated_episodes=independent: {kept}; were repeats copies, every bound would be too tight, so the certificate assumes independent_repeats, which a gate must allow"
            ));
        }
        notes.extend(discount_note(&config, &self.input.metadata));
        let input = InputInfo {
            test: test.input()?,
            ..self.input
        };
        let elapsed = self.started.elapsed().as_secs_f64();
        Ok(Certificate {
            schema: SCHEMA,
            id: None,
            job_id: None,
            riskcert_version: env!("CARGO_PKG_VERSION"),
            created_at: humantime::format_rfc3339_millis(std::time::SystemTime::now()).to_string(),
            input,
            config,
            assumes,
            value_risk: outcome.value_risk,
            baselines: outcome.baselines,
            policy,
            incumbent_id: None,
            comparison: None,
            timing: Timing {
                total_seconds: self.parse_seconds + elapsed,
                parse_seconds: self.parse_seconds,
                fit_seconds: outcome.fit_seconds,
                bound_seconds: outcome.bound_seconds,
            },
            notes,
        })
    }
}

/// A note when `discount` differs from the one the upload declares (the critic's γ): the
/// value risk is then of another return-to-go than the critic's target, and a smaller γ
/// shrinks the targets and the bound with them (0.9 for 0.99 passed a gate at 0.12 that the
/// critic's γ failed at 0.141, gate probe); a gate can `require=discount:…`.
fn discount_note(
    config: &Config,
    metadata: &serde_json::Map<String, serde_json::Value>,
) -> Option<String> {
    let declared = metadata.get("discount")?.as_f64()?;
    (declared != config.discount).then(|| {
        format!(
            "discount {} differs from the upload's declared discount {declared} (the critic's γ): value_risk bounds the error against the γ = {} return-to-go, not the critic's target; a gate can require=discount:{declared}",
            config.discount, config.discount
        )
    })
}

/// The time limit the network's time feature reads, when it is on.
fn time_limit(config: &Config) -> Option<usize> {
    if config.time_feature {
        config.time_limit
    } else {
        None
    }
}

/// The portions the headline needs: only the recursive chain (`recursive`, `best`, `select`
/// with a positive `selection.recursive`) cuts the episodes into portions; NR-NI, NR-I, the
/// holdout network and the constant use a prior block or the whole set, so for them the
/// portion schedule is not applied (and cannot refuse an upload).
fn cut_used_portions(
    episodes: usize,
    config: &Config,
) -> Result<Vec<std::ops::Range<usize>>, CertifyError> {
    if value::uses_portions(config) {
        value::chain_portions(episodes, config)
    } else {
        Ok(Vec::new())
    }
}

/// The setting guards that [`value::value_risk`] and the fits enforce at run time, checked
/// up front so that a job the service accepts does not fail on them: the standardization's
/// prior block, the baselines' two halves, the split-kl segments, and return-to-go targets
/// that stay finite in f32 (what the network trains on).
fn check_run_guards(v: &RolloutSet, config: &Config) -> Result<(), CertifyError> {
    value::check_run_settings(config, v.episodes())?;
    if config.excess_segments != 2 {
        crate::bounds::Segments::excess_uniform(config.excess_gamma, config.excess_segments)?;
    } else {
        crate::bounds::Segments::excess(config.excess_gamma)?;
    }
    let g = v.returns_to_go(config.discount);
    let outside = |i: &usize| !(g[*i] as f32).is_finite();
    if let Some(i) = (0..g.len()).find(outside) {
        // Returns-to-go sum from the episode's end, so the step that names the problem is
        // the last one whose sum is out of range: there the rewards first add up too far.
        let e = v.episode_offsets.partition_point(|&o| o <= i) - 1;
        let start = v.episode_offsets[e];
        let last = (i..v.episode_offsets[e + 1]).rfind(outside).unwrap_or(i);
        return Err(CertifyError::Data(format!(
            "validation episode {e}, step {}: the return-to-go at discount {}, summed from the episode's end, reaches {:e} here, too large for the network's f32 targets (at most ±3.4e38); rescale the rewards",
            last - start,
            config.discount,
            g[last]
        )));
    }
    check_input_range(v, "validation")
}

/// Inputs at least this large in magnitude are named when a fit diverges: far below
/// [`LARGEST_OBSERVATION`], yet where the f32 sums of squares (over a step's values, and of
/// the hidden activations without standardization) can overflow.
const SUSPECT_INPUT: f32 = 1e6;

/// A fit that diverged, with its likely cause named when the inputs are large: the
/// largest one, its episode and its value index. Ingest refuses an observation whose square
/// overflows f32 on its own, but several large values in one step, or one under
/// `model.standardize=none`, can still overflow the network's sums; the divergence message
/// alone ("gradient norm NaN at epoch 1") names none of them.
fn with_input_diagnosis(e: CertifyError, problem: &Problem, order: &[usize]) -> CertifyError {
    let CertifyError::Diverged(what) = &e else {
        return e;
    };
    let Some((x, episode, j)) = problem.largest_input() else {
        return e;
    };
    if x.abs() < SUSPECT_INPUT {
        return e;
    }
    let episode = order[episode];
    CertifyError::Diverged(format!(
        "{what}; the largest input is {x:e} (validation episode {episode}, observation value {j}): the network computes in f32 (at most 3.4e38), where sums of squares of inputs this large overflow, the more so without standardization (model.standardize=none) or with several such values in a step; rescale the observations"
    ))
}

/// Every observation of `set` within ±[`LARGEST_OBSERVATION`], else an error naming the first
/// one outside (episode, step, value index). Ingest refuses such values already; this holds
/// for a set built in memory too (a library user's), which ingest never saw.
fn check_input_range(set: &RolloutSet, what: &str) -> Result<(), CertifyError> {
    let Some(i) = set
        .observations
        .iter()
        .position(|x| x.abs() > LARGEST_OBSERVATION)
    else {
        return Ok(());
    };
    let (step, j) = (i / set.obs_dim.max(1), i % set.obs_dim.max(1));
    let e = set.episode_offsets.partition_point(|&o| o <= step) - 1;
    Err(CertifyError::Data(format!(
        "{what} episode {e}, step {}: observation value {j} is {:e}, {OBSERVATION_TOO_LARGE}",
        step - set.episode_offsets[e],
        set.observations[i]
    )))
}

/// [`check_submission`] and the job's [`cost::estimate`] on `threads` threads, refused when
/// it is over `budget`: what the service checks before it answers `202`. Works on sets read
/// with [`crate::ingest::check_path`] (no step columns).
pub fn check_submission_within(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &ConfigSources,
    budget: &cost::Budget,
    threads: usize,
) -> Result<(Config, cost::Cost), CertifyError> {
    let config = checked_submission(validation, test, sources)?.0.config;
    let counts = cost::Counts::of(validation, test, config.stride);
    let estimate = cost::estimate(&config, &counts, threads);
    cost::check(&config, &counts, estimate, budget)?;
    Ok((config, estimate))
}

/// Check, before any fit, that a submission can be certified: the settings resolve against
/// the upload's metadata, the test rollouts match the validation rollouts' dimensions,
/// there are enough episodes for the portions, `loss.clip` is declared, every episode fits
/// the declared time limit, and the policy statements' inputs are valid (returns inside a
/// declared `return_range`), and the guards the fits enforce at run time hold (see
/// `check_run_guards`). The service runs this before it answers `202`, so a job it accepts
/// fails only for reasons no check can foresee. It needs no step columns: a set from
/// [`crate::ingest::check_path`] will do.
pub fn check_submission(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &ConfigSources,
) -> Result<Config, CertifyError> {
    checked_submission(validation, test, sources).map(|(checked, _)| checked.config)
}

/// [`check_submission`], keeping the policy statements it computes on the way and the
/// numbers of validation and of test episodes kept that repeat an earlier one.
fn checked_submission(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &ConfigSources,
) -> Result<(Checked, usize), CertifyError> {
    let mut checked = checked_validation(validation, sources)?;
    let test_repeats = match test {
        Some(t) => check_test(validation, t, &checked.config, &mut checked.seen)?,
        None => 0,
    };
    Ok((checked, test_repeats))
}

/// The [`cost::estimate`] of certifying `validation` (and `test`) under `sources` on
/// `threads` threads, with the resolved settings and counts it was made from; `None` when
/// the settings do not resolve (the run reports why).
pub fn estimate_run(
    validation: &RolloutSet,
    test: Option<&RolloutSet>,
    sources: &ConfigSources,
    threads: usize,
) -> Option<(Config, cost::Counts, cost::Cost)> {
    let mut config = config::resolve(sources, &validation.metadata).ok()?;
    value::resolve_for_episodes(&mut config, validation.episodes());
    let counts = cost::Counts::of(validation, test, config.stride);
    let estimate = cost::estimate(&config, &counts, threads);
    Some((config, counts, estimate))
}

/// What [`checked_validation`] found of a validation set: the resolved settings, the policy
/// statements, and what the rest of the run reads of the episodes' contents, taken once.
struct Checked {
    config: Config,
    policy: PolicyCertificate,
    /// The validation episodes' index, for the duplicate check of a test set ([`check_test`]).
    seen: distinct::Seen,
    /// Validation episodes kept that repeat an earlier one (`seen.repeats` before a test set
    /// is added to it).
    repeats: usize,
    /// Each validation episode's content digest ([`order::episode_digests`]).
    digests: Vec<Option<[u8; 32]>>,
    /// The file's index of each episode in the order the bounds read them
    /// ([`order::drawn_order`]; its key is in `config.order_key`).
    order: Vec<usize>,
    /// Whether that key was given in the settings ([`order::DrawnOrder::key_chosen`]).
    key_chosen: bool,
}

/// Everything [`checked_submission`] checks that needs the validation set only. Each
/// episode's contents are digested once, here, for the duplicate check, the order and the
/// test set's checks.
fn checked_validation(
    validation: &RolloutSet,
    sources: &ConfigSources,
) -> Result<Checked, CertifyError> {
    let mut config = config::resolve(sources, &validation.metadata)?;
    value::resolve_for_episodes(&mut config, validation.episodes());
    let digests = order::episode_digests(validation);
    let seen = distinct::Seen::of_validation(validation, &digests, config.repeated_episodes)?;
    cut_used_portions(validation.episodes(), &config)?;
    value::loss_clip(&config)?;
    check_run_guards(validation, &config)?;
    let order::DrawnOrder {
        episodes: order,
        key_chosen,
    } = order::drawn_order(
        validation,
        &digests,
        &mut config,
        sources.order_secret.as_ref(),
    )?;
    let policy = policy::certify_policy_in_order(validation, &config, &order)?;
    check_episode_lengths(validation, &config)?;
    Ok(Checked {
        config,
        policy,
        repeats: seen.repeats,
        seen,
        digests,
        order,
        key_chosen,
    })
}

/// What [`checked_submission`] checks of a test set against its validation set under the
/// resolved `config`: distinct episodes and seeds across both (`seen`: the validation
/// episodes), the same dimensions, and the declared time limit. Returns how many test
/// episodes were kept that repeat an earlier one (`repeated_episodes=independent`).
fn check_test(
    validation: &RolloutSet,
    test: &RolloutSet,
    config: &Config,
    seen: &mut distinct::Seen,
) -> Result<usize, CertifyError> {
    let before = seen.repeats;
    seen.add_test(test)?;
    check_dimensions(validation, test)?;
    check_episode_lengths(test, config).map_err(|e| match e {
        CertifyError::Data(m) => CertifyError::Data(format!("test rollouts: {m}")),
        other => other,
    })?;
    check_input_range(test, "test")?;
    Ok(seen.repeats - before)
}

/// The test rollouts come from the validation rollouts' environment (same dimensions).
fn check_dimensions(validation: &RolloutSet, test: &RolloutSet) -> Result<(), CertifyError> {
    if test.obs_dim != validation.obs_dim || test.act_dim != validation.act_dim {
        return Err(CertifyError::Data(format!(
            "the test rollouts have obs_dim {} / act_dim {}, the validation rollouts {} / {}: they must come from the same environment",
            test.obs_dim, test.act_dim, validation.obs_dim, validation.act_dim
        )));
    }
    Ok(())
}

/// Every episode of `set` fits the declared time limit, when the time feature reads it.
fn check_episode_lengths(set: &RolloutSet, config: &Config) -> Result<(), CertifyError> {
    if let Some(limit) = time_limit(config) {
        for e in 0..set.episodes() {
            problem::check_episode_length(set, e, limit)?;
        }
    }
    Ok(())
}
