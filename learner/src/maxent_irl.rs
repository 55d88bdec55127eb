//! MaxEnt IRL (Ziebart et al. 2008; deep, Wulfmeier et al. 2015), state-only
//! as the thesis compares it (section 3.6, "the rewards of the baselines are
//! parameterized to be state-only"), with SAC as the MaxEnt RL inner loop.
//! Every `maxent-irl.iteration_steps` env steps, over the agent's newest
//! trajectories and as many of the expert's resampled with replacement:
//!
//!   loss = T (mean over agent states of r(s) - mean over expert states of r(s)),
//!
//! the likelihood gradient of the expert's trajectories, E_agent[grad r] -
//! E_expert[grad r] (thesis eq. 3.8 with the soft-optimal policy's samples),
//! one Adam step on it; SAC's minibatches are relabelled with r(s'). It
//! minimises the forward KL in trajectory space (Observation 3.3.0.1).
//! The authors' f-IRL code runs it in the same loop as f-IRL, with the same
//! reward network and settings: those are the defaults.
//!
//! From an expert density (section 3.6.1, eq. 3.42) the expert's
//! expectation is importance-sampled from the agent's states,
//! E_E[r] = E_agent[rho_E / rho_agent r], rho_agent their kernel density
//! estimate: loss = T mean over agent states of (1 - rho_E / rho_agent) r(s).
//! The authors' code (`f_div_current_state_loss`) takes the weights'
//! covariance with r instead, loss = T (mean w mean r - mean w r): the same
//! gradient scaled by mean w where the weights are right, and none where
//! the agent sees no expert mass (mean w ~ 0), where the unnormalised form
//! pushes r down on every state the agent visits until the clamp holds
//! (`maxent-irl.density_weights = "covariance"`).

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{AdamConfig, Mlp};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use serde::{Deserialize, Serialize};

use crate::agent::{Algorithm, Learning, Params, Schedule};
use crate::reward::{
    check_hidden, check_inner_sac, inner_sac, newest, newest_and_expert, require_expert,
    reward_dim, stack_states, RewardData, RewardModel, RewardNet,
};
use crate::sac::{Sac, SacConfig};

const TABLE: &str = "maxent-irl";

/// The `[maxent-irl]` table, with the inner SAC's as `[maxent-irl.sac]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MaxEntIrlConfig {
    /// Env steps of SAC between reward updates.
    pub iteration_steps: u64,
    /// Agent trajectories in each update (the newest); as many expert
    /// trajectories are resampled with replacement.
    pub trajectories: usize,
    pub reward_hidden: Vec<usize>,
    pub reward_lr: f32,
    pub reward_weight_decay: f32,
    /// Bound on r(s).
    pub reward_clamp: f32,
    /// Adam steps on the reward per iteration.
    pub reward_steps: usize,
    /// From an expert density: eq. 3.42's importance weights as they are,
    /// or their covariance with r (the authors' code).
    pub density_weights: DensityWeights,
    pub sac: SacConfig,
}

/// `maxent-irl.density_weights`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DensityWeights {
    /// T (mean r - mean w r), the thesis's eq. 3.42.
    #[default]
    Unnormalised,
    /// T (mean w mean r - mean w r), the authors' code.
    Covariance,
}

impl Default for MaxEntIrlConfig {
    fn default() -> Self {
        MaxEntIrlConfig {
            iteration_steps: 5000,
            trajectories: 10,
            reward_hidden: vec![64, 64],
            reward_lr: 1e-4,
            reward_weight_decay: 1e-3,
            reward_clamp: 10.0,
            reward_steps: 1,
            density_weights: DensityWeights::Unnormalised,
            sac: inner_sac(),
        }
    }
}

impl Params for MaxEntIrlConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive("maxent-irl.iteration_steps", self.iteration_steps as f64)?;
        positive("maxent-irl.trajectories", self.trajectories as f64)?;
        positive("maxent-irl.reward_lr", self.reward_lr as f64)?;
        positive("maxent-irl.reward_clamp", self.reward_clamp as f64)?;
        positive("maxent-irl.reward_steps", self.reward_steps as f64)?;
        check_hidden("maxent-irl.reward_hidden", &self.reward_hidden)?;
        check_inner_sac(&self.sac, TABLE)
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        require_expert(config, "MaxEnt IRL")
    }
}

/// The registry row: SAC with MaxEnt IRL's reward beside it.
pub struct MaxEntIrl {
    sac: Sac,
    reward: MaxEntIrlReward,
}

impl Algorithm for MaxEntIrl {
    const NAME: &'static str = TABLE;
    const DOC: &'static str =
        "MaxEnt IRL (Ziebart et al. 2008), state-only reward, SAC inner loop (f-IRL's baseline)";
    const SCHEDULE: Schedule = Schedule::RewardLearning;
    type Params = MaxEntIrlConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &MaxEntIrlConfig,
        rng: &mut Rng,
    ) -> Self {
        MaxEntIrl {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, agent, &cfg.sac, rng),
            reward: MaxEntIrlReward::new(obs_dim, cfg, rng),
        }
    }
    fn for_run(
        config: &Config,
        obs_dim: usize,
        act_dim: usize,
        cfg: &MaxEntIrlConfig,
        rng: &mut Rng,
    ) -> Self {
        MaxEntIrl {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, &config.agent, &cfg.sac, rng),
            reward: MaxEntIrlReward::new(reward_dim(config, obs_dim), cfg, rng),
        }
    }
    fn learning(self) -> Learning {
        Learning::RewardLearning {
            agent: Box::new(self.sac),
            reward: Box::new(self.reward),
        }
    }
}

pub struct MaxEntIrlReward {
    cfg: MaxEntIrlConfig,
    reward: RewardNet,
    x: DMatrix<f32>,
    owner: Vec<usize>,
    agent_states: Vec<f32>,
    /// rho_E / rho_agent at each agent state of `x` (from a density).
    weights: Vec<f32>,
}

impl MaxEntIrlReward {
    pub fn new(obs_dim: usize, cfg: &MaxEntIrlConfig, rng: &mut Rng) -> Self {
        MaxEntIrlReward {
            reward: RewardNet::new(
                obs_dim,
                &cfg.reward_hidden,
                AdamConfig::lr(cfg.reward_lr).with_weight_decay(cfg.reward_weight_decay),
                cfg.reward_clamp,
                rng,
            ),
            cfg: cfg.clone(),
            x: DMatrix::zeros(0, 0),
            owner: Vec::new(),
            agent_states: Vec::new(),
            weights: Vec::new(),
        }
    }

    /// The loss over agent trajectories `0..n_agent` of `trajectories` and
    /// expert ones after (or, with importance weights in `self.weights`,
    /// agent trajectories alone), with its gradient in `self.reward.grad`;
    /// returns (loss, mean agent reward, mean expert reward).
    fn loss(&mut self, trajectories: &[&[f32]], n_agent: usize, od: usize) -> (f64, f64, f64) {
        let horizon = trajectories.iter().map(|t| t.len() / od).max().unwrap_or(1) as f64;
        stack_states(trajectories, od, &mut self.x, &mut self.owner);
        let mut r = Vec::new();
        self.reward.forward(&self.x, &mut r);
        let weighted = !self.weights.is_empty();
        let is_agent: Vec<bool> = self.owner.iter().map(|&i| i < n_agent).collect();
        let n_a = is_agent.iter().filter(|&&a| a).count().max(1) as f64;
        let n_e = if weighted {
            n_a
        } else {
            (is_agent.len() as f64 - n_a).max(1.0)
        };
        // The agent's mean scaled by mean w in the covariance form.
        let agent_scale = match self.cfg.density_weights {
            DensityWeights::Covariance if weighted => {
                self.weights.iter().map(|&w| w as f64).sum::<f64>() / n_a
            }
            _ => 1.0,
        };
        // Each state's part in the two means: (agent, expert).
        let part = |k: usize| -> (f64, f64) {
            match (weighted, is_agent[k]) {
                (true, _) => (agent_scale / n_a, self.weights[k] as f64 / n_e),
                (false, true) => (1.0 / n_a, 0.0),
                (false, false) => (0.0, 1.0 / n_e),
            }
        };
        let (mut mean_a, mut mean_e) = (0.0, 0.0);
        let mut d = Vec::with_capacity(r.len());
        for (k, &rk) in r.iter().enumerate() {
            let (a, e) = part(k);
            mean_a += a * rk as f64;
            mean_e += e * rk as f64;
            d.push(horizon * (a - e));
        }
        self.reward.gradient(&d);
        (horizon * (mean_a - mean_e), mean_a, mean_e)
    }
}

impl RewardModel for MaxEntIrlReward {
    fn every(&self) -> u64 {
        self.cfg.iteration_steps
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.reward.visit_state(v)
    }

    fn update(&mut self, data: &RewardData, rng: &mut Rng) -> Vec<(&'static str, f64)> {
        let (expert, agent) = (data.expert, data.agent);
        let m = self.cfg.trajectories;
        let (trajectories, n_agent) = match expert.density() {
            Some(d) => {
                let t = newest(agent, m);
                agent.states_into(&mut self.agent_states);
                let at: Vec<f32> = t.concat();
                d.weights(&self.agent_states, &at, &mut self.weights);
                let n = t.len();
                (t, n)
            }
            None => newest_and_expert(agent, expert, m, rng),
        };
        let (mut loss, mut agent_reward, mut expert_reward) = (0.0, 0.0, 0.0);
        for _ in 0..self.cfg.reward_steps {
            (loss, agent_reward, expert_reward) = self.loss(&trajectories, n_agent, expert.dim);
            self.reward.step();
        }
        vec![
            ("maxent_irl_loss", loss),
            ("reward_agent_mean", agent_reward),
            ("reward_expert_mean", expert_reward),
        ]
    }

    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        self.reward.forward(states, out);
    }

    fn net(&self) -> &Mlp {
        &self.reward.net
    }

    fn flops_per_update(&self, horizon: usize) -> f64 {
        let steps = self.cfg.reward_steps as f64;
        (2 * self.cfg.trajectories * horizon) as f64 * 3.0 * steps * self.reward.forward_flops()
    }

    fn trajectories_kept(&self) -> usize {
        self.cfg.trajectories
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::StandIn;

    /// The gradient is the loss's, by finite differences, and Adam steps
    /// raise the expert states' reward above the agent's.
    #[test]
    fn the_reward_rises_on_expert_states_and_falls_on_the_agents() {
        let mut rng = Rng::new(9);
        let cfg = MaxEntIrlConfig {
            reward_hidden: vec![8],
            reward_lr: 1e-2,
            ..Default::default()
        };
        let mut m = MaxEntIrlReward::new(2, &cfg, &mut rng);
        let mut traj = |centre: f32| -> Vec<f32> {
            (0..40).map(|_| centre + 0.2 * rng.normal_f32()).collect()
        };
        let (a1, a2, e1, e2) = (traj(-1.0), traj(-1.0), traj(1.0), traj(1.0));
        let ts: Vec<&[f32]> = vec![&a1, &a2, &e1, &e2];
        m.loss(&ts, 2, 2);
        let grad = m.reward.grad.clone();
        let h = 1e-3f32;
        for (p, &g) in grad.iter().enumerate() {
            let x0 = m.reward.net.params()[p];
            m.reward.net.params_mut()[p] = x0 + h;
            let (lp, ..) = m.loss(&ts, 2, 2);
            m.reward.net.params_mut()[p] = x0 - h;
            let (lm, ..) = m.loss(&ts, 2, 2);
            m.reward.net.params_mut()[p] = x0;
            let fd = (lp - lm) / (2.0 * h as f64);
            assert!(
                (fd - g as f64).abs() < 2e-2 + 2e-2 * fd.abs(),
                "param {p}: finite difference {fd}, backward {g}"
            );
        }
        let (_, a0, e0) = m.loss(&ts, 2, 2);
        for _ in 0..100 {
            m.loss(&ts, 2, 2);
            m.reward.step();
        }
        let (_, a, e) = m.loss(&ts, 2, 2);
        assert!(
            e - a > (e0 - a0) + 1.0,
            "expert - agent reward {} -> {}",
            e0 - a0,
            e - a
        );
    }

    /// From an expert density (importance-sampled, eq. 3.42) the reward
    /// rises where the expert's states are.
    #[test]
    fn from_a_density_the_reward_rises_where_the_expert_is() {
        use crate::expert::tests::{at_expert_and_far, density_fixture, uniform_disc};
        let (expert, agent, mut rng) = density_fixture();
        for density_weights in [DensityWeights::Unnormalised, DensityWeights::Covariance] {
            let cfg = MaxEntIrlConfig {
                trajectories: 100,
                reward_lr: 1e-2,
                density_weights,
                ..Default::default()
            };
            let mut m = MaxEntIrlReward::new(2, &cfg, &mut rng);
            let before = at_expert_and_far(&mut |x, out| m.reward(x, out));
            for _ in 0..20 {
                m.update(&StandIn::new(2, 1).data(&expert, &agent), &mut rng);
            }
            let (near, far) = at_expert_and_far(&mut |x, out| m.reward(x, out));
            assert!(
                near - far > before.0 - before.1 + 0.5,
                "{density_weights:?}: r(expert) - r(far) {} -> {}",
                before.0 - before.1,
                near - far
            );
        }
        // The covariance form ignores a shift of r: with every weight equal
        // its gradient vanishes.
        let cfg = MaxEntIrlConfig {
            density_weights: DensityWeights::Covariance,
            reward_hidden: vec![4],
            ..Default::default()
        };
        let mut m = MaxEntIrlReward::new(2, &cfg, &mut rng);
        let states = uniform_disc(50, &mut rng);
        m.weights = vec![0.7; 50];
        m.loss(&[&states], 1, 2);
        assert!(
            m.reward.grad.iter().all(|g| g.abs() < 1e-5),
            "{:?}",
            m.reward.grad
        );
    }
}
