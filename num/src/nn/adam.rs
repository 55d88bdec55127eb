//! Adam over a flat parameter vector, with L2 (PyTorch `Adam(weight_decay)`)
//! or decoupled (AdamW) weight decay, and optional per-range decay for
//! per-layer regularisation.

use serde::{Deserialize, Serialize};
use std::ops::Range;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// AdamW: decay the weights directly instead of adding `wd * theta` to the gradient.
    pub decoupled: bool,
}

impl AdamConfig {
    pub fn lr(lr: f32) -> Self {
        AdamConfig {
            lr,
            ..Default::default()
        }
    }
    pub fn with_weight_decay(mut self, wd: f32) -> Self {
        self.weight_decay = wd;
        self
    }
}

impl Default for AdamConfig {
    /// PyTorch's defaults with lr 1e-3.
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            decoupled: false,
        }
    }
}

/// Bits of a counter per f32 in [`counter_to_f32s`].
const LIMB_BITS: u32 = 16;
/// f32 values a u64 counter takes.
const LIMBS: usize = 4;

/// A counter (a step count) as f32 values for a checkpoint's f32 tensors:
/// 16-bit limbs, least significant first. Each limb is an integer below
/// 2^16, which an f32 holds exactly; `n as f32` rounds past 2^24.
pub fn counter_to_f32s(n: u64) -> Vec<f32> {
    (0..LIMBS)
        .map(|i| ((n >> (LIMB_BITS * i as u32)) & 0xFFFF) as f32)
        .collect()
}

/// The counter [`counter_to_f32s`] wrote; None unless `v` is 1 to 4 limbs,
/// each an integer in [0, 2^16).
pub fn counter_from_f32s(v: &[f32]) -> Option<u64> {
    if v.is_empty() || v.len() > LIMBS {
        return None;
    }
    let mut n = 0u64;
    for (i, &limb) in v.iter().enumerate() {
        if !(0.0..65536.0).contains(&limb) || limb.fract() != 0.0 {
            return None;
        }
        n |= (limb as u64) << (LIMB_BITS * i as u32);
    }
    Some(n)
}

#[derive(Clone, Debug)]
pub struct Adam {
    pub config: AdamConfig,
    m: Vec<f32>,
    v: Vec<f32>,
    t: u64,
    /// Weight decay per parameter range, overriding `config.weight_decay` there.
    decay_ranges: Vec<(Range<usize>, f32)>,
}

impl Adam {
    pub fn new(num_params: usize, config: AdamConfig) -> Self {
        Adam {
            config,
            m: vec![0.0; num_params],
            v: vec![0.0; num_params],
            t: 0,
            decay_ranges: Vec::new(),
        }
    }

    /// Use weight decay `wd` on `range` instead of the global value.
    pub fn set_decay(&mut self, range: Range<usize>, wd: f32) {
        assert!(range.end <= self.m.len());
        assert!(
            self.decay_ranges
                .iter()
                .all(|(r, _)| r.end <= range.start || range.end <= r.start),
            "decay ranges must not overlap"
        );
        self.decay_ranges.push((range, wd));
        self.decay_ranges.sort_by_key(|(r, _)| r.start);
    }

    pub fn steps(&self) -> u64 {
        self.t
    }

    /// One step, PyTorch's formulation:
    /// params <- params - lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps).
    pub fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        assert_eq!(params.len(), self.m.len(), "Adam: parameter count changed");
        assert_eq!(grad.len(), self.m.len(), "Adam: gradient length");
        self.t += 1;
        // Parameters outside every listed range use the global decay.
        let global = self.config.weight_decay;
        let mut at = 0;
        for i in 0..=self.decay_ranges.len() {
            let (range, wd) = match self.decay_ranges.get(i) {
                Some((r, wd)) => (r.clone(), *wd),
                None => (params.len()..params.len(), global),
            };
            if range.start > at {
                self.update(params, grad, at..range.start, global);
            }
            if !range.is_empty() {
                self.update(params, grad, range.clone(), wd);
            }
            at = range.end;
        }
    }

    fn update(&mut self, params: &mut [f32], grad: &[f32], r: Range<usize>, wd: f32) {
        let c = self.config;
        let bc1 = 1.0 - (c.beta1 as f64).powi(self.t as i32);
        let bc2 = 1.0 - (c.beta2 as f64).powi(self.t as i32);
        let step_size = (c.lr as f64 / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (p, g) = (&mut params[r.clone()], &grad[r.clone()]);
        let (m, v) = (&mut self.m[r.clone()], &mut self.v[r]);
        for i in 0..p.len() {
            let mut gi = g[i];
            if wd != 0.0 {
                if c.decoupled {
                    p[i] -= c.lr * wd * p[i];
                } else {
                    gi += wd * p[i];
                }
            }
            m[i] = c.beta1 * m[i] + (1.0 - c.beta1) * gi;
            v[i] = c.beta2 * v[i] + (1.0 - c.beta2) * gi * gi;
            p[i] -= step_size * m[i] / (v[i].sqrt() * inv_sqrt_bc2 + c.eps);
        }
    }

    /// Optimiser state for checkpoints: (step count, first moments, second moments).
    pub fn state(&self) -> (u64, &[f32], &[f32]) {
        (self.t, &self.m, &self.v)
    }

    /// Its moments and step count, for saving or restoring (`<name>.m`, `.v`, `.t`).
    pub fn visit(
        &mut self,
        name: &str,
        v: &mut dyn crate::state::StateVisitor,
    ) -> Result<(), String> {
        v.floats(&format!("{name}.m"), &mut self.m)?;
        v.floats(&format!("{name}.v"), &mut self.v)?;
        v.counter(&format!("{name}.t"), &mut self.t)
    }

    /// Set the state [`Self::state`] returned.
    pub fn restore(&mut self, t: u64, m: &[f32], v: &[f32]) {
        assert_eq!(m.len(), self.m.len());
        assert_eq!(v.len(), self.v.len());
        self.t = t;
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counters past f32's 2^24 integers come back exactly; non-limbs are refused.
    #[test]
    fn counters_round_trip_through_f32_exactly() {
        for n in [0, 1, 65_535, 65_536, (1 << 24) + 1, (1 << 40) + 3, u64::MAX] {
            let limbs = counter_to_f32s(n);
            assert_eq!(counter_from_f32s(&limbs), Some(n), "{n}: {limbs:?}");
        }
        assert_eq!(counter_from_f32s(&[7.0]), Some(7));
        for bad in [
            &[][..],
            &[0.5],
            &[-1.0],
            &[65_536.0],
            &[f32::NAN],
            &[0.0; 5],
        ] {
            assert_eq!(counter_from_f32s(bad), None, "{bad:?}");
        }
    }

    /// f(x) = sum_i a_i (x_i - c_i)^2 has its minimum at c.
    #[test]
    fn minimises_a_quadratic() {
        let a = [1.0f32, 10.0, 0.1];
        let c = [3.0f32, -2.0, 0.5];
        let mut x = vec![0.0f32; 3];
        let mut adam = Adam::new(3, AdamConfig::lr(0.05));
        for _ in 0..3000 {
            let g: Vec<f32> = (0..3).map(|i| 2.0 * a[i] * (x[i] - c[i])).collect();
            adam.step(&mut x, &g);
        }
        for i in 0..3 {
            assert!((x[i] - c[i]).abs() < 1e-2, "x = {x:?}");
        }
    }

    /// The first step of Adam moves each parameter by lr * sign(g) (bias correction).
    #[test]
    fn first_step_is_lr_times_sign() {
        let mut x = vec![1.0f32, 1.0];
        let mut adam = Adam::new(2, AdamConfig::lr(0.1));
        adam.step(&mut x, &[5.0, -0.01]);
        assert!(
            (x[0] - 0.9).abs() < 1e-6 && (x[1] - 1.1).abs() < 1e-5,
            "{x:?}"
        );
    }

    /// With L2 decay and zero gradient, the optimum of wd/2 |x|^2 is 0.
    #[test]
    fn weight_decay_shrinks_to_zero_and_ranges_override() {
        let mut x = vec![1.0f32, 1.0];
        let mut adam = Adam::new(2, AdamConfig::lr(0.01).with_weight_decay(0.0));
        adam.set_decay(0..1, 1.0);
        for _ in 0..2000 {
            adam.step(&mut x, &[0.0, 0.0]);
        }
        assert!(x[0].abs() < 0.02, "{x:?}");
        assert_eq!(x[1], 1.0);
    }
}
