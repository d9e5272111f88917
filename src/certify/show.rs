//! How numbers read in messages, advice and summaries: fixed decimals between a small
//! magnitude and 10⁹, scientific notation outside, so that a huge clip or reward scale, or a
//! tiny δ, prints a dozen characters instead of hundreds of digits (or a misleading 0.0).

use std::fmt;

/// `x` with `.1` decimals, or in scientific notation from 10⁹ on ([`Fixed`]).
pub fn raw(x: f64) -> Fixed {
    Fixed(x, 1)
}

/// A number with a fixed count of decimals, in scientific notation (`1.235e12`,
/// `3.000e-7`) from 10⁹ in magnitude on and below what the decimals would show (a nonzero
/// value that would print as 0.0); pads to the width asked.
pub struct Fixed(pub f64, pub usize);

impl fmt::Display for Fixed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Fixed(x, decimals) = *self;
        let smallest = 0.5 * 10f64.powi(-(decimals.min(300) as i32));
        if x.abs() >= 1e9 || (x != 0.0 && x.abs() < smallest) {
            f.pad(&format!("{x:.3e}"))
        } else {
            f.pad(&format!("{x:.decimals$}"))
        }
    }
}

/// `x` in its shortest form, in scientific notation from 10⁹ in magnitude on and below
/// 10⁻⁴ (`5e300`, `1e-300`, not hundreds of digits).
pub fn shortest(x: f64) -> String {
    if x.abs() >= 1e9 || (x != 0.0 && x.abs() < 1e-4) {
        format!("{x:e}")
    } else {
        x.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Numbers print with their decimals between what those decimals show and 10⁹, and in
    /// scientific notation outside, padded to the width asked either way.
    #[test]
    fn fixed_switches_to_scientific_notation_outside_its_range() {
        assert_eq!(raw(53_707.94).to_string(), "53707.9");
        assert_eq!(Fixed(-12.345, 2).to_string(), "-12.35");
        assert_eq!(raw(1e300).to_string(), "1.000e300");
        assert_eq!(raw(-2.5e12).to_string(), "-2.500e12");
        assert_eq!(format!("{:>10}", raw(5.0)), "       5.0");
        assert_eq!(format!("{:>10}", raw(1e300)), " 1.000e300");
        assert_eq!(shortest(500_000.0), "500000");
        assert_eq!(shortest(1e300), "1e300");
        // Tiny values: not a 0.0 that hides them, nor 300 zeros.
        assert_eq!(raw(3e-7).to_string(), "3.000e-7");
        assert_eq!(raw(0.04).to_string(), "4.000e-2");
        assert_eq!(raw(0.05).to_string(), "0.1");
        assert_eq!(raw(0.0).to_string(), "0.0");
        assert_eq!(Fixed(0.004, 2).to_string(), "4.000e-3");
        assert_eq!(Fixed(0.006, 2).to_string(), "0.01");
        assert_eq!(shortest(0.025), "0.025");
        assert_eq!(shortest(1e-300), "1e-300");
    }
}
