//! PPO-Lagrangian (Ray, Achiam and Amodei 2019, the Safety Gym baseline):
//! PPO on the Lagrangian of the constrained problem, max_pi min_{lambda >= 0}
//! J_R(pi) - lambda (J_C(pi) - d), as OpenAI's safety-starter-agents runs it.
//!
//! One iteration, on a rollout of the current policy:
//! 1. the multiplier: lambda = softplus(p), and one Adam step on p of the
//!    loss -p (J_C - d), J_C the rollout's mean episode cost (lambda grows
//!    while the policy is unsafe, shrinks while it is safe);
//! 2. advantages: A_R by GAE on the reward (normalised over the rollout),
//!    A_C by GAE on the cost with its own value function (centred);
//!    A = (A_R - lambda A_C) / (1 + lambda);
//! 3. PPO's clipped-surrogate epochs on A; both value functions regress on
//!    their targets on every minibatch.

use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{Activation, Adam, AdamConfig, Mlp, MlpSpec};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::ppo::{Ppo, PpoConfig, ValueFn};
use crate::rollout::{standardised, Rollout};

const TABLE: &str = "ppo-lagrangian";

/// The `[ppo-lagrangian]` table (safety-starter-agents' defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoLagrangianConfig {
    /// d: the limit on the episode cost.
    pub cost_limit: f32,
    /// The multiplier's starting value.
    pub penalty_init: f32,
    /// Adam's learning rate on the multiplier's parameter.
    pub penalty_lr: f32,
    /// The PPO it runs (`[ppo-lagrangian.ppo]`, PPO's keys and defaults).
    pub ppo: PpoConfig,
}

impl Default for PpoLagrangianConfig {
    fn default() -> Self {
        PpoLagrangianConfig {
            cost_limit: 25.0,
            penalty_init: 1.0,
            penalty_lr: 0.05,
            ppo: PpoConfig::default(),
        }
    }
}

impl Params for PpoLagrangianConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive(&format!("{TABLE}.cost_limit"), self.cost_limit as f64)?;
        positive(&format!("{TABLE}.penalty_init"), self.penalty_init as f64)?;
        positive(&format!("{TABLE}.penalty_lr"), self.penalty_lr as f64)?;
        self.ppo.check_in(&format!("{TABLE}.ppo"))
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        self.ppo.check_run_in(&format!("{TABLE}.ppo"), config)
    }
}

pub struct PpoLagrangian {
    ppo: Ppo,
    cost_value: ValueFn,
    /// p, with lambda = softplus(p) >= 0.
    penalty: [f32; 1],
    penalty_adam: Adam,
    cfg: PpoLagrangianConfig,
}

fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

impl Algorithm for PpoLagrangian {
    const NAME: &'static str = TABLE;
    const DOC: &'static str = "PPO-Lagrangian (Ray et al. 2019): PPO on (A_R - lambda A_C) / (1 + lambda), \
         a cost value function, the multiplier learnt from the episode cost's excess over the limit";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = PpoLagrangianConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &PpoLagrangianConfig,
        rng: &mut Rng,
    ) -> Self {
        let ppo = <Ppo as Algorithm>::new(obs_dim, act_dim, agent, &cfg.ppo, rng);
        let spec = MlpSpec::layered(
            obs_dim,
            &agent.hidden,
            1,
            agent.activation,
            Activation::Identity,
        );
        PpoLagrangian {
            ppo,
            cost_value: ValueFn::new(spec, agent.critic_lr, rng),
            // softplus^-1(init) = ln(e^init - 1)
            penalty: [cfg.penalty_init.exp_m1().ln()],
            penalty_adam: Adam::new(1, AdamConfig::lr(cfg.penalty_lr)),
            cfg: cfg.clone(),
        }
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

impl PpoLagrangian {
    pub fn multiplier(&self) -> f32 {
        softplus(self.penalty[0])
    }

    /// Step 1: the rollout's mean episode cost (its whole episodes), and the
    /// multiplier's step on it; `None` (no step) without a whole episode.
    fn update_multiplier(&mut self, rollout: &Rollout) -> Option<f32> {
        let cost = rollout.episode_cost(1.0)?.0 as f32;
        // d/dp of -p (J_C - d)
        let grad = [-(cost - self.cfg.cost_limit)];
        self.penalty_adam.step(&mut self.penalty, &grad);
        Some(cost)
    }
}

impl OnPolicyAgent for PpoLagrangian {
    fn rollout_steps(&self) -> u64 {
        self.cfg.ppo.rollout_steps
    }

    fn update(&mut self, rollout: &Rollout, rng: &mut Rng) -> UpdateStats {
        let episode_cost = self.update_multiplier(rollout);
        let lambda = self.multiplier();
        // 2. Both advantages, then their mix.
        let (gamma, gae_lambda) = (self.ppo.gamma, self.ppo.cfg.gae_lambda);
        let v_mean = self
            .ppo
            .value
            .estimate(rollout, &rollout.reward, gamma, gae_lambda);
        self.cost_value
            .estimate(rollout, &rollout.cost, gamma, gae_lambda);
        let reward_adv = match self.cfg.ppo.normalize_advantage {
            true => standardised(&self.ppo.value.advantage, true),
            false => self.ppo.value.advantage.clone(),
        };
        let cost_adv = standardised(&self.cost_value.advantage, false);
        let mixed: Vec<f32> = reward_adv
            .iter()
            .zip(&cost_adv)
            .map(|(&r, &c)| (r - lambda * c) / (1.0 + lambda))
            .collect();
        // 3. PPO's epochs, the cost value beside the reward's.
        let mut stats = self
            .ppo
            .improve(rollout, &mixed, false, &mut [&mut self.cost_value], rng);
        stats.q_mean = v_mean;
        stats.episode_cost = episode_cost;
        stats.multiplier = Some(lambda);
        stats
    }
}

impl Agent for PpoLagrangian {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        self.ppo.policy()
    }

    fn cost_limit(&self) -> Option<f32> {
        Some(self.cfg.cost_limit)
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.ppo.visit_state(v)?;
        self.cost_value.visit("cost_value", v)?;
        v.floats("lagrangian.penalty", &mut self.penalty)?;
        self.penalty_adam.visit("lagrangian.penalty_adam", v)
    }

    fn flops_per_update(&self, batch: usize) -> f64 {
        // PPO's work plus the cost value's forward passes and minibatch steps.
        let n = self.cfg.ppo.rollout_steps as f64;
        let v = self.cost_value.spec().forward_flops_per_sample() as f64;
        self.ppo.flops_per_update(batch) + n * v * (2.0 + 3.0 * self.cfg.ppo.epochs as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> PpoLagrangian {
        let agent: AgentConfig =
            toml::from_str("algo = \"ppo-lagrangian\"\nhidden = [8]\nactivation = \"tanh\"")
                .unwrap();
        let cfg = PpoLagrangianConfig {
            cost_limit: 10.0,
            ..Default::default()
        };
        PpoLagrangian::new(3, 1, &agent, &cfg, &mut Rng::new(1))
    }

    /// A rollout of `episodes` whole episodes of 5 steps, each costing `cost` in all.
    fn episodes_costing(episodes: usize, cost: f32) -> Rollout {
        let n = episodes * 5;
        Rollout {
            reward: vec![0.0; n],
            cost: vec![cost / 5.0; n],
            segment_end: (0..n).map(|i| i % 5 == 4).collect(),
            episode_start: (0..n).map(|i| i % 5 == 0).collect(),
            episode_end: (0..n).map(|i| i % 5 == 4).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn the_multiplier_starts_at_its_init_and_moves_with_the_excess_cost() {
        let mut a = tiny();
        assert!((a.multiplier() - 1.0).abs() < 1e-6);
        // Unsafe (20 > 10): lambda grows, every step; then safe: it shrinks.
        let unsafe_rollout = episodes_costing(3, 20.0);
        let mut last = a.multiplier();
        for _ in 0..5 {
            assert_eq!(a.update_multiplier(&unsafe_rollout), Some(20.0));
            assert!(a.multiplier() > last, "{} -> {}", last, a.multiplier());
            last = a.multiplier();
        }
        let safe_rollout = episodes_costing(2, 2.0);
        for _ in 0..50 {
            a.update_multiplier(&safe_rollout);
            assert!(a.multiplier() >= 0.0);
        }
        assert!(a.multiplier() < 0.5 * last, "{last} -> {}", a.multiplier());
        // No whole episode: no step.
        let cut = Rollout {
            episode_start: vec![false; 10],
            ..episodes_costing(2, 50.0)
        };
        let before = a.multiplier();
        assert_eq!(a.update_multiplier(&cut), None);
        assert_eq!(a.multiplier(), before);
    }
}
