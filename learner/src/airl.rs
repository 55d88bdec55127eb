//! AIRL (Fu et al. 2018) on SAC, as the thesis re-implements it for its
//! comparison (section 3.6: "the original AIRL uses TRPO, we re-implement a
//! version of AIRL that uses SAC"), with a state-only reward g(s) and a
//! shaping potential h(s):
//!
//!   f(s, s') = g(s) + gamma (1 - terminated) h(s') - h(s),
//!   D(s, a, s') = exp f / (exp f + pi(a | s)),  logit D = f(s, s') - log pi(a | s),
//!
//! pi the agent's current policy. Every `airl.iteration_steps` env steps,
//! `airl.disc_steps` binary cross-entropy steps on the expert's recorded
//! transitions (1) against the agent's, drawn from its replay buffer (0).
//! The policy's reward is log D - log(1 - D) = f - log pi: SAC's
//! minibatches are relabelled with f(s, s') and SAC's own entropy term,
//! at the thesis's temperature alpha = 1, supplies -log pi. The reward it
//! learns, published as `weights/reward`, is g(s).
//!
//! The thesis's settings (Appendix 3.7.2): g and h two layers of 256 ReLU,
//! alpha = 1, batches of 256 for the discriminator; its learning rates
//! per task (Table 3.6: 1e-4 on Ant and HalfCheetah, 1e-5 on Hopper and
//! Walker) are config. Its schedule ("for every 1000 environment steps, we
//! alternatively train the policy and the reward/value model") is taken as
//! 100 discriminator steps per 1000 env steps, f-MAX's; SAC keeps
//! `agent.updates_per_step`.

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{reshape, AdamConfig, Mlp, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Algorithm, Learning, Params, Schedule};
use crate::replay::Batch;
use crate::reward::{
    check_hidden, check_inner_sac, sigmoid, softplus, RewardData, RewardModel, RewardNet,
};
use crate::sac::{squashed_log_prob, Sac, SacConfig};

const TABLE: &str = "airl";

/// Expert actions are clipped to +-this before their log-density (a
/// saturated tanh policy records +-1).
const ACTION_BOUND: f32 = 0.999;

/// f(s, s') of each column from g(s) and h of [s | s'] (2n values).
fn shaped(gamma: f32, g: &[f32], h: &[f32], not_done: &[f32], out: &mut Vec<f32>) {
    let n = g.len();
    out.clear();
    out.extend((0..n).map(|k| g[k] + gamma * not_done[k] * h[n + k] - h[k]));
}

/// The `[airl]` table, with the inner SAC's as `[airl.sac]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AirlConfig {
    /// Env steps of SAC between discriminator updates.
    pub iteration_steps: u64,
    pub disc_steps: usize,
    /// Transitions per class in each discriminator step.
    pub disc_batch: usize,
    /// g's and h's hidden layers.
    pub hidden: Vec<usize>,
    pub lr: f32,
    /// Bound on the discriminator's logit.
    pub logit_clamp: f32,
    /// Bound on g(s).
    pub reward_clamp: f32,
    /// The inner SAC: temperature 1, fixed.
    pub sac: SacConfig,
}

impl Default for AirlConfig {
    fn default() -> Self {
        AirlConfig {
            iteration_steps: 1000,
            disc_steps: 100,
            disc_batch: 256,
            hidden: vec![256, 256],
            lr: 1e-4,
            logit_clamp: 10.0,
            reward_clamp: 10.0,
            sac: SacConfig {
                init_alpha: 1.0,
                autotune: false,
                ..Default::default()
            },
        }
    }
}

impl Params for AirlConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive("airl.iteration_steps", self.iteration_steps as f64)?;
        positive("airl.disc_steps", self.disc_steps as f64)?;
        positive("airl.disc_batch", self.disc_batch as f64)?;
        positive("airl.lr", self.lr as f64)?;
        positive("airl.logit_clamp", self.logit_clamp as f64)?;
        positive("airl.reward_clamp", self.reward_clamp as f64)?;
        check_hidden("airl.hidden", &self.hidden)?;
        check_inner_sac(&self.sac, TABLE)
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        if config.expert.path.is_none() {
            return Err(ConfigError(
                "config key `expert.path`: AIRL learns from an expert recording's transitions \
                 (`saferl expert CHECKPOINT --out FILE`, then --expert FILE)"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// The registry row: SAC with AIRL's discriminator beside it.
pub struct Airl {
    sac: Sac,
    reward: AirlReward,
}

impl Algorithm for Airl {
    const NAME: &'static str = TABLE;
    const DOC: &'static str =
        "AIRL (Fu et al. 2018) on SAC: state-only reward g(s) and shaping h(s) in D = exp f / (exp f + pi) (f-IRL's baseline)";
    const SCHEDULE: Schedule = Schedule::RewardLearning;
    type Params = AirlConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &AirlConfig,
        rng: &mut Rng,
    ) -> Self {
        Airl {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, agent, &cfg.sac, rng),
            reward: AirlReward::new(obs_dim, act_dim, agent.gamma as f32, cfg, rng),
        }
    }
    fn learning(self) -> Learning {
        Learning::RewardLearning {
            agent: Box::new(self.sac),
            reward: Box::new(self.reward),
        }
    }
}

pub struct AirlReward {
    cfg: AirlConfig,
    gamma: f32,
    obs_dim: usize,
    act_dim: usize,
    /// The state-only reward g(s).
    g: RewardNet,
    /// The shaping potential h(s).
    h: RewardNet,
    /// The policy's tape (made at the first update, for its spec).
    policy_tape: Option<Tape>,
    // Scratch: one discriminator minibatch, expert columns first.
    s: DMatrix<f32>,
    a: DMatrix<f32>,
    s_and_next: DMatrix<f32>,
    not_done: Vec<f32>,
    agent: Batch,
    /// Scratch of [`RewardModel::minibatch_rewards`].
    relabel: RelabelScratch,
}

#[derive(Default)]
struct RelabelScratch {
    g: Vec<f32>,
    h: Vec<f32>,
    not_done: Vec<f32>,
}

impl AirlReward {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        gamma: f32,
        cfg: &AirlConfig,
        rng: &mut Rng,
    ) -> Self {
        let adam = AdamConfig::lr(cfg.lr);
        AirlReward {
            g: RewardNet::new(obs_dim, &cfg.hidden, adam, cfg.reward_clamp, rng),
            h: RewardNet::new(obs_dim, &cfg.hidden, adam, f32::MAX, rng),
            cfg: cfg.clone(),
            gamma,
            obs_dim,
            act_dim,
            policy_tape: None,
            s: DMatrix::zeros(0, 0),
            a: DMatrix::zeros(0, 0),
            s_and_next: DMatrix::zeros(0, 0),
            not_done: Vec::new(),
            agent: Batch::new(),
            relabel: RelabelScratch::default(),
        }
    }

    /// log pi(a | s) of each column of `s`, `a` under `policy`.
    fn log_pi(&mut self, policy: (&Mlp, PolicyHead), out: &mut Vec<f32>) {
        let (net, head) = policy;
        let PolicyHead::SquashedGaussian {
            log_std_min,
            log_std_max,
        } = head
        else {
            panic!("AIRL's discriminator needs a squashed-Gaussian policy (SAC's)");
        };
        let tape = self.policy_tape.get_or_insert_with(|| net.new_tape());
        let ad = self.act_dim;
        let y = net.forward(tape, &self.s);
        out.clear();
        for k in 0..self.s.ncols() {
            let col = &y.as_slice()[k * 2 * ad..(k + 1) * 2 * ad];
            let (mean, raw) = col.split_at(ad);
            let a = &self.a.as_slice()[k * ad..(k + 1) * ad];
            let ls = (log_std_min, log_std_max);
            out.push(squashed_log_prob(mean, raw, a, ls, ACTION_BOUND, None));
        }
    }

    /// One minibatch: `b` expert transitions, then `b` of the agent's.
    fn draw(&mut self, data: &RewardData, rng: &mut Rng) {
        let (od, ad, b) = (self.obs_dim, self.act_dim, self.cfg.disc_batch);
        reshape(&mut self.s, od, 2 * b);
        reshape(&mut self.a, ad, 2 * b);
        reshape(&mut self.s_and_next, od, 4 * b);
        self.not_done.resize(2 * b, 1.0);
        let n = data.expert.num_pairs() as u64;
        for k in 0..b {
            let (s, a, s2, done) = data.expert.transition(rng.below(n) as usize);
            self.s.column_mut(k).copy_from_slice(s);
            self.a.column_mut(k).copy_from_slice(a);
            self.s_and_next.column_mut(2 * b + k).copy_from_slice(s2);
            self.not_done[k] = if done { 0.0 } else { 1.0 };
        }
        data.replay.sample(b, rng, &mut self.agent);
        for k in 0..b {
            self.s
                .column_mut(b + k)
                .copy_from(&self.agent.obs.column(k));
            self.a
                .column_mut(b + k)
                .copy_from(&self.agent.action.column(k));
            self.s_and_next
                .column_mut(3 * b + k)
                .copy_from(&self.agent.next_obs.column(k));
            self.not_done[b + k] = 1.0 - self.agent.terminated[k];
        }
        self.s_and_next.columns_mut(0, 2 * b).copy_from(&self.s);
    }

    /// The BCE loss of the drawn minibatch on logits f - log pi, and the
    /// gradients of g and h in `self.g.grad`, `self.h.grad`; returns (loss,
    /// mean log pi of the expert's actions).
    fn loss(&mut self, policy: (&Mlp, PolicyHead), grad: bool) -> (f64, f64) {
        let b = self.s.ncols() / 2;
        let c = self.cfg.logit_clamp;
        let (mut logp, mut g, mut h, mut f) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        self.log_pi(policy, &mut logp);
        self.g.forward(&self.s, &mut g);
        self.h.forward(&self.s_and_next, &mut h);
        let not_done = std::mem::take(&mut self.not_done);
        shaped(self.gamma, &g, &h, &not_done, &mut f);
        let (mut loss, mut d_g) = (0.0f64, vec![0.0f64; 2 * b]);
        let mut d_h = vec![0.0f64; 4 * b];
        for k in 0..2 * b {
            let y = if k < b { 1.0 } else { 0.0 };
            let raw = f[k] - logp[k];
            let z = raw.clamp(-c, c);
            loss += (softplus(z) - y * z) as f64;
            // The clamp passes no gradient outside its bounds.
            let dz = if raw.abs() < c {
                (sigmoid(z) - y) as f64 / (2 * b) as f64
            } else {
                0.0
            };
            d_g[k] = dz;
            d_h[k] = -dz;
            d_h[2 * b + k] = self.gamma as f64 * not_done[k] as f64 * dz;
        }
        self.not_done = not_done;
        if grad {
            self.g.gradient(&d_g);
            self.h.gradient(&d_h);
        }
        let expert_logp = logp[..b].iter().map(|&l| l as f64).sum::<f64>() / b as f64;
        (loss / (2 * b) as f64, expert_logp)
    }
}

impl RewardModel for AirlReward {
    fn every(&self) -> u64 {
        self.cfg.iteration_steps
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.g.visit_state(v)?;
        self.h.visit_as("shaping", v)
    }

    fn update(&mut self, data: &RewardData, rng: &mut Rng) -> Vec<(&'static str, f64)> {
        if data.replay.is_empty() {
            return Vec::new();
        }
        let (mut loss, mut expert_logp) = (0.0, 0.0);
        for _ in 0..self.cfg.disc_steps {
            self.draw(data, rng);
            (loss, expert_logp) = self.loss(data.policy, true);
            self.g.step();
            self.h.step();
        }
        let od = self.obs_dim;
        let newest: Vec<&[f32]> = data.agent.all().last().into_iter().collect();
        let agent_reward = self.mean_reward(&newest, od);
        let expert_reward = self.mean_reward(&[data.expert.states()], od);
        vec![
            ("disc_loss", loss),
            ("airl_expert_logp", expert_logp),
            ("reward_agent_mean", agent_reward),
            ("reward_expert_mean", expert_reward),
        ]
    }

    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        self.g.forward(states, out);
    }

    /// f(s, s') = g(s) + gamma (1 - terminated) h(s') - h(s).
    fn minibatch_rewards(&mut self, batch: &Batch, _next: &DMatrix<f32>, out: &mut Vec<f32>) {
        let (od, n) = (self.obs_dim, batch.obs.ncols());
        reshape(&mut self.s_and_next, od, 2 * n);
        self.s_and_next.columns_mut(0, n).copy_from(&batch.obs);
        self.s_and_next.columns_mut(n, n).copy_from(&batch.next_obs);
        // Every SAC minibatch passes here: scratch buffers, no allocation.
        let s = &mut self.relabel;
        self.g.forward(&batch.obs, &mut s.g);
        self.h.forward(&self.s_and_next, &mut s.h);
        s.not_done.clear();
        s.not_done.extend(batch.terminated.iter().map(|t| 1.0 - t));
        shaped(self.gamma, &s.g, &s.h, &s.not_done, out);
    }

    fn net(&self) -> &Mlp {
        &self.g.net
    }

    fn flops_per_update(&self, _horizon: usize) -> f64 {
        // Per step on 2b transitions: g forward and backward, h on s and s'
        // forward and backward, the policy's forward.
        let n = (self.cfg.disc_steps * 2 * self.cfg.disc_batch) as f64;
        n * (3.0 * self.g.forward_flops() + 6.0 * self.h.forward_flops())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::Expert;
    use crate::reward::{StandIn, Trajectories};
    use saferl_core::nn::{Activation, MlpSpec};
    use saferl_wire::TransitionBatch;

    /// Expert transitions from states near (1, 1), the agent's near
    /// (-1, -1), one action dimension; a fixed small policy.
    fn setup(rng: &mut Rng) -> (Expert, StandIn, Mlp) {
        let mut expert = TransitionBatch::new(0, 2, 1);
        let mut agent = TransitionBatch::new(0, 2, 1);
        for t in 0..200 {
            let e = [1.0 + 0.1 * rng.normal_f32(), 1.0 + 0.1 * rng.normal_f32()];
            let e2 = [1.0 + 0.1 * rng.normal_f32(), 1.0 + 0.1 * rng.normal_f32()];
            expert.push(
                &e,
                &[0.3],
                0.0,
                0.0,
                &e2,
                false,
                t % 50 == 49,
                (t / 50) as u64,
                0,
            );
            let a = [-1.0 + 0.1 * rng.normal_f32(), -1.0 + 0.1 * rng.normal_f32()];
            let a2 = [-1.0 + 0.1 * rng.normal_f32(), -1.0 + 0.1 * rng.normal_f32()];
            agent.push(&a, &[-0.2], 0.0, 0.0, &a2, t % 7 == 0, false, 0, 0);
        }
        let expert = Expert::from_batches(&[expert], None).unwrap();
        let learner = StandIn::new(2, 1).with_transitions(&[agent], 1000);
        let policy = Mlp::new(
            MlpSpec::layered(2, &[4], 2, Activation::Tanh, Activation::Identity),
            rng,
        );
        (expert, learner, policy)
    }

    fn head() -> PolicyHead {
        PolicyHead::SquashedGaussian {
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }

    fn net(m: &mut AirlReward, which: usize) -> &mut Mlp {
        if which == 0 {
            &mut m.g.net
        } else {
            &mut m.h.net
        }
    }

    /// The gradients of g and h are the BCE loss's, by finite differences.
    #[test]
    fn the_gradients_are_the_discriminator_losss() {
        let mut rng = Rng::new(3);
        let (expert, learner, policy) = setup(&mut rng);
        let cfg = AirlConfig {
            hidden: vec![6],
            disc_batch: 16,
            ..Default::default()
        };
        let mut m = AirlReward::new(2, 1, 0.9, &cfg, &mut rng);
        let agent = Trajectories::new(2, 1);
        let data = learner.data(&expert, &agent);
        m.draw(&data, &mut rng);
        m.loss((&policy, head()), true);
        for which in 0..2 {
            let grad = if which == 0 {
                m.g.grad.clone()
            } else {
                m.h.grad.clone()
            };
            let eps = 1e-2f32;
            for (p, &gp) in grad.iter().enumerate() {
                let x0 = net(&mut m, which).params()[p];
                net(&mut m, which).params_mut()[p] = x0 + eps;
                let (lp, _) = m.loss((&policy, head()), false);
                net(&mut m, which).params_mut()[p] = x0 - eps;
                let (lm, _) = m.loss((&policy, head()), false);
                net(&mut m, which).params_mut()[p] = x0;
                let fd = (lp - lm) / (2.0 * eps as f64);
                assert!(
                    (fd - gp as f64).abs() < 1e-3 + 2e-2 * fd.abs(),
                    "net {which} param {p}: finite difference {fd}, backward {gp}"
                );
            }
        }
    }

    /// After updates, the learnt reward g and the policy's reward f are
    /// higher on the expert's states than on the agent's.
    #[test]
    fn updates_reward_expert_transitions_above_the_agents() {
        let mut rng = Rng::new(4);
        let (expert, learner, policy) = setup(&mut rng);
        let cfg = AirlConfig {
            hidden: vec![16],
            disc_batch: 64,
            disc_steps: 200,
            lr: 1e-2,
            ..Default::default()
        };
        let mut m = AirlReward::new(2, 1, 0.9, &cfg, &mut rng);
        let agent = Trajectories::new(2, 1);
        let mut data = learner.data(&expert, &agent);
        data.policy = (&policy, head());
        let metrics = m.update(&data, &mut rng);
        let get = |k: &str| metrics.iter().find(|(n, _)| *n == k).unwrap().1;
        let mut g = Vec::new();
        m.reward(
            &DMatrix::from_column_slice(2, 2, &[1.0, 1.0, -1.0, -1.0]),
            &mut g,
        );
        assert!(g[0] > g[1] + 0.5, "g(expert) {}, g(agent) {}", g[0], g[1]);
        assert!(get("disc_loss") < 0.3, "{metrics:?}");
        let mut batch = Batch::new();
        batch.obs = DMatrix::from_column_slice(2, 2, &[1.0, 1.0, -1.0, -1.0]);
        batch.next_obs = batch.obs.clone();
        batch.terminated = vec![0.0, 0.0];
        let mut f = Vec::new();
        m.minibatch_rewards(&batch, &batch.next_obs, &mut f);
        assert!(f[0] > f[1] + 0.5, "f(expert) {}, f(agent) {}", f[0], f[1]);
    }
}
