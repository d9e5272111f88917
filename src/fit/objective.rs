//! The objectives' arithmetic, in f64 on the CPU: the binary kl and its upper inverse, the
//! value of J from per-point losses and the KL, and the exact derivatives ∂J/∂ℓ_i and ∂J/∂KL
//! (implicit-function gradients through kl⁻¹⁺). The network's gradient is then obtained by
//! back-propagating Σ_i (∂J/∂ℓ_i)(∂ℓ_i/∂f_i)·f_i through burn and adding (∂J/∂KL)·∇KL,
//! which equals ∇J: it is the same chain rule as building
//! J = p* + a·(q − q.detach()) + b·(ε − ε.detach()) on the tape, without putting the scalar
//! part on the tape.

use super::{FitError, Objective};

/// Binary kl(q‖p) = q ln(q/p) + (1−q) ln((1−q)/(1−p)), with 0 ln 0 = 0; +∞ where p ∈ {0,1}
/// and q ≠ p.
pub(crate) fn kl_bin(q: f64, p: f64) -> f64 {
    let a = if q > 0.0 {
        if p <= 0.0 {
            return f64::INFINITY;
        }
        q * (q / p).ln()
    } else {
        0.0
    };
    let b = if q < 1.0 {
        if p >= 1.0 {
            return f64::INFINITY;
        }
        (1.0 - q) * ((1.0 - q) / (1.0 - p)).ln()
    } else {
        0.0
    };
    a + b
}

/// kl⁻¹⁺(q, ε) = max{p ∈ [q,1] : kl(q‖p) ≤ ε}, by bisection to 1e-13 (returns the upper end
/// of the final bracket, so the result is never below the exact value by more than rounding).
pub(crate) fn kl_inv_upper(q: f64, eps: f64) -> f64 {
    let q = q.clamp(0.0, 1.0);
    if eps <= 0.0 || q >= 1.0 {
        return q;
    }
    let (mut lo, mut hi) = (q, 1.0f64);
    for _ in 0..200 {
        if hi - lo <= 1e-13 {
            break;
        }
        let mid = 0.5 * (lo + hi);
        if kl_bin(q, mid) > eps {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// Implicit derivatives of p* = kl⁻¹⁺(q, ε): (∂p*/∂q, ∂p*/∂ε).
///
/// q is clamped to [1e-12, 1 − 1e-12] for the derivative (∂kl/∂q diverges logarithmically at
/// q = 0); where p* − q is below rounding the derivative of the Pinsker form q + √(ε/2) is used.
pub(crate) fn kl_inv_upper_grad(q: f64, eps: f64, p: f64) -> (f64, f64) {
    const T: f64 = 1e-12;
    let qc = q.clamp(T, 1.0 - T);
    let pc = p.clamp(T, 1.0 - T);
    if pc - qc <= 1e-14 {
        return (1.0, 0.25 / (eps.max(1e-300) / 2.0).sqrt());
    }
    let dq = (qc / pc).ln() - ((1.0 - qc) / (1.0 - pc)).ln();
    let dp = (pc - qc) / (pc * (1.0 - pc));
    (-dq / dp, 1.0 / dp)
}

/// Checks an objective's constants; the error names the argument.
pub(crate) fn validate(obj: &Objective) -> Result<(), FitError> {
    let bad = |name, reason: &str| {
        Err(FitError::InvalidArgument {
            name,
            reason: reason.into(),
        })
    };
    let (n, delta, gamma) = match *obj {
        Objective::Gibbs => return Ok(()),
        Objective::McAllester { n_bound, delta } | Objective::KlInverse { n_bound, delta } => {
            (n_bound, delta, None)
        }
        Objective::SplitKlPinsker {
            gamma,
            n_bound,
            delta,
        } => (n_bound, delta, Some((gamma, false))),
        Objective::SplitKlInverse {
            gamma,
            n_bound,
            delta,
        } => (n_bound, delta, Some((gamma, true))),
    };
    if n == 0 {
        return bad("objective.n_bound", "must be ≥ 1");
    }
    if !(delta > 0.0 && delta < 1.0) {
        return bad("objective.delta", "must lie in (0, 1)");
    }
    if let Some((g, strict)) = gamma
        && (!g.is_finite() || g < 0.0 || (strict && g == 0.0))
    {
        return bad(
            "objective.gamma",
            if strict {
                "must be finite and > 0"
            } else {
                "must be finite and ≥ 0"
            },
        );
    }
    Ok(())
}

/// J and ∂J/∂KL for one evaluation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Eval {
    /// The objective's value.
    pub value: f64,
    /// ∂J/∂KL.
    pub d_kl: f64,
}

/// Evaluates J on per-point losses `loss` (ℓ_i ∈ [0,1]), reference losses `ref_loss` (the
/// split objectives; ℓ_i of an independent reference draw), and `kl`. If `d_loss` is given it
/// receives ∂J/∂ℓ_i (same length as `loss`).
pub(crate) fn evaluate(
    obj: &Objective,
    loss: &[f64],
    ref_loss: Option<&[f64]>,
    kl: f64,
    d_loss: Option<&mut [f64]>,
) -> Eval {
    let b = loss.len().max(1) as f64;
    // The minibatch mean L̂ = Σ ℓ_i / B, which the split objectives do not use.
    let mean = || loss.iter().sum::<f64>() / b;
    let refl = ref_loss.unwrap_or(&[]);
    let uniform = |d_loss: Option<&mut [f64]>, g: f64| {
        if let Some(d) = d_loss {
            d.fill(g);
        }
    };
    match *obj {
        Objective::Gibbs => {
            uniform(d_loss, 1.0 / b);
            Eval {
                value: mean(),
                d_kl: 0.0,
            }
        }
        Objective::McAllester { n_bound, delta } => {
            uniform(d_loss, 1.0 / b);
            mcallester(mean(), kl, n_bound as f64, delta)
        }
        Objective::KlInverse { n_bound, delta } => {
            let (eval, d_mean) = kl_inverse(mean(), kl, n_bound as f64, delta);
            uniform(d_loss, d_mean / b);
            eval
        }
        Objective::SplitKlPinsker {
            gamma,
            n_bound,
            delta,
        } => {
            // ∂(ẑ⁺ − ẑ⁻)/∂ℓ_i = 1/B for Δ_i ≠ 0 (and the same subgradient at Δ_i = 0).
            uniform(d_loss, 1.0 / b);
            split_kl_pinsker(loss, refl, gamma, kl, n_bound as f64, delta)
        }
        Objective::SplitKlInverse {
            gamma,
            n_bound,
            delta,
        } => split_kl_inverse(loss, refl, gamma, kl, n_bound as f64, delta, d_loss),
    }
}

/// McAllester: J = L̂ + √r, r = (KL + ln(2√n/δ))/(2n); ∂J/∂KL = 1/(4n√r).
fn mcallester(mean: f64, kl: f64, n: f64, delta: f64) -> Eval {
    let r = ((kl + (2.0 * n.sqrt() / delta).ln()) / (2.0 * n)).max(0.0);
    Eval {
        value: mean + r.sqrt(),
        d_kl: 1.0 / (4.0 * n * r.sqrt().max(1e-300)),
    }
}

/// PAC-Bayes-kl: J = kl⁻¹⁺(L̂, ε), ε = (KL + ln(2√n/δ))/n. Returns J with ∂J/∂KL = (∂p*/∂ε)/n,
/// and ∂J/∂L̂ = ∂p*/∂q.
fn kl_inverse(mean: f64, kl: f64, n: f64, delta: f64) -> (Eval, f64) {
    let eps = ((kl + (2.0 * n.sqrt() / delta).ln()) / n).max(0.0);
    let p = kl_inv_upper(mean, eps);
    let (a, bb) = kl_inv_upper_grad(mean, eps, p);
    (
        Eval {
            value: p,
            d_kl: bb / n,
        },
        a,
    )
}

/// Split-kl with Pinsker on the excess Δ_i = ℓ_i − γ·ℓ'_i split at 0:
/// J = ẑ⁺ + √r − (ẑ⁻ − γ√r), ẑ^± the means of max(±Δ_i, 0), r = (KL + ln(4√n/δ))/(2n);
/// ∂J/∂KL = (1 + γ)/(4n√r).
fn split_kl_pinsker(loss: &[f64], refl: &[f64], gamma: f64, kl: f64, n: f64, delta: f64) -> Eval {
    let b = loss.len().max(1) as f64;
    let (mut zp, mut zm) = (0.0, 0.0);
    for (l, r) in loss.iter().zip(refl) {
        let delta_i = l - gamma * r;
        zp += delta_i.max(0.0);
        zm += (-delta_i).max(0.0);
    }
    zp /= b;
    zm /= b;
    let r = ((kl + (4.0 * n.sqrt() / delta).ln()) / (2.0 * n)).max(0.0);
    Eval {
        value: zp + r.sqrt() - zm + gamma * r.sqrt(),
        d_kl: (1.0 + gamma) / (4.0 * n * r.sqrt().max(1e-300)),
    }
}

/// Split-kl on the excess Δ_i = ℓ_i − γ·ℓ'_i ∈ [−γ, 1] in two segments:
/// J = −γ + γ·kl⁻¹⁺(Ẑ₁, ε) + kl⁻¹⁺(Ẑ₂, ε), Ẑ₁ the mean of clip((Δ_i + γ)/γ, 0, 1), Ẑ₂ of
/// clip(Δ_i, 0, 1), ε = (KL + ln(4√n/δ))/n. Writes ∂J/∂ℓ_i into `d_loss` when given.
fn split_kl_inverse(
    loss: &[f64],
    refl: &[f64],
    gamma: f64,
    kl: f64,
    n: f64,
    delta: f64,
    d_loss: Option<&mut [f64]>,
) -> Eval {
    let b = loss.len().max(1) as f64;
    let (mut z1, mut z2) = (0.0, 0.0);
    for (l, r) in loss.iter().zip(refl) {
        let delta_i = l - gamma * r;
        z1 += ((delta_i + gamma) / gamma).clamp(0.0, 1.0);
        z2 += delta_i.clamp(0.0, 1.0);
    }
    z1 /= b;
    z2 /= b;
    let eps = ((kl + (2.0 * 2.0 * n.sqrt() / delta).ln()) / n).max(0.0);
    let p1 = kl_inv_upper(z1, eps);
    let p2 = kl_inv_upper(z2, eps);
    let (a1, b1) = kl_inv_upper_grad(z1, eps, p1);
    let (a2, b2) = kl_inv_upper_grad(z2, eps, p2);
    if let Some(d) = d_loss {
        // ∂Ẑ₁/∂ℓ_i = 1[−γ < Δ_i < 0]/(γB), ∂Ẑ₂/∂ℓ_i = 1[0 < Δ_i < 1]/B.
        for ((di, l), r) in d.iter_mut().zip(loss).zip(refl) {
            let delta_i = l - gamma * r;
            let mut g = 0.0;
            if delta_i > -gamma && delta_i < 0.0 {
                g += gamma * a1 / (gamma * b);
            }
            if delta_i > 0.0 && delta_i < 1.0 {
                g += a2 / b;
            }
            *di = g;
        }
    }
    Eval {
        value: -gamma + gamma * p1 + p2,
        d_kl: (gamma * b1 + b2) / n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// kl⁻¹⁺ inverts kl, and the implicit derivatives match central finite differences.
    #[test]
    fn kl_inverse_and_its_gradient() {
        for &(q, eps) in &[(0.1, 0.05), (0.4, 0.01), (0.02, 0.3), (0.7, 0.002)] {
            let p = kl_inv_upper(q, eps);
            assert!(
                p > q && (kl_bin(q, p) - eps).abs() < 1e-9,
                "q={q} eps={eps} p={p}"
            );
            let (a, b) = kl_inv_upper_grad(q, eps, p);
            let h = 1e-6;
            let fa = (kl_inv_upper(q + h, eps) - kl_inv_upper(q - h, eps)) / (2.0 * h);
            let fb = (kl_inv_upper(q, eps + h) - kl_inv_upper(q, eps - h)) / (2.0 * h);
            assert!((a - fa).abs() < 1e-4 * fa.abs().max(1.0), "a {a} vs {fa}");
            assert!((b - fb).abs() < 1e-4 * fb.abs().max(1.0), "b {b} vs {fb}");
        }
    }
}
