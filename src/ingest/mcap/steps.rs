//! Steps (one message each) → episodes in the column [`Builder`]: episode order by first
//! appearance, contiguous steps with `t` = 0, 1, 2, …, an episode ending at its first
//! terminated or truncated step, the same dimensions everywhere, finite values; then the
//! `/rollout/episode` summaries are checked against the episodes they name.

use std::collections::HashMap;

use crate::ingest::columns::Builder;
use crate::ingest::error::{IngestError, Location, StepOrder};
use crate::rollout::LARGEST_OBSERVATION;

/// One decoded step message.
pub(crate) struct StepIn<'a> {
    pub episode: u64,
    pub t: u64,
    pub observation: &'a [f32],
    pub action: &'a [f32],
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// The values as written, when they were wider than f32 (JSON), for error messages.
    pub wide: Option<(&'a [f64], &'a [f64])>,
}

/// One decoded `/rollout/episode` summary.
#[derive(Debug, Clone)]
/// Fields the summary does not carry (in a recognised form) are `None` and not checked.
pub(crate) struct SummaryIn {
    pub episode: u64,
    pub steps: Option<u64>,
    pub terminated: Option<bool>,
    pub truncated: Option<bool>,
    pub seed: Option<i64>,
    /// A `seed` given but not a whole number in the i64 range (JSON summaries), as sent.
    pub unreadable_seed: Option<String>,
}

/// The episode whose steps are arriving.
#[derive(Debug, Clone, Copy)]
struct Open {
    id: u64,
    position: usize,
    next_t: u64,
    /// `t` and flag of the step that ended it.
    ended: Option<(u64, &'static str)>,
    terminated: bool,
    truncated: bool,
}

/// Assembles episodes from steps; see the module docs.
pub(crate) struct Steps {
    pub b: Builder,
    open: Option<Open>,
    /// Episode id → position in the upload.
    positions: HashMap<u64, usize>,
    summaries: Vec<SummaryIn>,
}

fn loc(position: usize, t: u64) -> Location {
    Location {
        episode: Some(position),
        line: None,
        step: Some(usize::try_from(t).unwrap_or(usize::MAX)),
    }
}

impl Steps {
    /// Assembles into `b` (an empty builder carrying the limits and the column mode).
    pub fn new(b: Builder) -> Self {
        Steps {
            b,
            open: None,
            positions: HashMap::new(),
            summaries: Vec::new(),
        }
    }

    /// Appends one step, checking its place in the sequence and its values.
    pub fn push(&mut self, s: &StepIn<'_>) -> Result<(), IngestError> {
        let open = match self.open {
            Some(open) if open.id == s.episode => continue_episode(open, s)?,
            _ => self.open_episode(s)?,
        };
        let at = loc(open.position, s.t);
        self.check_values(s, at)?;
        if s.terminated && s.truncated {
            return Err(IngestError::BothFlags { at });
        }
        // Accepted: a new episode closes the open one.
        if self.open.is_some_and(|o| o.id != s.episode) {
            self.close();
        }
        if open.next_t == 0 {
            self.positions.insert(s.episode, open.position);
        }
        if self.b.rewards.len() as u64 >= self.b.limits.max_steps {
            return Err(IngestError::LimitExceeded {
                limit: crate::ingest::Limit::Steps,
                value: self.b.limits.max_steps,
                line: None,
            });
        }
        if self.b.keep_steps {
            self.b.observations.extend_from_slice(s.observation);
            self.b.actions.extend_from_slice(s.action);
        } else if let Some(h) = self.b.hasher.as_mut() {
            h.observation(s.observation);
            h.action(s.action);
        }
        self.b.rewards.push(s.reward);
        let ended = if s.terminated {
            Some((s.t, "terminated"))
        } else if s.truncated {
            Some((s.t, "truncated"))
        } else {
            None
        };
        self.open = Some(Open {
            next_t: s.t + 1,
            ended,
            terminated: s.terminated,
            truncated: s.truncated,
            ..open
        });
        Ok(())
    }

    /// The first step `s` of a new episode: its id was not seen before (episodes are
    /// contiguous), the episode cap is not reached, and it starts at t = 0.
    fn open_episode(&self, s: &StepIn<'_>) -> Result<Open, IngestError> {
        let next = self.b.episodes() + usize::from(self.open.is_some());
        if let Some(&seen) = self.positions.get(&s.episode) {
            return Err(IngestError::McapStepOrder {
                at: loc(seen, s.t),
                episode_id: s.episode,
                problem: StepOrder::NotContiguous {
                    interrupted_by: seen + 1,
                },
            });
        }
        let position = next;
        if next as u64 >= self.b.limits.max_episodes {
            return Err(IngestError::LimitExceeded {
                limit: crate::ingest::Limit::Episodes,
                value: self.b.limits.max_episodes,
                line: None,
            });
        }
        if s.t != 0 {
            return Err(IngestError::McapStepOrder {
                at: loc(position, 0),
                episode_id: s.episode,
                problem: StepOrder::FirstNotZero { t: s.t },
            });
        }
        Ok(Open {
            id: s.episode,
            position,
            next_t: 0,
            ended: None,
            terminated: false,
            truncated: false,
        })
    }

    fn check_values(&mut self, s: &StepIn<'_>, at: Location) -> Result<(), IngestError> {
        let b = &mut self.b;
        match b.obs_dim {
            None if s.observation.is_empty() => {
                return Err(IngestError::ZeroObsDim {
                    at,
                    field: "observation",
                });
            }
            None => b.obs_dim = Some(s.observation.len()),
            Some(expected) if expected != s.observation.len() => {
                return Err(IngestError::Dimension {
                    at,
                    field: "observation",
                    got: s.observation.len(),
                    expected,
                });
            }
            Some(_) => {}
        }
        match b.act_dim {
            None => b.act_dim = Some(s.action.len()),
            Some(expected) if expected != s.action.len() => {
                return Err(IngestError::Dimension {
                    at,
                    field: "action",
                    got: s.action.len(),
                    expected,
                });
            }
            Some(_) => {}
        }
        let fields = [
            ("observation", s.observation, s.wide.map(|w| w.0)),
            ("action", s.action, s.wide.map(|w| w.1)),
        ];
        for (field, values, wide) in fields {
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                let detail = match wide.and_then(|w| w.get(i)) {
                    Some(x) if x.is_finite() => {
                        format!("is {x:e}, which overflows f32 (largest ±3.4028235e38)")
                    }
                    _ => format!("is {}", values[i]),
                };
                return Err(IngestError::NonFinite {
                    at,
                    field,
                    index: Some(i),
                    detail,
                });
            }
        }
        if let Some(i) = s
            .observation
            .iter()
            .position(|x| x.abs() > LARGEST_OBSERVATION)
        {
            return Err(IngestError::ObservationTooLarge {
                at,
                field: "observation",
                index: i,
                value: s.observation[i],
            });
        }
        if !s.reward.is_finite() {
            return Err(IngestError::NonFinite {
                at,
                field: "reward",
                index: None,
                detail: format!("is {}", s.reward),
            });
        }
        Ok(())
    }

    /// Closes the open episode.
    fn close(&mut self) {
        if let Some(open) = self.open.take() {
            let start = self.b.offsets.last().copied().unwrap_or(0);
            let end = self.b.rewards.len();
            self.b.offsets.push(end);
            self.b.terminated.push(open.terminated);
            self.b.truncated.push(open.truncated);
            self.b.seeds.push(None);
            self.b.digest_episode(start, end);
        }
    }

    /// Keeps a summary for the check in [`Steps::finish`].
    pub fn summary(&mut self, s: SummaryIn) {
        self.summaries.push(s);
    }

    /// Closes the last episode and checks the summaries; seeds come from them.
    pub fn finish(mut self) -> Result<Builder, IngestError> {
        self.close();
        let mut seen: HashMap<u64, ()> = HashMap::new();
        for s in &self.summaries {
            let unknown = Location::default();
            let mismatch = |at, detail| IngestError::McapEpisodeSummary {
                at,
                episode_id: s.episode,
                detail,
            };
            if seen.insert(s.episode, ()).is_some() {
                return Err(mismatch(
                    self.positions
                        .get(&s.episode)
                        .map_or(unknown, |&p| loc(p, 0).without_step()),
                    "appears more than once; send one summary per episode".to_string(),
                ));
            }
            let Some(&position) = self.positions.get(&s.episode) else {
                return Err(mismatch(
                    unknown,
                    "names an episode id that has no steps on `/rollout/step`".to_string(),
                ));
            };
            let at = loc(position, 0).without_step();
            if let Some(seed) = &s.unreadable_seed {
                return Err(mismatch(
                    at,
                    format!(
                        "declares `seed` {seed}; expected a whole number from -2^63 to \
                         2^63 - 1 (or null)"
                    ),
                ));
            }
            let len = (self.b.offsets[position + 1] - self.b.offsets[position]) as u64;
            if let Some(steps) = s.steps
                && steps != len
            {
                return Err(mismatch(
                    at,
                    format!("says {steps} steps, but the episode has {len}"),
                ));
            }
            let (term, trunc) = (self.b.terminated[position], self.b.truncated[position]);
            if s.terminated.is_some_and(|t| t != term) || s.truncated.is_some_and(|t| t != trunc) {
                let show = |v: Option<bool>| v.map_or("(absent)".to_string(), |b| b.to_string());
                return Err(mismatch(
                    at,
                    format!(
                        "says terminated = {}, truncated = {}, but the last step has \
                         terminated = {term}, truncated = {trunc}",
                        show(s.terminated),
                        show(s.truncated)
                    ),
                ));
            }
            self.b.seeds[position] = s.seed;
        }
        Ok(self.b)
    }
}

trait WithoutStep {
    fn without_step(self) -> Self;
}

impl WithoutStep for Location {
    fn without_step(self) -> Self {
        Location { step: None, ..self }
    }
}

/// Step `s` of the open episode `open`: the episode has not ended and `s` is its next step.
fn continue_episode(open: Open, s: &StepIn<'_>) -> Result<Open, IngestError> {
    // The step is the message's place in its episode (what `step` means in every error),
    // which `t` is only once the order holds.
    let at = loc(open.position, open.next_t);
    let order = |problem| IngestError::McapStepOrder {
        at,
        episode_id: s.episode,
        problem,
    };
    if let Some((end, flag)) = open.ended {
        return Err(order(StepOrder::AfterEnd { end, flag }));
    }
    if s.t < open.next_t {
        return Err(order(StepOrder::Duplicate {
            t: s.t,
            expected: open.next_t,
        }));
    }
    if s.t > open.next_t {
        return Err(order(StepOrder::Gap {
            expected: open.next_t,
            got: s.t,
        }));
    }
    Ok(open)
}
