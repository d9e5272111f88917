//! The local-reparameterization training step written out on CPU buffers: the forward pass,
//! its backward pass and the matrix products they call (the `gemm` crate, which burn-flex's
//! matrix products also run on), with every buffer kept from one minibatch to the next.
//!
//! It computes exactly what burn-flex computes for the graph of `net::NetT::forward_sample`
//! (training form) and its `backward()`, operation for operation and in the same
//! floating-point order, so a training run gives bit-identical posteriors on either path
//! (tests compare them); another backend keeps burn's graph. What it saves is the graph: the
//! per-step uploads of μ and σ², the tensors allocated for every intermediate, the gradients
//! read back.
//!
//! At layer l, with input h (b × i), h² its elementwise square and e = ½ε (b × o):
//!
//! - forward: m = h μ_W + μ_b, v = h² σ²_W + σ²_b, s = √v, q₁ = e / s, q₂ = e·s,
//!   a = m + (v·q₁ + q₂) (= m + ε√v in value), h' = ReLU(a) except after the last layer;
//! - backward, from G = ∂/∂a (the last layer's G is the coefficient vector c of Σ_i c_i g_i):
//!   ∂/∂v = G·q₁ (= G·ε/(2√v), the derivative of ε√v, s held fixed), ∂μ_W = hᵀG,
//!   ∂μ_b = Σ_rows G, ∂σ²_W = (h²)ᵀ ∂/∂v, ∂σ²_b = Σ_rows ∂/∂v, and into the layer below
//!   ∂/∂h = G μ_Wᵀ + ((∂/∂v σ²_Wᵀ)·h + (∂/∂v σ²_Wᵀ)·h) (the square's two factors summed
//!   first, as burn's gradient registry adds them), G' = ∂/∂h where h > 0 (or NaN), else 0.
//!
//! Where burn's pass takes its uniform-variance shortcut (σ² not trained and one value s for
//! every weight of a layer: v = (Σ_c h²_c)·s + σ²_b, and backward ∂/∂h²_c = (Σ_j ∂/∂v_j)·s),
//! so does this one, with the row sums taken by burn-flex's own kernel (`net::row_sums`):
//! their order of additions is that SIMD kernel's, which depends on the CPU.

use super::FitError;
use super::net::{self, NetShape};

/// Products at or above this many multiply-adds (m·n·k) run on the current rayon pool, as
/// burn-flex's do (`PARALLEL_THRESHOLD` = 192³ there): the same parallel split, so the same
/// kernels and the same sums.
const PARALLEL_THRESHOLD: usize = 192 * 192 * 192;

/// A matrix operand: a buffer and the strides of its rows and columns, element (r, c) at
/// `data[r·rows + c·cols]`.
#[derive(Clone, Copy)]
struct Operand<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
}

impl<'a> Operand<'a> {
    /// A row-major r × c matrix.
    fn row_major(data: &'a [f32], c: usize) -> Operand<'a> {
        Operand {
            data,
            rows: c,
            cols: 1,
        }
    }

    /// The transpose of a row-major r × c matrix, read in place (c × r).
    fn transposed(data: &'a [f32], c: usize) -> Operand<'a> {
        Operand {
            data,
            rows: 1,
            cols: c,
        }
    }
}

/// C = A·B into the row-major m × n buffer `c`, A being m × k and B k × n: one call of
/// `gemm::gemm` with burn-flex's arguments (C overwritten, factor 1, its parallelism rule).
/// The crate's one `unsafe` block: `gemm::gemm` takes raw pointers and strides.
#[allow(unsafe_code)]
fn matmul(m: usize, n: usize, k: usize, a: Operand, b: Operand, c: &mut [f32]) {
    assert!(m > 0 && n > 0 && k > 0, "matmul of an empty matrix");
    assert_eq!(c.len(), m * n, "matmul: output is not m × n");
    // Every element read lies inside its buffer: the last one is at (m−1, k−1) resp. (k−1, n−1).
    assert!((m - 1) * a.rows + (k - 1) * a.cols < a.data.len());
    assert!((k - 1) * b.rows + (n - 1) * b.cols < b.data.len());
    let parallelism = if m.saturating_mul(n).saturating_mul(k) >= PARALLEL_THRESHOLD {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above keep every read inside `a.data` and `b.data`; `c` holds
    // exactly m × n elements written at (r, col) = r·n + col; none of them alias (`c` is a
    // unique borrow); `read_dst = false` means `c`'s old contents are never read.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.data.as_ptr(),
            a.cols as isize,
            a.rows as isize,
            b.data.as_ptr(),
            b.cols as isize,
            b.rows as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// Σ over the rows of a row-major `rows × o` matrix into `out` (length o), each column summed
/// from row 0 down (burn-flex's first-dimension sum).
fn column_sums(x: &[f32], o: usize, out: &mut [f32]) {
    out.fill(0.0);
    for row in x.chunks_exact(o) {
        for (s, &v) in out.iter_mut().zip(row) {
            *s += v;
        }
    }
}

/// What the forward pass keeps of one layer for the backward pass.
#[derive(Debug, Default)]
struct Saved {
    /// q₁ = e / √v, b × o.
    q1: Vec<f32>,
    /// The layer's one weight variance where the forward pass took burn's shortcut.
    uniform: Option<f32>,
    /// h' = ReLU(a), b × o (not kept for the last layer).
    h: Vec<f32>,
    /// h'², b × o (not kept for the last layer).
    hsq: Vec<f32>,
}

/// The buffers of one training step, reused from one minibatch to the next (they grow to the
/// largest batch seen and are never shrunk).
#[derive(Debug)]
pub(super) struct LrtStep {
    shape: NetShape,
    saved: Vec<Saved>,
    /// m, then a, of the layer being computed.
    pre: Vec<f32>,
    /// v of the layer being computed.
    var: Vec<f32>,
    /// G of the layer being differentiated.
    grad: Vec<f32>,
    /// ∂/∂v of the layer being differentiated.
    grad_v: Vec<f32>,
    /// G μ_Wᵀ, then ∂/∂h.
    grad_h: Vec<f32>,
    /// ∂/∂v σ²_Wᵀ.
    grad_hsq: Vec<f32>,
}

impl LrtStep {
    /// Empty buffers for the network `shape`.
    pub(super) fn new(shape: &NetShape) -> LrtStep {
        LrtStep {
            shape: shape.clone(),
            saved: shape.layers.iter().map(|_| Saved::default()).collect(),
            pre: Vec::new(),
            var: Vec::new(),
            grad: Vec::new(),
            grad_v: Vec::new(),
            grad_h: Vec::new(),
            grad_hsq: Vec::new(),
        }
    }

    /// The training forward pass on `b` standardized rows `x` (b × d) with squares `xsq`
    /// and `eps_half[l]` = ½ε of layer l (b × fan_out): returns g (length b) and keeps what
    /// [`LrtStep::backward`] needs. `mu` and `var` are μ and σ² in the flat layout of
    /// [`NetShape`]; `train_var`: whether σ² is being trained (if not, a layer whose weight
    /// variances are one value takes burn's shortcut, see [`pre_variance`]).
    pub(super) fn forward(
        &mut self,
        (mu, var): (&[f32], &[f32]),
        (x, xsq): (&[f32], &[f32]),
        eps_half: &[Vec<f32>],
        train_var: bool,
    ) -> Result<Vec<f32>, FitError> {
        let b = x.len() / self.shape.input_dim;
        let last = self.shape.layers.len() - 1;
        for (l, eps_half) in eps_half.iter().enumerate() {
            let (i, o, off) = self.shape.layers[l];
            let (below, rest) = self.saved.split_at_mut(l);
            let (h, hsq) = match below.last() {
                Some(s) => (&s.h[..], &s.hsq[..]),
                None => (x, xsq),
            };
            let saved = &mut rest[0];
            saved.uniform = net::uniform_shortcut(var, (i, o, off), train_var);
            let (m, v) = (sized(&mut self.pre, b * o), sized(&mut self.var, b * o));
            pre_mean(b, (i, o, off), h, mu, m);
            pre_variance(b, (i, o, off), hsq, var, saved.uniform, v)?;
            resize(&mut saved.q1, b * o);
            for (((a, &v), &e), q1) in m.iter_mut().zip(v.iter()).zip(eps_half).zip(&mut saved.q1) {
                let s = v.sqrt();
                *q1 = e / s;
                *a += v * *q1 + e * s;
            }
            if l == last {
                return Ok(m.to_vec());
            }
            resize(&mut saved.h, b * o);
            resize(&mut saved.hsq, b * o);
            for ((h, hsq), &a) in saved.h.iter_mut().zip(&mut saved.hsq).zip(m.iter()) {
                *h = relu(a);
                *hsq = *h * *h;
            }
        }
        unreachable!("at least one layer")
    }

    /// The backward pass of Σ_i c_i g_i through the last [`LrtStep::forward`] (same `mu`,
    /// `var`, `x`, `xsq`, b = `coef.len()`): writes ∂/∂μ into `g_mu` and, if given (σ²
    /// trained), ∂/∂σ² into `g_var` (flat layouts of [`NetShape`]).
    pub(super) fn backward(
        &mut self,
        (mu, var): (&[f32], &[f32]),
        (x, xsq): (&[f32], &[f32]),
        coef: &[f32],
        (g_mu, mut g_var): (&mut [f32], Option<&mut [f32]>),
    ) -> Result<(), FitError> {
        let b = coef.len();
        sized(&mut self.grad, b).copy_from_slice(coef);
        for l in (0..self.shape.layers.len()).rev() {
            let (i, o, off) = self.shape.layers[l];
            let (w, bias) = (off..off + i * o, off + i * o..off + i * o + o);
            let (h, hsq) = match l {
                0 => (x, xsq),
                _ => (&self.saved[l - 1].h[..], &self.saved[l - 1].hsq[..]),
            };
            let g = &self.grad[..b * o];
            let dv = sized(&mut self.grad_v, b * o);
            for ((dv, &g), &q1) in dv.iter_mut().zip(g).zip(&self.saved[l].q1) {
                *dv = g * q1;
            }
            let dv = &*dv;
            column_sums(g, o, &mut g_mu[bias.clone()]);
            let ht = Operand::transposed(h, i);
            matmul(i, o, b, ht, Operand::row_major(g, o), &mut g_mu[w.clone()]);
            if let Some(gv) = g_var.as_deref_mut() {
                column_sums(dv, o, &mut gv[bias]);
                let hsqt = Operand::transposed(hsq, i);
                matmul(i, o, b, hsqt, Operand::row_major(dv, o), &mut gv[w.clone()]);
            }
            if l == 0 {
                break;
            }
            let grad_h = sized(&mut self.grad_h, b * i);
            let grad_hsq = sized(&mut self.grad_hsq, b * i);
            let mu_wt = Operand::transposed(&mu[w.clone()], o);
            matmul(b, i, o, Operand::row_major(g, o), mu_wt, grad_h);
            match self.saved[l].uniform {
                // v = (Σ_c h²_c)·s + σ²_b: ∂/∂h²_c = (Σ_j ∂/∂v_j)·s for every c.
                Some(s) => {
                    let sums = net::row_sums(dv, b, o)?;
                    for (row, &sum) in grad_hsq.chunks_exact_mut(i).zip(&sums) {
                        row.fill(sum * s);
                    }
                }
                None => {
                    let var_wt = Operand::transposed(&var[w], o);
                    matmul(b, i, o, Operand::row_major(dv, o), var_wt, grad_hsq);
                }
            }
            let below = &self.saved[l - 1];
            let grad = sized(&mut self.grad, b * i);
            for (((g, &gh), &ghsq), &h) in
                grad.iter_mut().zip(&*grad_h).zip(&*grad_hsq).zip(&below.h)
            {
                let from_square = ghsq * h;
                let dh = gh + (from_square + from_square);
                *g = if h.is_nan() || h > 0.0 { dh } else { 0.0 };
            }
        }
        Ok(())
    }
}

/// One forward-only local-reparameterization draw of g for `b` standardized rows `x` (b × d)
/// with squares `xsq` and the noise `eps[l]` = ε of layer l (b × fan_out): at every layer
/// a = (h μ_W + μ_b) + √(h² σ²_W + σ²_b)·ε, ReLU except after the last; the arithmetic of
/// `net::NetT::forward_sample`'s sampling form on burn-flex, to the bit (σ² is not trained
/// here, so a layer whose weight variances are one value takes the shortcut of
/// [`pre_variance`], as burn's pass does).
pub(super) fn sample(
    shape: &NetShape,
    (mu, var): (&[f32], &[f32]),
    (x, xsq): (&[f32], &[f32]),
    eps: &[Vec<f32>],
) -> Result<Vec<f32>, FitError> {
    // The thread's kept buffers, or fresh ones where this thread is already inside a draw (a
    // product on the pool may run another chunk's draw here while it waits).
    SCRATCH.with(|scratch| match scratch.try_borrow_mut() {
        Ok(mut kept) => sample_into(shape, (mu, var), (x, xsq), eps, &mut kept),
        Err(_) => sample_into(shape, (mu, var), (x, xsq), eps, &mut Default::default()),
    })
}

thread_local! {
    /// Per thread, the activations of [`sample`]'s layers, kept from one chunk to the next.
    static SCRATCH: std::cell::RefCell<[Vec<f32>; 4]> = Default::default();
}

/// [`sample`] with the buffers `[m/a, v, h, h²]` (any contents; overwritten).
fn sample_into(
    shape: &NetShape,
    (mu, var): (&[f32], &[f32]),
    (x, xsq): (&[f32], &[f32]),
    eps: &[Vec<f32>],
    [pre, pre_var, h, hsq]: &mut [Vec<f32>; 4],
) -> Result<Vec<f32>, FitError> {
    let b = x.len() / shape.input_dim;
    let last = shape.layers.len() - 1;
    for (l, &layer) in shape.layers.iter().enumerate() {
        let (i, o) = (layer.0, layer.1);
        let (hin, hsqin) = if l == 0 {
            (x, xsq)
        } else {
            (&h[..b * i], &hsq[..b * i])
        };
        let (a, v) = (sized(pre, b * o), sized(pre_var, b * o));
        pre_mean(b, layer, hin, mu, a);
        pre_variance(
            b,
            layer,
            hsqin,
            var,
            net::uniform_shortcut(var, layer, false),
            v,
        )?;
        for ((a, &v), &e) in a.iter_mut().zip(v.iter()).zip(&eps[l]) {
            *a += v.sqrt() * e;
        }
        if l == last {
            return Ok(a.to_vec());
        }
        for (s, x) in v.iter_mut().zip(a.iter_mut()) {
            *x = relu(*x);
            *s = *x * *x;
        }
        // This layer's a and v (now h' and h'²) are the next layer's input.
        std::mem::swap(pre, h);
        std::mem::swap(pre_var, hsq);
    }
    unreachable!("at least one layer")
}

/// m = h μ_W + μ_b (b × o) into `m` (b·o long), for the layer `(i, o, off)`.
fn pre_mean(b: usize, (i, o, off): (usize, usize, usize), h: &[f32], mu: &[f32], m: &mut [f32]) {
    let w = Operand::row_major(&mu[off..off + i * o], o);
    matmul(b, o, i, Operand::row_major(h, i), w, m);
    add_rows(m, &mu[off + i * o..off + i * o + o]);
}

/// v = h² σ²_W + σ²_b (b × o) into `v` (b·o long), for the layer `(i, o, off)`: a product, or, where
/// `uniform` gives σ²_W as one value s, burn's shortcut v = (Σ_c h²_c)·s + σ²_b, its row sums
/// taken by burn-flex's own kernel ([`net::row_sums`]).
fn pre_variance(
    b: usize,
    (i, o, off): (usize, usize, usize),
    hsq: &[f32],
    var: &[f32],
    uniform: Option<f32>,
    v: &mut [f32],
) -> Result<(), FitError> {
    let var_b = &var[off + i * o..off + i * o + o];
    match uniform {
        Some(s) => {
            let sums = net::row_sums(hsq, b, i)?;
            for (row, &sum) in v.chunks_exact_mut(o).zip(&sums) {
                let t = sum * s;
                for (v, &vb) in row.iter_mut().zip(var_b) {
                    *v = t + vb;
                }
            }
        }
        None => {
            let w = Operand::row_major(&var[off..off + i * o], o);
            matmul(b, o, i, Operand::row_major(hsq, i), w, v);
            add_rows(v, var_b);
        }
    }
    Ok(())
}

/// ReLU as burn-flex computes it: x where x > 0 or x is NaN, else 0.
#[inline]
fn relu(x: f32) -> f32 {
    if x.is_nan() || x > 0.0 { x } else { 0.0 }
}

/// x[r, c] += row[c] for every row r of the row-major matrix x.
fn add_rows(x: &mut [f32], row: &[f32]) {
    for r in x.chunks_exact_mut(row.len()) {
        for (v, &b) in r.iter_mut().zip(row) {
            *v += b;
        }
    }
}

/// The first `len` elements of `v`, which is lengthened (with zeros) where it is shorter and
/// otherwise kept as it is, so a buffer reused for layers of different widths is not
/// refilled each time (callers overwrite every element they read).
fn sized(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// Sets `v`'s length to `len` (new elements 0; their values are always overwritten).
fn resize(v: &mut Vec<f32>, len: usize) {
    v.resize(len, 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::net::{self, NetT};
    use crate::fit::rng::Rng;
    use crate::fit::{Backend, MeanInit, NetworkSpec, Posterior};

    /// The variances the tests run under: spread (every weight its own, log-variance in
    /// [−9, −3]) or the initial one value per layer (burn's uniform shortcut when untrained).
    fn variances(post: &Posterior, spread: bool, rng: &mut Rng) -> Vec<f32> {
        let log_var: Vec<f32> = match spread {
            true => post
                .log_var
                .iter()
                .map(|_| (-9.0 + 6.0 * rng.open01()) as f32)
                .collect(),
            false => post.log_var.clone(),
        };
        net::variances(&log_var)
    }

    /// The paper's network, 27 → 256 → 256 → 1, at its initialization (log-variance −6).
    fn paper_network(seed: u64) -> (NetShape, Posterior) {
        let spec = NetworkSpec::plain(27, vec![256, 256]);
        let post =
            Posterior::init(&spec, MeanInit::KaimingUniform, -6.0, seed, Backend::Flex).unwrap();
        (NetShape::of(&spec), post)
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The hand-written step and burn's graph (`NetT::forward_sample` in its training form,
    /// then `backward()` of Σ c_i g_i) give the same g and the same gradients, to the bit, on
    /// the paper's network: at the paper's batch (32), the default batch (256, whose products
    /// run on the pool) and a short last batch (7, with buffers kept from the larger ones);
    /// with trained spread variances (gradients of μ and σ²), untrained spread ones (μ only)
    /// and untrained uniform ones (μ only, through burn's row-sum shortcut); with ReLUs both
    /// active and inactive.
    #[test]
    fn matches_burns_graph_bit_for_bit() {
        let (shape, post) = paper_network(3);
        let mut rng = Rng::new(5, 5);
        let ad = net::device(Backend::Flex, true).unwrap();
        let plain = net::device(Backend::Flex, false).unwrap();
        let mut step = LrtStep::new(&shape);
        let p = post.num_params();
        for (spread, train_var) in [(true, true), (true, false), (false, false)] {
            let var = variances(&post, spread, &mut rng);
            let case = format!("spread {spread}, trained {train_var}");
            for b in [256, 32, 7] {
                let x: Vec<f32> = (0..b * 27)
                    .map(|_| (3.0 * rng.open01() - 1.5) as f32)
                    .collect();
                let xsq = net::squared(&x);
                let eps = net::draw_eps(&shape, b, &mut rng, 0.5);
                let coef: Vec<f32> = (0..b).map(|_| (rng.open01() - 0.5) as f32).collect();

                let netw = NetT::upload(&shape, &post.mu, Some(&var), &ad, true, train_var);
                let x2 = (x.clone(), xsq.clone());
                let gt = netw.forward_sample_from(&shape, x2, eps.clone(), true, &plain);
                let g_burn = net::download_ref(&gt).unwrap();
                let mut grads = (gt * net::upload(coef.clone(), b, 1, &plain)).backward();
                let (mut gm_burn, mut gv_burn) = (vec![0.0f32; p], vec![0.0f32; p]);
                netw.gradients(
                    &shape,
                    &mut grads,
                    &mut gm_burn,
                    train_var.then_some(&mut gv_burn[..]),
                )
                .unwrap();

                let g = step
                    .forward((&post.mu, &var), (&x, &xsq), &eps, train_var)
                    .unwrap();
                let (mut gm, mut gv) = (vec![f32::NAN; p], vec![0.0f32; p]);
                step.backward(
                    (&post.mu, &var),
                    (&x, &xsq),
                    &coef,
                    (&mut gm, train_var.then_some(&mut gv[..])),
                )
                .unwrap();

                assert_eq!(bits(&g), bits(&g_burn), "g at b = {b}, {case}");
                assert!(bits(&gm) == bits(&gm_burn), "∂μ at b = {b}, {case}");
                assert!(bits(&gv) == bits(&gv_burn), "∂σ² at b = {b}, {case}");
                let shortcut = step.saved.iter().filter(|s| s.uniform.is_some()).count();
                assert_eq!(shortcut, if spread { 0 } else { 3 }, "{case}");
                let inactive = step.saved[0].h.iter().filter(|&&h| h == 0.0).count();
                assert!(
                    inactive > 0 && inactive < step.saved[0].h.len(),
                    "both ReLU branches taken"
                );
            }
        }
    }

    /// The forward-only draw equals burn-flex's sampling form of `NetT::forward_sample` to the
    /// bit, at a bound pass's chunk (512 rows, products on the pool) and a short one, with
    /// spread variances and with one value per layer (burn's row-sum shortcut).
    #[test]
    fn sample_matches_burns_forward_bit_for_bit() {
        let (shape, post) = paper_network(4);
        let mut rng = Rng::new(6, 6);
        let plain = net::device(Backend::Flex, false).unwrap();
        for spread in [true, false] {
            let var = variances(&post, spread, &mut rng);
            let netw = NetT::upload(&shape, &post.mu, Some(&var), &plain, false, false);
            for b in [512, 13] {
                let x: Vec<f32> = (0..b * 27)
                    .map(|_| (3.0 * rng.open01() - 1.5) as f32)
                    .collect();
                let xsq = net::squared(&x);
                let eps = net::draw_eps(&shape, b, &mut rng, 1.0);
                let x2 = (x.clone(), xsq.clone());
                let burn =
                    net::download(netw.forward_sample_from(&shape, x2, eps.clone(), false, &plain))
                        .unwrap();
                let g = sample(&shape, (&post.mu, &var), (&x, &xsq), &eps).unwrap();
                assert_eq!(bits(&g), bits(&burn), "b = {b}, spread {spread}");
            }
        }
    }
}
