//! PAC-Bayes and concentration-bound arithmetic on the \[0,1\] scale (pure f64, no I/O).
//!
//! Everything a certificate states is computed here from plain numbers (empirical means,
//! KL divergences, sample counts, confidence levels), so a reader can recompute each bound
//! from the ingredients the certificate prints. Invalid arguments are [`BoundError`]s,
//! never panics. This file owns kl, its inverses, Maurer's ξ(n) and the PAC-Bayes-kl /
//! split-kl / recursive statements; [`mean`] owns the bounds on one fixed sample (means,
//! rates, CVaR).

pub mod mc;
pub mod mean;

pub use mean::{
    MeanBound, clopper_pearson_lower, clopper_pearson_upper, cvar_upper, mean_lower_anderson,
    mean_lower_betting, mean_lower_bound, mean_lower_hoeffding, mean_lower_kl, mean_upper_anderson,
    mean_upper_betting, mean_upper_bound, mean_upper_kl, mean_upper_kl as mean_upper_chernoff,
};

use thiserror::Error;

/// An argument outside the domain of a bound.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BoundError {
    /// A numeric argument is NaN, infinite where not allowed, or outside its range.
    #[error("invalid argument `{name}` = {value}: expected {expected}")]
    InvalidArgument {
        /// Name of the argument, as in the function signature.
        name: &'static str,
        /// The value received.
        value: f64,
        /// What the argument must satisfy.
        expected: &'static str,
    },
    /// Two arguments that must agree do not (e.g. segment edges and components).
    #[error("inconsistent arguments: {0}")]
    Inconsistent(String),
}

type Result<T> = std::result::Result<T, BoundError>;

fn check_unit(name: &'static str, v: f64) -> Result<f64> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(BoundError::InvalidArgument {
            name,
            value: v,
            expected: "a number in [0, 1]",
        })
    }
}

fn check_delta(name: &'static str, v: f64) -> Result<f64> {
    if v.is_finite() && v > 0.0 && v < 1.0 {
        Ok(v)
    } else {
        Err(BoundError::InvalidArgument {
            name,
            value: v,
            expected: "a number in (0, 1)",
        })
    }
}

fn check_nonneg(name: &'static str, v: f64) -> Result<f64> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(BoundError::InvalidArgument {
            name,
            value: v,
            expected: "a finite number ≥ 0",
        })
    }
}

fn check_count(name: &'static str, n: usize) -> Result<f64> {
    if n == 0 {
        Err(BoundError::InvalidArgument {
            name,
            value: 0.0,
            expected: "a count ≥ 1",
        })
    } else {
        Ok(n as f64)
    }
}

/// `x ln(x / y)` with the conventions 0 ln 0 = 0 and x ln(x/0) = ∞ for x > 0.
fn xlogxy(x: f64, y: f64) -> f64 {
    if x == 0.0 {
        0.0
    } else if y == 0.0 {
        f64::INFINITY
    } else {
        // x ln(x/y) = −x ln(1 + (y − x)/x): ln_1p keeps precision when y ≈ x.
        -x * ((y - x) / x).ln_1p()
    }
}

fn kl_unchecked(q: f64, p: f64) -> f64 {
    xlogxy(q, p) + xlogxy(1.0 - q, 1.0 - p)
}

/// Binary relative entropy kl(q‖p) = q ln(q/p) + (1−q) ln((1−q)/(1−p)), with 0 ln 0 = 0.
///
/// Returns +∞ when p ∈ {0, 1} and q ≠ p.
pub fn kl(q: f64, p: f64) -> Result<f64> {
    let q = check_unit("q", q)?;
    let p = check_unit("p", p)?;
    Ok(kl_unchecked(q, p))
}

/// Bisection for the boundary of `{p : kl(q‖p) ≤ eps}` between `inside` (kl ≤ eps) and
/// `outside`, run until the interval cannot shrink in f64.
fn bisect_kl(q: f64, eps: f64, mut inside: f64, mut outside: f64) -> f64 {
    for _ in 0..2200 {
        let mid = 0.5 * (inside + outside);
        if mid == inside || mid == outside {
            break;
        }
        if kl_unchecked(q, mid) <= eps {
            inside = mid;
        } else {
            outside = mid;
        }
    }
    inside
}

/// Upper kl inverse kl⁻¹⁺(q, ε) = max{p ∈ [q, 1] : kl(q‖p) ≤ ε}. ε = 0 returns q.
///
/// Solved by bisection to the last representable bit (the returned p always satisfies
/// kl(q‖p) ≤ ε, so the bound errs on the valid side by at most one ulp of the interval).
pub fn kl_inv_upper(q: f64, eps: f64) -> Result<f64> {
    let q = check_unit("q", q)?;
    let eps = check_nonneg("eps", eps)?;
    if eps == 0.0 || q == 1.0 {
        return Ok(q);
    }
    if kl_unchecked(q, 1.0) <= eps {
        return Ok(1.0);
    }
    Ok(bisect_kl(q, eps, q, 1.0))
}

/// Lower kl inverse kl⁻¹⁻(q, ε) = min{p ∈ [0, q] : kl(q‖p) ≤ ε}. ε = 0 returns q.
pub fn kl_inv_lower(q: f64, eps: f64) -> Result<f64> {
    let q = check_unit("q", q)?;
    let eps = check_nonneg("eps", eps)?;
    if eps == 0.0 || q == 0.0 {
        return Ok(q);
    }
    if kl_unchecked(q, 0.0) <= eps {
        return Ok(0.0);
    }
    Ok(bisect_kl(q, eps, q, 0.0))
}

/// Stirling remainder r(m) = ln m! − (m ln m − m + ½ ln(2πm)) for m ≥ 1.
///
/// Below 20 from m! itself (exact in f64 up to 22!); from 20 on by the asymptotic series
/// 1/(12m) − 1/(360m³) + 1/(1260m⁵) − 1/(1680m⁷), whose first omitted term 1/(1188m⁹) is
/// under 2·10⁻¹⁵ there.
fn stirling_remainder(m: usize) -> f64 {
    let mf = m as f64;
    if m < 20 {
        let factorial: f64 = (2..=m).map(|i| i as f64).product();
        factorial.ln() - (mf * mf.ln() - mf + 0.5 * (std::f64::consts::TAU * mf).ln())
    } else {
        let m2 = mf * mf;
        (1.0 / 12.0 - (1.0 / 360.0 - (1.0 / 1260.0 - 1.0 / (1680.0 * m2)) / m2) / m2) / mf
    }
}

/// Maurer's ξ(n) = Σ_{k=0..n} C(n,k) (k/n)^k (1 − k/n)^(n−k) (with 0⁰ = 1), the constant
/// of PAC-Bayes-kl for \[0,1\] losses (Maurer 2004); √n ≤ ξ(n) ≤ 2√n,
/// ξ(n) = √(πn/2) + 2/3 + O(1/√n).
///
/// Each term is computed in log space with the large parts cancelled analytically: for
/// 0 < k < n, by Stirling's formula with remainder r(·),
/// ln t_k = ½ ln(n / (2π k (n−k))) + r(n) − r(k) − r(n−k),
/// so no ln n! of size n ln n is ever formed; t_0 = t_n = 1 and t_k = t_{n−k}. The terms
/// are summed with Neumaier's compensated sum. O(n) time (about 10 ms at n = 10⁶),
/// relative error ≲ 10⁻¹³.
pub fn xi(n: usize) -> Result<f64> {
    check_count("n", n)?;
    let nf = n as f64;
    let rn = stirling_remainder(n);
    let term = |k: usize| -> f64 {
        let kf = k as f64;
        let log_t = 0.5 * (nf / (std::f64::consts::TAU * kf * (nf - kf))).ln() + rn
            - stirling_remainder(k)
            - stirling_remainder(n - k);
        log_t.exp()
    };
    // Neumaier summation of t_0 + t_n = 2, the pairs 2·t_k (k < n − k) and the middle term.
    let (mut sum, mut comp) = (2.0f64, 0.0f64);
    let mut add = |x: f64| {
        let t = sum + x;
        comp += if sum.abs() >= x.abs() {
            (sum - t) + x
        } else {
            (x - t) + sum
        };
        sum = t;
    };
    for k in 1..n.div_ceil(2) {
        add(2.0 * term(k));
    }
    if n >= 2 && n.is_multiple_of(2) {
        add(term(n / 2));
    }
    Ok(sum + comp)
}

/// Complexity term of PAC-Bayes-kl: ε = (KL + ln(ξ(n)/δ)) / n, with Maurer's [`xi`]
/// (ξ(n) ≤ 2√n, so this is never looser than the classical ln(2√n/δ)).
pub fn pac_bayes_epsilon(kl_div: f64, n: usize, delta: f64) -> Result<f64> {
    let kl_div = check_nonneg("kl", kl_div)?;
    let nf = check_count("n", n)?;
    let delta = check_delta("delta", delta)?;
    Ok((kl_div + (xi(n)? / delta).ln()) / nf)
}

/// PAC-Bayes-kl (Seeger 2002, Maurer 2004): with probability ≥ 1−δ over an i.i.d. sample
/// of n \[0,1\] losses, for every posterior ρ,
/// L(ρ) ≤ kl⁻¹⁺(L̂(ρ), (KL(ρ‖π) + ln(ξ(n)/δ))/n).
pub fn pac_bayes_kl(emp: f64, kl_div: f64, n: usize, delta: f64) -> Result<f64> {
    let emp = check_unit("emp", emp)?;
    kl_inv_upper(emp, pac_bayes_epsilon(kl_div, n, delta)?)
}

/// Monte-Carlo correction: an estimate L̂_MC of a \[0,1\] mean from m independent draws is
/// replaced by kl⁻¹⁺(L̂_MC, ln(1/δ_mc)/m), an upper bound on the exact mean with
/// probability ≥ 1−δ_mc (one-sided kl-Chernoff bound).
pub fn mc_upper(emp: f64, m: usize, delta_mc: f64) -> Result<f64> {
    let emp = check_unit("emp", emp)?;
    let mf = check_count("m", m)?;
    let delta_mc = check_delta("delta_mc", delta_mc)?;
    kl_inv_upper(emp, (1.0 / delta_mc).ln() / mf)
}

/// Segment edges b_0 < b_1 < … < b_K of a split-kl decomposition, with widths
/// α_j = b_j − b_{j−1}.
#[derive(Debug, Clone, PartialEq)]
pub struct Segments {
    edges: Vec<f64>,
}

impl Segments {
    /// Edges `b_0 < … < b_K` (K ≥ 1), all finite.
    pub fn new(edges: Vec<f64>) -> Result<Self> {
        if edges.len() < 2 {
            return Err(BoundError::Inconsistent(format!(
                "split-kl needs at least 2 segment edges, got {}",
                edges.len()
            )));
        }
        for w in edges.windows(2) {
            if !(w[0].is_finite() && w[1].is_finite() && w[1] > w[0]) {
                return Err(BoundError::Inconsistent(format!(
                    "split-kl edges must be finite and strictly increasing, got {edges:?}"
                )));
            }
        }
        Ok(Self { edges })
    }

    /// The excess-loss grid of the recursion: b = (−γ, 0, 1), i.e. K = 2, for
    /// Δ = ℓ_t − γ ℓ_{t−1} ∈ [−γ, 1].
    pub fn excess(gamma: f64) -> Result<Self> {
        if !(gamma.is_finite() && gamma > 0.0 && gamma < 1.0) {
            return Err(BoundError::InvalidArgument {
                name: "gamma",
                value: gamma,
                expected: "a number in (0, 1)",
            });
        }
        Self::new(vec![-gamma, 0.0, 1.0])
    }

    /// Excess-loss grid with K equal-width segments on [−γ, 1].
    pub fn excess_uniform(gamma: f64, k: usize) -> Result<Self> {
        Self::excess(gamma)?;
        check_count("k", k)?;
        let w = (1.0 + gamma) / k as f64;
        let mut edges: Vec<f64> = (0..k).map(|j| -gamma + w * j as f64).collect();
        edges.push(1.0);
        Self::new(edges)
    }

    /// The edges b_0..b_K.
    pub fn edges(&self) -> &[f64] {
        &self.edges
    }

    /// Number of segments K.
    pub fn k(&self) -> usize {
        self.edges.len() - 1
    }

    /// Segment values Z_j = clip((z − b_{j−1})/α_j, 0, 1), j = 1..K, so that
    /// z = b_0 + Σ_j α_j Z_j for z ∈ [b_0, b_K].
    pub fn decompose(&self, z: f64) -> impl Iterator<Item = f64> + '_ {
        self.edges
            .windows(2)
            .map(move |w| ((z - w[0]) / (w[1] - w[0])).clamp(0.0, 1.0))
    }

    /// Segment means Ẑ_j over a sample of values.
    pub fn components(&self, values: &[f64]) -> Vec<f64> {
        let mut sums = vec![0.0; self.k()];
        for &z in values {
            for (s, zj) in sums.iter_mut().zip(self.decompose(z)) {
                *s += zj;
            }
        }
        let n = values.len().max(1) as f64;
        sums.into_iter().map(|s| s / n).collect()
    }

    /// Recombine per-segment upper bounds u_j into b_0 + Σ_j α_j u_j.
    pub fn recombine(&self, uppers: &[f64]) -> f64 {
        self.edges[0]
            + self
                .edges
                .windows(2)
                .zip(uppers)
                .map(|(w, u)| (w[1] - w[0]) * u)
                .sum::<f64>()
    }
}

/// Complexity term of PAC-Bayes-split-kl with K segments: ε = (KL + ln(K ξ(n)/δ)) / n, i.e.
/// PAC-Bayes-kl for each of the K \[0,1\] segment variables at δ/K (union bound).
pub fn split_kl_epsilon(kl_div: f64, n: usize, k: usize, delta: f64) -> Result<f64> {
    check_count("k", k)?;
    pac_bayes_epsilon(kl_div, n, delta / k as f64)
}

/// PAC-Bayes-split-kl (Wu & Seldin 2022): with probability ≥ 1−δ, for every ρ,
/// E_ρ Z ≤ b_0 + Σ_j α_j kl⁻¹⁺(Ẑ_j, (KL + ln(K ξ(n)/δ))/n), given segment means Ẑ_j ∈ \[0,1\].
pub fn split_kl(
    components: &[f64],
    segments: &Segments,
    kl_div: f64,
    n: usize,
    delta: f64,
) -> Result<f64> {
    if components.len() != segments.k() {
        return Err(BoundError::Inconsistent(format!(
            "{} split-kl components for {} segments",
            components.len(),
            segments.k()
        )));
    }
    let eps = split_kl_epsilon(kl_div, n, segments.k(), delta)?;
    let uppers = components
        .iter()
        .map(|&c| kl_inv_upper(check_unit("component", c)?, eps))
        .collect::<Result<Vec<_>>>()?;
    Ok(segments.recombine(&uppers))
}

/// The ingredients of one PAC-Bayes-kl statement and its value.
#[derive(Debug, Clone, PartialEq)]
pub struct KlStatement {
    /// Monte-Carlo estimate L̂_MC of the posterior's empirical loss.
    pub loss: f64,
    /// L̂_MC after the MC correction (= `loss` when no correction is applied).
    pub loss_mc_upper: f64,
    /// How the correction was made ([`mc::mc_upper_paired`]); None without one.
    pub mc: Option<mc::McUpper>,
    /// (KL + ln(ξ(n)/δ))/n.
    pub epsilon: f64,
    /// kl⁻¹⁺(loss_mc_upper, epsilon).
    pub bound: f64,
}

/// PAC-Bayes-kl with the Monte-Carlo correction applied first ([`mc::mc_upper_paired`]):
/// `draws` = n·m independent \[0,1\] loss evaluations behind `loss`, `pairs` their spread
/// (None with one draw per unit); `delta_mc = None` skips the correction (exact L̂).
pub fn kl_statement(
    (loss, pairs): (f64, Option<mc::DrawPairs>),
    kl_div: f64,
    n: usize,
    draws: usize,
    delta: f64,
    delta_mc: Option<f64>,
) -> Result<KlStatement> {
    let loss = check_unit("loss", loss)?;
    let mc = delta_mc
        .map(|d| mc::mc_upper_paired(loss, draws, pairs, d))
        .transpose()?;
    let loss_mc_upper = mc.map_or(loss, |c| c.value);
    let epsilon = pac_bayes_epsilon(kl_div, n, delta)?;
    Ok(KlStatement {
        loss,
        loss_mc_upper,
        mc,
        epsilon,
        bound: kl_inv_upper(loss_mc_upper, epsilon)?,
    })
}

/// The ingredients of one PAC-Bayes-split-kl statement and its value.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitKlStatement {
    /// Segment means Ẑ_j (MC estimates).
    pub components: Vec<f64>,
    /// Ẑ_j after the MC correction at δ_mc/K each.
    pub components_mc_upper: Vec<f64>,
    /// How each correction was made ([`mc::mc_upper_paired`]); empty without one.
    pub components_mc: Vec<mc::McUpper>,
    /// Segment edges b_0..b_K.
    pub edges: Vec<f64>,
    /// (KL + ln(K ξ(n)/δ))/n.
    pub epsilon: f64,
    /// b_0 + Σ_j α_j kl⁻¹⁺(Ẑ_j^mc, ε).
    pub bound: f64,
}

/// PAC-Bayes-split-kl with each segment mean MC-corrected at δ_mc/K
/// ([`mc::mc_upper_paired`], with the segment's `pairs` when given; `delta_mc = None`: no
/// correction).
pub fn split_kl_statement(
    (components, pairs): (&[f64], Option<&[mc::DrawPairs]>),
    segments: &Segments,
    kl_div: f64,
    n: usize,
    draws: usize,
    delta: f64,
    delta_mc: Option<f64>,
) -> Result<SplitKlStatement> {
    let k = segments.k();
    if pairs.is_some_and(|p| p.len() != components.len()) {
        return Err(BoundError::Inconsistent(
            "one draw-pair spread per segment component".into(),
        ));
    }
    let (components_mc, components_mc_upper) = match delta_mc {
        Some(d) => {
            let mc = components
                .iter()
                .enumerate()
                .map(|(j, &c)| mc::mc_upper_paired(c, draws, pairs.map(|p| p[j]), d / k as f64))
                .collect::<Result<Vec<_>>>()?;
            let uppers = mc.iter().map(|c| c.value).collect();
            (mc, uppers)
        }
        None => (
            Vec::new(),
            components
                .iter()
                .map(|&c| check_unit("component", c))
                .collect::<Result<Vec<_>>>()?,
        ),
    };
    let bound = split_kl(&components_mc_upper, segments, kl_div, n, delta)?;
    Ok(SplitKlStatement {
        components: components.to_vec(),
        components_mc_upper,
        components_mc,
        edges: segments.edges().to_vec(),
        epsilon: split_kl_epsilon(kl_div, n, k, delta)?,
        bound,
    })
}

/// What one stage of the recursion measured.
#[derive(Debug, Clone, PartialEq)]
pub enum StageMeasure {
    /// The first statement: the posterior's own loss against its prior.
    Loss {
        /// MC estimate of the loss on U_s.
        loss: f64,
        /// The spread of its draws (None with one draw per unit).
        pairs: Option<mc::DrawPairs>,
    },
    /// A later statement: segment means of the excess loss Δ = ℓ_t − γ ℓ_{t−1} on U_t.
    Excess {
        /// Segment means Ẑ_j of Δ.
        components: Vec<f64>,
        /// The spread of each segment's draws (None with one draw per unit).
        pairs: Option<Vec<mc::DrawPairs>>,
    },
}

/// Inputs of one statement of the recursion.
#[derive(Debug, Clone, PartialEq)]
pub struct StageInput {
    /// What was measured.
    pub measure: StageMeasure,
    /// KL(ρ_t‖ρ_{t−1}) (or against π for the first statement).
    pub kl: f64,
    /// Units in the bound sample U_t.
    pub n: usize,
    /// Independent loss evaluations behind the MC estimate (n·m for m draws per unit).
    pub draws: usize,
}

/// One statement of the recursion: its ingredients, E_t (None for the first) and B_t.
#[derive(Debug, Clone, PartialEq)]
pub struct StageBound {
    /// PAC-Bayes-kl ingredients (first statement).
    pub kl_statement: Option<KlStatement>,
    /// Split-kl ingredients (later statements).
    pub split_statement: Option<SplitKlStatement>,
    /// E_t, the excess-loss bound; None for the first statement.
    pub e_t: Option<f64>,
    /// B_t = E_t + γ B_{t−1} (B_1 = the PAC-Bayes-kl bound).
    pub b_t: f64,
}

/// Recursive PAC-Bayes (Wu et al. 2024): B_1 = PAC-Bayes-kl, B_t = E_t + γ B_{t−1} with E_t
/// the split-kl bound of the excess loss on `segments`. δ and δ_mc are split evenly over the
/// statements (and δ_mc over the K segments inside a split-kl statement), so with probability
/// ≥ 1 − δ − δ_mc every B_t holds at once; in particular L(ρ_T) ≤ B_T.
pub fn recursive(
    stages: &[StageInput],
    gamma: f64,
    segments: &Segments,
    delta: f64,
    delta_mc: Option<f64>,
) -> Result<Vec<StageBound>> {
    if stages.is_empty() {
        return Err(BoundError::Inconsistent(
            "the recursion needs at least one stage".into(),
        ));
    }
    check_delta("delta", delta)?;
    if let Some(d) = delta_mc {
        check_delta("delta_mc", d)?;
    }
    let t = stages.len() as f64;
    let (d, dmc) = (delta / t, delta_mc.map(|x| x / t));
    let mut out: Vec<StageBound> = Vec::with_capacity(stages.len());
    for (i, s) in stages.iter().enumerate() {
        let stage = match (&s.measure, out.last()) {
            (StageMeasure::Loss { loss, pairs }, None) => {
                let st = kl_statement((*loss, *pairs), s.kl, s.n, s.draws, d, dmc)?;
                StageBound {
                    b_t: st.bound,
                    kl_statement: Some(st),
                    split_statement: None,
                    e_t: None,
                }
            }
            (StageMeasure::Excess { components, pairs }, Some(prev)) => {
                let st = split_kl_statement(
                    (components, pairs.as_deref()),
                    segments,
                    s.kl,
                    s.n,
                    s.draws,
                    d,
                    dmc,
                )?;
                let e_t = st.bound;
                StageBound {
                    b_t: e_t + gamma * prev.b_t,
                    kl_statement: None,
                    split_statement: Some(st),
                    e_t: Some(e_t),
                }
            }
            _ => {
                return Err(BoundError::Inconsistent(format!(
                    "stage {}: the first statement measures the loss, later ones the excess loss",
                    i + 1
                )));
            }
        };
        out.push(stage);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// kl inverses are inverses: kl⁻¹±(q, ε) is the outermost p with kl(q‖p) ≤ ε.
    #[test]
    fn kl_inverse_roundtrip() {
        for &q in &[0.01, 0.2, 0.5, 0.77] {
            for &eps in &[1e-6, 1e-3, 0.05, 0.3] {
                let up = kl_inv_upper(q, eps).unwrap();
                let lo = kl_inv_lower(q, eps).unwrap();
                assert!(up >= q && lo <= q);
                // The returned p is feasible, and moving it outwards by 1e-12 relative is not.
                assert!(kl(q, up).unwrap() <= eps && kl(q, lo).unwrap() <= eps);
                if up < 1.0 {
                    assert!(kl(q, (up * (1.0 + 1e-12)).min(1.0)).unwrap() > eps);
                }
                if lo > 0.0 {
                    assert!(kl(q, lo * (1.0 - 1e-12)).unwrap() > eps);
                }
            }
        }
    }

    /// Bad arguments are errors, not panics or NaNs.
    #[test]
    fn invalid_arguments_are_errors() {
        assert!(kl(f64::NAN, 0.5).is_err());
        assert!(kl(1.5, 0.5).is_err());
        assert!(kl_inv_upper(-0.1, 0.1).is_err());
        assert!(kl_inv_upper(0.1, f64::NAN).is_err());
        assert!(pac_bayes_kl(0.1, 1.0, 0, 0.05).is_err());
        assert!(pac_bayes_kl(0.1, 1.0, 10, 0.0).is_err());
        assert!(pac_bayes_kl(0.1, 1.0, 10, 1.0).is_err());
        assert!(pac_bayes_kl(0.1, -1.0, 10, 0.5).is_err());
        assert!(mc_upper(0.1, 0, 0.01).is_err());
        assert!(Segments::new(vec![0.0, 0.0]).is_err());
        assert!(recursive(&[], 0.5, &Segments::excess(0.5).unwrap(), 0.05, None).is_err());
    }

    /// ξ(n) agrees with the defining sum evaluated directly in f64 for small n, lies in
    /// [√n, 2√n], and follows its expansion √(πn/2) + 2/3 + O(1/√n) (within 1/√n from
    /// n = 100 on).
    #[test]
    fn maurer_xi_matches_definition_and_brackets() {
        for n in 1usize..=40 {
            let nf = n as f64;
            let mut direct = 0.0;
            let mut c = 1.0f64; // C(n, k)
            for k in 0..=n {
                if k > 0 {
                    c = c * (n - k + 1) as f64 / k as f64;
                }
                let p = k as f64 / nf;
                direct += c * p.powi(k as i32) * (1.0 - p).powi((n - k) as i32);
            }
            let x = xi(n).unwrap();
            assert!(
                (x - direct).abs() <= 1e-12 * direct,
                "n={n}: {x} vs {direct}"
            );
        }
        for &n in &[1usize, 2, 3, 7, 100, 1000, 12345, 1_000_000] {
            let (x, r) = (xi(n).unwrap(), (n as f64).sqrt());
            assert!(x >= r && x <= 2.0 * r, "n={n}: ξ = {x}");
            if n >= 100 {
                let asym = (std::f64::consts::PI * n as f64 / 2.0).sqrt() + 2.0 / 3.0;
                assert!((x - asym).abs() < 1.0 / r, "n={n}: {x} vs {asym}");
            }
        }
        assert!(xi(0).is_err());
        let t = std::time::Instant::now();
        let x = xi(1_000_000).unwrap();
        eprintln!("ξ(10⁶) = {x} in {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }

    /// The split-kl decomposition is exact: b_0 + Σ α_j Z_j = z on [b_0, b_K].
    #[test]
    fn segments_decompose_exactly() {
        let s = Segments::excess_uniform(0.5, 5).unwrap();
        for i in 0..=30 {
            let z = -0.5 + 1.5 * i as f64 / 30.0;
            let zs: Vec<f64> = s.decompose(z).collect();
            assert!((s.recombine(&zs) - z).abs() < 1e-12);
        }
    }
}
