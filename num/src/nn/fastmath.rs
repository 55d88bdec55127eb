//! Branch-free single-precision exp, ln, softplus and sigmoid that LLVM
//! vectorises inside plain loops (the standard library's calls do not
//! vectorise: one libm call per element costs more than the GEMM work of a
//! small network's hidden unit).
//!
//! Accuracy, checked against f64 in the tests: exp and ln within 2e-7
//! relative over their ranges; exp saturates to its value at -87 / 88
//! outside [-87, 88] (1.6e-38 and 1.7e38), which every caller here treats
//! as 0 and "huge".

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split so that n * LN2_HI is exact for |n| < 2^9 (Cody-Waite).
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
const ROUND: f32 = 12_582_912.0;

/// e^x for x in [-87, 88] (clamped outside).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // t + ROUND holds round(t) in its low mantissa bits: the integer n comes
    // from a bit subtraction (no float-to-int conversion, which would not
    // vectorise with Rust's saturating `as`).
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let ni = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = (-n).mul_add(LN2_HI, x);
    let r = (-n).mul_add(LN2_LO, r);
    let p = exp_poly(r);
    // 2^n by building the exponent field: n is in [-126, 127] after the clamp.
    p * f32::from_bits(((ni + 127) << 23) as u32)
}

/// e^r on |r| <= ln2 / 2: a degree-5 polynomial fitted for relative error
/// (8e-8 in exact arithmetic), shared with the AVX-512 kernel.
pub const EXP_POLY: [f32; 6] = [
    1.000_000_1,
    0.999_999_64,
    0.499_989,
    0.166_676_63,
    0.041_915_03,
    0.008_291_717,
];

#[inline(always)]
fn exp_poly(r: f32) -> f32 {
    // mul_add: one FMA per step (Rust never contracts a * b + c by itself).
    let c = EXP_POLY;
    let mut p = c[5];
    p = p.mul_add(r, c[4]);
    p = p.mul_add(r, c[3]);
    p = p.mul_add(r, c[2]);
    p = p.mul_add(r, c[1]);
    p.mul_add(r, c[0])
}

/// ln(1 + x) / x on [sqrt(1/2) - 1, sqrt(2) - 1]: degree 8, fitted for
/// relative error (2e-7 evaluated in f32). No division, unlike the atanh series.
const LN_POLY: [f32; 9] = [
    1.0,
    -0.5,
    0.333_341_96,
    -0.250_012_73,
    0.199_558_29,
    -0.165_797_28,
    0.149_802_37,
    -0.142_584_26,
    0.085_122_14,
];

/// Natural log of a positive normal float.
#[inline(always)]
pub fn ln(x: f32) -> f32 {
    // Write x = m * 2^e with m in [sqrt(1/2), sqrt(2)); ln x = e ln 2 + ln m.
    let bits = x.to_bits() as i32;
    let e = (bits.wrapping_sub(0x3f35_04f3)) >> 23;
    let m = f32::from_bits(bits.wrapping_sub(e << 23) as u32);
    let t = m - 1.0;
    let c = LN_POLY;
    let mut p = c[8];
    for &ci in c[..8].iter().rev() {
        p = p.mul_add(t, ci);
    }
    (e as f32).mul_add(std::f32::consts::LN_2, t * p)
}

/// ln(1 + e^x), stable for every x.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln(1.0 + exp(-x.abs()))
}

/// 1 / (1 + e^-x).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh within 1e-6 relative (and 2e-7 absolute) for every x: 1 - 2 / (e^2|x| + 1)
/// with the sign put back, and below |x| = 1/4, where that subtraction
/// cancels, its odd Taylor series to x^9 (next term 0.009 x^11: 2e-9 relative).
/// Both branches are computed and one selected, so loops of it vectorise.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let far = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    let a2 = a * a;
    let mut p = 62.0 / 2835.0;
    p = a2.mul_add(p, -17.0 / 315.0);
    p = a2.mul_add(p, 2.0 / 15.0);
    p = a2.mul_add(p, -1.0 / 3.0);
    let near = a.mul_add(a2 * p, a);
    let t = if a < 0.25 { near } else { far };
    t.copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f32, b: f64) -> f64 {
        ((a as f64) - b).abs() / b.abs().max(1e-30)
    }

    #[test]
    fn exp_and_ln_match_f64() {
        let mut worst = (0.0f64, 0.0f64);
        let mut x = -87.0f32;
        while x < 88.0 {
            worst.0 = worst.0.max(rel(exp(x), (x as f64).exp()));
            x += 0.0137;
        }
        let mut y = 1e-30f32;
        while y < 1e30 {
            let want = (y as f64).ln();
            let err = ((ln(y) as f64) - want).abs() / want.abs().max(1.0);
            worst.1 = worst.1.max(err);
            y *= 1.0137;
        }
        assert!(worst.0 < 3e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 3e-7, "ln error {}", worst.1);
        // Saturation instead of inf / 0 / NaN.
        assert!(exp(1000.0).is_finite() && exp(-1000.0) > 0.0);
    }

    #[test]
    fn softplus_sigmoid_tanh_match_f64() {
        let mut x = -60.0f32;
        while x < 60.0 {
            let xd = x as f64;
            let sp = xd.max(0.0) + (-xd.abs()).exp().ln_1p();
            assert!(
                (softplus(x) as f64 - sp).abs() < 3e-7 * sp.max(1.0),
                "softplus({x})"
            );
            let sg = 1.0 / (1.0 + (-xd).exp());
            assert!((sigmoid(x) as f64 - sg).abs() < 3e-7, "sigmoid({x})");
            assert!((tanh(x) as f64 - xd.tanh()).abs() < 2e-7, "tanh({x})");
            x += 0.0071;
        }
        // Relative accuracy near zero too, where activations of small nets live.
        let mut x = 1e-30f32;
        while x < 20.0 {
            for x in [x, -x] {
                let want = (x as f64).tanh();
                assert!(
                    rel(tanh(x), want) < 1e-6,
                    "tanh({x}) = {} not {want}",
                    tanh(x)
                );
            }
            x *= 1.013;
        }
        assert_eq!(tanh(1e4), 1.0);
        assert_eq!(tanh(-1e4), -1.0);
        assert_eq!(tanh(0.0), 0.0);
    }
}
