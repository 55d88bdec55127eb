//! f-IRL (thesis chapter 3, Algorithm 2): a stationary, state-only reward
//! r_theta(s) learnt by the analytic gradient of an f-divergence between
//! the expert's and the agent's state marginals, with SAC as the inner
//! MaxEnt RL loop. Every `firl.iteration_steps` env steps:
//! 1. the density ratio rho_E / rho_theta from a discriminator D trained by
//!    binary cross-entropy on expert (1) against agent (0) states (eq. 3.21):
//!    log(rho_E / rho_theta)(s) = the logit of D(s), clamped to +-10;
//! 2. over the agent's recent trajectories and as many expert trajectories
//!    resampled with replacement (eq. 3.23), per trajectory tau_i:
//!    t1_i = sum_t h_f(s_t) (FKL: -ratio, RKL: -log ratio, JS: -log(1 + ratio)),
//!    t2_i = sum_t r_theta(s_t); the loss is cov_i(t1, t2) / T (eq. 3.20) and
//!    its gradient d loss / d r_theta(s_t in tau_i) = (t1_i - mean t1) / (M T);
//! 3. `reward_steps` Adam steps on r_theta (the authors': one), published
//!    as `weights/reward`; SAC's minibatches are relabelled with r_theta(s')
//!    from then on.
//!
//! From an expert density (`[expert.density]`, section 3.6.1) step 1 is
//! exact on the expert's side: log rho_E(s) is known, log rho_theta(s) a
//! kernel density estimate of the agent's kept states; step 2 runs over the
//! agent's newest trajectories alone (eq. 3.20), on the density's
//! coordinates.
//!
//! The authors' settings are the defaults (their discriminator's residual
//! tanh blocks are a plain tanh MLP here; their reward net ReLU).
//! Trajectory sums run over the states an episode visited: the absorbing
//! state after a termination adds nothing to either sum.

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{AdamConfig, Mlp};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use serde::{Deserialize, Serialize};

use crate::agent::{Algorithm, Learning, Params, Schedule};
use crate::expert::Expert;
use crate::reward::{
    check_hidden, check_inner_sac, inner_sac, newest, newest_and_expert, require_expert,
    reward_dim, softplus, stack_states, ExpertStates, RewardData, RewardModel, RewardNet,
    StateDiscriminator,
};
use crate::sac::{Sac, SacConfig};

/// Which f-divergence between the expert's and the agent's state marginals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Divergence {
    /// KL(expert || agent).
    Fkl,
    /// KL(agent || expert).
    Rkl,
    /// Jensen-Shannon.
    Js,
}

impl Divergence {
    /// h_f at log-ratio `l` = log(rho_E / rho_theta), constants dropped
    /// (they do not change a covariance).
    pub fn h(self, l: f32) -> f32 {
        match self {
            Divergence::Fkl => -l.exp(),
            Divergence::Rkl => -l,
            Divergence::Js => -softplus(l),
        }
    }
}

/// The `[firl]` table (the authors' settings), with the inner SAC's as `[firl.sac]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FirlConfig {
    pub divergence: Divergence,
    /// Env steps of SAC between reward updates.
    pub iteration_steps: u64,
    /// Agent trajectories in each reward gradient (the most recent ones);
    /// as many expert trajectories are resampled with replacement.
    pub trajectories: usize,
    pub disc_hidden: Vec<usize>,
    pub disc_steps: usize,
    /// States per class in each discriminator step.
    pub disc_batch: usize,
    pub disc_lr: f32,
    pub disc_weight_decay: f32,
    /// Bound on the discriminator's logit (the log density ratio).
    pub logit_clamp: f32,
    pub reward_hidden: Vec<usize>,
    pub reward_lr: f32,
    pub reward_weight_decay: f32,
    /// Bound on r_theta(s).
    pub reward_clamp: f32,
    /// Adam steps on the reward per iteration (h_f held fixed).
    pub reward_steps: usize,
    /// The inner SAC: fixed temperature 0.2 as the authors ran it.
    pub sac: SacConfig,
}

impl Default for FirlConfig {
    fn default() -> Self {
        FirlConfig {
            divergence: Divergence::Fkl,
            iteration_steps: 5000,
            trajectories: 10,
            disc_hidden: vec![128, 128],
            disc_steps: 1200,
            disc_batch: 800,
            disc_lr: 3e-4,
            disc_weight_decay: 1e-4,
            logit_clamp: 10.0,
            reward_hidden: vec![64, 64],
            reward_lr: 1e-4,
            reward_weight_decay: 1e-3,
            reward_clamp: 10.0,
            reward_steps: 1,
            sac: inner_sac(),
        }
    }
}

impl Params for FirlConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive("firl.iteration_steps", self.iteration_steps as f64)?;
        positive("firl.trajectories", self.trajectories as f64)?;
        positive("firl.disc_batch", self.disc_batch as f64)?;
        positive("firl.disc_lr", self.disc_lr as f64)?;
        positive("firl.reward_lr", self.reward_lr as f64)?;
        positive("firl.logit_clamp", self.logit_clamp as f64)?;
        positive("firl.reward_clamp", self.reward_clamp as f64)?;
        positive("firl.reward_steps", self.reward_steps as f64)?;
        check_hidden("firl.disc_hidden", &self.disc_hidden)?;
        check_hidden("firl.reward_hidden", &self.reward_hidden)?;
        check_inner_sac(&self.sac, "firl")
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        require_expert(config, "f-IRL")
    }
}

/// The registry row: SAC with f-IRL's reward beside it.
pub struct Firl {
    sac: Sac,
    reward: FirlReward,
}

impl Algorithm for Firl {
    const NAME: &'static str = "firl";
    const DOC: &'static str =
        "f-IRL (Ni et al. 2020): state-only reward by the analytic f-divergence gradient (FKL, RKL, JS), SAC inner loop";
    const SCHEDULE: Schedule = Schedule::RewardLearning;
    type Params = FirlConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &FirlConfig,
        rng: &mut Rng,
    ) -> Self {
        Firl {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, agent, &cfg.sac, rng),
            reward: FirlReward::new(obs_dim, cfg, rng),
        }
    }
    fn for_run(
        config: &Config,
        obs_dim: usize,
        act_dim: usize,
        cfg: &FirlConfig,
        rng: &mut Rng,
    ) -> Self {
        Firl {
            sac: <Sac as Algorithm>::new(obs_dim, act_dim, &config.agent, &cfg.sac, rng),
            reward: FirlReward::new(reward_dim(config, obs_dim), cfg, rng),
        }
    }
    fn learning(self) -> Learning {
        Learning::RewardLearning {
            agent: Box::new(self.sac),
            reward: Box::new(self.reward),
        }
    }
}

pub struct FirlReward {
    cfg: FirlConfig,
    disc: StateDiscriminator,
    reward: RewardNet,
    // Scratch.
    x: DMatrix<f32>,
    agent_states: Vec<f32>,
    /// h_f at each column of `x`.
    h: Vec<f32>,
    /// Per column of the reward gradient's states: its trajectory.
    owner: Vec<usize>,
}

impl FirlReward {
    pub fn new(obs_dim: usize, cfg: &FirlConfig, rng: &mut Rng) -> Self {
        let disc = StateDiscriminator::new(
            obs_dim,
            &cfg.disc_hidden,
            AdamConfig::lr(cfg.disc_lr).with_weight_decay(cfg.disc_weight_decay),
            cfg.logit_clamp,
            cfg.disc_steps,
            cfg.disc_batch,
            rng,
        );
        let reward = RewardNet::new(
            obs_dim,
            &cfg.reward_hidden,
            AdamConfig::lr(cfg.reward_lr).with_weight_decay(cfg.reward_weight_decay),
            cfg.reward_clamp,
            rng,
        );
        FirlReward {
            disc,
            reward,
            cfg: cfg.clone(),
            x: DMatrix::zeros(0, 0),
            agent_states: Vec::new(),
            h: Vec::new(),
            owner: Vec::new(),
        }
    }

    /// Steps 1 and 2's first half: `trajectories` (row-major states) stacked
    /// into `x`, h_f of each state's log ratio into `h`: from the known
    /// density and the KDE of the agent's states `agent`, or from the
    /// discriminator.
    fn h_values(&mut self, expert: &Expert, trajectories: &[&[f32]], agent: &[f32]) {
        stack_states(trajectories, expert.dim, &mut self.x, &mut self.owner);
        match expert.density() {
            Some(d) => d.log_ratio(agent, self.x.as_slice(), &mut self.h),
            None => self.disc.logits(&self.x, &mut self.h),
        }
        let div = self.cfg.divergence;
        self.h.iter_mut().for_each(|l| *l = div.h(*l));
    }

    /// Step 2: the covariance loss over the trajectories in `x` with their
    /// h values, and, with `grad`, its gradient in `self.reward.grad`.
    /// Returns (loss, mean t1).
    fn reward_loss(&mut self, m: usize, grad: bool) -> (f32, f32) {
        let mut length = vec![0usize; m];
        self.owner.iter().for_each(|&i| length[i] += 1);
        let horizon = length.iter().copied().max().unwrap_or(1) as f32;
        let mut r = Vec::new();
        self.reward.forward(&self.x, &mut r);
        let cov = covariance_loss(&self.h, &r, &self.owner, m, horizon);
        if grad {
            self.reward.gradient(&cov.d_reward);
        }
        (cov.loss as f32, cov.mean_t1 as f32)
    }
}

/// Eq. 3.20's loss and its gradient in each state's reward.
pub struct CovarianceLoss {
    /// cov_i(t1_i, t2_i) / T.
    pub loss: f64,
    /// d loss / d r(s_k) = (t1_i - mean t1) / (M T) for s_k in trajectory i.
    pub d_reward: Vec<f64>,
    /// mean_i t1_i.
    pub mean_t1: f64,
}

/// Eq. 3.20 over `m` trajectories, from each visited state's h_f value
/// `h[k]`, reward `r[k]` and trajectory `owner[k]`: t1_i = sum h, t2_i =
/// sum r over trajectory i, the loss cov(t1, t2) / `horizon`. Its gradient
/// is alpha times the f-divergence's (Theorem 3.5.1), which the inner SAC's
/// temperature absorbs.
pub fn covariance_loss(
    h: &[f32],
    r: &[f32],
    owner: &[usize],
    m: usize,
    horizon: f32,
) -> CovarianceLoss {
    let (mut t1, mut t2) = (vec![0.0f64; m], vec![0.0f64; m]);
    for k in 0..h.len() {
        t1[owner[k]] += h[k] as f64;
        t2[owner[k]] += r[k] as f64;
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / m as f64;
    let (m1, m2) = (mean(&t1), mean(&t2));
    let cross = t1.iter().zip(&t2).map(|(a, b)| a * b).sum::<f64>() / m as f64;
    let scale = 1.0 / (m as f64 * horizon as f64);
    CovarianceLoss {
        loss: (cross - m1 * m2) / horizon as f64,
        d_reward: owner.iter().map(|&i| (t1[i] - m1) * scale).collect(),
        mean_t1: m1,
    }
}

impl RewardModel for FirlReward {
    fn every(&self) -> u64 {
        self.cfg.iteration_steps
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.reward.visit_state(v)?;
        self.disc.visit_state(v)
    }

    fn update(&mut self, data: &RewardData, rng: &mut Rng) -> Vec<(&'static str, f64)> {
        let (expert, agent) = (data.expert, data.agent);
        let od = expert.dim;
        agent.states_into(&mut self.agent_states);
        let m = self.cfg.trajectories;
        let (trajectories, n_agent, disc_loss) = match expert.density() {
            // Eq. 3.20 over the agent's trajectories; the ratio needs no fit.
            Some(_) => {
                let t = newest(agent, m);
                let n = t.len();
                (t, n, None)
            }
            // Step 1 on every kept agent state; eq. 3.23's mixture.
            None => {
                let disc_loss =
                    self.disc
                        .fit(&ExpertStates::Recorded(expert), &self.agent_states, rng);
                let (t, n) = newest_and_expert(agent, expert, m, rng);
                (t, n, Some(disc_loss))
            }
        };
        let agent_states = std::mem::take(&mut self.agent_states);
        self.h_values(expert, &trajectories, &agent_states);
        self.agent_states = agent_states;
        let (mut loss, mut t1) = (0.0, 0.0);
        for _ in 0..self.cfg.reward_steps {
            (loss, t1) = self.reward_loss(trajectories.len(), true);
            self.reward.step();
        }
        // Mean reward of the agent's states and the expert's, for the record.
        let agent_reward = self.mean_reward(&trajectories[..n_agent], od);
        let expert_reward = self.mean_reward(&[expert.states()], od);
        let mut out = vec![
            ("firl_loss", loss as f64),
            ("firl_h_mean", t1 as f64),
            ("reward_agent_mean", agent_reward),
            ("reward_expert_mean", expert_reward),
        ];
        out.extend(disc_loss.map(|l| ("disc_loss", l as f64)));
        out
    }

    fn trajectories_kept(&self) -> usize {
        self.cfg.trajectories
    }

    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        self.reward.forward(states, out);
    }

    fn net(&self) -> &Mlp {
        &self.reward.net
    }

    fn flops_per_update(&self, horizon: usize) -> f64 {
        // The discriminator's fit; then on the 2 M trajectories' states its
        // log ratios, the reward's forward and backward, and the recorded
        // mean rewards' forward.
        let n = (2 * self.cfg.trajectories * horizon) as f64;
        let steps = self.cfg.reward_steps as f64;
        self.disc.fit_flops()
            + n * (self.disc.forward_flops() + (3.0 * steps + 1.0) * self.reward.forward_flops())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::Expert;
    use crate::reward::StandIn;

    fn tiny(div: Divergence) -> (FirlReward, Rng) {
        let mut rng = Rng::new(5);
        let cfg = FirlConfig {
            divergence: div,
            disc_hidden: vec![6],
            reward_hidden: vec![5, 4],
            ..Default::default()
        };
        (FirlReward::new(2, &cfg, &mut rng), rng)
    }

    #[test]
    fn reward_gradient_is_the_covariance_gradient() {
        for div in [Divergence::Fkl, Divergence::Rkl, Divergence::Js] {
            let (mut f, mut rng) = tiny(div);
            let trajectories: Vec<Vec<f32>> = (0..6)
                .map(|i| {
                    let mut t = vec![0.0; 2 * (3 + i % 3)];
                    rng.fill_normal(&mut t, 1.0);
                    t
                })
                .collect();
            let ts: Vec<&[f32]> = trajectories.iter().map(Vec::as_slice).collect();
            stack_states(&ts, 2, &mut f.x, &mut f.owner);
            f.disc.logits(&f.x, &mut f.h);
            f.h.iter_mut().for_each(|l| *l = div.h(*l));
            f.reward_loss(ts.len(), true);
            let grad = f.reward.grad.clone();
            let h = 1e-2f32;
            for (p, &g) in grad.iter().enumerate() {
                let x0 = f.reward.net.params()[p];
                f.reward.net.params_mut()[p] = x0 + h;
                let (lp, _) = f.reward_loss(ts.len(), false);
                f.reward.net.params_mut()[p] = x0 - h;
                let (lm, _) = f.reward_loss(ts.len(), false);
                f.reward.net.params_mut()[p] = x0;
                let fd = (lp - lm) / (2.0 * h);
                assert!(
                    (fd - g).abs() < 1e-3 + 2e-2 * g.abs(),
                    "{div:?} param {p}: finite difference {fd}, backward {g}"
                );
            }
        }
    }

    /// A deterministic chain MDP small enough to solve exactly: states
    /// 0..5, actions left / stay / right (clamped at the ends), start at 2,
    /// horizon T, tabular reward r(s) = theta_s. The MaxEnt policy of
    /// temperature alpha, by soft value iteration, puts on an action
    /// sequence the probability exp(sum_t r(s_t) / alpha) / Z.
    struct Chain {
        horizon: usize,
        alpha: f64,
    }

    const CHAIN_STATES: usize = 5;

    impl Chain {
        fn next(s: usize, a: usize) -> usize {
            (s + a).saturating_sub(1).min(CHAIN_STATES - 1)
        }

        /// pi_t(a | s) for t = 0..T, by soft value iteration backwards.
        fn policy(&self, theta: &[f64]) -> Vec<[[f64; 3]; CHAIN_STATES]> {
            let mut v = [0.0f64; CHAIN_STATES];
            let mut pi = vec![[[0.0; 3]; CHAIN_STATES]; self.horizon];
            for t in (0..self.horizon).rev() {
                let mut v_new = [0.0; CHAIN_STATES];
                for s in 0..CHAIN_STATES {
                    let q: Vec<f64> = (0..3)
                        .map(|a| {
                            let s2 = Self::next(s, a);
                            theta[s2] + v[s2]
                        })
                        .collect();
                    let top = q.iter().cloned().fold(f64::MIN, f64::max);
                    let z: f64 = q.iter().map(|x| ((x - top) / self.alpha).exp()).sum();
                    v_new[s] = top + self.alpha * z.ln();
                    for a in 0..3 {
                        pi[t][s][a] = ((q[a] - v_new[s]) / self.alpha).exp();
                    }
                }
                v = v_new;
            }
            pi
        }

        /// Every action sequence's states s_1..s_T and probability.
        fn trajectories(&self, theta: &[f64]) -> Vec<(Vec<usize>, f64)> {
            let pi = self.policy(theta);
            let mut out = vec![(vec![], 1.0)];
            for step in pi.iter() {
                out = out
                    .into_iter()
                    .flat_map(|(states, p): (Vec<usize>, f64)| {
                        let s = *states.last().unwrap_or(&2);
                        (0..3).map(move |a| {
                            let mut next = states.clone();
                            next.push(Self::next(s, a));
                            (next, p * step[s][a])
                        })
                    })
                    .collect();
            }
            out
        }

        /// rho_theta(s) = (1 / T) sum_t P(s_t = s).
        fn marginal(&self, theta: &[f64]) -> Vec<f64> {
            let mut rho = vec![0.0; CHAIN_STATES];
            for (states, p) in self.trajectories(theta) {
                for &s in &states {
                    rho[s] += p / self.horizon as f64;
                }
            }
            rho
        }
    }

    /// D_f(rho_E || rho) = sum_s rho f(rho_E / rho), f as in Table 3.2.
    fn f_divergence(div: Divergence, expert: &[f64], rho: &[f64]) -> f64 {
        let f = |u: f64| match div {
            Divergence::Fkl => u * u.ln(),
            Divergence::Rkl => -u.ln(),
            Divergence::Js => u * u.ln() - (1.0 + u) * ((1.0 + u) / 2.0).ln(),
        };
        rho.iter().zip(expert).map(|(&q, &p)| q * f(p / q)).sum()
    }

    /// Theorem 3.5.1 on the chain: the covariance of sum_t h_f and sum_t
    /// grad r over the MaxEnt policy's trajectories, divided by alpha T, is
    /// the gradient of D_f(rho_E || rho_theta) by finite differences, for
    /// FKL, RKL and JS: computed exactly over the 243 action sequences, and
    /// estimated by `covariance_loss` (f-IRL's own estimator, h_f from the
    /// exact log ratio) from 20,000 sampled trajectories.
    #[test]
    fn the_sample_gradient_of_eq_3_20_is_the_f_divergence_gradient() {
        let chain = Chain {
            horizon: 5,
            alpha: 0.5,
        };
        let theta = [0.3, -0.2, 0.1, 0.5, -0.4];
        let expert = [0.1, 0.15, 0.2, 0.3, 0.25];
        let t = chain.horizon as f64;
        let rho = chain.marginal(&theta);
        for div in [Divergence::Fkl, Divergence::Rkl, Divergence::Js] {
            // Central differences of the exact divergence.
            let fd: Vec<f64> = (0..CHAIN_STATES)
                .map(|s| {
                    let eps = 1e-5;
                    let mut up = theta;
                    up[s] += eps;
                    let mut down = theta;
                    down[s] -= eps;
                    (f_divergence(div, &expert, &chain.marginal(&up))
                        - f_divergence(div, &expert, &chain.marginal(&down)))
                        / (2.0 * eps)
                })
                .collect();
            let h = |s: usize| div.h((expert[s] / rho[s]).ln() as f32) as f64;
            // The exact covariance over every trajectory.
            let paths = chain.trajectories(&theta);
            let mean_t1: f64 = paths
                .iter()
                .map(|(states, p)| p * states.iter().map(|&s| h(s)).sum::<f64>())
                .sum();
            let mut exact = [0.0; CHAIN_STATES];
            for (states, p) in &paths {
                let t1: f64 = states.iter().map(|&s| h(s)).sum();
                for &s in states {
                    exact[s] += p * (t1 - mean_t1) / (chain.alpha * t);
                }
            }
            for s in 0..CHAIN_STATES {
                assert!(
                    (exact[s] - fd[s]).abs() < 1e-6 + 1e-4 * fd[s].abs(),
                    "{div:?} state {s}: covariance {} against finite differences {}",
                    exact[s],
                    fd[s]
                );
            }
            // The estimator on sampled trajectories.
            let mut rng = Rng::new(21);
            let pi = chain.policy(&theta);
            let m = 20_000;
            let (mut hs, mut rs, mut owner, mut visited) = (vec![], vec![], vec![], vec![]);
            for i in 0..m {
                let mut s = 2;
                for step in &pi {
                    let u = rng.uniform();
                    let a = if u < step[s][0] {
                        0
                    } else if u < step[s][0] + step[s][1] {
                        1
                    } else {
                        2
                    };
                    s = Chain::next(s, a);
                    hs.push(h(s) as f32);
                    rs.push(theta[s] as f32);
                    owner.push(i);
                    visited.push(s);
                }
            }
            let cov = covariance_loss(&hs, &rs, &owner, m, t as f32);
            let mut sampled = vec![0.0; CHAIN_STATES];
            for (k, &s) in visited.iter().enumerate() {
                sampled[s] += cov.d_reward[k] / chain.alpha;
            }
            let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            let err: Vec<f64> = sampled.iter().zip(&fd).map(|(a, b)| a - b).collect();
            assert!(
                norm(&err) < 0.05 * norm(&fd),
                "{div:?}: sampled gradient {sampled:?} against {fd:?}"
            );
        }
    }

    /// From an expert density the reward rises where the expert's states
    /// are, for FKL, RKL and JS: agent trajectories uniform on the
    /// reacher's disc, the expert N((-0.1, 0.05), 0.05^2) inside it.
    #[test]
    fn from_a_density_the_reward_rises_where_the_expert_is() {
        use crate::expert::tests::{at_expert_and_far, density_fixture};
        let (expert, agent, mut rng) = density_fixture();
        for div in [Divergence::Fkl, Divergence::Rkl, Divergence::Js] {
            let cfg = FirlConfig {
                divergence: div,
                trajectories: 100,
                reward_lr: 1e-2,
                reward_steps: 2,
                ..Default::default()
            };
            let mut f = FirlReward::new(2, &cfg, &mut rng);
            let before = at_expert_and_far(&mut |x, out| f.reward(x, out));
            for _ in 0..20 {
                let m = f.update(&StandIn::new(2, 1).data(&expert, &agent), &mut rng);
                assert!(m.iter().all(|(k, _)| *k != "disc_loss"), "no discriminator");
            }
            let (near, far) = at_expert_and_far(&mut |x, out| f.reward(x, out));
            assert!(
                near - far > before.0 - before.1 + 0.5,
                "{div:?}: r(expert) - r(far) {} -> {}",
                before.0 - before.1,
                near - far
            );
        }
    }

    #[test]
    fn the_discriminator_separates_expert_from_agent_states() {
        // Expert states near (1, 1), the agent's near (-1, -1): after fitting,
        // the log ratio is high on the expert's and low on the agent's.
        let mut rng = Rng::new(5);
        let mut disc =
            StateDiscriminator::new(2, &[6], AdamConfig::lr(1e-2), 10.0, 300, 32, &mut rng);
        let mut agent = Vec::new();
        let mut expert_batch = TransitionBatch::new(0, 2, 1);
        for _ in 0..50 {
            let s = [1.0 + 0.1 * rng.normal_f32(), 1.0 + 0.1 * rng.normal_f32()];
            expert_batch.push(&s, &[0.0], 0.0, 0.0, &s, false, false, 0, 1);
            agent.extend([-1.0 + 0.1 * rng.normal_f32(), -1.0 + 0.1 * rng.normal_f32()]);
        }
        let expert = Expert::from_batches(&[expert_batch], None).unwrap();
        disc.fit(&ExpertStates::Recorded(&expert), &agent, &mut rng);
        let mut l = Vec::new();
        disc.logits(
            &DMatrix::from_column_slice(2, 2, &[1.0, 1.0, -1.0, -1.0]),
            &mut l,
        );
        assert!(l[0] > 2.0 && l[1] < -2.0, "log ratios {l:?}");
    }

    use saferl_wire::TransitionBatch;
}
