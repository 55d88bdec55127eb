//! Inference-only MLPs with pre-packed weights: the planner's hot path.
//!
//! A batch is *feature-major*: feature f of sample j sits at `f * ld + j`,
//! so one feature of 16 consecutive samples is one AVX-512 vector. A layer
//! Y = act(W X + b) runs as register tiles of 32 samples (two vectors) by up
//! to 12 output units: 24 accumulators start at the bias, the whole inner
//! dimension streams through them (one weight broadcast per unit and step,
//! from a panel packed once per network), and the activation is applied in
//! registers before the only store. Nothing is packed per call, nothing is
//! allocated per call once the scratch has grown to the batch size.
//!
//! Columns are computed in whole vectors of 16: a caller's buffers must be
//! readable up to the next multiple of 16 columns (see [`padded_ld`]); the
//! values computed there are ignored.
//!
//! With AVX2 and FMA but no AVX-512 (AMD before Zen 4, most laptops) the
//! same loop runs on 8-lane vectors: tiles of 16 samples (two vectors) by
//! up to 6 units, 12 accumulators of the 16 ymm registers, reading the same
//! packed panels; it allocates nothing either. Elsewhere (or with
//! `SAFERL_KERNEL=portable`) the layout runs through [`crate::nn::gemm`]
//! and scalar activations: correct, slower, and matrixmultiply allocates its
//! packing buffers per call.

use super::fastmath;
use crate::nn::{gemm, Activation, Mlp, Strided};
use std::sync::atomic::{AtomicU8, Ordering};

/// Output units per register tile (12 x 2 vectors = 24 of the 32 zmm registers).
const UNITS: usize = 12;
/// Samples per SIMD vector.
pub const LANES: usize = 16;
/// Columns a forward pass takes through all layers at once (see `forward`).
const CHUNK: usize = 512;
/// Leading dimension of the chunk buffers: 33 lines of 64 bytes (odd, see `padded_ld`).
const CHUNK_LD: usize = CHUNK + LANES;

/// A leading dimension for `n` columns: a multiple of 16 whose number of
/// 64-byte lines is odd, so that walking down a column block touches every
/// L1 set (a power-of-two stride would map it onto two sets and thrash).
pub fn padded_ld(n: usize) -> usize {
    let mut v = n.div_ceil(LANES).max(1);
    if v.is_multiple_of(2) {
        v += 1;
    }
    v * LANES
}

/// Columns actually computed for `n`: the next multiple of 16.
pub fn computed_cols(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

#[derive(Clone, Debug)]
struct PackedLayer {
    k: usize,
    m: usize,
    act: Activation,
    /// (first unit, units) of each panel: a balanced split of m into
    /// ceil(m / 12) panels, so no panel has few accumulators.
    panels: Vec<(usize, usize)>,
    /// Panel p: k steps of UNITS weights (unit-minor, zero padded).
    packed: Vec<f32>,
    /// The same weights `[m, k]` row-major, for the portable path.
    rows: Vec<f32>,
    bias: Vec<f32>,
}

/// An MLP ready for batched inference in the feature-major layout.
#[derive(Clone, Debug)]
pub struct PackedMlp {
    layers: Vec<PackedLayer>,
    input: usize,
    output: usize,
}

/// Two ping-pong activation buffers; they grow to the largest batch seen.
#[derive(Clone, Debug, Default)]
pub struct PackedScratch {
    /// Two hidden-layer chunks and the output.
    bufs: [Vec<f32>; 3],
}

impl PackedScratch {
    pub fn new() -> Self {
        Self::default()
    }
}

impl PackedMlp {
    /// Pack `mlp`. `affine = (scale, shift)` folds an input standardisation
    /// x' = x * scale + shift into the first layer (W' = W diag(scale),
    /// b' = b + W shift). `out_rows` keeps only the first rows of the last
    /// layer (e.g. the mean half of a Gaussian head).
    pub fn new(mlp: &Mlp, affine: Option<(&[f32], &[f32])>, out_rows: Option<usize>) -> Self {
        let spec = mlp.spec();
        let nl = spec.layers();
        let mut layers = Vec::with_capacity(nl);
        for l in 0..nl {
            let (w, b) = mlp.layer(l);
            let (k, full_m) = (spec.sizes[l], spec.sizes[l + 1]);
            let m = if l + 1 == nl {
                out_rows.unwrap_or(full_m).min(full_m)
            } else {
                full_m
            };
            let mut rows = w[..m * k].to_vec();
            let mut bias = b[..m].to_vec();
            if l == 0 {
                if let Some((scale, shift)) = affine {
                    assert_eq!(scale.len(), k, "input scale width");
                    assert_eq!(shift.len(), k, "input shift width");
                    for i in 0..m {
                        let row = &mut rows[i * k..(i + 1) * k];
                        let mut extra = 0.0f64;
                        for p in 0..k {
                            extra += row[p] as f64 * shift[p] as f64;
                            row[p] *= scale[p];
                        }
                        bias[i] += extra as f32;
                    }
                }
            }
            let np = m.div_ceil(UNITS);
            let panels: Vec<(usize, usize)> = (0..np)
                .map(|p| (p * m / np, (p + 1) * m / np - p * m / np))
                .collect();
            let mut packed = vec![0.0f32; np * k * UNITS];
            for (p, &(r0, r)) in panels.iter().enumerate() {
                for kk in 0..k {
                    for u in 0..r {
                        packed[(p * k + kk) * UNITS + u] = rows[(r0 + u) * k + kk];
                    }
                }
            }
            layers.push(PackedLayer {
                k,
                m,
                act: spec.activation(l),
                panels,
                packed,
                rows,
                bias,
            });
        }
        PackedMlp {
            input: spec.input(),
            output: layers.last().unwrap().m,
            layers,
        }
    }

    pub fn input_dim(&self) -> usize {
        self.input
    }
    pub fn output_dim(&self) -> usize {
        self.output
    }
    /// 2 x multiply-adds of one sample (the GEMM work, no padding counted).
    pub fn flops_per_sample(&self) -> usize {
        self.layers.iter().map(|l| 2 * l.k * l.m).sum()
    }

    /// Forward `n` samples of `x` (`input` rows with leading dimension `ldx`,
    /// readable up to the next multiple of 16 columns). Returns the output
    /// (`output` rows) and its leading dimension, in `scratch`.
    pub fn forward<'s>(
        &self,
        x: &[f32],
        ldx: usize,
        n: usize,
        scratch: &'s mut PackedScratch,
    ) -> (&'s [f32], usize) {
        self.forward_with(Kernel::detected(), x, ldx, n, scratch)
    }

    /// [`Self::forward`] on a chosen kernel (which the CPU must support).
    pub fn forward_with<'s>(
        &self,
        kernel: Kernel,
        x: &[f32],
        ldx: usize,
        n: usize,
        scratch: &'s mut PackedScratch,
    ) -> (&'s [f32], usize) {
        // Once per forward: the layers' SIMD paths rely on it.
        assert!(kernel.supported(), "{kernel:?} kernel on a CPU without it");
        let cols = computed_cols(n);
        assert!(ldx >= cols, "ldx {ldx} below the {cols} computed columns");
        assert!(x.len() >= (self.input - 1) * ldx + cols, "input too short");
        let ld = padded_ld(n);
        let widest = self.layers.iter().map(|l| l.m).max().unwrap();
        let [b0, b1, out] = &mut scratch.bufs;
        if out.len() < self.output * ld {
            out.resize(self.output * ld, 0.0);
        }
        if self.layers.len() > 1 {
            for b in [&mut *b0, &mut *b1] {
                if b.len() < widest * CHUNK_LD {
                    b.resize(widest * CHUNK_LD, 0.0);
                }
            }
        }
        // Column chunks go through every layer before the next chunk starts,
        // so the hidden activations stay in L2 however large the batch.
        let last = self.layers.len() - 1;
        for c0 in (0..cols).step_by(CHUNK) {
            let cn = CHUNK.min(cols - c0);
            for (l, layer) in self.layers.iter().enumerate() {
                // Layer l reads x (l = 0) or the buffer the previous layer
                // wrote; it writes b0 (l even) or b1 (l odd), or the output
                // at this chunk's columns when it is the last.
                let dst_out = l == last;
                match (l, l % 2 == 0, dst_out) {
                    (0, _, true) => {
                        layer.forward_with(kernel, &x[c0..], ldx, cn, &mut out[c0..], ld)
                    }
                    (0, _, false) => layer.forward_with(kernel, &x[c0..], ldx, cn, b0, CHUNK_LD),
                    (_, false, true) => {
                        layer.forward_with(kernel, b0, CHUNK_LD, cn, &mut out[c0..], ld)
                    }
                    (_, false, false) => layer.forward_with(kernel, b0, CHUNK_LD, cn, b1, CHUNK_LD),
                    (_, true, true) => {
                        layer.forward_with(kernel, b1, CHUNK_LD, cn, &mut out[c0..], ld)
                    }
                    (_, true, false) => layer.forward_with(kernel, b1, CHUNK_LD, cn, b0, CHUNK_LD),
                }
            }
        }
        (&out[..self.output * ld], ld)
    }
}

impl PackedLayer {
    /// y[:, 0..cols] = act(W x + b); cols is a multiple of 16; `kernel` is
    /// one the CPU supports (checked by the caller, `PackedMlp::forward_with`).
    fn forward_with(
        &self,
        kernel: Kernel,
        x: &[f32],
        ldx: usize,
        cols: usize,
        y: &mut [f32],
        ldy: usize,
    ) {
        debug_assert!(cols.is_multiple_of(LANES));
        assert!(x.len() >= (self.k - 1) * ldx + cols);
        assert!(y.len() >= (self.m - 1) * ldy + cols);
        match kernel {
            // SAFETY (both): the CPU has the instructions (asserted by the caller);
            // the asserts bound every load (k rows of `cols` columns of x)
            // and store (m rows of y).
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { avx512::layer(self, x, ldx, cols, y, ldy) },
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { avx2::layer(self, x, ldx, cols, y, ldy) },
            _ => self.forward_portable(x, ldx, cols, y, ldy),
        }
    }

    fn forward_portable(&self, x: &[f32], ldx: usize, cols: usize, y: &mut [f32], ldy: usize) {
        let (k, m) = (self.k, self.m);
        gemm(
            1.0,
            &self.rows,
            Strided::row_major(m, k),
            x,
            Strided {
                rows: k,
                cols,
                rs: ldx,
                cs: 1,
            },
            0.0,
            y,
            Strided {
                rows: m,
                cols,
                rs: ldy,
                cs: 1,
            },
        );
        for i in 0..m {
            let b = self.bias[i];
            let row = &mut y[i * ldy..i * ldy + cols];
            match self.act {
                Activation::Identity => row.iter_mut().for_each(|v| *v += b),
                Activation::Relu => row.iter_mut().for_each(|v| *v = (*v + b).max(0.0)),
                Activation::Tanh => row.iter_mut().for_each(|v| *v = fastmath::tanh(*v + b)),
                Activation::Silu => row.iter_mut().for_each(|v| {
                    let z = *v + b;
                    *v = z * fastmath::sigmoid(z)
                }),
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{fastmath, PackedLayer, LANES, UNITS};
    use crate::nn::Activation;
    use std::arch::x86_64::*;

    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;

    /// e^-z (z >= -88 after a clamp: e^88 still has a finite reciprocal),
    /// the range reduction and polynomial of `fastmath::exp`, 16 lanes.
    #[inline(always)]
    unsafe fn exp_neg(z: __m512) -> __m512 {
        let z = _mm512_max_ps(z, _mm512_set1_ps(-88.0));
        // -z = n ln2 + r: n = round(-z log2 e), r = -(z + n ln2) (two-part ln2).
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(z, _mm512_set1_ps(-LOG2E)),
        );
        let r = _mm512_fmadd_ps(n, _mm512_set1_ps(LN2_HI), z);
        let r = _mm512_fmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        // e^-r' with r' = -r: the polynomial with alternating signs.
        let c = fastmath::EXP_POLY;
        let mut p = _mm512_set1_ps(-c[5]);
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c[4]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(-c[3]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c[2]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(-c[1]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c[0]));
        _mm512_scalef_ps(p, n)
    }

    /// 1 / (1 + e^-z): a 14-bit reciprocal estimate and one Newton step.
    #[inline(always)]
    unsafe fn sigmoid(z: __m512) -> __m512 {
        let d = _mm512_add_ps(_mm512_set1_ps(1.0), exp_neg(z));
        let r = _mm512_rcp14_ps(d);
        _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)))
    }

    /// z sigmoid(z), the Newton step folded into the product.
    #[inline(always)]
    unsafe fn silu(z: __m512) -> __m512 {
        let d = _mm512_add_ps(_mm512_set1_ps(1.0), exp_neg(z));
        let r = _mm512_rcp14_ps(d);
        _mm512_mul_ps(
            _mm512_mul_ps(z, r),
            _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)),
        )
    }

    /// One register tile: R units x V vectors of samples, over all k; the
    /// raw sums (bias included) go to y. A function of its own so that the
    /// 2R accumulators get the register file to themselves (no spills).
    #[inline(never)]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const R: usize, const V: usize>(
        k: usize,
        x: *const f32,
        ldx: usize,
        w: *const f32,
        bias: *const f32,
        y: *mut f32,
        ldy: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(*bias.add(r));
            for a in row.iter_mut() {
                *a = b;
            }
        }
        let (mut xp, mut wp) = (x, w);
        for _ in 0..k {
            let mut xv = [_mm512_setzero_ps(); V];
            for (v, xv) in xv.iter_mut().enumerate() {
                *xv = _mm512_loadu_ps(xp.add(v * LANES));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let b = _mm512_set1_ps(*wp.add(r));
                for (a, xv) in row.iter_mut().zip(&xv) {
                    *a = _mm512_fmadd_ps(*xv, b, *a);
                }
            }
            xp = xp.add(ldx);
            wp = wp.add(UNITS);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                _mm512_storeu_ps(y.add(r * ldy + v * LANES), *a);
            }
        }
    }

    /// The activation over a just-written tile (still in L1).
    #[inline(never)]
    #[target_feature(enable = "avx512f")]
    unsafe fn activate_tile(
        y: *mut f32,
        ldy: usize,
        units: usize,
        vectors: usize,
        act: Activation,
    ) {
        macro_rules! each {
            ($f:expr) => {
                for r in 0..units {
                    for v in 0..vectors {
                        let p = y.add(r * ldy + v * LANES);
                        _mm512_storeu_ps(p, $f(_mm512_loadu_ps(p)));
                    }
                }
            };
        }
        match act {
            Activation::Identity => {}
            Activation::Relu => each!(|z| _mm512_max_ps(z, _mm512_setzero_ps())),
            Activation::Silu => each!(|z| silu(z)),
            Activation::Tanh => each!(|z: __m512| _mm512_fmsub_ps(
                _mm512_set1_ps(2.0),
                sigmoid(_mm512_add_ps(z, z)),
                _mm512_set1_ps(1.0)
            )),
        }
    }

    /// The tile for a runtime unit count, two or one vectors wide.
    macro_rules! dispatch {
        ($r:expr, $v:expr, $($args:expr),*) => {
            match ($r, $v) {
                (1, 2) => tile::<1, 2>($($args),*), (1, _) => tile::<1, 1>($($args),*),
                (2, 2) => tile::<2, 2>($($args),*), (2, _) => tile::<2, 1>($($args),*),
                (3, 2) => tile::<3, 2>($($args),*), (3, _) => tile::<3, 1>($($args),*),
                (4, 2) => tile::<4, 2>($($args),*), (4, _) => tile::<4, 1>($($args),*),
                (5, 2) => tile::<5, 2>($($args),*), (5, _) => tile::<5, 1>($($args),*),
                (6, 2) => tile::<6, 2>($($args),*), (6, _) => tile::<6, 1>($($args),*),
                (7, 2) => tile::<7, 2>($($args),*), (7, _) => tile::<7, 1>($($args),*),
                (8, 2) => tile::<8, 2>($($args),*), (8, _) => tile::<8, 1>($($args),*),
                (9, 2) => tile::<9, 2>($($args),*), (9, _) => tile::<9, 1>($($args),*),
                (10, 2) => tile::<10, 2>($($args),*), (10, _) => tile::<10, 1>($($args),*),
                (11, 2) => tile::<11, 2>($($args),*), (11, _) => tile::<11, 1>($($args),*),
                (12, 2) => tile::<12, 2>($($args),*), (12, _) => tile::<12, 1>($($args),*),
                _ => unreachable!("panels hold 1 to 12 units"),
            }
        };
    }

    /// The whole layer: column blocks of 32 samples outside (their k x 32
    /// inputs stay in L1 while every panel's weights stream past), panels inside.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn layer(
        l: &PackedLayer,
        x: &[f32],
        ldx: usize,
        cols: usize,
        y: &mut [f32],
        ldy: usize,
    ) {
        let (xp, yp, wp, bp) = (
            x.as_ptr(),
            y.as_mut_ptr(),
            l.packed.as_ptr(),
            l.bias.as_ptr(),
        );
        let mut c = 0;
        while c < cols {
            let v = if cols - c >= 2 * LANES { 2 } else { 1 };
            for (p, &(r0, r)) in l.panels.iter().enumerate() {
                let y = yp.add(r0 * ldy + c);
                dispatch!(
                    r,
                    v,
                    l.k,
                    xp.add(c),
                    ldx,
                    wp.add(p * l.k * UNITS),
                    bp.add(r0),
                    y,
                    ldy
                );
                activate_tile(y, ldy, r, v, l.act);
            }
            c += v * LANES;
        }
    }
}

/// The AVX2 + FMA kernel: the AVX-512 one's loop at half the width.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{fastmath, PackedLayer, LANES, UNITS};
    use crate::nn::Activation;
    use std::arch::x86_64::*;

    /// Units per register tile: 6 x 2 accumulators, two input vectors and
    /// one broadcast weight fill 15 of the 16 ymm registers.
    const TILE_UNITS: usize = 6;
    /// Lanes of a ymm vector; a tile covers LANES = 2 x 8 samples.
    const YMM: usize = 8;

    /// One register tile: R units x 16 samples, over all k. `w` points at
    /// the tile's first unit inside a panel (stride UNITS per step).
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const R: usize>(
        k: usize,
        x: *const f32,
        ldx: usize,
        w: *const f32,
        bias: *const f32,
        y: *mut f32,
        ldy: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            let b = _mm256_broadcast_ss(&*bias.add(r));
            *row = [b, b];
        }
        let (mut xp, mut wp) = (x, w);
        for _ in 0..k {
            let x0 = _mm256_loadu_ps(xp);
            let x1 = _mm256_loadu_ps(xp.add(YMM));
            for (r, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*wp.add(r));
                row[0] = _mm256_fmadd_ps(x0, b, row[0]);
                row[1] = _mm256_fmadd_ps(x1, b, row[1]);
            }
            xp = xp.add(ldx);
            wp = wp.add(UNITS);
        }
        for (r, row) in acc.iter().enumerate() {
            _mm256_storeu_ps(y.add(r * ldy), row[0]);
            _mm256_storeu_ps(y.add(r * ldy + YMM), row[1]);
        }
    }

    /// The activation over a just-written tile (still in L1); plain loops
    /// over 16 samples that LLVM vectorises (fastmath is branch-free).
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn activate_tile(y: *mut f32, ldy: usize, units: usize, act: Activation) {
        for r in 0..units {
            let row = std::slice::from_raw_parts_mut(y.add(r * ldy), LANES);
            match act {
                Activation::Identity => {}
                Activation::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
                Activation::Tanh => row.iter_mut().for_each(|v| *v = fastmath::tanh(*v)),
                Activation::Silu => row.iter_mut().for_each(|v| *v *= fastmath::sigmoid(*v)),
            }
        }
    }

    /// The tile for a runtime unit count.
    macro_rules! dispatch {
        ($r:expr, $($args:expr),*) => {
            match $r {
                1 => tile::<1>($($args),*),
                2 => tile::<2>($($args),*),
                3 => tile::<3>($($args),*),
                4 => tile::<4>($($args),*),
                5 => tile::<5>($($args),*),
                6 => tile::<6>($($args),*),
                _ => unreachable!("tiles hold 1 to 6 units"),
            }
        };
    }

    /// The whole layer: column blocks of 16 samples outside (their k x 16
    /// inputs stay in L1), panels inside, each panel as one or two tiles.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn layer(
        l: &PackedLayer,
        x: &[f32],
        ldx: usize,
        cols: usize,
        y: &mut [f32],
        ldy: usize,
    ) {
        let (xp, yp, wp, bp) = (
            x.as_ptr(),
            y.as_mut_ptr(),
            l.packed.as_ptr(),
            l.bias.as_ptr(),
        );
        for c in (0..cols).step_by(LANES) {
            for (p, &(r0, r)) in l.panels.iter().enumerate() {
                // Split 1-12 units into tiles of at most 6, as even as possible.
                let first = if r > TILE_UNITS { r.div_ceil(2) } else { r };
                for (u0, units) in [(0, first), (first, r - first)] {
                    if units == 0 {
                        continue;
                    }
                    let y = yp.add((r0 + u0) * ldy + c);
                    dispatch!(
                        units,
                        l.k,
                        xp.add(c),
                        ldx,
                        wp.add(p * l.k * UNITS + u0),
                        bp.add(r0 + u0),
                        y,
                        ldy
                    );
                    activate_tile(y, ldy, units, l.act);
                }
            }
        }
    }
}

/// The instruction set the packed layers (and the planner's elementwise
/// passes) run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    Avx512,
    Avx2,
    Portable,
}

impl Kernel {
    pub const ALL: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2, Kernel::Portable];

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// The CPU features this kernel's code may use: every feature that a
    /// `#[target_feature(enable = ...)]` function run behind a choice of it
    /// enables (here, in the ensemble's head and in the planner's noise).
    /// [`Self::supported`] detects exactly these; a test checks the sources.
    pub fn required_features(self) -> &'static [&'static str] {
        match self {
            Kernel::Avx512 => &["avx512f", "avx512dq", "avx512bw", "avx512vl"],
            Kernel::Avx2 => &["avx2", "fma"],
            Kernel::Portable => &[],
        }
    }

    /// Whether this CPU can run it: it has every required feature.
    pub fn supported(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 | Kernel::Avx2 => self
                .required_features()
                .iter()
                .all(|&f| cpu_has(f) == Some(true)),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The fastest kernel this CPU supports, no faster than `SAFERL_KERNEL`
    /// (avx512, avx2 or portable) asks for: to test a slower path or to
    /// compare. Detected once.
    pub fn detected() -> Kernel {
        static DETECTED: AtomicU8 = AtomicU8::new(u8::MAX);
        match DETECTED.load(Ordering::Relaxed) {
            u8::MAX => {
                let cap = match std::env::var("SAFERL_KERNEL") {
                    Ok(v) => Kernel::ALL
                        .into_iter()
                        .find(|k| k.name() == v.trim())
                        .unwrap_or_else(|| {
                            tracing::warn!(
                                "SAFERL_KERNEL={v:?} is not one of avx512, avx2, portable; ignored"
                            );
                            Kernel::Avx512
                        }),
                    Err(_) => Kernel::Avx512,
                };
                let k = Kernel::ALL
                    .into_iter()
                    .skip_while(|k| *k != cap)
                    .find(|k| k.supported())
                    .unwrap_or(Kernel::Portable);
                DETECTED.store(k as u8, Ordering::Relaxed);
                k
            }
            i => Kernel::ALL[i as usize],
        }
    }
}

/// Whether the CPU has `feature`; None for a name this table lacks (which
/// `Kernel::supported` reads as absent). `is_x86_feature_detected!` takes
/// only literals, hence one arm per feature.
#[cfg(target_arch = "x86_64")]
fn cpu_has(feature: &str) -> Option<bool> {
    use std::is_x86_feature_detected as has;
    Some(match feature {
        "avx512f" => has!("avx512f"),
        "avx512dq" => has!("avx512dq"),
        "avx512bw" => has!("avx512bw"),
        "avx512vl" => has!("avx512vl"),
        "avx2" => has!("avx2"),
        "fma" => has!("fma"),
        _ => return None,
    })
}

/// Features named by `#[target_feature(enable = ...)]` in the Rust source
/// `src` that the kernel the function belongs to does not list in
/// [`Kernel::required_features`], as messages (empty: all listed). A function
/// enabling an `avx512*` feature, or named `*avx512*`, belongs to
/// [`Kernel::Avx512`]; one enabling `avx2` to [`Kernel::Avx2`]; any other is
/// reported too. For the tests that keep the lists complete.
#[doc(hidden)]
pub fn unlisted_target_features(src: &str) -> Vec<String> {
    const ATTR: &str = "#[target_feature(enable = \"";
    let lines: Vec<&str> = src.lines().collect();
    let mut missing = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let Some(rest) = line.trim_start().strip_prefix(ATTR) else {
            continue;
        };
        let features: Vec<&str> = rest.split('"').next().unwrap().split(',').collect();
        let name = lines[i + 1..]
            .iter()
            .find(|l| l.contains("fn "))
            .map_or("", |l| l.trim());
        let kernel = if name.contains("avx512") || features.iter().any(|f| f.starts_with("avx512"))
        {
            Kernel::Avx512
        } else if features.contains(&"avx2") {
            Kernel::Avx2
        } else {
            missing.push(format!("line {}: {features:?} belong to no kernel", i + 1));
            continue;
        };
        for f in features {
            if !kernel.required_features().contains(&f) {
                missing.push(format!(
                    "line {}: {f} (in `{name}`) is not a required feature of {kernel:?}",
                    i + 1
                ));
            }
        }
    }
    missing
}

/// The name of the kernel in use on this machine (see [`Kernel::detected`]).
pub fn simd_kernel() -> &'static str {
    Kernel::detected().name()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::MlpSpec;
    use crate::rng::Rng;
    use nalgebra::DMatrix;

    /// Every feature an AVX-512 or AVX2 function enables is one its kernel's
    /// `supported` detects (the planner checks its own sources likewise).
    #[test]
    fn kernels_require_every_feature_their_code_enables() {
        for (file, src) in [
            ("packed.rs", include_str!("packed.rs")),
            ("ensemble.rs", include_str!("ensemble.rs")),
        ] {
            let missing = unlisted_target_features(src);
            assert!(missing.is_empty(), "{file}: {missing:#?}");
        }
        // The scan sees the attributes at all.
        let probe = "#[target_feature(enable = \"avx2,bmi2\")]\nunsafe fn f() {}";
        assert_eq!(unlisted_target_features(probe).len(), 1);
        #[cfg(target_arch = "x86_64")]
        for k in Kernel::ALL {
            for f in k.required_features() {
                assert!(
                    cpu_has(f).is_some(),
                    "{k:?} requires {f}, which cpu_has lacks"
                );
            }
        }
    }

    /// Packed forward (with a folded input affine and a cut output) against
    /// Mlp::forward on the standardised input.
    #[test]
    fn packed_forward_matches_mlp() {
        let mut rng = Rng::new(4);
        for (sizes, hidden, out) in [
            (
                vec![23, 200, 200, 38],
                Activation::Silu,
                Activation::Identity,
            ),
            (vec![17, 256, 256, 6], Activation::Relu, Activation::Tanh),
            (vec![5, 7, 1], Activation::Tanh, Activation::Identity),
        ] {
            let spec = MlpSpec::new(sizes.clone(), hidden, out);
            let mlp: Mlp = Mlp::new(spec, &mut rng);
            let k = sizes[0];
            let scale: Vec<f32> = (0..k).map(|_| rng.uniform_f32(0.5, 2.0)).collect();
            let shift: Vec<f32> = (0..k).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
            let keep = (*sizes.last().unwrap()).div_ceil(2);
            let packed = PackedMlp::new(&mlp, Some((&scale, &shift)), Some(keep));
            for n in [1usize, 16, 37, 70] {
                let ld = padded_ld(n);
                let mut x = vec![0.0f32; k * ld];
                let mut xs = DMatrix::<f32>::zeros(k, n);
                for j in 0..n {
                    for f in 0..k {
                        let v = rng.uniform_f32(-2.0, 2.0);
                        x[f * ld + j] = v;
                        xs[(f, j)] = v * scale[f] + shift[f];
                    }
                }
                let mut tape = mlp.new_tape();
                let want = mlp.forward(&mut tape, &xs).clone();
                for kernel in Kernel::ALL.into_iter().filter(|k| k.supported()) {
                    let mut scratch = PackedScratch::new();
                    let (y, ldy) = packed.forward_with(kernel, &x, ld, n, &mut scratch);
                    for j in 0..n {
                        for o in 0..keep {
                            let (a, b) = (y[o * ldy + j], want[(o, j)]);
                            assert!(
                                (a - b).abs() < 1e-4 * (1.0 + b.abs()),
                                "{kernel:?} {sizes:?} n {n} unit {o} sample {j}: {a} vs {b}"
                            );
                        }
                    }
                }
            }
        }
    }
}
