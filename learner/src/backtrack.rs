//! BACKTRACK (thesis section 4.4.2, eq. 4.15): the recovery rule of CPO and
//! SDDPG on its own. With LBPO's collection, Q evaluation and trust region:
//! while the policy pi_B is safe (epsilon = (1 - gamma)(d - D(s0)) > 0) it
//! maximises mean Q^R(s, pi(s)), while unsafe it minimises mean Q^C(s, pi(s)),
//! and the line search keeps only the KL radius. The thesis's question:
//! does recovery alone explain how near the baselines come to the limit?

use saferl_core::config::{AgentConfig, Config, ConfigError};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::lbpo::{Budget, Lbpo, LbpoConfig, QTargets, Rule};
use crate::rollout::Rollout;

/// The `[backtrack]` table: LBPO's, without the barrier's keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BacktrackConfig {
    pub rollout_steps: u64,
    pub noise_std: f32,
    pub q_hidden: Vec<usize>,
    pub q_lr: f32,
    pub q_steps: usize,
    pub q_targets: QTargets,
    pub lambda: f32,
    pub cost_limit: f32,
    pub budget: Budget,
    pub trust_region: f32,
    pub cg_iters: usize,
    pub cg_damping: f32,
    pub line_search_steps: usize,
    pub line_search_ratio: f32,
}

impl Default for BacktrackConfig {
    fn default() -> Self {
        let l = LbpoConfig::default();
        BacktrackConfig {
            rollout_steps: l.rollout_steps,
            noise_std: l.noise_std,
            q_hidden: l.q_hidden,
            q_lr: l.q_lr,
            q_steps: l.q_steps,
            q_targets: l.q_targets,
            lambda: l.lambda,
            cost_limit: l.cost_limit,
            budget: l.budget,
            trust_region: l.trust_region,
            cg_iters: l.cg_iters,
            cg_damping: l.cg_damping,
            line_search_steps: l.line_search_steps,
            line_search_ratio: l.line_search_ratio,
        }
    }
}

impl BacktrackConfig {
    /// LBPO's settings with these (the barrier's are LBPO's defaults, unused).
    fn lbpo(&self) -> LbpoConfig {
        LbpoConfig {
            rollout_steps: self.rollout_steps,
            noise_std: self.noise_std,
            q_hidden: self.q_hidden.clone(),
            q_lr: self.q_lr,
            q_steps: self.q_steps,
            q_targets: self.q_targets,
            lambda: self.lambda,
            cost_limit: self.cost_limit,
            budget: self.budget,
            trust_region: self.trust_region,
            cg_iters: self.cg_iters,
            cg_damping: self.cg_damping,
            line_search_steps: self.line_search_steps,
            line_search_ratio: self.line_search_ratio,
            ..LbpoConfig::default()
        }
    }
}

impl Params for BacktrackConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.lbpo().check_in(Backtrack::NAME)
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        self.lbpo().check_run_in(Backtrack::NAME, config)
    }
}

pub struct Backtrack(Lbpo);

impl Algorithm for Backtrack {
    const NAME: &'static str = "backtrack";
    const DOC: &'static str =
        "BACKTRACK (thesis eq. 4.15): LBPO's trust region on Q^R while safe, \
         on Q^C while unsafe; recovery alone, no barrier";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = BacktrackConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &BacktrackConfig,
        rng: &mut Rng,
    ) -> Self {
        let lbpo = cfg.lbpo();
        Backtrack(Lbpo::with_rule(
            Rule::RecoveryOnly,
            obs_dim,
            act_dim,
            agent,
            &lbpo,
            rng,
        ))
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

impl OnPolicyAgent for Backtrack {
    fn rollout_steps(&self) -> u64 {
        self.0.rollout_steps()
    }
    fn needs_behaviour_density(&self) -> bool {
        self.0.needs_behaviour_density()
    }
    fn update(&mut self, rollout: &Rollout, rng: &mut Rng) -> UpdateStats {
        self.0.update(rollout, rng)
    }
}

impl Agent for Backtrack {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        self.0.policy()
    }
    fn cost_limit(&self) -> Option<f32> {
        self.0.cost_limit()
    }
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.0.visit_state(v)
    }
    fn flops_per_update(&self, batch: usize) -> f64 {
        self.0.flops_per_update(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    /// While safe it steps along Q^R whatever that does to Q^C (only the
    /// radius limits it); while unsafe it lowers Q^C.
    #[test]
    fn it_follows_the_reward_while_safe_and_the_cost_while_unsafe() {
        let agent: AgentConfig =
            toml::from_str("algo = \"backtrack\"\nhidden = [8]\nactivation = \"tanh\"").unwrap();
        let mut raised_cost = 0;
        for seed in 0..8 {
            let mut rng = Rng::new(seed);
            let cfg = BacktrackConfig::default();
            let mut b = Backtrack::new(3, 2, &agent, &cfg, &mut rng);
            let mut obs = DMatrix::zeros(3, 40);
            rng.fill_normal(obs.as_mut_slice(), 1.0);
            let safe = b.0.improve(&obs, 0.01);
            assert!(!safe.recovery);
            assert!(safe.fraction > 0.0, "{safe:?}");
            assert!(safe.kl <= cfg.trust_region && safe.kl > 0.1 * cfg.trust_region);
            raised_cost += (safe.cost_increase > 1e-4) as usize;
            let unsafe_step = b.0.improve(&obs, -0.01);
            assert!(unsafe_step.recovery);
            assert!(unsafe_step.cost_increase < 0.0, "{unsafe_step:?}");
        }
        // Random Q functions: the reward's step raises the cost about half the time.
        assert!(raised_cost > 0, "never raised Q^C while following Q^R");
    }
}
