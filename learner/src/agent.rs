//! What the learner role needs from an off-policy algorithm.

use saferl_core::config::{Algo, Config};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_core::wire::PolicyHead;

use crate::replay::Batch;
use crate::{sac::Sac, td3::Td3};

/// Diagnostics of one gradient step.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    /// Present on steps that updated the actor.
    pub actor_loss: Option<f32>,
    pub q_mean: f32,
    pub alpha: Option<f32>,
    pub entropy: Option<f32>,
}

pub trait Agent: Send {
    /// One gradient step on a sampled minibatch.
    fn update(&mut self, batch: &Batch, rng: &mut Rng) -> UpdateStats;
    /// The acting network and its head.
    fn policy(&self) -> (&Mlp, PolicyHead);
    /// Every network, named, for checkpoints.
    fn nets(&self) -> Vec<(String, &Mlp)>;
    /// Non-network state (temperature, optimiser moments) for checkpoints.
    fn extra_state(&self) -> Vec<(String, Vec<f32>)>;
    /// Floating-point operations of one update at this batch size (GEMM work).
    fn flops_per_update(&self, batch: usize) -> f64;
}

/// The agent a config asks for.
pub fn make_agent(
    config: &Config,
    obs_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
) -> Box<dyn Agent> {
    match config.agent.algo {
        Algo::Sac => Box::new(Sac::new(
            obs_dim,
            act_dim,
            &config.agent,
            &config.sac(),
            rng,
        )),
        Algo::Td3 => Box::new(Td3::new(
            obs_dim,
            act_dim,
            &config.agent,
            &config.td3(),
            rng,
        )),
    }
}
