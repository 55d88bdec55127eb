//! The scalar types the networks run on: f32 in production, f64 as the
//! reference that finite-difference tests check against.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// A real scalar with a GEMM. Implemented for f32 and f64.
pub trait Float:
    nalgebra::Scalar
    + Copy
    + Default
    + Debug
    + PartialOrd
    + Send
    + Sync
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn tanh(self) -> Self;
    fn sqrt(self) -> Self;
    fn is_finite(self) -> bool;
    fn max(self, other: Self) -> Self;
    fn min(self, other: Self) -> Self;

    /// C <- alpha * A B + beta * C with arbitrary row/column strides
    /// (A is m x k, B is k x n, C is m x n).
    ///
    /// # Safety
    /// The pointers with their strides must address valid, non-overlapping
    /// (for C) memory of the stated shapes. Use [`gemm`] for a checked call.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );
}

macro_rules! impl_float {
    ($t:ty, $gemm:path, $tanh:path) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            #[inline]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline]
            fn tanh(self) -> Self {
                $tanh(self)
            }
            #[inline]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
            #[inline]
            unsafe fn gemm_raw(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: *const Self,
                rsa: isize,
                csa: isize,
                b: *const Self,
                rsb: isize,
                csb: isize,
                beta: Self,
                c: *mut Self,
                rsc: isize,
                csc: isize,
            ) {
                $gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            }
        }
    };
}

// f32's tanh is the branch-free one, which vectorises inside the activation
// loops (libm's tanhf, one call per unit, cost more than a 64-wide layer's
// GEMM); f64, the finite-difference reference, keeps the standard library's.
impl_float!(f32, matrixmultiply::sgemm, super::fastmath::tanh);
impl_float!(f64, matrixmultiply::dgemm, f64::tanh);

/// A strided view of a matrix in a slice: element (i, j) is at `i*rs + j*cs`.
#[derive(Clone, Copy, Debug)]
pub struct Strided {
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl Strided {
    /// Row-major `rows x cols`.
    pub const fn row_major(rows: usize, cols: usize) -> Self {
        Strided {
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
    /// Column-major `rows x cols` (nalgebra's layout).
    pub const fn col_major(rows: usize, cols: usize) -> Self {
        Strided {
            rows,
            cols,
            rs: 1,
            cs: rows,
        }
    }
    /// The transpose, which costs nothing: swap the shape and the strides.
    pub const fn t(self) -> Self {
        Strided {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
    fn span(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
        }
    }
}

/// A product whose output has at most this many rows or columns (or whose
/// inner dimension is 1) is done by [`small_gemm`]: matrixmultiply's packed
/// kernels run a 1-row or 1-column product at a few GFLOP/s, plain dot
/// products and axpys at tens. (A small inner dimension with a large output,
/// like a first layer, stays with matrixmultiply, which is faster there.)
const THIN: usize = 2;

/// Checked GEMM: `c <- alpha * a b + beta * c`. Panics on shape or bounds
/// mismatch (a programming error, never a data error).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn gemm<T: Float>(
    alpha: T,
    a: &[T],
    sa: Strided,
    b: &[T],
    sb: Strided,
    beta: T,
    c: &mut [T],
    sc: Strided,
) {
    assert_eq!(sa.cols, sb.rows, "gemm: inner dimensions differ");
    assert_eq!(sa.rows, sc.rows, "gemm: row counts differ");
    assert_eq!(sb.cols, sc.cols, "gemm: column counts differ");
    assert!(a.len() >= sa.span() && b.len() >= sb.span() && c.len() >= sc.span());
    if sc.rows == 0 || sc.cols == 0 {
        return;
    }
    if sa.rows <= THIN || sb.cols <= THIN || sa.cols == 1 {
        small_gemm(alpha, a, sa, b, sb, beta, c, sc);
        return;
    }
    // SAFETY: the bounds were checked above; c is a unique borrow, so it
    // cannot overlap a or b.
    unsafe {
        T::gemm_raw(
            sa.rows,
            sa.cols,
            sb.cols,
            alpha,
            a.as_ptr(),
            sa.rs as isize,
            sa.cs as isize,
            b.as_ptr(),
            sb.rs as isize,
            sb.cs as isize,
            beta,
            c.as_mut_ptr(),
            sc.rs as isize,
            sc.cs as isize,
        )
    }
}

/// Dot product with 16 independent accumulators, so that it vectorises.
#[inline(always)]
fn dot<T: Float>(x: &[T], y: &[T]) -> T {
    let mut acc = [T::ZERO; 16];
    let (xc, yc) = (x.chunks_exact(16), y.chunks_exact(16));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        for i in 0..16 {
            acc[i] += a[i] * b[i];
        }
    }
    let mut s = T::ZERO;
    for (a, b) in xr.iter().zip(yr) {
        s += *a * *b;
    }
    for v in acc {
        s += v;
    }
    s
}

/// GEMM for a thin output (or k = 1) by dot products
/// or axpys along whichever operand is contiguous.
#[allow(clippy::too_many_arguments)]
fn small_gemm<T: Float>(
    alpha: T,
    a: &[T],
    sa: Strided,
    b: &[T],
    sb: Strided,
    beta: T,
    c: &mut [T],
    sc: Strided,
) {
    let (m, k, n) = (sa.rows, sa.cols, sb.cols);
    let scale = |c: &mut T| {
        *c = if beta == T::ZERO { T::ZERO } else { beta * *c };
    };
    if sa.cs == 1 && sb.rs == 1 {
        // Rows of A and columns of B are contiguous: one dot product per entry.
        for i in 0..m {
            let ar = &a[i * sa.rs..i * sa.rs + k];
            for j in 0..n {
                let ci = &mut c[i * sc.rs + j * sc.cs];
                scale(ci);
                *ci += alpha * dot(ar, &b[j * sb.cs..j * sb.cs + k]);
            }
        }
    } else if sa.rs == 1 && sc.rs == 1 {
        // Columns of A and C are contiguous: C[:, j] += sum_p A[:, p] B[p, j].
        for j in 0..n {
            let cj = &mut c[j * sc.cs..j * sc.cs + m];
            cj.iter_mut().for_each(scale);
            for p in 0..k {
                let w = alpha * b[p * sb.rs + j * sb.cs];
                let ap = &a[p * sa.cs..p * sa.cs + m];
                for (cv, &av) in cj.iter_mut().zip(ap) {
                    *cv += w * av;
                }
            }
        }
    } else if sb.cs == 1 && sc.cs == 1 {
        // Rows of B and C are contiguous: C[i, :] += sum_p A[i, p] B[p, :].
        for i in 0..m {
            let ci = &mut c[i * sc.rs..i * sc.rs + n];
            ci.iter_mut().for_each(scale);
            for p in 0..k {
                let w = alpha * a[i * sa.rs + p * sa.cs];
                let bp = &b[p * sb.rs..p * sb.rs + n];
                for (cv, &bv) in ci.iter_mut().zip(bp) {
                    *cv += w * bv;
                }
            }
        }
    } else {
        for i in 0..m {
            for j in 0..n {
                let mut s = T::ZERO;
                for p in 0..k {
                    s += a[i * sa.rs + p * sa.cs] * b[p * sb.rs + j * sb.cs];
                }
                let ci = &mut c[i * sc.rs + j * sc.cs];
                scale(ci);
                *ci += alpha * s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every layout and every thin shape (the small-GEMM paths) against a naive product.
    #[test]
    fn thin_and_strided_products_match_naive() {
        let mut seed = 1u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        for &(m, k, n) in &[
            (1, 7, 9),
            (9, 1, 7),
            (7, 9, 1),
            (3, 40, 17),
            (33, 2, 5),
            (6, 6, 6),
            (2, 2, 2),
        ] {
            let a: Vec<f64> = (0..m * k).map(|_| next()).collect();
            let b: Vec<f64> = (0..k * n).map(|_| next()).collect();
            let c0: Vec<f64> = (0..m * n).map(|_| next()).collect();
            let layouts = |r, c| [Strided::row_major(r, c), Strided::col_major(r, c)];
            for sa in layouts(m, k) {
                for sb in layouts(k, n) {
                    for sc in layouts(m, n) {
                        let mut c = c0.clone();
                        gemm(0.5, &a, sa, &b, sb, 2.0, &mut c, sc);
                        for i in 0..m {
                            for j in 0..n {
                                let want: f64 = 2.0 * c0[i * sc.rs + j * sc.cs]
                                    + 0.5
                                        * (0..k)
                                            .map(|p| {
                                                a[i * sa.rs + p * sa.cs] * b[p * sb.rs + j * sb.cs]
                                            })
                                            .sum::<f64>();
                                assert!(
                                    (c[i * sc.rs + j * sc.cs] - want).abs() < 1e-12,
                                    "{m}x{k}x{n}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn gemm_matches_naive_with_transposes() {
        let (m, k, n) = (3, 4, 2);
        let a: Vec<f64> = (0..m * k).map(|i| i as f64 * 0.5 - 1.0).collect();
        let b: Vec<f64> = (0..k * n).map(|i| (i as f64).sin()).collect();
        let sa = Strided::row_major(m, k);
        let sb = Strided::row_major(k, n);
        let mut c = vec![0.0; m * n];
        gemm(1.0, &a, sa, &b, sb, 0.0, &mut c, Strided::row_major(m, n));
        for i in 0..m {
            for j in 0..n {
                let want: f64 = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
                assert!((c[i * n + j] - want).abs() < 1e-12);
            }
        }
        // (A B)^T = B^T A^T, written column-major.
        let mut ct = vec![0.0; m * n];
        gemm(
            1.0,
            &b,
            sb.t(),
            &a,
            sa.t(),
            0.0,
            &mut ct,
            Strided::col_major(n, m),
        );
        for i in 0..m {
            for j in 0..n {
                assert!((ct[i * n + j] - c[i * n + j]).abs() < 1e-12);
            }
        }
    }
}
