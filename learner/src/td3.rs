//! TD3 (Fujimoto et al. 2018) with the paper's defaults: twin critics,
//! target policy smoothing (noise 0.2 clipped at 0.5), the actor and the
//! targets updated every second critic update, tau 0.005.
//!
//! 1. a' = clip(pi'(s') + clip(N(0, 0.2), -0.5, 0.5), -1, 1);
//! 2. critics: y = r + gamma (1 - terminated) min_k Q'_k(s', a');
//! 3. every `policy_delay` updates: actor ascends Q1(s, pi(s)), then Polyak
//!    averaging of the actor's and the critics' targets.

use nalgebra::DMatrix;
use saferl_core::config::{AgentConfig, ConfigError};
use saferl_core::nn::{polyak, reshape, Activation, Adam, AdamConfig, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OffPolicyAgent, Params, Schedule, UpdateStats};
use crate::critic::TwinCritic;
use crate::replay::Batch;
use saferl_core::config::{non_negative, positive};

/// The `[td3]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Target policy smoothing noise (std, in [-1, 1] action units).
    pub policy_noise: f32,
    /// Clip of the smoothing noise.
    pub noise_clip: f32,
    /// Actor and targets update every this many critic updates.
    pub policy_delay: u64,
    /// Gaussian exploration noise std of the actor (in [-1, 1] action units).
    pub exploration_noise: f32,
}

impl Default for Td3Config {
    fn default() -> Self {
        Td3Config {
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            exploration_noise: 0.1,
        }
    }
}

impl Params for Td3Config {
    fn check(&self) -> Result<(), ConfigError> {
        non_negative("td3.policy_noise", self.policy_noise as f64)?;
        non_negative("td3.noise_clip", self.noise_clip as f64)?;
        positive("td3.policy_delay", self.policy_delay as f64)?;
        non_negative("td3.exploration_noise", self.exploration_noise as f64)
    }
}

impl Algorithm for Td3 {
    const NAME: &'static str = "td3";
    const DOC: &'static str =
        "TD3 (Fujimoto et al. 2018): deterministic actor, twin critics, target smoothing, delayed actor updates";
    const SCHEDULE: Schedule = Schedule::OffPolicy;
    fn learning(self) -> Learning {
        Learning::OffPolicy(Box::new(self))
    }
    type Params = Td3Config;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &Td3Config,
        rng: &mut Rng,
    ) -> Self {
        let spec = MlpSpec::layered(
            obs_dim,
            &agent.hidden,
            act_dim,
            agent.activation,
            Activation::Tanh,
        );
        let actor = Mlp::new(spec, rng);
        let critic = TwinCritic::new(
            obs_dim,
            act_dim,
            &agent.hidden,
            agent.activation,
            agent.critic_lr,
            rng,
        );
        let n = actor.num_params();
        Td3 {
            actor_target: actor.clone(),
            actor_adam: Adam::new(n, AdamConfig::lr(agent.actor_lr)),
            actor_grad: vec![0.0; n],
            actor_tape: actor.new_tape(),
            target_tape: actor.new_tape(),
            actor,
            critic,
            cfg: cfg.clone(),
            gamma: agent.gamma as f32,
            train_actor: agent.train_actor,
            tau: agent.tau as f32,
            updates: 0,
            next_a: DMatrix::zeros(0, 0),
            q_next: Vec::new(),
            y: Vec::new(),
            a_pi: DMatrix::zeros(0, 0),
            dq_da: DMatrix::zeros(0, 0),
        }
    }
}

pub struct Td3 {
    actor: Mlp,
    actor_target: Mlp,
    critic: TwinCritic,
    actor_adam: Adam,
    actor_grad: Vec<f32>,
    actor_tape: Tape,
    target_tape: Tape,
    cfg: Td3Config,
    gamma: f32,
    /// False keeps the initial (random) actor: the critics then learn its Q
    /// (LOOP's "Q of a random policy" ablation, `agent.train_actor`).
    train_actor: bool,
    tau: f32,
    updates: u64,
    next_a: DMatrix<f32>,
    q_next: Vec<f32>,
    y: Vec<f32>,
    a_pi: DMatrix<f32>,
    dq_da: DMatrix<f32>,
}

impl OffPolicyAgent for Td3 {
    fn update(&mut self, batch: &Batch, rng: &mut Rng) -> UpdateStats {
        let n = batch.len();
        let ad = self.actor.spec().output_dim();
        // 1. Smoothed target action.
        self.target_tape
            .input_mut(self.actor.spec(), n)
            .as_mut_slice()
            .copy_from_slice(batch.next_obs.as_slice());
        let a_next = self
            .actor_target
            .forward_tape(&mut self.target_tape)
            .as_slice();
        reshape(&mut self.next_a, ad, n);
        let clip = self.cfg.noise_clip;
        for (o, &a) in self.next_a.as_mut_slice().iter_mut().zip(a_next) {
            let noise = (self.cfg.policy_noise * rng.normal_f32()).clamp(-clip, clip);
            *o = (a + noise).clamp(-1.0, 1.0);
        }
        // 2. Critics.
        self.critic
            .target_min(&batch.next_obs, &self.next_a, &mut self.q_next);
        self.y.clear();
        for b in 0..n {
            self.y
                .push(batch.reward[b] + self.gamma * (1.0 - batch.terminated[b]) * self.q_next[b]);
        }
        let (critic_loss, q_mean) = self.critic.update(&batch.obs, &batch.action, &self.y, 1.0);
        self.updates += 1;
        // 3. Delayed actor and targets.
        let mut actor_loss = None;
        if !self.train_actor && self.updates.is_multiple_of(self.cfg.policy_delay) {
            self.critic.update_targets(self.tau);
        } else if self.updates.is_multiple_of(self.cfg.policy_delay) {
            self.actor_tape
                .input_mut(self.actor.spec(), n)
                .as_mut_slice()
                .copy_from_slice(batch.obs.as_slice());
            let a = self.actor.forward_tape(&mut self.actor_tape);
            reshape(&mut self.a_pi, ad, n);
            self.a_pi.as_mut_slice().copy_from_slice(a.as_slice());
            let q1 = self
                .critic
                .action_gradient(&batch.obs, &self.a_pi, false, &mut self.dq_da);
            let inv_n = 1.0 / n as f32;
            for v in self.dq_da.as_mut_slice() {
                *v *= -inv_n;
            }
            self.actor.backward(
                &mut self.actor_tape,
                &self.dq_da,
                Some(&mut self.actor_grad),
                None,
            );
            self.actor_adam
                .step(self.actor.params_mut(), &self.actor_grad);
            polyak(
                self.actor_target.params_mut(),
                self.actor.params(),
                self.tau,
            );
            self.critic.update_targets(self.tau);
            actor_loss = Some(-q1);
        }
        UpdateStats {
            critic_loss,
            actor_loss,
            q_mean,
            alpha: None,
            entropy: None,
            ..Default::default()
        }
    }
}

impl Agent for Td3 {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.actor,
            PolicyHead::Deterministic {
                noise_std: self.cfg.exploration_noise,
            },
        )
    }

    fn critics(&self) -> Option<[&Mlp; 2]> {
        Some([&self.critic.q[0], &self.critic.q[1]])
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.actor)?;
        v.net("actor_target", &mut self.actor_target)?;
        self.actor_adam.visit("actor.adam", v)?;
        self.critic.visit_state(v)?;
        v.counter("updates", &mut self.updates)
    }

    fn flops_per_update(&self, batch: usize) -> f64 {
        let fa = self.actor.spec().forward_flops_per_sample() as f64;
        let fq = self.critic.spec().forward_flops_per_sample() as f64;
        // Every update: target actor, 2 target Qs, 2 Qs forward + backward (~2x).
        let critic = fa + 2.0 * fq + 2.0 * fq + 2.0 * 2.0 * fq;
        // Every `policy_delay` updates: actor forward + backward, Q1 forward + input gradient.
        let actor = (3.0 * fa + 2.0 * fq) / self.cfg.policy_delay as f64;
        (critic + actor) * batch as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_core::nn::counter_from_f32s;

    /// Step and update counts past 2^24 (where f32 stops holding every
    /// integer) come back exactly from the checkpoint's extra state.
    #[test]
    fn extra_state_keeps_counters_past_2_pow_24_exact() {
        let agent: AgentConfig = toml::from_str("algo = \"td3\"\nhidden = [4]").unwrap();
        let mut td3 = Td3::new(2, 1, &agent, &Td3Config::default(), &mut Rng::new(1));
        let count = (1u64 << 40) + 3;
        let zeros = vec![0.0; td3.actor.num_params()];
        td3.actor_adam.restore(count, &zeros, &zeros);
        td3.updates = count + 2;
        let mut saved = saferl_core::state::StateSaver::default();
        td3.visit_state(&mut saved).unwrap();
        let counter = |name: &str| counter_from_f32s(&saved.tensors[name]);
        assert_eq!(counter("actor.adam.t"), Some(count));
        assert_eq!(counter("updates"), Some(count + 2));
    }
}
