//! Bounds on the mean, a rate or the CVaR of one fixed sample of \[0,1\] (or \[0, b\])
//! values: kl-Chernoff, Hoeffding, Anderson (DKW), Clopper–Pearson and the CVaR bound of
//! Thomas & Learned-Miller. No learning and no posterior: the sample is the data.

use super::{
    BoundError, Result, check_count, check_delta, check_nonneg, check_unit, kl_inv_lower, mc_upper,
};

/// δ for a construction built on the one-sided DKW inequality with Massart's constant,
/// P(sup_x (F̂_n(x) − F(x)) > ε) ≤ e^{−2nε²}, which is proved for e^{−2nε²} ≤ 1/2: δ ∈ (0, 1/2].
fn check_delta_dkw(name: &'static str, v: f64) -> Result<f64> {
    if v.is_finite() && v > 0.0 && v <= 0.5 {
        Ok(v)
    } else {
        Err(BoundError::InvalidArgument {
            name,
            value: v,
            expected: "a number in (0, 1/2] (the DKW inequality with Massart's constant)",
        })
    }
}

/// The DKW band width ε = √(ln(1/δ)/(2n)).
fn dkw_epsilon(n: f64, delta: f64) -> f64 {
    ((1.0 / delta).ln() / (2.0 * n)).sqrt()
}

/// The values of `xs` (at least one) checked to lie in \[0,1\], in the given order.
fn checked_unit(name: &'static str, xs: &[f64]) -> Result<Vec<f64>> {
    check_count("n", xs.len())?;
    xs.iter().map(|&x| check_unit(name, x)).collect()
}

/// The values of `xs` checked to lie in \[0,1\], sorted ascending.
fn sorted_unit(name: &'static str, xs: &[f64]) -> Result<Vec<f64>> {
    let mut v = checked_unit(name, xs)?;
    v.sort_by(f64::total_cmp);
    Ok(v)
}

/// Mean of the empirical distribution of `sorted` (ascending, each atom of mass 1/n) after
/// the top mass ε is removed and put at 0: Σ_i x_(i) · min(1/n, max(0, 1 − ε − (i−1)/n)).
fn mean_without_top_mass(sorted: &[f64], eps: f64) -> f64 {
    let w = 1.0 / sorted.len() as f64;
    let mut budget = 1.0 - eps.min(1.0);
    let mut acc = 0.0;
    for &x in sorted {
        if budget <= 0.0 {
            break;
        }
        acc += w.min(budget) * x;
        budget -= w;
    }
    acc
}

/// Anderson's (1969) lower bound on the mean of n i.i.d. \[0,1\] variables: with
/// ε = √(ln(1/δ)/(2n)), move mass ε of the empirical distribution from its largest values to
/// 0 and take the mean. By the one-sided DKW inequality (Massart's constant) the true CDF lies
/// above F̂_n − ε with probability ≥ 1 − δ, and this distribution is the smallest in that band,
/// so E X ≥ the value. Needs δ ≤ 1/2.
pub fn mean_lower_anderson(xs: &[f64], delta: f64) -> Result<f64> {
    let sorted = sorted_unit("x", xs)?;
    let delta = check_delta_dkw("delta", delta)?;
    Ok(mean_without_top_mass(
        &sorted,
        dkw_epsilon(sorted.len() as f64, delta),
    ))
}

/// Anderson's upper bound on a \[0,1\] mean: 1 − [`mean_lower_anderson`] of 1 − x (mass ε
/// moved from the smallest values to 1). Needs δ ≤ 1/2.
pub fn mean_upper_anderson(xs: &[f64], delta: f64) -> Result<f64> {
    let flipped: Vec<f64> = checked_unit("x", xs)?.iter().map(|x| 1.0 - x).collect();
    Ok(1.0 - mean_lower_anderson(&flipped, delta)?)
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

/// Truncation c of the bets: λ_t(m) ≤ c/m, so every capital factor is ≥ 1 − c > 0
/// (Waudby-Smith & Ramdas suggest c = 1/2 or 3/4; 3/4 lets the capital grow faster when the
/// data sit far from the ends of \[0,1\], e.g. differences of two policies' returns).
pub const BETTING_TRUNCATION: f64 = 0.75;

/// Predictable plug-in bets λ̇_1..λ̇_n for a fixed sample size n (Waudby-Smith & Ramdas 2024,
/// eq. (26)–(27) with the fixed-n rate): μ̂_t = (1/2 + Σ_{i≤t} x_i)/(t + 1),
/// σ̂²_t = (1/4 + Σ_{i≤t} (x_i − μ̂_i)²)/(t + 1) and λ̇_t = √(2 ln(1/δ) / (n σ̂²_{t−1})).
/// λ̇_t uses x_1..x_{t−1} only.
fn plug_in_bets(xs: &[f64], delta: f64) -> Vec<f64> {
    let n = xs.len() as f64;
    let log_inv_delta = (1.0 / delta).ln();
    let (mut sum_x, mut sum_sq) = (0.0, 0.0);
    let mut bets = Vec::with_capacity(xs.len());
    for (i, &x) in xs.iter().enumerate() {
        let t = i as f64; // x_1..x_t seen so far, t = i
        let var = (0.25 + sum_sq) / (t + 1.0);
        bets.push((2.0 * log_inv_delta / (n * var)).sqrt());
        sum_x += x;
        let mu = (0.5 + sum_x) / (t + 2.0);
        sum_sq += (x - mu) * (x - mu);
    }
    bets
}

/// ln sup_{t≤n} K_t(m) with K_t(m) = Π_{i≤t} (1 + λ_i(m)(x_i − m)), λ_i(m) = min(λ̇_i, c/m).
fn log_max_capital(xs: &[f64], bets: &[f64], m: f64) -> f64 {
    let cap = if m > 0.0 {
        BETTING_TRUNCATION / m
    } else {
        f64::INFINITY
    };
    let (mut log_k, mut best) = (0.0f64, 0.0f64);
    for (&x, &b) in xs.iter().zip(bets) {
        log_k += (b.min(cap) * (x - m)).ln_1p();
        best = best.max(log_k);
    }
    best
}

/// Hedged-capital betting lower bound on the mean of n i.i.d. \[0,1\] variables
/// (Waudby-Smith & Ramdas, JRSS-B 2024), one-sided, in the order the sample is given:
/// for a candidate mean m the capital K_t(m) = Π_{i≤t} (1 + λ_i(m)(x_i − m)) with the
/// predictable plug-in bets λ_i(m) = min(λ̇_i, c/m) (`plug_in_bets`, c = 3/4) is a
/// non-negative martingale when E X = m, so by Ville's inequality
/// P(sup_{t≤n} K_t(E X) ≥ 1/δ) ≤ δ. Every factor is non-increasing in m, so the rejected
/// means {m : sup_t K_t(m) ≥ 1/δ} form an interval [0, m*); m* is found by bisection and the
/// returned value is the largest rejected m found (≤ m*, the valid side). With probability
/// ≥ 1 − δ, E X ≥ the value. Valid for every δ ∈ (0, 1).
pub fn mean_lower_betting(xs: &[f64], delta: f64) -> Result<f64> {
    let xs = checked_unit("x", xs)?;
    let delta = check_delta("delta", delta)?;
    let bets = plug_in_bets(&xs, delta);
    let threshold = (1.0 / delta).ln();
    let rejected = |m: f64| log_max_capital(&xs, &bets, m) >= threshold;
    if !rejected(0.0) {
        return Ok(0.0);
    }
    // m = 1 is never rejected: every factor is 1 + λ(x − 1) ≤ 1.
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid == lo || mid == hi {
            break;
        }
        if rejected(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(lo)
}

/// Betting upper bound on a \[0,1\] mean: 1 − [`mean_lower_betting`] of 1 − x (the capital
/// that bets on the mean being lower). Valid for every δ ∈ (0, 1).
pub fn mean_upper_betting(xs: &[f64], delta: f64) -> Result<f64> {
    let flipped: Vec<f64> = checked_unit("x", xs)?.iter().map(|x| 1.0 - x).collect();
    Ok(1.0 - mean_lower_betting(&flipped, delta)?)
}

/// A bound on a \[0,1\] mean that is the tighter of Anderson's and the betting bound, each
/// at δ/2 (union bound: both hold at once with probability ≥ 1 − δ, so the tighter does).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanBound {
    /// The bound: max (lower) or min (upper) of the two.
    pub value: f64,
    /// Anderson's bound at δ/2.
    pub anderson: f64,
    /// The hedged-capital betting bound at δ/2.
    pub betting: f64,
    /// The δ of each part, δ/2.
    pub part_delta: f64,
}

/// Lower bound on a \[0,1\] mean at δ: max([`mean_lower_anderson`](x, δ/2),
/// [`mean_lower_betting`](x, δ/2)). Valid for every δ ∈ (0, 1) (δ/2 < 1/2 as Anderson needs).
pub fn mean_lower_bound(xs: &[f64], delta: f64) -> Result<MeanBound> {
    let part_delta = check_delta("delta", delta)? / 2.0;
    let anderson = mean_lower_anderson(xs, part_delta)?;
    let betting = mean_lower_betting(xs, part_delta)?;
    Ok(MeanBound {
        value: anderson.max(betting),
        anderson,
        betting,
        part_delta,
    })
}

/// Upper bound on a \[0,1\] mean at δ: min([`mean_upper_anderson`](x, δ/2),
/// [`mean_upper_betting`](x, δ/2)).
pub fn mean_upper_bound(xs: &[f64], delta: f64) -> Result<MeanBound> {
    let part_delta = check_delta("delta", delta)? / 2.0;
    let anderson = mean_upper_anderson(xs, part_delta)?;
    let betting = mean_upper_betting(xs, part_delta)?;
    Ok(MeanBound {
        value: anderson.min(betting),
        anderson,
        betting,
        part_delta,
    })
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

/// Exact Clopper–Pearson lower bound on a probability: the p with P(Bin(n, p) ≥ k) = δ, i.e.
/// 1 − [`clopper_pearson_upper`]`(n − k, n, δ)`; 0 when k = 0. With probability ≥ 1−δ, the
/// true rate is ≥ this value.
pub fn clopper_pearson_lower(k: usize, n: usize, delta: f64) -> Result<f64> {
    check_count("n", n)?;
    if k > n {
        return Err(BoundError::Inconsistent(format!(
            "{k} successes out of n = {n}"
        )));
    }
    Ok(1.0 - clopper_pearson_upper(n - k, n, delta)?)
}

/// CVaR_α upper bound of Thomas & Learned-Miller (2019) for losses in [0, b]: with
/// ε = √(ln(1/δ)/(2n)) (one-sided DKW, Massart's constant), move mass ε of the empirical
/// distribution from its lowest values to b and take the CVaR_α (the mean of the worst α
/// fraction) of the result. With probability ≥ 1−δ, CVaR_α(X) ≤ this value. Needs δ ≤ 1/2.
pub fn cvar_upper(losses: &[f64], alpha: f64, upper: f64, delta: f64) -> Result<f64> {
    let nf = check_count("n", losses.len())?;
    let delta = check_delta_dkw("delta", delta)?;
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
    let eps = dkw_epsilon(nf, delta);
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

    /// Anderson's bounds: below (above) the sample mean by at most ε, equal to it as n → ∞
    /// with δ fixed, and refused for δ > 1/2.
    #[test]
    fn anderson_shape_and_domain() {
        let xs: Vec<f64> = (0..200).map(|i| ((i * 37) % 101) as f64 / 100.0).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let lo = mean_lower_anderson(&xs, 0.05).unwrap();
        let hi = mean_upper_anderson(&xs, 0.05).unwrap();
        let eps = (20f64.ln() / 400.0).sqrt();
        assert!(lo < mean && lo >= mean - eps - 1e-12, "{lo} {mean}");
        assert!(hi > mean && hi <= mean + eps + 1e-12, "{hi} {mean}");
        assert!(mean_lower_anderson(&xs, 0.6).is_err());
        assert!(mean_lower_anderson(&[1.5], 0.1).is_err());
        assert!(mean_lower_anderson(&[], 0.1).is_err());
        assert!(cvar_upper(&xs, 0.1, 1.0, 0.6).is_err());
        assert!(clopper_pearson_upper(3, 2, 0.05).is_err());
        assert!(cvar_upper(&[], 0.1, 1.0, 0.05).is_err());
        assert!(cvar_upper(&[0.5], 0.0, 1.0, 0.05).is_err());
    }
}
