//! How numbers read in messages, advice and summaries: fixed decimals below 10⁹ in
//! magnitude, scientific notation from there on, so that a huge clip or reward scale prints
//! a dozen characters instead of hundreds of digits.

use std::fmt;

/// `x` with `.1` decimals, or in scientific notation from 10⁹ on ([`Fixed`]).
pub fn raw(x: f64) -> Fixed {
    Fixed(x, 1)
}

/// A number with a fixed count of decimals below 10⁹ in magnitude and in scientific
/// notation (`1.235e12`) from there on, so that a huge clip or reward scale prints a dozen
/// characters instead of hundreds of digits; pads to the width asked.
pub struct Fixed(pub f64, pub usize);

impl fmt::Display for Fixed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Fixed(x, decimals) = *self;
        if x.abs() >= 1e9 {
            f.pad(&format!("{x:.3e}"))
        } else {
            f.pad(&format!("{x:.decimals$}"))
        }
    }
}

/// `x` in its shortest form, in scientific notation from 10⁹ on (`5e300`, not 301 digits).
pub fn shortest(x: f64) -> String {
    if x.abs() >= 1e9 {
        format!("{x:e}")
    } else {
        x.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Numbers print with their decimals below 10⁹ and in scientific notation above, padded
    /// to the width asked either way.
    #[test]
    fn fixed_switches_to_scientific_notation_at_a_billion() {
        assert_eq!(raw(53_707.94).to_string(), "53707.9");
        assert_eq!(Fixed(-12.345, 2).to_string(), "-12.35");
        assert_eq!(raw(1e300).to_string(), "1.000e300");
        assert_eq!(raw(-2.5e12).to_string(), "-2.500e12");
        assert_eq!(format!("{:>10}", raw(5.0)), "       5.0");
        assert_eq!(format!("{:>10}", raw(1e300)), " 1.000e300");
        assert_eq!(shortest(500_000.0), "500000");
        assert_eq!(shortest(1e300), "1e300");
    }
}
