//! A policy network as actors, evaluators and `saferl eval` run it: the
//! network and its head (how outputs become actions in [-1, 1]), with
//! preallocated buffers.

use anyhow::{anyhow, Result};
use nalgebra::DMatrix;

use crate::nn::{Mlp, Tape};
use crate::rng::Rng;
use saferl_wire::{PolicyHead, Weights};

pub struct Policy {
    net: Mlp,
    head: PolicyHead,
    pub version: u64,
    act_dim: usize,
    tape: Tape,
}

impl Policy {
    pub fn new(net: Mlp, head: PolicyHead, version: u64) -> Result<Self> {
        let out = net.spec().output_dim();
        let per = head.outputs_per_action();
        if !out.is_multiple_of(per) {
            return Err(anyhow!(
                "a squashed-Gaussian policy needs an even output width"
            ));
        }
        let act_dim = out / per;
        let tape = net.new_tape();
        Ok(Policy {
            net,
            head,
            version,
            act_dim,
            tape,
        })
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        let head = w
            .head
            .ok_or_else(|| anyhow!("weights {:?} carry no policy head", w.net))?;
        let net = Mlp::from_params(w.spec.clone(), w.params.clone()).map_err(|e| anyhow!(e))?;
        Policy::new(net, head, w.version)
    }

    /// Replace the parameters in place (same shape), keeping the buffers.
    pub fn update_from(&mut self, w: &Weights) -> Result<()> {
        if w.spec != *self.net.spec() {
            *self = Policy::from_weights(w)?;
            return Ok(());
        }
        self.net.params_mut().copy_from_slice(&w.params);
        self.head = w.head.unwrap_or(self.head);
        self.version = w.version;
        Ok(())
    }

    pub fn obs_dim(&self) -> usize {
        self.net.spec().input()
    }
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }
    pub fn net(&self) -> &Mlp {
        &self.net
    }

    /// Actions in [-1, 1] for `n` observations (row-major, `obs_dim` each).
    /// `explore` samples (SAC) or adds Gaussian noise (deterministic heads);
    /// otherwise the action is deterministic (evaluation).
    pub fn act(&mut self, obs: &[f32], explore: bool, rng: &mut Rng, out: &mut [f32]) {
        self.act_into(obs, explore, rng, out, None);
    }

    /// Exploring actions as [`act`](Self::act) draws them, and each one's
    /// log-density under the distribution it was drawn from (`logp`, one per
    /// observation). `false` (and `logp` untouched) where the head has no
    /// exact density.
    pub fn act_logp(
        &mut self,
        obs: &[f32],
        rng: &mut Rng,
        out: &mut [f32],
        logp: &mut [f32],
    ) -> bool {
        self.act_into(obs, true, rng, out, Some(logp))
    }

    fn act_into(
        &mut self,
        obs: &[f32],
        explore: bool,
        rng: &mut Rng,
        out: &mut [f32],
        mut logp: Option<&mut [f32]>,
    ) -> bool {
        let od = self.obs_dim();
        let n = obs.len() / od;
        assert_eq!(obs.len(), n * od);
        assert_eq!(out.len(), n * self.act_dim);
        let input: &mut DMatrix<f32> = self.tape.input_mut(self.net.spec(), n);
        input.as_mut_slice().copy_from_slice(obs);
        let y = self.net.forward_tape(&mut self.tape).as_slice();
        let (ad, head) = (self.act_dim, self.head);
        let draw = explore && head.explores();
        let per_sample = head.outputs_per_action() * ad;
        let mut exact = draw;
        for (b, (col, o)) in y
            .chunks_exact(per_sample)
            .zip(out.chunks_exact_mut(ad))
            .enumerate()
        {
            let mut density = 0.0f32;
            for (i, o) in o.iter_mut().enumerate() {
                let raw_log_std = col.get(ad + i).copied().unwrap_or(0.0);
                let z = draw.then(|| rng.normal_f32());
                *o = head.act(col[i], raw_log_std, z);
                if let (Some(z), true) = (z, logp.is_some()) {
                    match head.log_density(raw_log_std, z, *o) {
                        Some(d) => density += d,
                        None => exact = false,
                    }
                }
            }
            if let (Some(l), true) = (logp.as_deref_mut(), exact) {
                l[b] = density;
            }
        }
        exact && logp.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, MlpSpec};

    #[test]
    fn heads_shape_actions_into_the_unit_box() {
        let mut rng = Rng::new(0);
        let spec = MlpSpec::new(vec![3, 16, 2], Activation::Relu, Activation::Identity);
        let net = Mlp::new(spec, &mut rng);
        let mut sac = Policy::new(
            net.clone(),
            PolicyHead::SquashedGaussian {
                log_std_min: -20.0,
                log_std_max: 2.0,
            },
            1,
        )
        .unwrap();
        assert_eq!(sac.act_dim(), 1);
        let obs = [0.5f32, -0.2, 3.0, 1.0, 1.0, 1.0];
        let mut a = [0.0f32; 2];
        let mut b = [0.0f32; 2];
        sac.act(&obs, false, &mut rng, &mut a);
        sac.act(&obs, false, &mut rng, &mut b);
        assert_eq!(a, b, "deterministic mode is deterministic");
        let mut tape = net.new_tape();
        let y = net
            .forward(&mut tape, &DMatrix::from_column_slice(3, 2, &obs))
            .clone();
        assert_eq!(a[0], y[(0, 0)].tanh());
        sac.act(&obs, true, &mut rng, &mut b);
        assert_ne!(a, b);
        assert!(b.iter().all(|v| v.abs() <= 1.0));
        let mut td3 = Policy::new(net, PolicyHead::Deterministic { noise_std: 5.0 }, 1).unwrap();
        let mut c = [0.0f32; 4];
        td3.act(&obs, true, &mut rng, &mut c);
        assert!(c.iter().all(|v| v.abs() <= 1.0));
    }
}
