//! Seeded, self-contained random numbers for `fit`: every random draw of the module (mean
//! initialization, minibatch shuffles, the ε of the local reparameterization) comes from here,
//! never from a backend's global RNG, so that one seed gives bit-identical results on any
//! thread, in any order of concurrent fits.
//!
//! - Seeding: SplitMix64 (Steele, Lea & Flood 2014) expands `(seed, stream)` into the 256-bit
//!   state of xoshiro256++ (Blackman & Vigna 2019), the generator used for all draws.
//! - Uniforms: the top 53 bits of a 64-bit word, u = (k + ½)·2⁻⁵³ ∈ (0, 1).
//! - Standard normals: the ziggurat of Marsaglia & Tsang (2000) with 256 layers (as in
//!   `rand_distr`), computed in f64 and rounded to f32 at the end. It is exact (rejection
//!   sampling plus Marsaglia's exact tail method), not an approximation of the Gaussian.
//! - Integers below m: Lemire's multiply-shift ⌊u64·m / 2⁶⁴⌋ (bias ≤ m/2⁶⁴, negligible).

use std::sync::OnceLock;

/// One SplitMix64 step: advances `state` and returns the next output.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256++ generator seeded through SplitMix64.
#[derive(Clone, Debug)]
pub(crate) struct Rng {
    s: [u64; 4],
}

impl Rng {
    /// A generator for `(seed, stream)`: different streams of one seed are independent
    /// for all practical purposes (distinct SplitMix64 expansions).
    pub(crate) fn new(seed: u64, stream: u64) -> Self {
        // s0, s1 depend injectively on `seed`, s2, s3 on `stream` (the first SplitMix64
        // output is a bijection of its state), so distinct pairs give distinct states.
        let mut a = seed;
        let mut b = stream ^ 0x6A09_E667_F3BC_C909;
        let mut s = [
            splitmix64(&mut a),
            splitmix64(&mut a),
            splitmix64(&mut b),
            splitmix64(&mut b),
        ];
        if s == [0; 4] {
            s[0] = 1;
        }
        Rng { s }
    }

    /// The next 64 random bits.
    #[inline(always)]
    pub(crate) fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// A uniform in the open interval (0, 1), 53 bits of resolution.
    #[inline]
    pub(crate) fn open01(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
    }

    /// A uniform integer in `0..m` (`m ≥ 1`).
    #[inline]
    pub(crate) fn below(&mut self, m: usize) -> usize {
        ((self.next_u64() as u128 * m as u128) >> 64) as usize
    }

    /// A fresh generator split off this one (consumes one word of this stream).
    pub(crate) fn split(&mut self) -> Rng {
        let a = self.next_u64();
        let b = self.next_u64();
        Rng::new(a, b)
    }

    /// The rare branches of the ziggurat: the base strip's tail, or the wedge test.
    #[cold]
    fn normal_slow(&mut self, t: &Tables, i: usize, u: f64, x: f64) -> Option<f64> {
        if i == 0 {
            return Some(self.normal_tail(u < 0.0));
        }
        let y = t.f[i] + (t.f[i + 1] - t.f[i]) * self.open01();
        (y < (-0.5 * x * x).exp()).then_some(x)
    }

    /// Marsaglia's exact tail sampler beyond R.
    #[cold]
    fn normal_tail(&mut self, negative: bool) -> f64 {
        loop {
            let x = -self.open01().ln() / ZIG_R;
            let y = -self.open01().ln();
            if 2.0 * y >= x * x {
                return if negative { -(ZIG_R + x) } else { ZIG_R + x };
            }
        }
    }

    /// Fills `out` with independent standard normals in f32.
    ///
    /// Fast path: each 64-bit word feeds two candidates, each from 32 bits (8 layer bits and a
    /// 24-bit uniform u ∈ (−1, 1), the resolution of an f32 mantissa); x = u·x_i is accepted
    /// when |x| < x_{i+1} (≈ 99 % of draws). The wedge and tail tests of the remaining ≈ 1 %
    /// run in f64 ([`Rng::normal_slow`]).
    pub(crate) fn fill_normal_f32(&mut self, out: &mut [f32]) {
        let t = tables();
        let t32 = tables32();
        let len = out.len();
        let mut k = 0;
        while k < len {
            let bits = self.next_u64();
            for half in [bits as u32, (bits >> 32) as u32] {
                if k == len {
                    break;
                }
                let i = (half & 0xff) as usize;
                let u = ((half >> 8) as f32 + 0.5) * (2.0 / 16_777_216.0) - 1.0;
                let x = u * t32.x[i];
                if x.abs() < t32.x[i + 1] {
                    out[k] = x;
                    k += 1;
                } else if let Some(x) = self.normal_slow(t, i, u as f64, x as f64) {
                    out[k] = x as f32;
                    k += 1;
                }
            }
        }
    }

    /// Fisher–Yates shuffle of `v` in place.
    pub(crate) fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

/// Start of the tail of the 256-layer normal ziggurat.
const ZIG_R: f64 = 3.654_152_885_361_009;
/// Area of each layer of the 256-layer normal ziggurat (unnormalized density e^{−x²/2}).
const ZIG_V: f64 = 0.004_928_673_233_99;

/// Ziggurat tables: `x` decreasing from x₀ = V/f(R) to x₂₅₆ = 0, `f[i] = e^{−x_i²/2}`.
struct Tables {
    x: [f64; 257],
    f: [f64; 257],
}

/// The `x` table rounded to f32, for the fast path of [`Rng::fill_normal_f32`].
struct Tables32 {
    x: [f32; 257],
}

fn tables32() -> &'static Tables32 {
    static T: OnceLock<Tables32> = OnceLock::new();
    T.get_or_init(|| {
        let t = tables();
        let mut x = [0.0f32; 257];
        for (d, s) in x.iter_mut().zip(t.x.iter()) {
            *d = *s as f32;
        }
        Tables32 { x }
    })
}

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| {
        let pdf = |x: f64| (-0.5 * x * x).exp();
        let mut x = [0.0f64; 257];
        x[0] = ZIG_V / pdf(ZIG_R);
        x[1] = ZIG_R;
        for i in 1..255 {
            x[i + 1] = (-2.0 * (ZIG_V / x[i] + pdf(x[i])).ln()).sqrt();
        }
        x[256] = 0.0;
        let mut f = [0.0f64; 257];
        for i in 0..257 {
            f[i] = pdf(x[i]);
        }
        Tables { x, f }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ziggurat recursion closes: the top layer ends at x ≈ 0 with f ≈ 1, so the
    /// layers tile the density (a wrong R or V would leave a gap or an overlap).
    #[test]
    fn ziggurat_tables_close() {
        let t = tables();
        // Layer 255 spans [0, x255] × [f255, 1] and must have area V.
        let top = t.x[255] * (1.0 - t.f[255]);
        assert!((top - ZIG_V).abs() < 1e-9, "top layer area {top}");
        for i in 0..256 {
            assert!(t.x[i] > t.x[i + 1]);
        }
    }
}
