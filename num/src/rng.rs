//! A small seeded random number generator (xoshiro256++ seeded by splitmix64).
//!
//! saferl owns its generator so that a seed means the same stream on every
//! platform and every dependency version: determinism is a product feature.

/// xoshiro256++ with helpers for the distributions RL needs.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng {
            s,
            spare_normal: None,
        }
    }

    /// The generator's whole state: its four words, whether a normal is
    /// cached and the cached normal's bits.
    pub fn state_words(&self) -> [u64; 6] {
        let [a, b, c, d] = self.s;
        let (has, bits) = self.spare_normal.map_or((0, 0), |z| (1, z.to_bits()));
        [a, b, c, d, has, bits]
    }

    /// Set the state [`Self::state_words`] returned.
    pub fn set_state_words(&mut self, w: [u64; 6]) {
        self.s = [w[0], w[1], w[2], w[3]];
        self.spare_normal = (w[4] != 0).then(|| f64::from_bits(w[5]));
    }

    /// A stream keyed by a seed and a tuple of counters (an episode, a
    /// batch): what it draws depends on those counters alone, so a
    /// component resumed at them draws the same.
    pub fn keyed(seed: u64, parts: &[u64]) -> Self {
        let mut sm = seed;
        for &p in parts {
            sm = splitmix64(&mut sm) ^ p.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
        Rng::new(splitmix64(&mut sm))
    }

    /// An independent stream derived from this seed and a label, so that
    /// components (env i, actor j, learner) do not share or shift each other's streams.
    pub fn derive(seed: u64, stream: u64) -> Self {
        let mut sm = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        Rng::new(splitmix64(&mut sm))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = (s[0].wrapping_add(s[3])).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1) with 53 bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [low, high).
    #[inline]
    pub fn uniform_range(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.uniform()
    }

    #[inline]
    pub fn uniform_f32(&mut self, low: f32, high: f32) -> f32 {
        self.uniform_range(low as f64, high as f64) as f32
    }

    /// Uniform integer in [0, n); n must be positive. Lemire's method without bias.
    #[inline]
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "Rng::below(0)");
        loop {
            let x = self.next_u64();
            let m = (x as u128) * (n as u128);
            let low = m as u64;
            if low >= n.wrapping_neg() % n {
                return (m >> 64) as u64;
            }
        }
    }

    /// Standard normal by the Box-Muller transform (pairs cached).
    /// Fisher-Yates: a uniformly random order of `xs`.
    pub fn shuffle<T>(&mut self, xs: &mut [T]) {
        for i in (1..xs.len()).rev() {
            let j = self.below(i as u64 + 1) as usize;
            xs.swap(i, j);
        }
    }

    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * u2;
        self.spare_normal = Some(r * theta.sin());
        r * theta.cos()
    }

    #[inline]
    pub fn normal_f32(&mut self) -> f32 {
        self.normal() as f32
    }

    /// Fill with N(0, std^2).
    pub fn fill_normal(&mut self, out: &mut [f32], std: f32) {
        for v in out {
            *v = self.normal_f32() * std;
        }
    }

    /// The xoshiro256++ state. Checkpoints do not save it yet (resuming a
    /// run is not built); it leaves out the cached second normal of a pair.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// A generator at state `s`: the same `next_u64` stream as the one whose
    /// [`Self::state`] gave `s`, but `normal` starts a fresh pair (the cached
    /// spare is not part of the state). Used by the known-answer tests.
    pub fn from_state(s: [u64; 4]) -> Self {
        Rng {
            s,
            spare_normal: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// xoshiro256++ from the state [1, 2, 3, 4]: the values rand_xoshiro's
    /// test `reference` (rust-random/rngs, rand_xoshiro/src/xoshiro256plusplus.rs)
    /// took from Vigna's reference xoshiro256plusplus.c.
    #[test]
    fn xoshiro256plusplus_matches_the_reference() {
        let mut r = Rng::from_state([1, 2, 3, 4]);
        let expected: [u64; 10] = [
            41943041,
            58720359,
            3588806011781223,
            3591011842654386,
            9228616714210784205,
            9973669472204895162,
            14011001112246962877,
            12406186145184390807,
            15849039046786891736,
            10450023813501588000,
        ];
        for e in expected {
            assert_eq!(r.next_u64(), e);
        }
    }

    /// splitmix64 from 1477776061723855037: the first values of rand_xoshiro's
    /// test `reference` (rand_xoshiro/src/splitmix64.rs), from Vigna's splitmix64.c.
    #[test]
    fn splitmix64_matches_the_reference() {
        let mut state = 1477776061723855037u64;
        let expected: [u64; 10] = [
            1985237415132408290,
            2979275885539914483,
            13511426838097143398,
            8488337342461049707,
            15141737807933549159,
            17093170987380407015,
            16389528042912955399,
            13177319091862933652,
            10841969400225389492,
            17094824097954834098,
        ];
        for e in expected {
            assert_eq!(splitmix64(&mut state), e);
        }
    }

    /// Our seeding (the state is four splitmix64 outputs of the seed; derive
    /// mixes in the stream label) pinned, so that a change to it is a
    /// deliberate one: a seed must keep meaning the same run.
    #[test]
    fn seeding_is_pinned() {
        assert_eq!(
            Rng::new(0).state(),
            [
                0xe220_a839_7b1d_cdaf,
                0x6e78_9e6a_a1b9_65f4,
                0x06c4_5d18_8009_454f,
                0xf88b_b8a8_724c_81ec
            ]
        );
        let mut r = Rng::new(0);
        for e in [
            0x5317_5d61_490b_23df,
            0x61da_6f3d_c380_d507,
            0x5c0f_df91_ec9a_7bfc,
        ] {
            assert_eq!(r.next_u64(), e);
        }
        let mut d = Rng::derive(7, 3);
        for e in [
            0xf8b5_50f8_2f71_773c,
            0x5e18_ec2d_e50d_63a2,
            0x4e45_7dab_80ed_a0c4,
        ] {
            assert_eq!(d.next_u64(), e);
        }
    }

    /// from_state continues the u64 stream exactly but not a half-used
    /// normal pair (what its docs say; no resume relies on more).
    #[test]
    fn from_state_continues_the_u64_stream_but_not_a_normal_pair() {
        let mut a = Rng::new(5);
        a.normal();
        let mut b = Rng::from_state(a.state());
        let spare = a.normal();
        assert_ne!(b.normal(), spare);
        let mut c = Rng::from_state(a.state());
        assert_eq!(c.next_u64(), a.next_u64());
    }

    #[test]
    fn same_seed_same_stream() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        let mut c = Rng::new(8);
        assert_ne!(Rng::new(7).next_u64(), c.next_u64());
    }

    #[test]
    fn moments_match_closed_forms() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let (mut su, mut sn, mut sn2) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            su += r.uniform();
            let z = r.normal();
            sn += z;
            sn2 += z * z;
        }
        let n = n as f64;
        // Standard errors: uniform mean 0.29/sqrt(n), normal mean 1/sqrt(n), var sqrt(2/n).
        assert!((su / n - 0.5).abs() < 5.0 * 0.29 / n.sqrt());
        assert!((sn / n).abs() < 5.0 / n.sqrt());
        assert!((sn2 / n - 1.0).abs() < 5.0 * (2.0 / n).sqrt());
    }

    #[test]
    fn below_is_uniform() {
        let mut r = Rng::new(3);
        let mut counts = [0usize; 5];
        for _ in 0..50_000 {
            counts[r.below(5) as usize] += 1;
        }
        for c in counts {
            assert!((c as f64 - 10_000.0).abs() < 500.0, "{counts:?}");
        }
    }
}
