//! The one numerical kernel of the forward pass: a batched dense layer `Y = X Wᵀ + b`, optionally
//! followed by ReLU, with `W` stored transposed (`[n_in][n_out]`, see [`pack`]), so that one input
//! multiplies a contiguous run of outputs.
//!
//! The body is written once, generically, and compiled three times: portable (whatever the
//! build target allows), and with AVX2+FMA or AVX-512 enabled for CPUs that have them, chosen at
//! run time ([`Kernel::detect`]). It works on register tiles of up to 4 rows × 128 outputs, so each
//! weight is loaded once per tile of rows and the accumulators never leave registers.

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
    ///
    /// `live` is scratch of at least `layer.n_in` entries (the caller owns it, so nothing is
    /// zeroed or allocated per call).
    pub(super) fn dense(
        self,
        layer: &Dense,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        relu: bool,
        live: &mut [u16],
    ) {
        debug_assert!(x.len() >= rows * layer.n_in && y.len() >= rows * layer.n_out);
        debug_assert!(live.len() >= layer.n_in);
        match self {
            Kernel::Portable => dense_impl::<false, false>(layer, x, rows, y, relu, live),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a policy only holds this variant if `is_supported` found AVX2 and FMA on
            // this CPU (`Policy::with_kernel`).
            Kernel::Avx2Fma => unsafe { dense_avx2(layer, x, rows, y, relu, live) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for AVX-512F.
            Kernel::Avx512 => unsafe { dense_avx512(layer, x, rows, y, relu, live) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => dense_impl::<false, false>(layer, x, rows, y, relu, live),
        }
    }
}

/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dense_avx2(
    layer: &Dense,
    x: &[f32],
    rows: usize,
    y: &mut [f32],
    relu: bool,
    live: &mut [u16],
) {
    dense_impl::<true, false>(layer, x, rows, y, relu, live)
}

/// # Safety
/// The CPU must support AVX-512F, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn dense_avx512(
    layer: &Dense,
    x: &[f32],
    rows: usize,
    y: &mut [f32],
    relu: bool,
    live: &mut [u16],
) {
    dense_impl::<true, true>(layer, x, rows, y, relu, live)
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, x: f32, w: f32) -> f32 {
    if FMA {
        w.mul_add(x, acc)
    } else {
        acc + x * w
    }
}

#[inline(always)]
fn dense_impl<const FMA: bool, const WIDE: bool>(
    layer: &Dense,
    x: &[f32],
    rows: usize,
    y: &mut [f32],
    relu: bool,
    live: &mut [u16],
) {
    let mut r = 0;
    while r < rows {
        // Tiles of R rows × C columns keep R·C/16 (AVX-512) or R·C/8 (AVX2) independent
        // accumulators in flight: enough to hide the FMA latency, few enough to stay in the 32
        // (WIDE) or 16 vector registers. Sizes measured on the development machine.
        let step = match (rows - r, WIDE) {
            (1, true) => rows_impl::<1, 128, FMA>(layer, x, r, y, relu, live),
            (2, true) => rows_impl::<2, 128, FMA>(layer, x, r, y, relu, live),
            (3, true) => rows_impl::<3, 64, FMA>(layer, x, r, y, relu, live),
            (_, true) => rows_impl::<4, 64, FMA>(layer, x, r, y, relu, live),
            (1, false) => rows_impl::<1, 64, FMA>(layer, x, r, y, relu, live),
            (2, false) => rows_impl::<2, 32, FMA>(layer, x, r, y, relu, live),
            (3, false) => rows_impl::<3, 32, FMA>(layer, x, r, y, relu, live),
            (_, false) => rows_impl::<4, 16, FMA>(layer, x, r, y, relu, live),
        };
        r += step;
    }
}

/// Rows `r0 .. r0 + R` of the output, in tiles of `C` columns; returns `R`.
#[inline(always)]
fn rows_impl<const R: usize, const C: usize, const FMA: bool>(
    layer: &Dense,
    x: &[f32],
    r0: usize,
    y: &mut [f32],
    relu: bool,
    live: &mut [u16],
) -> usize {
    let (n_in, n_out) = (layer.n_in, layer.n_out);
    let xs: [&[f32]; R] = core::array::from_fn(|j| &x[(r0 + j) * n_in..(r0 + j + 1) * n_in]);
    // Inputs that are zero in all R rows contribute nothing: padded observation slots and ReLU
    // zeros are skipped. The list is built without branches.
    let mut n_live = 0;
    for i in 0..n_in.min(live.len()) {
        live[n_live] = i as u16;
        // `|` rather than `any`: no short-circuit, so no branch to mispredict.
        n_live += usize::from(xs.iter().fold(false, |nz, r| nz | (r[i] != 0.0)));
    }
    let live = &live[..n_live];
    let mut col = 0;
    while col + C <= n_out {
        tile::<R, C, FMA>(layer, &xs, live, col, y, r0, relu);
        col += C;
    }
    while col + PANEL <= n_out {
        tile::<R, PANEL, FMA>(layer, &xs, live, col, y, r0, relu);
        col += PANEL;
    }
    // The remaining columns (fewer than a panel): one at a time.
    for c in col..n_out {
        for (j, xr) in xs.iter().enumerate() {
            let mut acc = layer.b[c];
            for &i in live {
                let i = i as usize;
                acc = madd::<FMA>(acc, xr[i], layer.wt[i * n_out + c]);
            }
            y[(r0 + j) * n_out + c] = if relu { acc.max(0.0) } else { acc };
        }
    }
    R
}

/// Columns `col .. col + C` of rows `r0 .. r0 + R`.
///
/// Written so that LLVM keeps `acc` in registers: fixed-size arrays indexed only by loops with
/// constant trip counts. (Indexing accumulators by a run-time panel number, or a panel-major weight
/// layout with one pointer per panel, were measured and spill to the stack: 3–10× slower.)
#[inline(always)]
fn tile<const R: usize, const C: usize, const FMA: bool>(
    layer: &Dense,
    xs: &[&[f32]; R],
    live: &[u16],
    col: usize,
    y: &mut [f32],
    r0: usize,
    relu: bool,
) {
    let n_out = layer.n_out;
    let mut acc = [[0.0f32; C]; R];
    for a in acc.iter_mut() {
        a.copy_from_slice(&layer.b[col..col + C]);
    }
    for &i in live {
        let i = i as usize;
        let w = &layer.wt[i * n_out + col..i * n_out + col + C];
        for j in 0..R {
            let xv = xs[j][i];
            for (a, &wv) in acc[j].iter_mut().zip(w) {
                *a = madd::<FMA>(*a, xv, wv);
            }
        }
    }
    for (j, a) in acc.iter().enumerate() {
        let out = &mut y[(r0 + j) * n_out + col..(r0 + j) * n_out + col + C];
        for (o, &v) in out.iter_mut().zip(a) {
            *o = if relu { v.max(0.0) } else { v };
        }
    }
}

/// Output columns per accumulator (one 512-bit register of f32).
const PANEL: usize = 16;

/// Packs `W` (row-major `[n_out][n_in]`, f64) into the kernel's layout: `Wᵀ` in f32.
pub(super) fn pack(w: &[f64], n_out: usize, n_in: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n_out * n_in];
    for o in 0..n_out {
        for i in 0..n_in {
            out[i * n_out + o] = w[o * n_in + i] as f32;
        }
    }
    out
}
