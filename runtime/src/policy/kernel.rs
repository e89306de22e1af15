//! The one numerical kernel of the forward pass: a batched dense layer `Y = X Wᵀ + b`, optionally
//! followed by ReLU, with `W` stored transposed.
//!
//! The body is written once, generically, and compiled three times: portable (whatever the
//! build target allows), and with AVX2+FMA or AVX-512 enabled for CPUs that have them, chosen at
//! run time ([`Kernel::detect`]). It works on register tiles of up to 4 rows × 32 outputs, so each
//! weight is loaded once per 4 rows and the accumulators never leave registers.

use super::Dense;

/// Which compiled variant of the kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Plain Rust for the build target; multiply and add are separate (no FMA).
    Portable,
    /// x86-64 with AVX2 and FMA.
    Avx2Fma,
    /// x86-64 with AVX-512F (and AVX2, FMA).
    Avx512,
}

impl Kernel {
    /// The fastest variant this CPU supports.
    pub fn detect() -> Kernel {
        [Kernel::Avx512, Kernel::Avx2Fma]
            .into_iter()
            .find(|k| k.is_supported())
            .unwrap_or(Kernel::Portable)
    }

    /// Every variant this CPU supports.
    pub fn supported() -> impl Iterator<Item = Kernel> {
        [Kernel::Portable, Kernel::Avx2Fma, Kernel::Avx512]
            .into_iter()
            .filter(|k| k.is_supported())
    }

    /// Whether this CPU can run the variant.
    pub fn is_supported(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => {
                Kernel::Avx2Fma.is_supported() && std::arch::is_x86_feature_detected!("avx512f")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// A short name, for reports.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx2Fma => "avx2+fma",
            Kernel::Avx512 => "avx512",
        }
    }

    /// `y[r] = W x[r] + b` for `rows` rows (then ReLU if `relu`). `x` holds `rows × n_in` values,
    /// `y` `rows × n_out`.
    #[inline]
    pub(super) fn dense(self, layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
        debug_assert!(x.len() >= rows * layer.n_in && y.len() >= rows * layer.n_out);
        match self {
            Kernel::Portable => dense_impl::<false>(layer, x, rows, y, relu),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a policy only holds this variant if `is_supported` found AVX2 and FMA on
            // this CPU (`Policy::with_kernel`).
            Kernel::Avx2Fma => unsafe { dense_avx2(layer, x, rows, y, relu) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for AVX-512F.
            Kernel::Avx512 => unsafe { dense_avx512(layer, x, rows, y, relu) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => dense_impl::<false>(layer, x, rows, y, relu),
        }
    }
}

/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dense_avx2(layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
    dense_impl::<true>(layer, x, rows, y, relu)
}

/// # Safety
/// The CPU must support AVX-512F, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn dense_avx512(layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
    dense_impl::<true>(layer, x, rows, y, relu)
}

/// Output columns per register tile.
const COLS: usize = 32;

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, x: f32, w: f32) -> f32 {
    if FMA {
        w.mul_add(x, acc)
    } else {
        acc + x * w
    }
}

#[inline(always)]
fn dense_impl<const FMA: bool>(layer: &Dense, x: &[f32], rows: usize, y: &mut [f32], relu: bool) {
    let mut r = 0;
    while r < rows {
        match rows - r {
            1 => rows_impl::<1, FMA>(layer, x, r, y, relu),
            2 => rows_impl::<2, FMA>(layer, x, r, y, relu),
            3 => rows_impl::<3, FMA>(layer, x, r, y, relu),
            _ => rows_impl::<4, FMA>(layer, x, r, y, relu),
        }
        r += (rows - r).min(4);
    }
}

/// Rows `r0 .. r0 + R` of the output.
#[inline(always)]
fn rows_impl<const R: usize, const FMA: bool>(
    layer: &Dense,
    x: &[f32],
    r0: usize,
    y: &mut [f32],
    relu: bool,
) {
    let (n_in, n_out) = (layer.n_in, layer.n_out);
    let xs: [&[f32]; R] = core::array::from_fn(|j| &x[(r0 + j) * n_in..(r0 + j + 1) * n_in]);
    let mut col = 0;
    while col + COLS <= n_out {
        let mut acc = [[0.0f32; COLS]; R];
        for a in acc.iter_mut() {
            a.copy_from_slice(&layer.b[col..col + COLS]);
        }
        for i in 0..n_in {
            let w = &layer.wt[i * n_out + col..i * n_out + col + COLS];
            for j in 0..R {
                let xv = xs[j][i];
                for (a, &wv) in acc[j].iter_mut().zip(w) {
                    *a = madd::<FMA>(*a, xv, wv);
                }
            }
        }
        for (j, a) in acc.iter().enumerate() {
            let out = &mut y[(r0 + j) * n_out + col..(r0 + j) * n_out + col + COLS];
            for (o, &v) in out.iter_mut().zip(a) {
                *o = if relu { v.max(0.0) } else { v };
            }
        }
        col += COLS;
    }
    // The remaining columns (fewer than a tile): one at a time.
    for c in col..n_out {
        for j in 0..R {
            let mut acc = layer.b[c];
            for (i, &xv) in xs[j].iter().enumerate() {
                acc = madd::<FMA>(acc, xv, layer.wt[i * n_out + c]);
            }
            y[(r0 + j) * n_out + c] = if relu { acc.max(0.0) } else { acc };
        }
    }
}
