//! The Monte-Carlo correction of a PAC-Bayes statement: from the MC estimate of a posterior's
//! empirical loss (m posterior draws per unit) to an upper bound on the exact empirical loss,
//! either by the kl-Chernoff bound alone or, when the draws come in pairs, also by an
//! empirical Bernstein bound that pays for the draws' own spread rather than for the worst
//! spread a \[0,1\] mean could have.
//!
//! The setting: given the bound sample, N = n·m independent values X_k ∈ \[0,1\] (the unit
//! losses of n units under m independent posterior draws each), with E X̄ = L̂ the exact
//! empirical (Gibbs) loss. The values are independent but not identically distributed (each
//! unit has its own mean μ_i and variance v_i); every bound below holds for that case.

use super::{Result, check_count, check_delta, check_unit, kl_inv_upper, mc_upper};

/// The spread of the draws behind an MC mean, from independent pairs of draws of the same
/// unit: draws 2j and 2j+1 of every unit (j < ⌊m/2⌋) give D = (X_a − X_b)²/2, an unbiased
/// estimate of that unit's variance v_i with 2D ∈ \[0, 1\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrawPairs {
    /// The mean D̄ of the halved squared differences over all pairs.
    pub mean_half_sq_diff: f64,
    /// The number of pairs, n·⌊m/2⌋.
    pub pairs: usize,
}

/// An MC correction and what it was made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct McUpper {
    /// The upper bound on the exact empirical loss: `kl`, or the smaller of `kl` and
    /// `bernstein` when the draws came in pairs.
    pub value: f64,
    /// kl⁻¹⁺(X̄, ln(1/δ_kl)/N), at δ_kl = δ_mc without pairs and δ_mc/2 with them.
    pub kl: f64,
    /// X̄ + t (empirical Bernstein, see [`mc_upper_paired`]), when the draws came in pairs.
    pub bernstein: Option<f64>,
    /// v̄⁺, the upper bound on the draws' mean variance that `bernstein` used.
    pub variance_upper: Option<f64>,
}

/// The MC correction at δ_mc of an MC mean `emp` of `draws` = N values.
///
/// Without pairs (one draw per unit, or `pairs` = None): kl⁻¹⁺(X̄, ln(1/δ_mc)/N), as
/// [`mc_upper`]. With pairs: the smaller of two bounds on the complement of three events of
/// total probability δ_mc:
/// - kl⁻¹⁺(X̄, ln(2/δ_mc)/N) (fails with probability ≤ δ_mc/2);
/// - v̄ = (1/N)Σ_k Var X_k ≤ v̄⁺ = ½ kl⁻¹⁺(2D̄, ln(4/δ_mc)/P) over the P independent pairs
///   (kl-Chernoff for the \[0,1\] values 2D, whose means average to 2v̄; fails with
///   probability ≤ δ_mc/4);
/// - Bernstein's inequality for the independent Y_k = E X_k − X_k ≤ 1:
///   P(Ȳ ≥ t) ≤ exp(−N t²/(2v̄ + 2t/3)), so with L = ln(4/δ_mc) and
///   t = L/(3N) + √((L/(3N))² + 2v̄⁺L/N), L̂ ≤ X̄ + t (fails with probability ≤ δ_mc/4).
///
/// Which bound is used is fixed by the configuration (m ≥ 2 gives pairs), never by the data.
pub fn mc_upper_paired(
    emp: f64,
    draws: usize,
    pairs: Option<DrawPairs>,
    delta_mc: f64,
) -> Result<McUpper> {
    let emp = check_unit("emp", emp)?;
    let n = check_count("draws", draws)?;
    let delta_mc = check_delta("delta_mc", delta_mc)?;
    let Some(p) = pairs.filter(|p| p.pairs > 0) else {
        let kl = mc_upper(emp, draws, delta_mc)?;
        return Ok(McUpper {
            value: kl,
            kl,
            bernstein: None,
            variance_upper: None,
        });
    };
    let two_d = check_unit("2·mean_half_sq_diff", 2.0 * p.mean_half_sq_diff)?;
    // kl⁻¹⁺(X̄, ln(2/δ_mc)/N): `mc_upper` at δ_mc/2 (1/(δ_mc/2) and 2/δ_mc round alike).
    let kl = mc_upper(emp, draws, delta_mc / 2.0)?;
    let l = (4.0 / delta_mc).ln();
    let variance_upper = 0.5 * kl_inv_upper(two_d, l / p.pairs as f64)?;
    let a = l / (3.0 * n);
    let t = a + (a * a + 2.0 * variance_upper * l / n).sqrt();
    let bernstein = (emp + t).min(1.0);
    Ok(McUpper {
        value: kl.min(bernstein),
        kl,
        bernstein: Some(bernstein),
        variance_upper: Some(variance_upper),
    })
}

/// [`DrawPairs`] of unit values laid out as `values[d·units + i]` (draw d of unit i, m
/// draws): pairs (2j, 2j+1) for j < ⌊m/2⌋. None when m < 2.
pub fn draw_pairs(values: &[f64], units: usize) -> Option<DrawPairs> {
    let m = values.len().checked_div(units)?;
    let pairs = units * (m / 2);
    if pairs == 0 {
        return None;
    }
    let sum: f64 = (0..m / 2)
        .flat_map(|j| {
            let a = &values[2 * j * units..(2 * j + 1) * units];
            let b = &values[(2 * j + 1) * units..(2 * j + 2) * units];
            a.iter().zip(b).map(|(x, y)| 0.5 * (x - y) * (x - y))
        })
        .sum();
    Some(DrawPairs {
        mean_half_sq_diff: sum / pairs as f64,
        pairs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Without pairs the correction is `mc_upper` to the bit; with pairs it is never above
    /// the kl bound at δ_mc/2, and far below it when the draws barely differ.
    #[test]
    fn paired_correction_is_the_smaller_bound() {
        let plain = mc_upper_paired(0.007, 83_050, None, 0.01).unwrap();
        assert_eq!(plain.value, mc_upper(0.007, 83_050, 0.01).unwrap());
        assert_eq!(plain.bernstein, None);
        let tight = DrawPairs {
            mean_half_sq_diff: 1e-6,
            pairs: 41_525,
        };
        let p = mc_upper_paired(0.007, 83_050, Some(tight), 0.01).unwrap();
        assert!(p.value <= p.kl && p.value >= 0.007);
        assert!(
            p.value - 0.007 < 0.2 * (plain.value - 0.007),
            "{p:?} vs {plain:?}"
        );
        // Widely spread draws: Bernstein loses, the kl bound (at δ_mc/2) is used.
        let wide = DrawPairs {
            mean_half_sq_diff: 0.25,
            pairs: 500,
        };
        let w = mc_upper_paired(0.5, 1_000, Some(wide), 0.01).unwrap();
        assert_eq!(w.value, w.kl);
        assert!(w.kl > mc_upper(0.5, 1_000, 0.01).unwrap());
    }

    /// Pairs are taken within a unit, across consecutive draws.
    #[test]
    fn draw_pairs_pair_draws_of_the_same_unit() {
        // 3 draws of 2 units (rows = draws): only draws 0 and 1 pair up.
        let v = [0.1, 0.5, 0.3, 0.5, 0.9, 0.9];
        let p = draw_pairs(&v, 2).unwrap();
        assert_eq!(p.pairs, 2);
        let want = (0.5 * 0.2f64.powi(2) + 0.0) / 2.0;
        assert!((p.mean_half_sq_diff - want).abs() < 1e-15);
        assert_eq!(draw_pairs(&v[..2], 2), None);
        assert_eq!(draw_pairs(&[], 0), None);
    }
}
