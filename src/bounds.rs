//! PAC-Bayes and concentration-bound arithmetic on the \[0,1\] scale (pure f64, no I/O).
//!
//! Everything a certificate states is computed here from plain numbers (empirical means,
//! KL divergences, sample counts, confidence levels), so a reader can recompute each bound
//! from the ingredients the certificate prints. Invalid arguments are [`BoundError`]s,
//! never panics.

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

/// Complexity term of PAC-Bayes-kl: ε = (KL + ln(2√n/δ)) / n.
pub fn pac_bayes_epsilon(kl_div: f64, n: usize, delta: f64) -> Result<f64> {
    let kl_div = check_nonneg("kl", kl_div)?;
    let nf = check_count("n", n)?;
    let delta = check_delta("delta", delta)?;
    Ok((kl_div + (2.0 * nf.sqrt() / delta).ln()) / nf)
}

/// PAC-Bayes-kl (Seeger/Maurer): with probability ≥ 1−δ over an i.i.d. sample of size n,
/// for every posterior ρ, L(ρ) ≤ kl⁻¹⁺(L̂(ρ), (KL(ρ‖π) + ln(2√n/δ))/n).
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

/// One-sided kl-Chernoff lower bound on the mean of n i.i.d. \[0,1\] variables:
/// with probability ≥ 1−δ, E X ≥ kl⁻¹⁻(X̄, ln(1/δ)/n).
pub fn mean_lower_kl(mean: f64, n: usize, delta: f64) -> Result<f64> {
    let mean = check_unit("mean", mean)?;
    let nf = check_count("n", n)?;
    let delta = check_delta("delta", delta)?;
    kl_inv_lower(mean, (1.0 / delta).ln() / nf)
}

/// One-sided kl-Chernoff upper bound on the mean of n i.i.d. \[0,1\] variables (the test-set
/// bound): with probability ≥ 1−δ, E X ≤ kl⁻¹⁺(X̄, ln(1/δ)/n).
pub fn mean_upper_kl(mean: f64, n: usize, delta: f64) -> Result<f64> {
    mc_upper(mean, n, delta)
}

/// Hoeffding's lower bound on a \[0,1\] mean: X̄ − √(ln(1/δ)/(2n)) (never tighter than
/// [`mean_lower_kl`]; kept as a reference point).
pub fn mean_lower_hoeffding(mean: f64, n: usize, delta: f64) -> Result<f64> {
    let mean = check_unit("mean", mean)?;
    let nf = check_count("n", n)?;
    let delta = check_delta("delta", delta)?;
    Ok(mean - ((1.0 / delta).ln() / (2.0 * nf)).sqrt())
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

/// Complexity term of PAC-Bayes-split-kl with K segments: ε = (KL + ln(2K√n/δ)) / n.
pub fn split_kl_epsilon(kl_div: f64, n: usize, k: usize, delta: f64) -> Result<f64> {
    check_count("k", k)?;
    pac_bayes_epsilon(kl_div, n, delta / k as f64)
}

/// PAC-Bayes-split-kl (Wu & Seldin 2022): with probability ≥ 1−δ, for every ρ,
/// E_ρ Z ≤ b_0 + Σ_j α_j kl⁻¹⁺(Ẑ_j, (KL + ln(2K√n/δ))/n), given segment means Ẑ_j ∈ \[0,1\].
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
    /// (KL + ln(2√n/δ))/n.
    pub epsilon: f64,
    /// kl⁻¹⁺(loss_mc_upper, epsilon).
    pub bound: f64,
}

/// PAC-Bayes-kl with the Monte-Carlo correction applied first: `draws` = n·m independent
/// \[0,1\] loss evaluations behind `loss`; `delta_mc = None` skips the correction (exact L̂).
pub fn kl_statement(
    loss: f64,
    kl_div: f64,
    n: usize,
    draws: usize,
    delta: f64,
    delta_mc: Option<f64>,
) -> Result<KlStatement> {
    let loss = check_unit("loss", loss)?;
    let loss_mc_upper = match delta_mc {
        Some(d) => mc_upper(loss, draws, d)?,
        None => loss,
    };
    let epsilon = pac_bayes_epsilon(kl_div, n, delta)?;
    Ok(KlStatement {
        loss,
        loss_mc_upper,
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
    /// Segment edges b_0..b_K.
    pub edges: Vec<f64>,
    /// (KL + ln(2K√n/δ))/n.
    pub epsilon: f64,
    /// b_0 + Σ_j α_j kl⁻¹⁺(Ẑ_j^mc, ε).
    pub bound: f64,
}

/// PAC-Bayes-split-kl with each segment mean MC-corrected at δ_mc/K (`None`: no correction).
pub fn split_kl_statement(
    components: &[f64],
    segments: &Segments,
    kl_div: f64,
    n: usize,
    draws: usize,
    delta: f64,
    delta_mc: Option<f64>,
) -> Result<SplitKlStatement> {
    let k = segments.k();
    let components_mc_upper = components
        .iter()
        .map(|&c| match delta_mc {
            Some(d) => mc_upper(c, draws, d / k as f64),
            None => check_unit("component", c),
        })
        .collect::<Result<Vec<_>>>()?;
    let bound = split_kl(&components_mc_upper, segments, kl_div, n, delta)?;
    Ok(SplitKlStatement {
        components: components.to_vec(),
        components_mc_upper,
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
    },
    /// A later statement: segment means of the excess loss Δ = ℓ_t − γ ℓ_{t−1} on U_t.
    Excess {
        /// Segment means Ẑ_j of Δ.
        components: Vec<f64>,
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
            (StageMeasure::Loss { loss }, None) => {
                let st = kl_statement(*loss, s.kl, s.n, s.draws, d, dmc)?;
                StageBound {
                    b_t: st.bound,
                    kl_statement: Some(st),
                    split_statement: None,
                    e_t: None,
                }
            }
            (StageMeasure::Excess { components }, Some(prev)) => {
                let st = split_kl_statement(components, segments, s.kl, s.n, s.draws, d, dmc)?;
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

/// Regularized incomplete beta I_x(a, b) (statrs).
fn beta_reg(a: f64, b: f64, x: f64) -> f64 {
    statrs::function::beta::beta_reg(a, b, x)
}

/// Exact Clopper–Pearson upper bound on a probability: the p with
/// P(Bin(n, p) ≤ k) = δ, i.e. the (1−δ) quantile of Beta(k+1, n−k); 1 when k = n.
/// With probability ≥ 1−δ, the true rate is ≤ this value.
pub fn clopper_pearson_upper(k: usize, n: usize, delta: f64) -> Result<f64> {
    check_count("n", n)?;
    let delta = check_delta("delta", delta)?;
    if k > n {
        return Err(BoundError::Inconsistent(format!(
            "{k} successes out of n = {n}"
        )));
    }
    if k == n {
        return Ok(1.0);
    }
    // P(Bin(n,p) ≤ k) = I_{1−p}(n−k, k+1), decreasing in p.
    let cdf = |p: f64| beta_reg((n - k) as f64, k as f64 + 1.0, 1.0 - p);
    let (mut lo, mut hi) = (k as f64 / n as f64, 1.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid == lo || mid == hi {
            break;
        }
        if cdf(mid) > delta {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(hi)
}

/// CVaR_α upper bound of Thomas & Learned-Miller (2019) for losses in [0, b]: with
/// ε = √(ln(1/δ)/(2n)) (one-sided DKW, Massart's constant), move mass ε of the empirical
/// distribution from its lowest values to b and take the CVaR_α (the mean of the worst α
/// fraction) of the result. With probability ≥ 1−δ, CVaR_α(X) ≤ this value.
pub fn cvar_upper(losses: &[f64], alpha: f64, upper: f64, delta: f64) -> Result<f64> {
    let nf = check_count("n", losses.len())?;
    let delta = check_delta("delta", delta)?;
    if !(alpha.is_finite() && alpha > 0.0 && alpha <= 1.0) {
        return Err(BoundError::InvalidArgument {
            name: "alpha",
            value: alpha,
            expected: "a number in (0, 1]",
        });
    }
    check_nonneg("upper", upper)?;
    let mut xs = Vec::with_capacity(losses.len());
    for &x in losses {
        if !(x.is_finite() && (0.0..=upper).contains(&x)) {
            return Err(BoundError::InvalidArgument {
                name: "losses",
                value: x,
                expected: "values in [0, upper]",
            });
        }
        xs.push(x);
    }
    xs.sort_by(f64::total_cmp);
    let eps = ((1.0 / delta).ln() / (2.0 * nf)).sqrt();
    // Atoms (value, mass) of the shifted distribution, worst first: mass min(ε, 1) at b, then
    // the empirical atoms from the top down, with ε removed from the bottom.
    let mut remaining = alpha;
    let mut acc = 0.0;
    let top = eps.min(1.0);
    let take = top.min(remaining);
    acc += take * upper;
    remaining -= take;
    let mut budget = 1.0 - top; // empirical mass that survives the shift
    for &x in xs.iter().rev() {
        if remaining <= 0.0 || budget <= 0.0 {
            break;
        }
        let m = (1.0 / nf).min(budget).min(remaining);
        acc += m * x;
        remaining -= m;
        budget -= 1.0 / nf;
    }
    Ok(acc / alpha)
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
        assert!(clopper_pearson_upper(3, 2, 0.05).is_err());
        assert!(cvar_upper(&[], 0.1, 1.0, 0.05).is_err());
        assert!(cvar_upper(&[0.5], 0.0, 1.0, 0.05).is_err());
        assert!(Segments::new(vec![0.0, 0.0]).is_err());
        assert!(recursive(&[], 0.5, &Segments::excess(0.5).unwrap(), 0.05, None).is_err());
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

    /// Clopper–Pearson matches closed forms: k = 0 gives 1 − δ^{1/n}.
    #[test]
    fn clopper_pearson_zero_failures() {
        for &n in &[1usize, 10, 100] {
            let u = clopper_pearson_upper(0, n, 0.05).unwrap();
            let exact = 1.0 - 0.05f64.powf(1.0 / n as f64);
            assert!((u - exact).abs() < 1e-10, "{u} vs {exact}");
        }
        assert_eq!(clopper_pearson_upper(5, 5, 0.05).unwrap(), 1.0);
    }

    /// Clopper–Pearson is the exact binomial tail: P(Bin(n,u) ≤ k) = δ at the bound.
    #[test]
    fn clopper_pearson_is_binomial_tail() {
        let (k, n, d) = (7usize, 40usize, 0.025);
        let u = clopper_pearson_upper(k, n, d).unwrap();
        let mut cdf = 0.0;
        let mut c = 1.0f64; // C(n, i)
        for i in 0..=k {
            if i > 0 {
                c = c * (n - i + 1) as f64 / i as f64;
            }
            cdf += c * u.powi(i as i32) * (1.0 - u).powi((n - i) as i32);
        }
        assert!((cdf - d).abs() < 1e-9, "tail {cdf}");
    }

    /// The CVaR bound dominates the empirical CVaR and equals b when ε ≥ α.
    #[test]
    fn cvar_bound_shape() {
        let xs: Vec<f64> = (0..100).map(|i| i as f64 / 100.0).collect();
        let b = cvar_upper(&xs, 0.1, 1.0, 0.05).unwrap();
        let emp = xs[90..].iter().sum::<f64>() / 10.0;
        assert!(b > emp);
        // ε = √(ln 20 / 200) ≈ 0.122 > α = 0.1: all of the worst α mass sits at b.
        assert!((b - 1.0).abs() < 1e-12);
        let b2 = cvar_upper(&xs, 0.5, 1.0, 0.05).unwrap();
        assert!(b2 < 1.0 && b2 > xs[50..].iter().sum::<f64>() / 50.0);
    }
}
