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
    ($t:ty, $gemm:path) => {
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
                <$t>::tanh(self)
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

impl_float!(f32, matrixmultiply::sgemm);
impl_float!(f64, matrixmultiply::dgemm);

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

#[cfg(test)]
mod tests {
    use super::*;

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
        gemm(1.0, &b, sb.t(), &a, sa.t(), 0.0, &mut ct, Strided::col_major(n, m));
        for i in 0..m {
            for j in 0..n {
                assert!((ct[i * n + j] - c[i * n + j]).abs() < 1e-12);
            }
        }
    }
}
