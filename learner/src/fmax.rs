//! f-MAX (Ghasemipour et al. 2019) on state marginals, the adversarial
//! imitation baselines of thesis section 3.6: GAIL (Jensen-Shannon) and
//! f-MAX-RKL (reverse KL; [32]'s AIRL variant that learns no reward), with
//! FAIRL (forward KL) for completeness, SAC underneath. Every
//! `iteration_steps` env steps:
//! 1. `disc_steps` binary cross-entropy steps of a state discriminator D(s),
//!    expert states (1) against the agent's (0), its logit
//!    l(s) = log D - log(1 - D) clamped to +-`logit_clamp`;
//! 2. the agent's reward is f-MAX's of the divergence, from the newest
//!    discriminator, times `reward_scale` (SAC's minibatches relabelled with
//!    it at s'): GAIL log D(s) = -softplus(-l), f-MAX-RKL l, FAIRL -l e^l.
//!
//! These learn a policy, not a reward (the discriminator tends to 1/2
//! everywhere at the optimum, Observation 3.3.0.4): the net published as
//! `weights/reward` is the discriminator, whose logit the reward transforms.
//!
//! From the authors' settings (f-IRL's `adv_irl` configs, after rl_swiss):
//! the discriminator (128 x 128 tanh, Adam 3e-4 with beta1 = 0, 256 states
//! per class, 100 steps per 1000 env steps, logit clamp 10) and the reward
//! scale 0.2. Left out, and said so: their WGAN-style gradient penalty on
//! interpolated states (weight 4; it needs a second-order backward pass),
//! their observation normalisation by the expert's mean and deviation, and
//! their one SAC update per discriminator step (here SAC keeps
//! `agent.updates_per_step`, as under every other method). The
//! discriminator's agent states are the learner's 100 newest trajectories
//! where theirs are a 200k-state replay buffer.

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{AdamConfig, Mlp};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use serde::{Deserialize, Serialize};

use crate::agent::{Algorithm, Learning, Params, Schedule};
use crate::reward::{
    check_hidden, check_inner_sac, inner_sac, require_expert, reward_dim, softplus, ExpertStates,
    RewardData, RewardModel, StateDiscriminator,
};
use crate::sac::{Sac, SacConfig};

/// Which f-divergence the policy minimises, by its reward.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FMaxDivergence {
    /// Jensen-Shannon: GAIL.
    Js,
    /// Reverse KL(agent || expert): f-MAX-RKL.
    Rkl,
    /// Forward KL(expert || agent): FAIRL.
    Fkl,
}

impl FMaxDivergence {
    /// The reward at discriminator logit `l`.
    pub fn reward(self, l: f32) -> f32 {
        match self {
            FMaxDivergence::Js => -softplus(-l),
            FMaxDivergence::Rkl => l,
            FMaxDivergence::Fkl => -l * l.exp(),
        }
    }
}

/// The `[gail]` and `[f-max-rkl]` tables (one shape; the row fixes the
/// divergence).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FMaxConfig {
    /// Env steps of SAC between discriminator updates.
    pub iteration_steps: u64,
    pub disc_steps: usize,
    /// States per class in each discriminator step.
    pub disc_batch: usize,
    pub disc_hidden: Vec<usize>,
    pub disc_lr: f32,
    /// Adam's beta1 for the discriminator (the authors': 0).
    pub disc_beta1: f32,
    pub disc_weight_decay: f32,
    pub logit_clamp: f32,
    pub reward_scale: f32,
    pub sac: SacConfig,
}

impl Default for FMaxConfig {
    fn default() -> Self {
        FMaxConfig {
            iteration_steps: 1000,
            disc_steps: 100,
            disc_batch: 256,
            disc_hidden: vec![128, 128],
            disc_lr: 3e-4,
            disc_beta1: 0.0,
            disc_weight_decay: 0.0,
            logit_clamp: 10.0,
            reward_scale: 0.2,
            sac: inner_sac(),
        }
    }
}

impl FMaxConfig {
    fn check_in(&self, table: &str) -> Result<(), ConfigError> {
        positive(
            &format!("{table}.iteration_steps"),
            self.iteration_steps as f64,
        )?;
        positive(&format!("{table}.disc_steps"), self.disc_steps as f64)?;
        positive(&format!("{table}.disc_batch"), self.disc_batch as f64)?;
        positive(&format!("{table}.disc_lr"), self.disc_lr as f64)?;
        positive(&format!("{table}.logit_clamp"), self.logit_clamp as f64)?;
        positive(&format!("{table}.reward_scale"), self.reward_scale as f64)?;
        if !(0.0..1.0).contains(&self.disc_beta1) {
            return Err(ConfigError(format!(
                "config key `{table}.disc_beta1`: must be in [0, 1), got {}",
                self.disc_beta1
            )));
        }
        check_hidden(&format!("{table}.disc_hidden"), &self.disc_hidden)?;
        check_inner_sac(&self.sac, table)
    }
}

/// GAIL's table.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct GailConfig(pub FMaxConfig);

impl Params for GailConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.0.check_in(Gail::NAME)
    }
    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        require_expert(config, "GAIL")
    }
}

/// f-MAX-RKL's table.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct FMaxRklConfig(pub FMaxConfig);

impl Params for FMaxRklConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.0.check_in(FMaxRkl::NAME)
    }
    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        require_expert(config, "f-MAX-RKL")
    }
}

/// The `gail` registry row.
pub struct Gail(FMax);

/// The `f-max-rkl` registry row.
pub struct FMaxRkl(FMax);

/// SAC with an f-MAX discriminator's reward beside it.
struct FMax {
    sac: Sac,
    reward: FMaxReward,
}

impl FMax {
    /// `reward_dim`: the discriminator's input (the expert's coordinates).
    fn new(
        div: FMaxDivergence,
        (obs_dim, act_dim, reward_dim): (usize, usize, usize),
        agent: &AgentConfig,
        cfg: &FMaxConfig,
        rng: &mut Rng,
    ) -> Self {
        FMax {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, agent, &cfg.sac, rng),
            reward: FMaxReward::new(div, reward_dim, cfg, rng),
        }
    }

    fn learning(self) -> Learning {
        Learning::RewardLearning {
            agent: Box::new(self.sac),
            reward: Box::new(self.reward),
        }
    }
}

impl Algorithm for Gail {
    const NAME: &'static str = "gail";
    const DOC: &'static str =
        "GAIL (Ho and Ermon 2016) on states: f-MAX with Jensen-Shannon, reward log D(s), SAC (f-IRL's baseline)";
    const SCHEDULE: Schedule = Schedule::RewardLearning;
    type Params = GailConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &GailConfig,
        rng: &mut Rng,
    ) -> Self {
        let dims = (obs_dim, act_dim, obs_dim);
        Gail(FMax::new(FMaxDivergence::Js, dims, agent, &cfg.0, rng))
    }
    fn for_run(
        config: &Config,
        obs_dim: usize,
        act_dim: usize,
        cfg: &GailConfig,
        rng: &mut Rng,
    ) -> Self {
        let dims = (obs_dim, act_dim, reward_dim(config, obs_dim));
        Gail(FMax::new(
            FMaxDivergence::Js,
            dims,
            &config.agent,
            &cfg.0,
            rng,
        ))
    }
    fn learning(self) -> Learning {
        self.0.learning()
    }
}

impl Algorithm for FMaxRkl {
    const NAME: &'static str = "f-max-rkl";
    const DOC: &'static str =
        "f-MAX-RKL (Ghasemipour et al. 2019) on states: reward the discriminator's logit, SAC (f-IRL's baseline)";
    const SCHEDULE: Schedule = Schedule::RewardLearning;
    type Params = FMaxRklConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &FMaxRklConfig,
        rng: &mut Rng,
    ) -> Self {
        let dims = (obs_dim, act_dim, obs_dim);
        FMaxRkl(FMax::new(FMaxDivergence::Rkl, dims, agent, &cfg.0, rng))
    }
    fn for_run(
        config: &Config,
        obs_dim: usize,
        act_dim: usize,
        cfg: &FMaxRklConfig,
        rng: &mut Rng,
    ) -> Self {
        let dims = (obs_dim, act_dim, reward_dim(config, obs_dim));
        FMaxRkl(FMax::new(
            FMaxDivergence::Rkl,
            dims,
            &config.agent,
            &cfg.0,
            rng,
        ))
    }
    fn learning(self) -> Learning {
        self.0.learning()
    }
}

pub struct FMaxReward {
    divergence: FMaxDivergence,
    cfg: FMaxConfig,
    disc: StateDiscriminator,
    agent_states: Vec<f32>,
}

impl FMaxReward {
    pub fn new(
        divergence: FMaxDivergence,
        obs_dim: usize,
        cfg: &FMaxConfig,
        rng: &mut Rng,
    ) -> Self {
        let adam = AdamConfig {
            beta1: cfg.disc_beta1,
            ..AdamConfig::lr(cfg.disc_lr).with_weight_decay(cfg.disc_weight_decay)
        };
        FMaxReward {
            disc: StateDiscriminator::new(
                obs_dim,
                &cfg.disc_hidden,
                adam,
                cfg.logit_clamp,
                cfg.disc_steps,
                cfg.disc_batch,
                rng,
            ),
            divergence,
            cfg: cfg.clone(),
            agent_states: Vec::new(),
        }
    }
}

impl RewardModel for FMaxReward {
    fn every(&self) -> u64 {
        self.cfg.iteration_steps
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.disc.visit_state(v)
    }

    fn update(&mut self, data: &RewardData, rng: &mut Rng) -> Vec<(&'static str, f64)> {
        let (expert, agent) = (data.expert, data.agent);
        agent.states_into(&mut self.agent_states);
        // From a density, the expert's states importance-sampled from the
        // agent's (thesis eq. 3.43).
        let expert_states = ExpertStates::of(expert, &self.agent_states);
        let disc_loss = self.disc.fit(&expert_states, &self.agent_states, rng);
        let od = expert.dim;
        // Mean reward on the newest agent trajectory and on the expert's
        // first, for the record.
        let newest: Vec<&[f32]> = agent.all().last().into_iter().collect();
        let agent_reward = self.mean_reward(&newest, od);
        let expert_reward = self.mean_reward(&[expert.episode(0)], od);
        vec![
            ("disc_loss", disc_loss as f64),
            ("reward_agent_mean", agent_reward),
            ("reward_expert_mean", expert_reward),
        ]
    }

    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        let (div, scale) = (self.divergence, self.cfg.reward_scale);
        self.disc.logits(states, out);
        for l in out.iter_mut() {
            *l = scale * div.reward(*l);
        }
    }

    fn net(&self) -> &Mlp {
        &self.disc.net
    }

    fn flops_per_update(&self, horizon: usize) -> f64 {
        // The fit, and the recorded mean rewards of two trajectories.
        self.disc.fit_flops() + (2 * horizon) as f64 * self.disc.forward_flops()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::Expert;
    use crate::reward::{StandIn, Trajectories};

    /// Each reward is f-MAX's for its divergence: in terms of D = sigmoid(l),
    /// GAIL's log D, f-MAX-RKL's log D - log(1 - D), FAIRL's
    /// -(D / (1 - D)) log(D / (1 - D)).
    #[test]
    fn the_rewards_are_f_maxs_of_the_discriminator() {
        for l in [-3.0f32, -0.5, 0.0, 0.7, 2.5] {
            let d = 1.0 / (1.0 + (-l).exp());
            let ratio = d / (1.0 - d);
            assert!((FMaxDivergence::Js.reward(l) - d.ln()).abs() < 1e-5);
            assert!((FMaxDivergence::Rkl.reward(l) - ratio.ln()).abs() < 1e-4);
            assert!((FMaxDivergence::Fkl.reward(l) + ratio * ratio.ln()).abs() < 1e-3);
        }
        // GAIL's and f-MAX-RKL's rewards grow with D everywhere.
        for div in [FMaxDivergence::Js, FMaxDivergence::Rkl] {
            assert!(div.reward(1.0) > div.reward(0.0) && div.reward(0.0) > div.reward(-1.0));
        }
    }

    /// After an update the reward is higher on expert states than on the
    /// agent's, for every divergence whose reward rises with D.
    #[test]
    fn an_update_rewards_expert_states_above_the_agents() {
        use saferl_wire::TransitionBatch;
        let mut rng = Rng::new(2);
        let mut expert_batch = TransitionBatch::new(0, 2, 1);
        let mut agent_batch = TransitionBatch::new(0, 2, 1);
        for t in 0..60 {
            let e = [0.8 + 0.1 * rng.normal_f32(), 0.5 + 0.1 * rng.normal_f32()];
            expert_batch.push(&e, &[0.0], 0.0, 0.0, &e, false, false, 0, 1);
            let a = [-0.8 + 0.1 * rng.normal_f32(), 0.0 + 0.1 * rng.normal_f32()];
            agent_batch.push(&a, &[0.0], 0.0, 0.0, &a, false, t == 59, 0, 1);
        }
        let expert = Expert::from_batches(&[expert_batch], None).unwrap();
        let mut agent = Trajectories::new(2, 10);
        agent.observe(&agent_batch);
        for div in [FMaxDivergence::Js, FMaxDivergence::Rkl] {
            let cfg = FMaxConfig {
                disc_hidden: vec![8],
                disc_lr: 1e-2,
                disc_steps: 200,
                disc_batch: 32,
                ..FMaxConfig::default()
            };
            let mut m = FMaxReward::new(div, 2, &cfg, &mut rng);
            let metrics = m.update(&StandIn::new(2, 1).data(&expert, &agent), &mut rng);
            let get = |k: &str| metrics.iter().find(|(n, _)| *n == k).unwrap().1;
            assert!(
                get("reward_expert_mean") > get("reward_agent_mean") + 0.5,
                "{div:?}: {metrics:?}"
            );
        }
    }

    /// From an expert density (the discriminator's expert side
    /// importance-sampled, eq. 3.43) the reward rises where the expert's
    /// states are.
    #[test]
    fn from_a_density_the_reward_rises_where_the_expert_is() {
        use crate::expert::tests::{at_expert_and_far, density_fixture};
        let (expert, agent, mut rng) = density_fixture();
        for div in [FMaxDivergence::Js, FMaxDivergence::Rkl] {
            let cfg = FMaxConfig {
                disc_hidden: vec![32],
                disc_lr: 1e-2,
                disc_steps: 300,
                disc_batch: 128,
                ..FMaxConfig::default()
            };
            let mut m = FMaxReward::new(div, 2, &cfg, &mut rng);
            m.update(&StandIn::new(2, 1).data(&expert, &agent), &mut rng);
            let (near, far) = at_expert_and_far(&mut |x, out| m.reward(x, out));
            assert!(near > far + 0.5, "{div:?}: r(expert) {near}, r(far) {far}");
        }
    }
}
