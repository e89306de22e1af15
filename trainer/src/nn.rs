//! The trainer's layer library on `ndarray` (`docs/ARCHITECTURE.md`, §1 for the `trainer` crate
//! and §5 for the networks each stage trains): each layer has a forward pass and a backward pass
//! that returns the input gradient too (the actor's loss is differentiated through the critic),
//! and a finite-difference gradient test.
//!
//! Generic over the float type ([`Real`]): training runs in `f32`, the gradient tests in `f64`,
//! where central differences are accurate to ~1e-8. Parameters live in one flat buffer per
//! network ([`Params`]); a layer holds offsets into it, so exporting to a weight file is a copy
//! and the optimiser ([`Adam`]) steps over one slice.
//!
//! The layers: [`Linear`], [`LayerNorm`], masked multi-head [`Attention`], ReLU, tanh; the
//! losses MSE and Huber; [`logsumexp`] and [`softmax`]; the diagonal Gaussian's log-probability
//! and entropy; the optimiser Adam with global gradient-norm clipping.

use ndarray::{Array1, Array2, Array3, ArrayView1, ArrayView2, ArrayView3, Axis};
use num_traits::Float;

/// A float the layers run in (`f32` for training, `f64` for gradient checks).
pub trait Real:
    Float
    + ndarray::LinalgScalar
    + ndarray::ScalarOperand
    + core::ops::AddAssign
    + core::ops::SubAssign
    + core::fmt::Debug
    + 'static
{
}
impl<T> Real for T where
    T: Float
        + ndarray::LinalgScalar
        + ndarray::ScalarOperand
        + core::ops::AddAssign
        + core::ops::SubAssign
        + core::fmt::Debug
        + 'static
{
}

fn real<F: Real>(x: f64) -> F {
    F::from(x).expect("a float constant")
}

/// A network's parameters and their gradients, each one flat buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct Params<F> {
    /// The values.
    pub data: Vec<F>,
    /// Accumulated gradients (same layout).
    pub grad: Vec<F>,
}

impl<F: Real> Params<F> {
    /// No parameters yet.
    pub fn new() -> Params<F> {
        Params {
            data: Vec::new(),
            grad: Vec::new(),
        }
    }

    /// Appends `n` parameters with `init(i)` as values; returns their offset.
    pub fn alloc(&mut self, n: usize, mut init: impl FnMut(usize) -> F) -> usize {
        let at = self.data.len();
        self.data.extend((0..n).map(&mut init));
        self.grad.resize(self.data.len(), F::zero());
        at
    }

    /// Sets every gradient to zero.
    pub fn zero_grad(&mut self) {
        self.grad.iter_mut().for_each(|g| *g = F::zero());
    }

    /// Clips the gradient's global L2 norm to `max_norm`; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: F) -> F {
        let norm = self.grad.iter().fold(F::zero(), |s, &g| s + g * g).sqrt();
        if norm > max_norm && norm > F::zero() {
            let k = max_norm / norm;
            self.grad.iter_mut().for_each(|g| *g = *g * k);
        }
        norm
    }
}

impl<F: Real> Default for Params<F> {
    fn default() -> Self {
        Params::new()
    }
}

/// Sets the calling thread's floating-point unit to flush subnormal results and inputs to zero
/// (x86-64's FTZ and DAZ bits of MXCSR; a no-op elsewhere). Training produces subnormal numbers
/// (the conservative term's softmax weights of far-from-best actions, gradients through dead
/// units), and every operation on one costs ~100 cycles; without this the CQL step slowed
/// down by half over a run. Values below 1.2e-38 become 0, which no update notices. Call it at
/// the start of every thread that trains (it is per thread).
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    {
        #[allow(deprecated)]
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        // SAFETY: SSE is part of the x86-64 baseline; setting FTZ and DAZ changes only how
        // this thread rounds subnormal floats, no memory is touched.
        #[allow(deprecated)]
        unsafe {
            _mm_setcsr(_mm_getcsr() | FTZ | DAZ)
        };
    }
}

/// A fully connected layer `y = x Wᵀ + b` over a batch (rows), with `W` of shape
/// `[out, in]` stored row-major in the parameter buffer, then `b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Linear {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// Offset of `W` in the buffer (`b` follows it).
    pub offset: usize,
}

impl Linear {
    /// A layer in `params`, weights and biases uniform in `±1/√inputs` (PyTorch's default)
    /// from `uniform` (a source of numbers in `[0, 1)`).
    pub fn new<F: Real>(
        params: &mut Params<F>,
        inputs: usize,
        outputs: usize,
        mut uniform: impl FnMut() -> f64,
    ) -> Linear {
        let bound = 1.0 / (inputs.max(1) as f64).sqrt();
        let offset = params.alloc(outputs * inputs + outputs, |_| {
            real((2.0 * uniform() - 1.0) * bound)
        });
        Linear {
            inputs,
            outputs,
            offset,
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.outputs * self.inputs + self.outputs
    }

    /// Whether the layer has no parameters (never, for a real layer).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn w<'a, F: Real>(&self, p: &'a [F]) -> ArrayView2<'a, F> {
        ArrayView2::from_shape(
            (self.outputs, self.inputs),
            &p[self.offset..self.offset + self.outputs * self.inputs],
        )
        .expect("the layer's weights fit its buffer")
    }

    fn b<'a, F: Real>(&self, p: &'a [F]) -> ArrayView1<'a, F> {
        let at = self.offset + self.outputs * self.inputs;
        ArrayView1::from(&p[at..at + self.outputs])
    }

    /// `y = x Wᵀ + b` for a batch `x` of shape `[n, inputs]`.
    pub fn forward<F: Real>(&self, params: &Params<F>, x: ArrayView2<'_, F>) -> Array2<F> {
        let mut y = x.dot(&self.w(&params.data).t());
        y += &self.b(&params.data);
        y
    }

    /// Given the input `x` and the loss gradient `dy` of the output, adds `dL/dW` and `dL/db`
    /// to the buffer's gradients and returns `dL/dx`.
    pub fn backward<F: Real>(
        &self,
        params: &mut Params<F>,
        x: ArrayView2<'_, F>,
        dy: ArrayView2<'_, F>,
    ) -> Array2<F> {
        let dw = dy.t().dot(&x);
        let db = dy.sum_axis(Axis(0));
        let (o, i) = (self.outputs, self.inputs);
        let g = &mut params.grad[self.offset..self.offset + o * i + o];
        for (gi, d) in g.iter_mut().zip(dw.iter().chain(db.iter())) {
            *gi += *d;
        }
        dy.dot(&self.w(&params.data))
    }
}

/// ReLU.
pub fn relu<F: Real>(x: &Array2<F>) -> Array2<F> {
    x.mapv(|v| v.max(F::zero()))
}

/// ReLU's backward: `dy` where the input was positive, else 0.
pub fn relu_backward<F: Real>(x: &Array2<F>, dy: ArrayView2<'_, F>) -> Array2<F> {
    let mut dx = dy.to_owned();
    dx.zip_mut_with(x, |d, &v| {
        if v <= F::zero() {
            *d = F::zero();
        }
    });
    dx
}

/// tanh.
pub fn tanh<F: Real>(x: &Array2<F>) -> Array2<F> {
    x.mapv(F::tanh)
}

/// tanh's backward from its output `y`: `dy · (1 − y²)`.
pub fn tanh_backward<F: Real>(y: &Array2<F>, dy: ArrayView2<'_, F>) -> Array2<F> {
    let mut dx = dy.to_owned();
    dx.zip_mut_with(y, |d, &t| *d = *d * (F::one() - t * t));
    dx
}

/// Mean squared error over every element, and its gradient with respect to `pred`.
pub fn mse<F: Real>(pred: &Array2<F>, target: ArrayView2<'_, F>) -> (F, Array2<F>) {
    let n = real::<F>(pred.len().max(1) as f64);
    let diff = pred - &target;
    let loss = diff.iter().fold(F::zero(), |s, &d| s + d * d) / n;
    let grad = diff.mapv(|d| real::<F>(2.0) * d / n);
    (loss, grad)
}

/// Huber loss (quadratic within `delta`, linear beyond), mean over elements, and its gradient.
pub fn huber<F: Real>(pred: &Array2<F>, target: ArrayView2<'_, F>, delta: F) -> (F, Array2<F>) {
    let n = real::<F>(pred.len().max(1) as f64);
    let half = real::<F>(0.5);
    let diff = pred - &target;
    let loss = diff.iter().fold(F::zero(), |s, &d| {
        let a = d.abs();
        s + if a <= delta {
            half * d * d
        } else {
            delta * (a - half * delta)
        }
    }) / n;
    let grad = diff.mapv(|d| d.max(-delta).min(delta) / n);
    (loss, grad)
}

/// Adam (Kingma & Ba 2015) over a whole parameter buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam<F> {
    /// Learning rate.
    pub lr: F,
    /// First-moment decay.
    pub beta1: F,
    /// Second-moment decay.
    pub beta2: F,
    /// Denominator floor.
    pub eps: F,
    m: Vec<F>,
    v: Vec<F>,
    t: i32,
}

impl<F: Real> Adam<F> {
    /// Adam with learning rate `lr` and the usual β₁ 0.9, β₂ 0.999, ε 1e-8.
    pub fn new(lr: F) -> Adam<F> {
        Adam {
            lr,
            beta1: real(0.9),
            beta2: real(0.999),
            eps: real(1e-8),
            m: Vec::new(),
            v: Vec::new(),
            t: 0,
        }
    }

    /// One step on `params` from their accumulated gradients.
    pub fn step(&mut self, params: &mut Params<F>) {
        let n = params.data.len();
        self.m.resize(n, F::zero());
        self.v.resize(n, F::zero());
        self.t += 1;
        let c1 = F::one() - self.beta1.powi(self.t);
        let c2 = F::one() - self.beta2.powi(self.t);
        // Moments of parameters whose gradient stays zero (a dead ReLU unit) decay towards
        // subnormal numbers, which are ~100× slower to compute with; below `tiny` they are
        // flushed to zero, which changes no update by more than that amount.
        let tiny = F::min_positive_value() * real::<F>(1e6);
        for i in 0..n {
            let g = params.grad[i];
            self.m[i] = self.beta1 * self.m[i] + (F::one() - self.beta1) * g;
            self.v[i] = self.beta2 * self.v[i] + (F::one() - self.beta2) * g * g;
            if self.m[i].abs() < tiny {
                self.m[i] = F::zero();
            }
            if self.v[i] < tiny {
                self.v[i] = F::zero();
            }
            let mh = self.m[i] / c1;
            let vh = self.v[i] / c2;
            params.data[i] -= self.lr * mh / (vh.sqrt() + self.eps);
        }
    }
}

/// Layer normalisation over each row's features, with a learned gain and bias
/// (`y = γ ⊙ (x − μ) / √(σ² + ε) + β`), `γ` then `β` in the parameter buffer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerNorm {
    /// Features per row.
    pub features: usize,
    /// Offset of `γ` (`β` follows).
    pub offset: usize,
    /// The variance floor ε.
    pub eps: f64,
}

/// What [`LayerNorm::forward`] keeps for the backward pass.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerNormCache<F> {
    /// The normalised input `x̂`.
    pub normed: Array2<F>,
    /// `1 / √(σ² + ε)` per row.
    pub inv_std: Array1<F>,
}

impl LayerNorm {
    /// A layer with `γ = 1`, `β = 0`, ε = 1e-5.
    pub fn new<F: Real>(params: &mut Params<F>, features: usize) -> LayerNorm {
        let offset = params.alloc(2 * features, |i| {
            if i < features {
                F::one()
            } else {
                F::zero()
            }
        });
        LayerNorm {
            features,
            offset,
            eps: 1e-5,
        }
    }

    /// The normalised batch and what the backward pass needs.
    pub fn forward<F: Real>(
        &self,
        params: &Params<F>,
        x: ArrayView2<'_, F>,
    ) -> (Array2<F>, LayerNormCache<F>) {
        let d = self.features;
        let n = real::<F>(d as f64);
        let eps = real::<F>(self.eps);
        let gamma = &params.data[self.offset..self.offset + d];
        let beta = &params.data[self.offset + d..self.offset + 2 * d];
        let mut normed = x.to_owned();
        let mut inv_std = Array1::zeros(x.nrows());
        let mut y = Array2::zeros(x.raw_dim());
        for (i, mut row) in normed.rows_mut().into_iter().enumerate() {
            let mean = row.fold(F::zero(), |s, &v| s + v) / n;
            let var = row.fold(F::zero(), |s, &v| s + (v - mean) * (v - mean)) / n;
            let k = F::one() / (var + eps).sqrt();
            inv_std[i] = k;
            row.mapv_inplace(|v| (v - mean) * k);
            for j in 0..d {
                y[[i, j]] = gamma[j] * row[j] + beta[j];
            }
        }
        (y, LayerNormCache { normed, inv_std })
    }

    /// Adds `dL/dγ`, `dL/dβ` to the gradients and returns `dL/dx`.
    pub fn backward<F: Real>(
        &self,
        params: &mut Params<F>,
        cache: &LayerNormCache<F>,
        dy: ArrayView2<'_, F>,
    ) -> Array2<F> {
        let d = self.features;
        let n = real::<F>(d as f64);
        let mut dx = Array2::zeros(dy.raw_dim());
        for i in 0..dy.nrows() {
            let xh = cache.normed.row(i);
            let mut dxh = vec![F::zero(); d];
            for j in 0..d {
                let g = dy[[i, j]];
                params.grad[self.offset + j] += g * xh[j];
                params.grad[self.offset + d + j] += g;
                dxh[j] = g * params.data[self.offset + j];
            }
            let sum = dxh.iter().fold(F::zero(), |s, &v| s + v);
            let dot = dxh
                .iter()
                .zip(xh.iter())
                .fold(F::zero(), |s, (&a, &b)| s + a * b);
            let k = cache.inv_std[i];
            for j in 0..d {
                dx[[i, j]] = k / n * (n * dxh[j] - sum - xh[j] * dot);
            }
        }
        dx
    }
}

/// Row-wise log-sum-exp `log Σⱼ exp(x[i, j])`, computed stably (shifted by each row's maximum);
/// CQL's regulariser (paper eq. 5) takes it over sampled actions' Q-values.
pub fn logsumexp<F: Real>(x: &Array2<F>) -> Array1<F> {
    x.rows()
        .into_iter()
        .map(|r| {
            let m = r.fold(F::neg_infinity(), |a, &b| a.max(b));
            if m == F::neg_infinity() {
                return m;
            }
            m + r.fold(F::zero(), |s, &v| s + (v - m).exp()).ln()
        })
        .collect()
}

/// Row-wise softmax (stable).
pub fn softmax<F: Real>(x: &Array2<F>) -> Array2<F> {
    let lse = logsumexp(x);
    let mut y = x.clone();
    for (mut row, &l) in y.rows_mut().into_iter().zip(lse.iter()) {
        row.mapv_inplace(|v| (v - l).exp());
    }
    y
}

/// Backward of [`logsumexp`]: `d lse_i / d x_ij = softmax(x)_ij`, times the upstream `dl`.
pub fn logsumexp_backward<F: Real>(x: &Array2<F>, dl: ArrayView1<'_, F>) -> Array2<F> {
    let mut g = softmax(x);
    for (mut row, &d) in g.rows_mut().into_iter().zip(dl.iter()) {
        row.mapv_inplace(|v| v * d);
    }
    g
}

/// Backward of [`softmax`] from its output `y`: `dx = y ⊙ (dy − Σⱼ dy ⊙ y)` per row.
pub fn softmax_backward<F: Real>(y: &Array2<F>, dy: ArrayView2<'_, F>) -> Array2<F> {
    let mut dx = Array2::zeros(y.raw_dim());
    for ((mut out, yr), dr) in dx.rows_mut().into_iter().zip(y.rows()).zip(dy.rows()) {
        let dot = yr
            .iter()
            .zip(dr.iter())
            .fold(F::zero(), |s, (&a, &b)| s + a * b);
        for ((o, &a), &b) in out.iter_mut().zip(yr.iter()).zip(dr.iter()) {
            *o = a * (b - dot);
        }
    }
    dx
}

/// Log-density of a diagonal Gaussian, per row: `Σⱼ −½((a−μ)/σ)² − log σ − ½ log 2π`, with
/// `log_std` per action dimension (MAPPO's learned log-std). Returns the log-probabilities and
/// their gradients with respect to `mean` (per element) and `log_std` (summed over rows).
pub fn gaussian_log_prob<F: Real>(
    action: ArrayView2<'_, F>,
    mean: ArrayView2<'_, F>,
    log_std: ArrayView1<'_, F>,
) -> (Array1<F>, Array2<F>, Array1<F>) {
    let half_log_2pi = real::<F>(0.5 * (2.0 * std::f64::consts::PI).ln());
    let half = real::<F>(0.5);
    let (n, d) = mean.dim();
    let mut lp = Array1::zeros(n);
    let mut d_mean = Array2::zeros((n, d));
    let mut d_log_std = Array1::zeros(d);
    for i in 0..n {
        for j in 0..d {
            let s = log_std[j].exp();
            let z = (action[[i, j]] - mean[[i, j]]) / s;
            lp[i] -= half * z * z + log_std[j] + half_log_2pi;
            d_mean[[i, j]] = z / s;
            d_log_std[j] += z * z - F::one();
        }
    }
    (lp, d_mean, d_log_std)
}

/// Entropy of a diagonal Gaussian, `Σⱼ log σⱼ + ½ log 2πe`; its gradient with respect to each
/// `log σⱼ` is 1.
pub fn gaussian_entropy<F: Real>(log_std: ArrayView1<'_, F>) -> F {
    let c = real::<F>(0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln());
    log_std.iter().fold(F::zero(), |s, &l| s + l + c)
}

/// Multi-head scaled dot-product attention with a key-padding mask (Vaswani et al. 2017), over
/// a batch of token sequences already embedded to `d_model`: per head `h`,
/// `softmax(q_h k_hᵀ / √d_h) v_h` with `q = x Wqᵀ + bq`, `k = x Wkᵀ + bk`, `v = x Wvᵀ + bv` and
/// padded tokens left out of every softmax. The heads' outputs are concatenated; the output
/// projection is a separate [`Linear`] (the weight file's `attn.out`).
///
/// Only the first `queries` tokens ask (1 for the deployed policy, where the ego token attends
/// to every road user; the token count for full self-attention); every present token answers. A
/// row whose tokens are all padding gives zeros.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Attention {
    /// Width of a token.
    pub d_model: usize,
    /// Heads (`d_model` is a multiple of it).
    pub heads: usize,
    /// Query projection.
    pub q: Linear,
    /// Key projection.
    pub k: Linear,
    /// Value projection.
    pub v: Linear,
}

/// What [`Attention::forward`] keeps for the backward pass.
#[derive(Clone, Debug, PartialEq)]
pub struct AttentionCache<F> {
    n: usize,
    tokens: usize,
    queries: usize,
    x: Array2<F>,
    xq: Array2<F>,
    q: Array2<F>,
    k: Array2<F>,
    v: Array2<F>,
    mask: Vec<bool>,
    /// Attention weights `[row][head][query][token]`, flat.
    weights: Vec<F>,
}

impl Attention {
    /// Three `d_model × d_model` projections in `params` (PyTorch's default initialisation).
    pub fn new<F: Real>(
        params: &mut Params<F>,
        d_model: usize,
        heads: usize,
        mut uniform: impl FnMut() -> f64,
    ) -> Attention {
        assert!(
            heads > 0 && d_model.is_multiple_of(heads),
            "d_model {d_model} is not a multiple of {heads} heads"
        );
        let q = Linear::new(params, d_model, d_model, &mut uniform);
        let k = Linear::new(params, d_model, d_model, &mut uniform);
        let v = Linear::new(params, d_model, d_model, &mut uniform);
        Attention {
            d_model,
            heads,
            q,
            k,
            v,
        }
    }

    /// The attended values `[n, queries, d_model]` for tokens `x` of shape
    /// `[n, tokens, d_model]` with `mask[i, j]` true where token `j` of row `i` is present.
    pub fn forward<F: Real>(
        &self,
        params: &Params<F>,
        x: ArrayView3<'_, F>,
        mask: ArrayView2<'_, bool>,
        queries: usize,
    ) -> (Array3<F>, AttentionCache<F>) {
        let (n, t, d) = x.dim();
        assert_eq!(d, self.d_model, "token width");
        assert_eq!(mask.dim(), (n, t), "mask shape");
        let nq = queries.min(t);
        let flat = |rows: usize, take: usize| {
            Array2::from_shape_fn((rows * take, d), |(r, c)| x[[r / take, r % take, c]])
        };
        let xf = flat(n, t);
        let xq = flat(n, nq);
        let q = self.q.forward(params, xq.view());
        let k = self.k.forward(params, xf.view());
        let v = self.v.forward(params, xf.view());
        let (heads, dh) = (self.heads, d / self.heads);
        let scale = F::one() / real::<F>(dh as f64).sqrt();
        let mut weights = vec![F::zero(); n * heads * nq * t];
        let mut out = Array3::zeros((n, nq, d));
        let mut scores = vec![F::zero(); t];
        for i in 0..n {
            for h in 0..heads {
                let cols = h * dh..(h + 1) * dh;
                for a in 0..nq {
                    let mut max = F::neg_infinity();
                    for j in 0..t {
                        if mask[[i, j]] {
                            let s = cols
                                .clone()
                                .fold(F::zero(), |s, c| s + q[[i * nq + a, c]] * k[[i * t + j, c]])
                                * scale;
                            scores[j] = s;
                            max = max.max(s);
                        }
                    }
                    if max == F::neg_infinity() {
                        continue; // every token is padding: zeros
                    }
                    let w = &mut weights[((i * heads + h) * nq + a) * t..][..t];
                    let mut total = F::zero();
                    for j in 0..t {
                        if mask[[i, j]] {
                            w[j] = (scores[j] - max).exp();
                            total += w[j];
                        }
                    }
                    for j in 0..t {
                        w[j] = w[j] / total;
                        if w[j] != F::zero() {
                            for c in cols.clone() {
                                out[[i, a, c]] += w[j] * v[[i * t + j, c]];
                            }
                        }
                    }
                }
            }
        }
        let cache = AttentionCache {
            n,
            tokens: t,
            queries: nq,
            x: xf,
            xq,
            q,
            k,
            v,
            mask: mask.iter().copied().collect(),
            weights,
        };
        (out, cache)
    }

    /// Adds the projections' gradients to the buffer and returns `dL/dx`, `[n, tokens,
    /// d_model]`, from the output's gradient `dy`, `[n, queries, d_model]`.
    pub fn backward<F: Real>(
        &self,
        params: &mut Params<F>,
        cache: &AttentionCache<F>,
        dy: ArrayView3<'_, F>,
    ) -> Array3<F> {
        let (n, t, nq, d) = (cache.n, cache.tokens, cache.queries, self.d_model);
        assert_eq!(dy.dim(), (n, nq, d), "gradient shape");
        let (heads, dh) = (self.heads, d / self.heads);
        let scale = F::one() / real::<F>(dh as f64).sqrt();
        let (q, k, v) = (&cache.q, &cache.k, &cache.v);
        let mut dq = Array2::zeros(q.raw_dim());
        let mut dk = Array2::zeros(k.raw_dim());
        let mut dv = Array2::zeros(v.raw_dim());
        let mut dw = vec![F::zero(); t];
        for i in 0..n {
            for h in 0..heads {
                let cols = h * dh..(h + 1) * dh;
                for a in 0..nq {
                    let w = &cache.weights[((i * heads + h) * nq + a) * t..][..t];
                    let mut dot = F::zero();
                    for j in 0..t {
                        dw[j] = F::zero();
                        if cache.mask[i * t + j] {
                            for c in cols.clone() {
                                let g = dy[[i, a, c]];
                                dw[j] += g * v[[i * t + j, c]];
                                dv[[i * t + j, c]] += w[j] * g;
                            }
                            dot += w[j] * dw[j];
                        }
                    }
                    for j in 0..t {
                        if !cache.mask[i * t + j] {
                            continue;
                        }
                        let ds = w[j] * (dw[j] - dot) * scale;
                        for c in cols.clone() {
                            dq[[i * nq + a, c]] += ds * k[[i * t + j, c]];
                            dk[[i * t + j, c]] += ds * q[[i * nq + a, c]];
                        }
                    }
                }
            }
        }
        let dxq = self.q.backward(params, cache.xq.view(), dq.view());
        let dxk = self.k.backward(params, cache.x.view(), dk.view());
        let dxv = self.v.backward(params, cache.x.view(), dv.view());
        Array3::from_shape_fn((n, t, d), |(i, j, c)| {
            let r = i * t + j;
            let from_q = if j < nq {
                dxq[[i * nq + j, c]]
            } else {
                F::zero()
            };
            dxk[[r, c]] + dxv[[r, c]] + from_q
        })
    }
}

/// A batch as a 2-D array from rows.
pub fn batch<F: Real>(rows: &[Vec<F>]) -> Array2<F> {
    let n = rows.len();
    let d = rows.first().map_or(0, Vec::len);
    Array2::from_shape_fn((n, d), |(i, j)| rows[i][j])
}

/// A 1-D array, for convenience in tests and callers.
pub fn vector<F: Real>(v: &[F]) -> Array1<F> {
    Array1::from(v.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::rng::Rng;

    /// A two-layer network `tanh(relu(x W1ᵀ + b1) W2ᵀ + b2)` and its MSE against `target`.
    struct Net {
        l1: Linear,
        l2: Linear,
    }

    impl Net {
        fn loss(&self, p: &Params<f64>, x: &Array2<f64>, target: &Array2<f64>) -> f64 {
            let h = relu(&self.l1.forward(p, x.view()));
            let y = tanh(&self.l2.forward(p, h.view()));
            mse(&y, target.view()).0
        }

        /// Loss, with parameter gradients accumulated and the input gradient returned.
        fn backward(
            &self,
            p: &mut Params<f64>,
            x: &Array2<f64>,
            target: &Array2<f64>,
        ) -> (f64, Array2<f64>) {
            let z1 = self.l1.forward(p, x.view());
            let h = relu(&z1);
            let y = tanh(&self.l2.forward(p, h.view()));
            let (loss, dy) = mse(&y, target.view());
            let dz2 = tanh_backward(&y, dy.view());
            let dh = self.l2.backward(p, h.view(), dz2.view());
            let dz1 = relu_backward(&z1, dh.view());
            (loss, self.l1.backward(p, x.view(), dz1.view()))
        }
    }

    fn setup(seed: u64) -> (Net, Params<f64>, Array2<f64>, Array2<f64>) {
        let mut rng = Rng::new(seed);
        let mut p = Params::new();
        let l1 = Linear::new(&mut p, 5, 7, || rng.uniform());
        let l2 = Linear::new(&mut p, 7, 3, || rng.uniform());
        let x = Array2::from_shape_fn((4, 5), |_| rng.range(-2.0, 2.0));
        let t = Array2::from_shape_fn((4, 3), |_| rng.range(-0.9, 0.9));
        (Net { l1, l2 }, p, x, t)
    }

    #[test]
    fn parameter_and_input_gradients_match_central_differences() {
        for seed in 1..6 {
            let (net, mut p, x, t) = setup(seed);
            p.zero_grad();
            let (loss, dx) = net.backward(&mut p, &x, &t);
            assert!((loss - net.loss(&p, &x, &t)).abs() < 1e-12);
            let h = 1e-6;
            for i in 0..p.data.len() {
                let mut q = p.clone();
                q.data[i] += h;
                let up = net.loss(&q, &x, &t);
                q.data[i] -= 2.0 * h;
                let down = net.loss(&q, &x, &t);
                let fd = (up - down) / (2.0 * h);
                assert!(
                    (fd - p.grad[i]).abs() < 1e-7 + 1e-5 * fd.abs(),
                    "param {i}: {fd} vs {}",
                    p.grad[i]
                );
            }
            for ((r, c), &g) in dx.indexed_iter() {
                let mut xp = x.clone();
                xp[[r, c]] += h;
                let up = net.loss(&p, &xp, &t);
                xp[[r, c]] -= 2.0 * h;
                let down = net.loss(&p, &xp, &t);
                let fd = (up - down) / (2.0 * h);
                assert!(
                    (fd - g).abs() < 1e-7 + 1e-5 * fd.abs(),
                    "input {r},{c}: {fd} vs {g}"
                );
            }
        }
    }

    #[test]
    fn huber_gradient_matches_differences_on_both_sides_of_delta() {
        let pred = batch(&[vec![0.3, -2.5, 4.0], vec![0.0, 1.2, -0.4]]);
        let target = batch(&[vec![0.0, 0.0, 0.0], vec![0.5, -1.0, 0.1]]);
        let (_, g) = huber(&pred, target.view(), 1.0);
        let h = 1e-6;
        for ((r, c), &gi) in g.indexed_iter() {
            let mut a = pred.clone();
            a[[r, c]] += h;
            let up = huber(&a, target.view(), 1.0).0;
            a[[r, c]] -= 2.0 * h;
            let down = huber(&a, target.view(), 1.0).0;
            assert!(((up - down) / (2.0 * h) - gi).abs() < 1e-8);
        }
        assert!(
            (huber(&batch(&[vec![3.0]]), batch(&[vec![0.0]]).view(), 1.0).0 - 2.5).abs() < 1e-12
        );
    }

    #[test]
    fn adam_fits_a_small_regression_and_clipping_bounds_the_norm() {
        let (net, mut p, x, t) = setup(9);
        let start = net.loss(&p, &x, &t);
        let mut opt = Adam::new(1e-2);
        for _ in 0..500 {
            p.zero_grad();
            net.backward(&mut p, &x, &t);
            opt.step(&mut p);
        }
        let end = net.loss(&p, &x, &t);
        assert!(end < start * 0.01, "{start} -> {end}");
        p.grad
            .iter_mut()
            .enumerate()
            .for_each(|(i, g)| *g = i as f64);
        let before = p.clip_grad_norm(1.0);
        assert!(before > 1.0);
        let after = p.grad.iter().map(|g| g * g).sum::<f64>().sqrt();
        assert!((after - 1.0).abs() < 1e-12);
    }

    /// Central-difference gradient of a scalar function of a 2-D array.
    fn numeric(x: &Array2<f64>, f: impl Fn(&Array2<f64>) -> f64) -> Array2<f64> {
        let h = 1e-6;
        let mut g = Array2::zeros(x.raw_dim());
        for (idx, gi) in g.indexed_iter_mut() {
            let mut a = x.clone();
            a[idx] += h;
            let up = f(&a);
            a[idx] -= 2.0 * h;
            *gi = (up - f(&a)) / (2.0 * h);
        }
        g
    }

    fn close(a: &Array2<f64>, b: &Array2<f64>) {
        for (x, y) in a.iter().zip(b.iter()) {
            assert!((x - y).abs() < 1e-7 + 1e-5 * y.abs(), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn logsumexp_and_softmax_are_stable_and_their_gradients_match_differences() {
        let x = batch(&[
            vec![1000.0, 1000.0],
            vec![-3.0, 0.5],
            vec![f64::NEG_INFINITY, 2.0],
        ]);
        let l = logsumexp(&x);
        assert!((l[0] - (1000.0 + 2f64.ln())).abs() < 1e-9, "no overflow");
        assert!((l[2] - 2.0).abs() < 1e-12);
        let s = softmax(&x);
        assert!(s.rows().into_iter().all(|r| (r.sum() - 1.0).abs() < 1e-12));
        let x = batch(&[vec![0.3, -1.2, 2.0, 0.1], vec![1.5, 1.4, -0.7, 0.0]]);
        let w = vector(&[0.7, -1.3]);
        let g = logsumexp_backward(&x, w.view());
        close(&g, &numeric(&x, |a| logsumexp(a).dot(&w)));
        let dy = batch(&[vec![0.2, -0.5, 1.0, 0.3], vec![-1.0, 0.4, 0.0, 2.0]]);
        let g = softmax_backward(&softmax(&x), dy.view());
        close(&g, &numeric(&x, |a| (softmax(a) * &dy).sum()));
    }

    #[test]
    fn gaussian_log_prob_and_its_gradients_match_differences() {
        let act = batch(&[vec![0.5, -1.0], vec![2.0, 0.3], vec![-0.2, 0.0]]);
        let mean = batch(&[vec![0.1, -0.7], vec![1.0, 0.5], vec![0.0, -0.4]]);
        let ls = vector(&[-0.3, 0.4]);
        let (lp, dm, dls) = gaussian_log_prob(act.view(), mean.view(), ls.view());
        // Against the textbook density.
        let s0 = (-0.3f64).exp();
        let s1 = 0.4f64.exp();
        let pdf = |x: f64, m: f64, s: f64| {
            (-(x - m) * (x - m) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt())
        };
        assert!((lp[0] - (pdf(0.5, 0.1, s0) * pdf(-1.0, -0.7, s1)).ln()).abs() < 1e-12);
        let total = |m: &Array2<f64>, l: &Array1<f64>| {
            gaussian_log_prob(act.view(), m.view(), l.view()).0.sum()
        };
        close(&dm, &numeric(&mean, |m| total(m, &ls)));
        let l2 = ls.clone().insert_axis(Axis(0));
        let num = numeric(&l2, |l| total(&mean, &l.row(0).to_owned()));
        close(&dls.insert_axis(Axis(0)), &num);
        let h = gaussian_entropy(ls.view());
        let want = -0.3 + 0.4 + (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
        assert!((h - want).abs() < 1e-12);
    }

    #[test]
    fn layer_norm_normalises_and_its_gradients_match_differences() {
        let mut rng = Rng::new(11);
        let mut p: Params<f64> = Params::new();
        let ln = LayerNorm::new(&mut p, 5);
        // Non-trivial gain and bias, so their gradients are tested too.
        for v in p.data.iter_mut() {
            *v += rng.range(-0.5, 0.5);
        }
        let x = Array2::from_shape_fn((3, 5), |_| rng.range(-3.0, 3.0));
        let w = Array2::from_shape_fn((3, 5), |_| rng.range(-1.0, 1.0));
        let loss = |p: &Params<f64>, x: &Array2<f64>| (ln.forward(p, x.view()).0 * &w).sum();
        let (_, cache) = ln.forward(&p, x.view());
        for r in cache.normed.rows() {
            assert!(r.sum().abs() < 1e-9 && ((r.mapv(|v| v * v).sum() / 5.0) - 1.0).abs() < 1e-4);
        }
        p.zero_grad();
        let dx = ln.backward(&mut p, &cache, w.view());
        close(&dx, &numeric(&x, |a| loss(&p, a)));
        let h = 1e-6;
        for i in 0..p.data.len() {
            let mut q = p.clone();
            q.data[i] += h;
            let up = loss(&q, &x);
            q.data[i] -= 2.0 * h;
            let fd = (up - loss(&q, &x)) / (2.0 * h);
            assert!((fd - p.grad[i]).abs() < 1e-7 + 1e-5 * fd.abs(), "param {i}");
        }
    }

    #[test]
    fn attention_masks_padding_and_its_gradients_match_differences() {
        let mut rng = Rng::new(21);
        let mut p: Params<f64> = Params::new();
        let att = Attention::new(&mut p, 8, 2, || rng.uniform());
        let (n, t) = (3, 5);
        let x = Array3::from_shape_fn((n, t, 8), |_| rng.range(-1.5, 1.5));
        // Row 0 full, row 1 with padding in the middle, row 2 all padding.
        let mask = Array2::from_shape_fn((n, t), |(i, j)| match i {
            0 => true,
            1 => j != 1 && j != 3,
            _ => false,
        });
        for queries in [1, t] {
            let w = Array3::from_shape_fn((n, queries, 8), |_| rng.range(-1.0, 1.0));
            let loss = |p: &Params<f64>, x: &Array3<f64>| {
                (att.forward(p, x.view(), mask.view(), queries).0 * &w).sum()
            };
            let (y, cache) = att.forward(&p, x.view(), mask.view(), queries);
            assert!(y.index_axis(Axis(0), 2).iter().all(|&v| v == 0.0));
            // A padded token's content changes nothing.
            let mut x2 = x.clone();
            x2[[1, 3, 0]] += 10.0;
            let y2 = att.forward(&p, x2.view(), mask.view(), queries).0;
            let (a, b) = (y.index_axis(Axis(0), 1), y2.index_axis(Axis(0), 1));
            let rows = if queries == 1 { 1 } else { 3 }; // query 3 itself is moved
            for r in 0..rows {
                for c in 0..8 {
                    assert!((a[[r, c]] - b[[r, c]]).abs() < 1e-12);
                }
            }
            p.zero_grad();
            let dx = att.backward(&mut p, &cache, w.view());
            let h = 1e-6;
            for ((i, j, c), &g) in dx.indexed_iter() {
                let mut xp = x.clone();
                xp[[i, j, c]] += h;
                let up = loss(&p, &xp);
                xp[[i, j, c]] -= 2.0 * h;
                let fd = (up - loss(&p, &xp)) / (2.0 * h);
                assert!(
                    (fd - g).abs() < 1e-7 + 1e-5 * fd.abs(),
                    "x[{i},{j},{c}]: {fd} vs {g}"
                );
            }
            for i in 0..p.data.len() {
                let mut q = p.clone();
                q.data[i] += h;
                let up = loss(&q, &x);
                q.data[i] -= 2.0 * h;
                let fd = (up - loss(&q, &x)) / (2.0 * h);
                assert!((fd - p.grad[i]).abs() < 1e-7 + 1e-5 * fd.abs(), "param {i}");
            }
        }
    }

    #[test]
    fn the_same_code_runs_in_f32() {
        let mut rng = Rng::new(3);
        let mut p: Params<f32> = Params::new();
        let l = Linear::new(&mut p, 3, 2, || rng.uniform());
        let x = batch(&[vec![1.0f32, 2.0, 3.0]]);
        let y = l.forward(&p, x.view());
        let dx = l.backward(&mut p, x.view(), batch(&[vec![1.0f32, 0.0]]).view());
        assert_eq!((y.dim(), dx.dim(), p.data.len()), ((1, 2), (1, 3), l.len()));
        assert_eq!(vector(&[1.0f32]).len(), 1);
    }
}
