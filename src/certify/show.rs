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

/// `x` with four significant digits, but no decimals from 1,000 on (`53708`, `9.474`,
/// `0.5358`), in scientific notation from 10⁹ in magnitude on and below 10⁻⁴: an estimate in
/// advice (what a lever would give), where fixed decimals would print a clip of 1's losses
/// as `1` and `0`.
pub fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    if x.abs() >= 1e9 || x.abs() < 1e-4 {
        return format!("{x:.3e}");
    }
    let decimals = (3 - x.abs().log10().floor() as i32).max(0) as usize;
    format!("{x:.decimals$}")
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

/// `x` ≥ 0 in scientific notation with `decimals` decimals in the mantissa, rounded up: a δ
/// or a share of one, never shown smaller than it is (re-probe: a share of 8.49915e-5 read
/// "8.499e-5", a smaller δ than certified).
pub fn sci_up(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$e}");
    // Within 1e-12 of `x` is `x` (a share of 0.025 × 0.05 is 0.00125 and 2e-19).
    if s.parse::<f64>().is_ok_and(|v| v >= x * (1.0 - 1e-12)) {
        return s;
    }
    let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
    let (m, e): (f64, i32) = (m.parse().unwrap_or(0.0), e.parse().unwrap_or(0));
    let up = m + 10f64.powi(-(decimals as i32));
    if up >= 10.0 {
        format!("{:.decimals$}e{}", 1.0, e + 1)
    } else {
        format!("{up:.decimals$}e{e}")
    }
}

/// The direction a shown number is rounded in, so that the text never states more than the
/// certificate: an upper bound up, a lower bound and a confidence down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Toward {
    /// Round up (an upper bound: `≤ 0.14102` for 0.141016…).
    Up,
    /// Round down (a lower bound, a confidence: `≥ 0.989` for 0.98999…).
    Down,
}

impl Toward {
    fn round(self, x: f64) -> f64 {
        match self {
            Toward::Up => x.ceil(),
            Toward::Down => x.floor(),
        }
    }

    /// Whether `shown` (the number the text says) lies on this side of `x`, or on it.
    fn holds(self, shown: f64, x: f64) -> bool {
        match self {
            Toward::Up => shown >= x,
            Toward::Down => shown <= x,
        }
    }

    /// One step of `unit` further this way.
    fn step(self, unit: f64) -> f64 {
        match self {
            Toward::Up => unit,
            Toward::Down => -unit,
        }
    }
}

/// A bound or a confidence shown with `.1` decimals rounded [`Toward`] its safe side, or more
/// where that keeps fewer than three significant digits (0.00522, not 0.01, for 0.005213 at
/// two decimals), in scientific notation (three decimals of the mantissa, rounded the same
/// way) where [`Fixed`] would use it. For decimals d, the shown value is ⌈x·10^d⌉/10^d (up) or ⌊x·10^d⌋/10^d
/// (down): less than 10^−d from x, and never on the unsafe side of it (checked on the shown
/// number itself, since the product x·10^d is rounded).
pub struct Outward(pub f64, pub usize, pub Toward);

/// An upper bound `x` with `decimals` decimals, rounded up ([`Outward`]).
pub fn upper(x: f64, decimals: usize) -> Outward {
    Outward(x, decimals, Toward::Up)
}

/// A lower bound or a confidence `x` with `decimals` decimals, rounded down ([`Outward`]).
pub fn lower(x: f64, decimals: usize) -> Outward {
    Outward(x, decimals, Toward::Down)
}

impl fmt::Display for Outward {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Outward(x, decimals, toward) = *self;
        let decimals = decimals.min(17);
        let smallest = 0.5 * 10f64.powi(-(decimals as i32));
        if !x.is_finite() || x == 0.0 {
            return f.pad(&format!("{x:.decimals$}"));
        }
        // The products below are rounded; one step more where that put the shown number on
        // the wrong side of x (the shown text parses back to exactly the number compared).
        if x.abs() >= 1e9 || x.abs() < smallest {
            let e = x.abs().log10().floor() as i32;
            // 10^e is 0 below 1e-323 (a subnormal x): scale in two steps there.
            let mantissa = match e {
                ..-300 => x * 1e300 / 10f64.powi(e + 300),
                _ => x / 10f64.powi(e),
            };
            let mut m = toward.round(mantissa * 1e3);
            let text = loop {
                let (mut mm, mut ee) = (m / 1e3, e);
                if mm.abs() >= 10.0 {
                    (mm, ee) = (mm / 10.0, e + 1);
                }
                let text = format!("{mm:.3}e{ee}");
                match text.parse::<f64>() {
                    Ok(shown) if !toward.holds(shown, x) => m += toward.step(1.0),
                    _ => break text,
                }
            };
            return f.pad(&text);
        }
        // At least three significant digits: 0.005213 at two decimals is 0.00522, not a
        // 0.01 that may be the top of its range and say nothing.
        let decimals = decimals.max((2 - x.abs().log10().floor() as i32).clamp(0, 17) as usize);
        let scale = 10f64.powi(decimals as i32);
        let mut k = toward.round(x * scale);
        while !toward.holds(k / scale, x) {
            k += toward.step(1.0);
        }
        f.pad(&format!("{:.decimals$}", k / scale))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Advice numbers keep four significant digits at any scale.
    #[test]
    fn significant_keeps_four_digits() {
        assert_eq!(significant(53_707.94), "53708");
        assert_eq!(significant(9.474_166), "9.474");
        assert_eq!(significant(0.535_812), "0.5358");
        assert_eq!(significant(0.267_9), "0.2679");
        assert_eq!(significant(-12.345_6), "-12.35");
        assert_eq!(significant(2.5e12), "2.500e12");
        assert_eq!(significant(3e-7), "3.000e-7");
        assert_eq!(significant(0.0), "0");
    }

    /// A bound shown rounded never lies on the unsafe side of the stated one: upper bounds
    /// round up, lower bounds and confidences down, at any magnitude (fixed decimals or
    /// scientific notation), and a value already at the shown precision is unchanged.
    #[test]
    fn outward_rounding_never_states_more_than_the_value() {
        assert_eq!(lower(0.989_999_999_999, 3).to_string(), "0.989");
        assert_eq!(upper(0.141_016_188, 5).to_string(), "0.14102");
        assert_eq!(upper(0.141_014, 5).to_string(), "0.14102");
        assert_eq!(lower(0.141_019, 5).to_string(), "0.14101");
        assert_eq!(lower(0.975, 3).to_string(), "0.975");
        assert_eq!(upper(0.5, 4).to_string(), "0.5000");
        assert_eq!(lower(-12.341, 2).to_string(), "-12.35");
        assert_eq!(upper(-12.349, 2).to_string(), "-12.34");
        assert_eq!(lower(9.999_999_999_999_766e-5, 3).to_string(), "9.999e-5");
        assert_eq!(upper(9.999_6e-5, 3).to_string(), "1.000e-4");
        assert_eq!(upper(2.500_01e12, 1).to_string(), "2.501e12");
        assert_eq!(lower(-2.500_01e12, 1).to_string(), "-2.501e12");
        assert_eq!(format!("{:>8}", upper(32.11, 1)), "    32.2");
        assert_eq!(upper(0.0, 3).to_string(), "0.000");
        // Three significant digits at least: a small bound is not rounded to its range's top.
        assert_eq!(upper(0.005_213, 2).to_string(), "0.00522");
        assert_eq!(upper(0.014_9, 2).to_string(), "0.0149");
        assert_eq!(lower(0.038_06, 2).to_string(), "0.0380");
        assert_eq!(upper(5.371, 1).to_string(), "5.38");
        assert_eq!(upper(1919.046, 2).to_string(), "1919.05");
        // A subnormal bound is a number, not "infe-324" (re-probe).
        assert_eq!(upper(5e-324, 2).to_string(), "4.941e-324");
        assert_eq!(lower(1.5e-310, 2).to_string(), "1.500e-310");
        // Against the value itself, over many magnitudes and both signs.
        let mut x = 1.234_567_891e-7_f64;
        while x < 1e12 {
            for v in [x, -x] {
                for d in [1, 3, 5] {
                    let up: f64 = upper(v, d).to_string().parse().unwrap();
                    let down: f64 = lower(v, d).to_string().parse().unwrap();
                    assert!(up >= v && down <= v, "{v} at {d}: {up} / {down}");
                }
            }
            x *= 7.3;
        }
    }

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
        // A δ rounded up, never down; what nearest rounding gives where it is not below.
        assert_eq!(sci_up(8.49915e-5, 3), "8.500e-5");
        assert_eq!(sci_up(1.049376e-7, 3), "1.050e-7");
        assert_eq!(sci_up(0.02125, 2), "2.13e-2");
        assert_eq!(sci_up(0.00125, 2), "1.25e-3");
        assert_eq!(sci_up(0.025 * 0.05, 2), "1.25e-3");
        assert_eq!(sci_up(9.9991e-3, 2), "1.00e-2");
        assert_eq!(sci_up(0.0, 2), "0.00e0");
    }
}
