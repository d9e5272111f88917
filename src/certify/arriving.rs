//! Test rollouts that arrive while the chains are fitted: the test set is only ever used to
//! report test risks, so a run may start fitting on the validation set while the test upload
//! is still being read on a thread of its own (issue 15). The test set is checked against
//! the validation set and turned into its [`Problem`] on that thread; the first evaluation
//! that needs it waits for it there, and a refused test set stops the fits at their next
//! progress report and fails the run with the error it would have failed with up front.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::OnceLock;

use super::config::Config;
use super::distinct::Seen;
use super::problem::Problem;
use super::{CertifyError, TestInput, check_test};
use crate::rollout::RolloutSet;

/// A test set made ready for evaluation: its identity for `input.test` and its problem (the
/// rollouts themselves are not kept).
pub(super) struct Arrived {
    pub(super) input: TestInput,
    pub(super) problem: Problem,
    /// Test episodes kept that repeat an earlier one (`repeated_episodes=independent`), as
    /// [`check_test`] counted them.
    repeats: usize,
}

impl Arrived {
    /// The problem of `test` under `config` (stride, discount, time feature), with its
    /// identity and the `repeats` [`check_test`] counted. Checks nothing against the
    /// validation set: see [`check_test`].
    pub(super) fn of(
        test: &RolloutSet,
        config: &Config,
        repeats: usize,
    ) -> Result<Arrived, CertifyError> {
        Ok(Arrived {
            repeats,
            input: TestInput {
                sha256: test.source.sha256.clone(),
                episodes: test.episodes(),
                steps: test.steps(),
            },
            // A test risk is a mean over all test episodes: the file's order will do.
            problem: Problem::build(
                test,
                config.discount,
                config.stride,
                super::time_limit(config),
                &(0..test.episodes()).collect::<Vec<_>>(),
            )?,
        })
    }
}

/// Where a run's test problem comes from.
#[derive(Clone, Copy)]
pub(super) enum TestProblem<'a> {
    /// No test rollouts were given.
    Absent,
    /// Read and checked before the run started.
    Ready(&'a Arrived),
    /// Being read beside the run by [`read_beside`], which fills the cell exactly once.
    Arriving(&'a OnceLock<Result<Arrived, CertifyError>>),
}

impl<'a> TestProblem<'a> {
    /// The test problem, waiting for it if it is still being read. A refused test set gives
    /// [`refused`]'s stand-in error; the run's caller replaces it with the real one.
    pub(super) fn problem(self) -> Result<Option<&'a Problem>, CertifyError> {
        Ok(self.arrived()?.map(|a| &a.problem))
    }

    /// `input.test`, waiting as [`TestProblem::problem`] does.
    pub(super) fn input(self) -> Result<Option<TestInput>, CertifyError> {
        Ok(self.arrived()?.map(|a| a.input.clone()))
    }

    /// The test episodes kept that repeat an earlier one (0 without a test set), waiting as
    /// [`TestProblem::problem`] does.
    pub(super) fn repeats(self) -> Result<usize, CertifyError> {
        Ok(self.arrived()?.map_or(0, |a| a.repeats))
    }

    fn arrived(self) -> Result<Option<&'a Arrived>, CertifyError> {
        match self {
            TestProblem::Absent => Ok(None),
            TestProblem::Ready(a) => Ok(Some(a)),
            TestProblem::Arriving(cell) => match cell.wait() {
                Ok(a) => Ok(Some(a)),
                Err(_) => Err(refused()),
            },
        }
    }
}

/// The error a waiting evaluation returns when the test set was refused; never shown (the
/// caller returns the test set's own error instead).
fn refused() -> CertifyError {
    CertifyError::Data("the test rollouts were refused".into())
}

/// Reads the test set with `read`, checks it against `validation` (whose episodes `seen`
/// indexes) under `config` ([`check_test`]) and fills `cell` with its [`Arrived`] or the
/// first error; a panic in any of it fills the cell with an error too, so no evaluation
/// waits forever.
pub(super) fn read_beside(
    cell: &OnceLock<Result<Arrived, CertifyError>>,
    read: impl FnOnce() -> Result<RolloutSet, CertifyError>,
    (validation, mut seen): (&RolloutSet, Seen),
    config: &Config,
) {
    let arrived = catch_unwind(AssertUnwindSafe(|| {
        let test = read()?;
        let repeats = check_test(validation, &test, config, &mut seen)?;
        Arrived::of(&test, config, repeats)
    }))
    .unwrap_or_else(|_| {
        Err(CertifyError::Data(
            "internal: reading the test rollouts panicked".into(),
        ))
    });
    // The cell is filled here only, once.
    let _ = cell.set(arrived);
}

/// The outcome of a run whose test set arrived beside it: the test set's own error wins over
/// the run's (a waiting evaluation only saw [`refused`], and a run the refusal stopped,
/// `stopped_by_test`, was cancelled for it), unless the caller cancelled the run.
pub(super) fn settle<T>(
    run: Result<T, CertifyError>,
    cell: OnceLock<Result<Arrived, CertifyError>>,
    stopped_by_test: bool,
) -> Result<T, CertifyError> {
    match (run, cell.into_inner()) {
        (Err(CertifyError::Cancelled), _) if !stopped_by_test => Err(CertifyError::Cancelled),
        (_, Some(Err(e))) => Err(e),
        (run, _) => run,
    }
}
