//! Stage plans: which episodes each stage of a chain trains on and is bounded on.

use std::ops::Range;

use super::super::config::Method;

/// The role of a stage in a chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Role {
    /// Builds the prior; makes no statement.
    Prior,
    /// The first statement: PAC-Bayes-kl of the loss against the prior.
    First,
    /// A later statement: split-kl of the excess loss against ρ_{t−1}.
    Excess,
}

/// One stage of a chain: trained on `train` episodes, bounded on `bound` episodes.
#[derive(Debug, Clone)]
pub(super) struct StagePlan {
    pub(super) index: usize,
    pub(super) role: Role,
    pub(super) train: Range<usize>,
    pub(super) bound: Range<usize>,
}

/// A chain of stages: a prior block, then statements.
#[derive(Debug, Clone)]
pub(super) struct ChainPlan {
    pub(super) method: Method,
    /// Episodes `0..prior_end` build the prior (standardization included).
    pub(super) prior_end: usize,
    pub(super) stages: Vec<StagePlan>,
}

impl ChainPlan {
    pub(super) fn statements(&self) -> usize {
        self.stages.iter().filter(|s| s.role != Role::Prior).count()
    }
}

pub(super) fn plan_recursive(portions: &[Range<usize>], bound_start: usize) -> ChainPlan {
    let e = portions.last().map_or(0, |p| p.end);
    let s = bound_start.max(1);
    let prior_end = if s > 1 { portions[s - 2].end } else { 0 };
    let mut stages = Vec::new();
    if s > 1 {
        stages.push(StagePlan {
            index: s - 1,
            role: Role::Prior,
            train: 0..prior_end,
            bound: 0..0,
        });
    }
    for (i, p) in portions.iter().enumerate().skip(s - 1) {
        let role = if i + 1 == s {
            Role::First
        } else {
            Role::Excess
        };
        stages.push(StagePlan {
            index: i + 1,
            role,
            train: p.clone(),
            bound: p.start..e,
        });
    }
    ChainPlan {
        method: Method::Recursive,
        prior_end,
        stages,
    }
}

pub(super) fn plan_nr_ni(episodes: usize) -> ChainPlan {
    ChainPlan {
        method: Method::NrNi,
        prior_end: 0,
        stages: vec![StagePlan {
            index: 1,
            role: Role::First,
            train: 0..episodes,
            bound: 0..episodes,
        }],
    }
}

/// NR-I: the prior fitted on episodes `0..half`, one statement trained and bounded on
/// `half..episodes`.
pub(super) fn plan_nr_i(episodes: usize, half: usize) -> ChainPlan {
    ChainPlan {
        method: Method::NrI,
        prior_end: half,
        stages: vec![
            StagePlan {
                index: 1,
                role: Role::Prior,
                train: 0..half,
                bound: 0..0,
            },
            StagePlan {
                index: 2,
                role: Role::First,
                train: half..episodes,
                bound: half..episodes,
            },
        ],
    }
}
