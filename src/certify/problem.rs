//! From rollouts to a learning problem: kept steps, return-to-go targets, inputs (with the
//! optional time feature), and the cut of the episodes into portions.

use std::ops::Range;

use super::CertifyError;
use crate::rollout::RolloutSet;

/// The regression data of one rollout set: one pair (x, G) per kept step.
///
/// Pairs are ordered by episode, so the pairs of episodes `a..b` are the contiguous range
/// `pair_offsets[a]..pair_offsets[b]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// Input dimension d (observation dimension, + 1 with the time feature).
    pub input_dim: usize,
    /// Row-major `pairs × input_dim` inputs x_t = s_t (‖ (L_max − t)/L_max).
    pub x: Vec<f32>,
    /// Targets G_t = Σ_{k≥t} γ^{k−t} r_k (computed in f64, stored as f64).
    pub y: Vec<f64>,
    /// `episodes + 1` offsets into the pairs.
    pub pair_offsets: Vec<usize>,
}

impl Problem {
    /// Keep steps t = 0, stride, 2·stride, … of every episode, with targets G_t at `discount`
    /// and, when `time_limit` is `Some(L)`, the extra input (L − t)/L; the problem's episode
    /// k is the set's episode `order[k]` (a permutation of the set's episodes: see
    /// `certify::order`).
    pub fn build(
        set: &RolloutSet,
        discount: f64,
        stride: usize,
        time_limit: Option<usize>,
        order: &[usize],
    ) -> Result<Problem, CertifyError> {
        debug_assert_eq!(order.len(), set.episodes());
        let g = set.returns_to_go(discount);
        let d = set.obs_dim + usize::from(time_limit.is_some());
        let approx = set.steps() / stride.max(1) + set.episodes();
        let mut x = Vec::with_capacity(approx * d);
        let mut y = Vec::with_capacity(approx);
        let mut pair_offsets = Vec::with_capacity(set.episodes() + 1);
        pair_offsets.push(0);
        for &e in order {
            let range = set.episode_range(e);
            if let Some(limit) = time_limit {
                check_episode_length(set, e, limit)?;
            }
            for (t, i) in range.enumerate().step_by(stride.max(1)) {
                x.extend_from_slice(set.observation(i));
                if let Some(limit) = time_limit {
                    x.push(((limit - t) as f64 / limit as f64) as f32);
                }
                y.push(g[i]);
            }
            pair_offsets.push(y.len());
        }
        Ok(Problem {
            input_dim: d,
            x,
            y,
            pair_offsets,
        })
    }

    /// A copy holding only episodes `eps` (renumbered from 0): what a stage may see when it
    /// must not see the others.
    pub fn restrict(&self, eps: Range<usize>) -> Problem {
        let r = self.pair_range(eps.clone());
        let base = self.pair_offsets[eps.start];
        Problem {
            input_dim: self.input_dim,
            x: self.x_of(eps.clone()).to_vec(),
            y: self.y[r].to_vec(),
            pair_offsets: self.pair_offsets[eps.start..=eps.end]
                .iter()
                .map(|o| o - base)
                .collect(),
        }
    }

    /// Number of pairs.
    pub fn pairs(&self) -> usize {
        self.y.len()
    }

    /// Number of episodes.
    pub fn episodes(&self) -> usize {
        self.pair_offsets.len() - 1
    }

    /// Pair range of episodes `eps`.
    pub fn pair_range(&self, eps: Range<usize>) -> Range<usize> {
        self.pair_offsets[eps.start]..self.pair_offsets[eps.end]
    }

    /// Inputs of episodes `eps`, row-major.
    pub fn x_of(&self, eps: Range<usize>) -> &[f32] {
        let r = self.pair_range(eps);
        &self.x[r.start * self.input_dim..r.end * self.input_dim]
    }

    /// Targets of episodes `eps`.
    pub fn y_of(&self, eps: Range<usize>) -> &[f64] {
        &self.y[self.pair_range(eps)]
    }

    /// Targets of episodes `eps` as f32 (what the network trains on).
    pub fn y32_of(&self, eps: Range<usize>) -> Vec<f32> {
        self.y_of(eps).iter().map(|&v| v as f32).collect()
    }

    /// The input of largest magnitude, with its episode and its index in the row (the
    /// observation's value index; `obs_dim` is the time feature); `None` without inputs.
    pub fn largest_input(&self) -> Option<(f32, usize, usize)> {
        let (i, &x) = self
            .x
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))?;
        let row = i / self.input_dim.max(1);
        let episode = self.pair_offsets.partition_point(|&o| o <= row) - 1;
        Some((x, episode, i % self.input_dim.max(1)))
    }

    /// Per-feature mean and standard deviation of the inputs of episodes `eps` (scale 1 for
    /// constant features), and the mean and standard deviation of their targets.
    pub fn standardization(&self, eps: Range<usize>) -> (Vec<f32>, Vec<f32>, f32, f32) {
        let x = self.x_of(eps.clone());
        let y = self.y_of(eps);
        let d = self.input_dim;
        let n = (x.len() / d).max(1) as f64;
        let mut mean = vec![0.0f64; d];
        for row in x.chunks_exact(d) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; d];
        for row in x.chunks_exact(d) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        let scale: Vec<f32> = var
            .iter()
            .map(|s| {
                let sd = (s / n).sqrt();
                if sd > 1e-8 { sd as f32 } else { 1.0 }
            })
            .collect();
        let ym = y.iter().sum::<f64>() / y.len().max(1) as f64;
        let ysd = (y.iter().map(|v| (v - ym).powi(2)).sum::<f64>() / y.len().max(1) as f64).sqrt();
        (
            mean.into_iter().map(|m| m as f32).collect(),
            scale,
            ym as f32,
            if ysd > 1e-8 { ysd as f32 } else { 1.0 },
        )
    }
}

/// Episode `e` of `set` must be no longer than the declared time limit (the time feature
/// (L − t)/L would leave [0, 1] otherwise).
pub fn check_episode_length(set: &RolloutSet, e: usize, limit: usize) -> Result<(), CertifyError> {
    let len = set.episode_range(e).len();
    if len > limit {
        return Err(CertifyError::Setting {
            key: "time_limit".into(),
            reason: format!(
                "episode {e} has {len} steps, more than the declared time limit {limit}"
            ),
        });
    }
    Ok(())
}

/// Cut `episodes` episodes into contiguous portions at cumulative `fractions` (last = 1):
/// portion t holds episodes `[b_{t−1}, b_t)` with b_t = round(f_t · E), b_0 = 0. Every portion
/// must hold at least one episode.
pub fn cut_portions(episodes: usize, fractions: &[f64]) -> Result<Vec<Range<usize>>, CertifyError> {
    let mut out = Vec::with_capacity(fractions.len());
    let mut prev = 0usize;
    for (i, &f) in fractions.iter().enumerate() {
        let b = if i + 1 == fractions.len() {
            episodes
        } else {
            (f * episodes as f64).round() as usize
        };
        if b <= prev {
            return Err(CertifyError::Setting {
                key: "portions".into(),
                reason: format!(
                    "portion {} (cumulative fraction {f}) of {} gets no episode out of {episodes}; \
                     at least {} episodes are needed for these portions, or use fewer/larger portions",
                    i + 1,
                    fractions.len(),
                    min_episodes(fractions)
                ),
            });
        }
        out.push(prev..b);
        prev = b;
    }
    Ok(out)
}

/// Where [`min_episodes`] stops searching: a schedule that needs more episodes than this for
/// every portion to be non-empty is reported as needing this many (far beyond any upload the
/// limits admit in practice).
const MIN_EPISODES_SEARCH_LIMIT: usize = 100_000;

/// Smallest episode count for which every portion of `fractions` holds ≥ 1 episode.
fn min_episodes(fractions: &[f64]) -> usize {
    (1..MIN_EPISODES_SEARCH_LIMIT)
        .find(|&e| {
            let mut prev = 0;
            fractions.iter().enumerate().all(|(i, &f)| {
                let b = if i + 1 == fractions.len() {
                    e
                } else {
                    (f * e as f64).round() as usize
                };
                let ok = b > prev;
                prev = b;
                ok
            })
        })
        .unwrap_or(MIN_EPISODES_SEARCH_LIMIT)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's schedule on 100 episodes gives portions of 3, 4, 6, 12, 25, 50 episodes.
    #[test]
    fn paper_portions_on_100_episodes() {
        let p = cut_portions(100, &[0.03, 0.07, 0.13, 0.25, 0.5, 1.0]).unwrap();
        let sizes: Vec<usize> = p.iter().map(|r| r.len()).collect();
        assert_eq!(sizes, vec![3, 4, 6, 12, 25, 50]);
    }

    /// Too few episodes for the portions is an error naming `portions` and the numbers.
    #[test]
    fn too_few_episodes() {
        let e = cut_portions(10, &[0.03, 0.07, 0.13, 0.25, 0.5, 1.0]).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("portions") && msg.contains("out of 10"),
            "{msg}"
        );
        let f = [0.03, 0.07, 0.13, 0.25, 0.5, 1.0];
        let m = min_episodes(&f);
        assert!(cut_portions(m, &f).is_ok() && cut_portions(m - 1, &f).is_err());
    }
}
