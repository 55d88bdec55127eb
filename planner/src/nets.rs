//! The networks a plan uses, behind small traits so that tests can plan
//! with exact analytic models, and the packed implementations the service
//! builds from wire messages.
//!
//! Everything works on the feature-major layout of
//! [`saferl_core::nn::packed::PackedMlp`]: feature f of column j at
//! `f * ld + j`, buffers readable up to the next multiple of 16 columns.

use anyhow::{anyhow, bail, Result};
use saferl_core::nn::ensemble::PackedEnsemble;
use saferl_core::nn::packed::{PackedMlp, PackedScratch};
use saferl_core::nn::Mlp;
use saferl_wire::{PolicyHead, Weights};

/// Buffers a network call may use (grown once, reused).
#[derive(Default, Debug)]
pub struct Scratch {
    pub packed: PackedScratch,
}

/// A dynamics model: `members` slots, each stepping columns in place.
pub trait Dynamics: Send + Sync {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Members the planner propagates (the elites).
    fn members(&self) -> usize;
    fn has_cost(&self) -> bool;
    /// Rows of noise one step consumes (the target width).
    fn noise_dim(&self) -> usize;
    fn version(&self) -> u64;
    /// One step of member `g` on columns `c0..c0 + n` of `xa` ([obs; act]
    /// rows, leading dimension `ld`, `c0` a multiple of 16): the obs rows
    /// become the next states, rewards and costs go to `reward[c0..]`,
    /// `cost[c0..]`. `eps`: `noise_dim` rows of `n` standard normals, or
    /// `None` for the mean prediction.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &self,
        g: usize,
        xa: &mut [f32],
        ld: usize,
        c0: usize,
        n: usize,
        eps: Option<&[f32]>,
        reward: &mut [f32],
        cost: &mut [f32],
        scratch: &mut Scratch,
    );
    /// GEMM FLOPs of one member on one column (0 if not a network).
    fn flops_per_sample(&self) -> usize {
        0
    }
}

impl Dynamics for PackedEnsemble {
    fn obs_dim(&self) -> usize {
        self.spec().obs_dim
    }
    fn act_dim(&self) -> usize {
        self.spec().act_dim
    }
    fn members(&self) -> usize {
        self.len()
    }
    fn has_cost(&self) -> bool {
        self.spec().predict_cost
    }
    fn noise_dim(&self) -> usize {
        self.spec().target_dim()
    }
    fn version(&self) -> u64 {
        self.version
    }
    fn step(
        &self,
        g: usize,
        xa: &mut [f32],
        ld: usize,
        c0: usize,
        n: usize,
        eps: Option<&[f32]>,
        reward: &mut [f32],
        cost: &mut [f32],
        scratch: &mut Scratch,
    ) {
        PackedEnsemble::step(
            self,
            g,
            xa,
            ld,
            c0,
            n,
            eps,
            reward,
            cost,
            &mut scratch.packed,
        );
    }
    fn flops_per_sample(&self) -> usize {
        PackedEnsemble::flops_per_sample(self)
    }
}

/// The parameterised actor pi_phi, acting in [-1, 1]^A.
pub trait ActorNet: Send + Sync {
    fn act_dim(&self) -> usize;
    fn version(&self) -> u64;
    /// Actions for `n` columns of `obs` (obs rows, `ld`) into `out`
    /// (act rows, `ldo`). `eps` (act rows of `n`) makes it explore: SAC
    /// samples its squashed Gaussian, a deterministic head adds its noise.
    #[allow(clippy::too_many_arguments)]
    fn act(
        &self,
        obs: &[f32],
        ld: usize,
        n: usize,
        eps: Option<&[f32]>,
        out: &mut [f32],
        ldo: usize,
        scratch: &mut Scratch,
    );
    fn flops_per_sample(&self) -> usize {
        0
    }
}

/// A critic Q(s, a).
pub trait ValueNet: Send + Sync {
    fn version(&self) -> u64;
    /// Q of `n` columns of `xa` ([obs; act] rows, `ld`) into `out[..n]`.
    fn value(&self, xa: &[f32], ld: usize, n: usize, out: &mut [f32], scratch: &mut Scratch);
    fn flops_per_sample(&self) -> usize {
        0
    }
}

/// The actor of a `weights/actor` message, packed.
pub struct PackedPolicy {
    net: PackedMlp,
    head: PolicyHead,
    act_dim: usize,
    version: u64,
}

impl PackedPolicy {
    /// `sampling`: keep the log-std half of a squashed-Gaussian head (needed
    /// only to sample actor trajectories; the mean alone is half the last layer).
    pub fn from_weights(w: &Weights, obs_dim: usize, sampling: bool) -> Result<Self> {
        let head = w
            .head
            .ok_or_else(|| anyhow!("weights {:?} carry no policy head", w.net))?;
        if w.spec.input() != obs_dim {
            bail!(
                "the actor takes {} inputs, the environment gives {obs_dim}",
                w.spec.input()
            );
        }
        let out = w.spec.output_dim();
        let per = head.outputs_per_action();
        if !out.is_multiple_of(per) {
            bail!("a squashed-Gaussian actor needs an even output width");
        }
        let act_dim = out / per;
        // Without sampling only the actions (or means) are computed.
        let rows = if sampling { out } else { act_dim };
        let mlp: Mlp =
            Mlp::from_params(w.spec.clone(), w.params.clone()).map_err(|e| anyhow!(e))?;
        Ok(PackedPolicy {
            net: PackedMlp::new(&mlp, None, Some(rows)),
            head,
            act_dim,
            version: w.version,
        })
    }
}

impl ActorNet for PackedPolicy {
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn version(&self) -> u64 {
        self.version
    }
    fn act(
        &self,
        obs: &[f32],
        ld: usize,
        n: usize,
        eps: Option<&[f32]>,
        out: &mut [f32],
        ldo: usize,
        scratch: &mut Scratch,
    ) {
        let (y, ldy) = self.net.forward(obs, ld, n, &mut scratch.packed);
        let (ad, head) = (self.act_dim, self.head);
        let two_rows = head.outputs_per_action() == 2;
        for a in 0..ad {
            let row = &y[a * ldy..a * ldy + n];
            let dst = &mut out[a * ldo..a * ldo + n];
            match eps {
                None => {
                    for (d, &v) in dst.iter_mut().zip(row) {
                        *d = head.act(v, 0.0, None);
                    }
                }
                Some(e) => {
                    let e = &e[a * n..(a + 1) * n];
                    for j in 0..n {
                        let raw_log_std = if two_rows { y[(ad + a) * ldy + j] } else { 0.0 };
                        dst[j] = head.act(row[j], raw_log_std, Some(e[j]));
                    }
                }
            }
        }
    }
    fn flops_per_sample(&self) -> usize {
        self.net.flops_per_sample()
    }
}

/// A critic of a `weights/q1` (or `q2`) message: MLP on [obs; act] -> 1.
pub struct PackedValue {
    net: PackedMlp,
    version: u64,
}

impl PackedValue {
    pub fn from_weights(w: &Weights, obs_dim: usize, act_dim: usize) -> Result<Self> {
        if w.spec.input() != obs_dim + act_dim || w.spec.output_dim() != 1 {
            bail!(
                "a critic maps obs_dim + act_dim = {} inputs to 1 output; {:?} has sizes {:?}",
                obs_dim + act_dim,
                w.net,
                w.spec.sizes
            );
        }
        let mlp: Mlp =
            Mlp::from_params(w.spec.clone(), w.params.clone()).map_err(|e| anyhow!(e))?;
        Ok(PackedValue {
            net: PackedMlp::new(&mlp, None, None),
            version: w.version,
        })
    }
}

impl ValueNet for PackedValue {
    fn version(&self) -> u64 {
        self.version
    }
    fn value(&self, xa: &[f32], ld: usize, n: usize, out: &mut [f32], scratch: &mut Scratch) {
        let (y, _) = self.net.forward(xa, ld, n, &mut scratch.packed);
        out[..n].copy_from_slice(&y[..n]);
    }
    fn flops_per_sample(&self) -> usize {
        self.net.flops_per_sample()
    }
}
