//! Standard normals fast enough for probabilistic model propagation: about a
//! million per planned action at the thesis settings, where one
//! `Rng::normal` (scalar Box-Muller with libm calls) each would cost more
//! than the planner's GEMMs.
//!
//! Bits come from SplitMix64 over a counter (a bijective, well-mixed hash;
//! one 64-bit output per pair of normals), turned into normals by
//! Box-Muller with branch-free polynomial log, sin and cos, in fixed-size
//! chunks that LLVM vectorises.

use saferl_core::nn::fastmath;

/// Pairs per chunk: 16 pairs = 32 normals.
const CHUNK: usize = 16;
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// A stream of N(0, 1) samples: reproducible from its seed.
#[derive(Clone, Debug)]
pub struct NormalStream {
    key: u64,
    counter: u64,
    /// Leftover samples of the last chunk.
    spare: [f32; 2 * CHUNK],
    spare_at: usize,
}

#[inline(always)]
fn splitmix(z: u64) -> u64 {
    let z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    let z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// sin and cos of |phi| <= pi/2 (Taylor to phi^11 / phi^12: error below 6e-8).
#[inline(always)]
fn sincos(phi: f32) -> (f32, f32) {
    let p2 = phi * phi;
    let mut s = -1.0 / 39_916_800.0f32;
    s = s.mul_add(p2, 1.0 / 362_880.0);
    s = s.mul_add(p2, -1.0 / 5040.0);
    s = s.mul_add(p2, 1.0 / 120.0);
    s = s.mul_add(p2, -1.0 / 6.0);
    s = s.mul_add(p2, 1.0);
    let mut c = 1.0 / 479_001_600.0f32;
    c = c.mul_add(p2, -1.0 / 3_628_800.0);
    c = c.mul_add(p2, 1.0 / 40_320.0);
    c = c.mul_add(p2, -1.0 / 720.0);
    c = c.mul_add(p2, 1.0 / 24.0);
    c = c.mul_add(p2, -0.5);
    c = c.mul_add(p2, 1.0);
    (s * phi, c)
}

/// 32 normals from 16 counters.
#[inline(always)]
fn chunk(key: u64, counter: u64, out: &mut [f32; 2 * CHUNK]) {
    let mut h = [0u64; CHUNK];
    for (i, h) in h.iter_mut().enumerate() {
        *h = splitmix(key.wrapping_add((counter + i as u64).wrapping_mul(GOLDEN)));
    }
    let (lo, hi) = out.split_at_mut(CHUNK);
    for i in 0..CHUNK {
        // u1 in (0, 1] from the top 24 bits, u2 in [0, 1) from the next 24.
        let u1 = (((h[i] >> 40) + 1) as f32) * (1.0 / 16_777_216.0);
        let u2 = (((h[i] >> 16) & 0xFF_FFFF) as f32) * (1.0 / 16_777_216.0);
        let r = (-2.0 * fastmath::ln(u1)).sqrt();
        // theta = 2 pi u2 - pi is uniform on [-pi, pi); use its half angle,
        // then sin theta = 2 s c, cos theta = c^2 - s^2.
        let (s, c) = sincos(std::f32::consts::PI * (u2 - 0.5));
        lo[i] = r * (c * c - s * s);
        hi[i] = r * (2.0 * s * c);
    }
}

impl NormalStream {
    pub fn new(seed: u64) -> Self {
        NormalStream {
            key: splitmix(seed ^ 0x5EED_0FA0_15E5),
            counter: 0,
            spare: [0.0; 2 * CHUNK],
            spare_at: 2 * CHUNK,
        }
    }

    /// Fill `out` with independent N(0, 1) samples.
    pub fn fill(&mut self, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if saferl_core::nn::packed::Kernel::detected() == saferl_core::nn::packed::Kernel::Avx512 {
            // SAFETY: the Avx512 kernel is chosen only on a CPU with every
            // feature fill_avx512 enables (Kernel::required_features).
            unsafe { self.fill_avx512(out) };
            return;
        }
        self.fill_any(out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw")]
    unsafe fn fill_avx512(&mut self, out: &mut [f32]) {
        self.fill_any(out);
    }

    #[inline(always)]
    fn fill_any(&mut self, out: &mut [f32]) {
        let mut at = 0;
        while self.spare_at < 2 * CHUNK && at < out.len() {
            out[at] = self.spare[self.spare_at];
            self.spare_at += 1;
            at += 1;
        }
        let mut buf = [0.0f32; 2 * CHUNK];
        let rest = &mut out[at..];
        let mut blocks = rest.chunks_exact_mut(2 * CHUNK);
        for b in &mut blocks {
            chunk(self.key, self.counter, &mut buf);
            self.counter += CHUNK as u64;
            b.copy_from_slice(&buf);
        }
        let tail = blocks.into_remainder();
        if !tail.is_empty() {
            chunk(self.key, self.counter, &mut self.spare);
            self.counter += CHUNK as u64;
            let k = tail.len();
            tail.copy_from_slice(&self.spare[..k]);
            self.spare_at = k;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX-512 fill runs when the Avx512 kernel is chosen: every feature
    /// it enables must be one that kernel's detection requires.
    #[test]
    fn target_features_are_required_by_their_kernel() {
        let missing = saferl_core::nn::packed::unlisted_target_features(include_str!("noise.rs"));
        assert!(missing.is_empty(), "noise.rs: {missing:#?}");
    }

    #[test]
    fn moments_and_tails_are_gaussian() {
        let mut s = NormalStream::new(42);
        let n = 1 << 20;
        let mut v = vec![0.0f32; n];
        // Odd-sized pieces exercise the spare handling.
        let mut at = 0;
        for piece in [7usize, 33, 1000, 1].iter().cycle() {
            if at >= n {
                break;
            }
            let end = (at + piece).min(n);
            s.fill(&mut v[at..end]);
            at = end;
        }
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt =
            v.iter().map(|&x| (x as f64 - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        let tail2 = v.iter().filter(|x| x.abs() > 2.0).count() as f64 / n as f64;
        let tail3 = v.iter().filter(|x| x.abs() > 3.0).count() as f64 / n as f64;
        assert!(mean.abs() < 0.005, "mean {mean}");
        assert!((var - 1.0).abs() < 0.005, "var {var}");
        assert!((kurt - 3.0).abs() < 0.05, "kurtosis {kurt}");
        assert!((tail2 - 0.0455).abs() < 0.001, "P(|z|>2) {tail2}");
        assert!((tail3 - 0.0027).abs() < 0.0003, "P(|z|>3) {tail3}");
        // Neighbouring samples are uncorrelated (the two halves of a pair too).
        let lag1 = (0..n - 1)
            .map(|i| v[i] as f64 * v[i + 1] as f64)
            .sum::<f64>()
            / n as f64;
        let lag16 = (0..n - 16)
            .map(|i| v[i] as f64 * v[i + 16] as f64)
            .sum::<f64>()
            / n as f64;
        assert!(lag1.abs() < 0.005 && lag16.abs() < 0.005, "{lag1} {lag16}");
        // Same seed, same stream; another seed, another stream.
        let (mut a, mut b, mut c) = (
            NormalStream::new(1),
            NormalStream::new(1),
            NormalStream::new(2),
        );
        let (mut x, mut y, mut z) = (vec![0.0; 100], vec![0.0; 100], vec![0.0; 100]);
        a.fill(&mut x);
        b.fill(&mut y);
        c.fill(&mut z);
        assert_eq!(x, y);
        assert_ne!(x, z);
    }
}
