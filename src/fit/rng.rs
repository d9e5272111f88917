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

/// SplitMix64's increment ⌊2⁶⁴/φ⌉ (odd), φ = (1 + √5)/2 the golden ratio.
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// A second odd multiplier, ≈ 2⁶⁴/φ₃ with φ₃ ≈ 1.2207 the real root of x⁴ = x + 1 (the
/// generalized golden ratio of the R₃ sequence), so that `label` and `index` are spread by
/// different constants.
const R3_GAMMA: u64 = 0xD1B5_4A32_D192_ED03;

/// SplitMix64's output function (Stafford's "Mix13" variant of the MurmurHash3 finalizer):
/// z ← (z ⊕ z≫30)·c₁, z ← (z ⊕ z≫27)·c₂, z ⊕ z≫31. A bijection of u64 with full avalanche.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One SplitMix64 step: advances `state` by [`GOLDEN_GAMMA`] and returns its mix.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(GOLDEN_GAMMA);
    mix64(*state)
}

/// The seed of one independent use (`label`, `index`) of a configured `seed`:
/// mix64(seed ⊕ label·γ_φ ⊕ index·γ_R₃), wrapping products. `certify` names each use
/// (initialization, training, bound pass, …) by a label and its chain and stage by the index;
/// the certificate records `seed`, so every draw can be recomputed from it.
pub fn derive_seed(seed: u64, label: u64, index: u64) -> u64 {
    mix64(seed ^ label.wrapping_mul(GOLDEN_GAMMA) ^ index.wrapping_mul(R3_GAMMA))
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
        xoshiro_next(&mut self.s)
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
        // The state is worked on in a local copy, which the compiler keeps in registers, and
        // handed back to `self` only around the slow branch, which draws from it too.
        let mut s = self.s;
        while k < len {
            let bits = xoshiro_next(&mut s);
            for half in [bits as u32, (bits >> 32) as u32] {
                if k == len {
                    break;
                }
                let (i, u, x, inside) = candidate(t32, half);
                if inside {
                    out[k] = x;
                    k += 1;
                } else {
                    self.s = s;
                    let slow = self.normal_slow(t, i, u as f64, x as f64);
                    s = self.s;
                    if let Some(x) = slow {
                        out[k] = x as f32;
                        k += 1;
                    }
                }
            }
        }
        self.s = s;
    }

    /// Fisher–Yates shuffle of `v` in place.
    pub(crate) fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

/// The ziggurat candidate of 32 random bits: the layer i (the low 8 bits), the uniform
/// u = (k + ½)·2⁻²³ − 1 ∈ (−1, 1) of the top 24 bits k, x = u·x_i, and whether x lies inside
/// layer i's rectangle, |x| < x_{i+1} (then it is accepted as it is).
#[inline(always)]
fn candidate(t32: &Tables32, half: u32) -> (usize, f32, f32, bool) {
    let i = (half & 0xff) as usize;
    let u = ((half >> 8) as f32 + 0.5) * (2.0 / 16_777_216.0) - 1.0;
    let x = u * t32.x[i];
    (i, u, x, x.abs() < t32.x[i + 1])
}

/// One step of xoshiro256++ on the state `s`: returns the output
/// rotl(s₀ + s₃, 23) + s₀ and advances the state.
#[inline(always)]
fn xoshiro_next(s: &mut [u64; 4]) -> u64 {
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
    use super::super::posterior::{STREAM_INIT, STREAM_SAMPLE};
    use super::super::train::STREAM_TRAIN;
    use super::*;

    /// The first draws of every seeded stream, pinned to literal values computed once.
    ///
    /// Why: a certificate records only its `seed`; anyone must be able to recompute every number
    /// in it from that seed. A change to SplitMix64, xoshiro256++, the seeding of `(seed,
    /// stream)`, the order of the `split`s in `Trainer::run`, the shuffle, the uniforms or the
    /// ziggurat would silently change every certificate's numbers. If this test fails, the
    /// change breaks reproducibility of recorded certificates: revert it, or make it on purpose
    /// (a new certificate version) and recompute these values.
    #[test]
    fn seeded_streams_are_pinned() {
        let got = pinned_draws();
        assert_eq!(
            got.len(),
            PINNED.len(),
            "one pinned row per stream and seed"
        );
        for ((name, seed, v), (p_name, p_seed, p_v)) in got.iter().zip(PINNED) {
            assert_eq!((name, seed), (p_name, p_seed));
            assert_eq!(v.as_slice(), *p_v, "stream `{name}` of seed {seed} changed");
        }
    }

    /// The draws [`seeded_streams_are_pinned`] compares, for seeds 0 and 42.
    fn pinned_draws() -> Vec<(&'static str, u64, Vec<u64>)> {
        let mut out = Vec::new();
        for seed in [0u64, 42] {
            // Derived seeds (`certify` labels 1..=5, chain 0 stage 2 → index 2; chain 1 → 1000).
            let derived = [(1, 0), (2, 2), (3, 1002), (4, 1002), (5, 0)];
            out.push((
                "derive_seed",
                seed,
                derived
                    .iter()
                    .map(|&(l, i)| derive_seed(seed, l, i))
                    .collect(),
            ));
            // Mean initialization (posterior.rs): raw words, then uniforms in (0, 1).
            let mut init = Rng::new(seed, STREAM_INIT);
            let mut v: Vec<u64> = (0..3).map(|_| init.next_u64()).collect();
            v.extend((0..2).map(|_| init.open01().to_bits()));
            out.push(("init", seed, v));
            // Monte-Carlo draws of the bound pass (posterior.rs): standard normals in f32.
            let mut mc = Rng::new(seed, STREAM_SAMPLE);
            out.push(("mc_normals", seed, normals(&mut mc, 6)));
            // Training (train.rs): one call's streams, split off in this order.
            let mut trainer = Rng::new(seed, STREAM_TRAIN);
            let mut call = trainer.split();
            let mut shuffle = call.split();
            let mut eps = call.split();
            let mut reference = call.split();
            let mut eval = call.split();
            let mut last = call.split();
            let mut order: Vec<u64> = (0..10).collect();
            shuffle.shuffle(&mut order);
            out.push(("minibatch_order", seed, order));
            out.push(("eps", seed, normals(&mut eps, 4)));
            out.push(("ref_eps", seed, normals(&mut reference, 2)));
            out.push(("eval_eps", seed, normals(&mut eval, 2)));
            out.push(("final_eps", seed, normals(&mut last, 2)));
            out.push((
                "below_1000",
                seed,
                (0..4).map(|_| trainer.below(1000) as u64).collect(),
            ));
        }
        out
    }

    fn normals(rng: &mut Rng, n: usize) -> Vec<u64> {
        let mut z = vec![0.0f32; n];
        rng.fill_normal_f32(&mut z);
        z.iter().map(|x| u64::from(x.to_bits())).collect()
    }

    /// `(stream, seed, first draws)`: u64 words as drawn, f64 uniforms and f32 normals as their
    /// IEEE bits, the shuffle as the permuted indices 0..10.
    const PINNED: &[(&str, u64, &[u64])] = &[
        (
            "derive_seed",
            0,
            &[
                0xE220A8397B1DCDAF,
                0x869CB156EBC521B6,
                0x74A464FFD68C1E48,
                0xB63B55F03886D025,
                0x1B39896A51A8749B,
            ],
        ),
        (
            "init",
            0,
            &[
                0xC4C0CB22F990CA63,
                0x5596BC44F3EA7928,
                0xDFBBDCE6F6D84754,
                0x3FEA31E06EE3FFCE,
                0x3FD4430BCA057B65,
            ],
        ),
        (
            "mc_normals",
            0,
            &[
                0xBF83E1D9, 0xBF5FB1F9, 0x3CC66B03, 0x3E442774, 0x3D3B126A, 0x3FB6A102,
            ],
        ),
        (
            "minibatch_order",
            0,
            &[0x8, 0x9, 0x0, 0x2, 0x4, 0x3, 0x1, 0x6, 0x5, 0x7],
        ),
        ("eps", 0, &[0xBE4B8C90, 0x3F5FFE47, 0x3F6E35C9, 0xBECB771C]),
        ("ref_eps", 0, &[0xBF3608BD, 0x3E81BCA6]),
        ("eval_eps", 0, &[0x4017AA27, 0xBF82063B]),
        ("final_eps", 0, &[0x3E35417C, 0x3FDC8CFD]),
        ("below_1000", 0, &[0xB8, 0x6, 0x126, 0x3C1]),
        (
            "derive_seed",
            42,
            &[
                0xBDD732262FEB6E95,
                0x71409107E66A2555,
                0x86AD1BA353C64C64,
                0xD357C856DC757685,
                0x3A3790371A46687B,
            ],
        ),
        (
            "init",
            42,
            &[
                0x96D1BBE0214C468E,
                0x997E8EF33AE04FC6,
                0xC737E974A6F91715,
                0x3FE39CA5E112C4C2,
                0x3FD2645D4A7E364B,
            ],
        ),
        (
            "mc_normals",
            42,
            &[
                0xBEF1F606, 0x3F9ED86B, 0x3F0AD75C, 0x3C4F2D8B, 0xBEE316D5, 0x3F68626F,
            ],
        ),
        (
            "minibatch_order",
            42,
            &[0x7, 0x6, 0x3, 0x0, 0x4, 0x1, 0x9, 0x8, 0x2, 0x5],
        ),
        ("eps", 42, &[0xBFE4B53E, 0xBF827C1B, 0x3DD77A5C, 0xBF96E20C]),
        ("ref_eps", 42, &[0xBEAF7526, 0xBEF64094]),
        ("eval_eps", 42, &[0x3FA7AFBE, 0x4003D402]),
        ("final_eps", 42, &[0x3D509383, 0x3DA722D2]),
        ("below_1000", 42, &[0x217, 0x19F, 0x358, 0x375]),
    ];

    /// The draws of [`Rng::fill_normal_f32`] written out the plain way, on `rng`'s own state
    /// throughout (the draws its local copy of the state must reproduce).
    fn fill_normal_plain(rng: &mut Rng, out: &mut [f32]) {
        let (t, t32) = (tables(), tables32());
        let mut k = 0;
        while k < out.len() {
            let bits = rng.next_u64();
            for half in [bits as u32, (bits >> 32) as u32] {
                if k == out.len() {
                    break;
                }
                let (i, u, x, inside) = candidate(t32, half);
                if inside {
                    out[k] = x;
                    k += 1;
                } else if let Some(x) = rng.normal_slow(t, i, u as f64, x as f64) {
                    out[k] = x as f32;
                    k += 1;
                }
            }
        }
    }

    /// [`Rng::fill_normal_f32`] draws what the plain loop draws and leaves the generator where
    /// the plain loop leaves it, across the slow branches (wedge and tail draws, which take
    /// further words from the state in the middle of a fill): short, odd and long fills one
    /// after another on one generator, for 20 seeds.
    #[test]
    fn normals_equal_the_plain_loop() {
        let lengths = [0, 1, 2, 3, 17, 513, 1000, 100_003];
        let mut tails = 0;
        for seed in 0..20u64 {
            let (mut a, mut b) = (Rng::new(seed, 77), Rng::new(seed, 77));
            for &n in &lengths {
                let (mut x, mut y) = (vec![0.0f32; n], vec![0.0f32; n]);
                a.fill_normal_f32(&mut x);
                fill_normal_plain(&mut b, &mut y);
                let bits = |v: &[f32]| v.iter().map(|z| z.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&x), bits(&y), "seed {seed}, length {n}");
                assert_eq!(a.s, b.s, "generator state after seed {seed}, length {n}");
                tails += x.iter().filter(|v| v.abs() as f64 > ZIG_R).count();
            }
        }
        assert!(tails > 0, "the fills reached the tail branch");
    }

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
