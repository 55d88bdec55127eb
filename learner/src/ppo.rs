//! Proximal Policy Optimization (Schulman et al. 2017), clipped surrogate,
//! in the order Stable-Baselines3 performs one improvement. The thesis's
//! safe-RL baselines (PPO-Lagrangian, and LBPO's own rollouts) build on it.
//!
//! Given a rollout of the current policy pi_old (actions drawn by the
//! actors, with their log-densities log pi_old(a|s)):
//! 1. values V(s_t), V(s_{t+1}); GAE(gamma, lambda) advantages A_t and value
//!    targets A_t + V(s_t) (segments cut by the rollout bootstrap);
//! 2. `epochs` passes over the rollout in shuffled minibatches, each:
//!    a. ratio r = exp(log pi(a|s) - log pi_old(a|s)), A normalised per minibatch;
//!    b. policy: minimise -mean(min(r A, clip(r, 1 - eps, 1 + eps) A));
//!    c. value: minimise mean((V(s) - target)^2) / 2;
//!    d. each network's gradient clipped to norm `max_grad_norm`, one Adam step.
//!
//! The policy is a squashed Gaussian, a = tanh(u), u ~ N(mean(s), std(s)):
//! the actors' own head; log pi(a|s) is taken at u = atanh(a).

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{reshape, Activation, Adam, AdamConfig, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::{PolicyHead, HALF_LOG_2PI, SQUASH_EPS};
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::rollout::{gae, Rollout};

/// The `[ppo]` table (SB3's defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Env steps per rollout over all actors (SB3's n_steps x n_envs).
    pub rollout_steps: u64,
    /// Passes over each rollout.
    pub epochs: usize,
    pub minibatch_size: usize,
    /// The clip range eps of the ratio.
    pub clip: f32,
    pub gae_lambda: f32,
    pub max_grad_norm: f32,
    pub normalize_advantage: bool,
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// The initial log-std of every action dimension.
    pub init_log_std: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            rollout_steps: 2048,
            epochs: 10,
            minibatch_size: 64,
            clip: 0.2,
            gae_lambda: 0.95,
            max_grad_norm: 0.5,
            normalize_advantage: true,
            log_std_min: -5.0,
            log_std_max: 2.0,
            init_log_std: 0.0,
        }
    }
}

impl Params for PpoConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.check_in("ppo")
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        self.check_run_in("ppo", config)
    }
}

impl PpoConfig {
    /// The checks, naming keys under `table` (PPO's own, or the table of
    /// an algorithm built on it).
    pub fn check_in(&self, table: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{table}.{k}");
        positive(&key("rollout_steps"), self.rollout_steps as f64)?;
        positive(&key("epochs"), self.epochs as f64)?;
        positive(&key("minibatch_size"), self.minibatch_size as f64)?;
        positive(&key("clip"), self.clip as f64)?;
        positive(&key("max_grad_norm"), self.max_grad_norm as f64)?;
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err(ConfigError(format!(
                "config key `{}` = {}: must be in [0, 1]",
                key("gae_lambda"),
                self.gae_lambda
            )));
        }
        if self.log_std_min >= self.log_std_max {
            return Err(ConfigError(format!(
                "config keys `{}` and `{}`: min must be below max",
                key("log_std_min"),
                key("log_std_max")
            )));
        }
        if !(self.log_std_min..=self.log_std_max).contains(&self.init_log_std) {
            return Err(ConfigError(format!(
                "config key `{}` = {}: must lie in [log_std_min, log_std_max]",
                key("init_log_std"),
                self.init_log_std
            )));
        }
        Ok(())
    }

    pub fn check_run_in(&self, table: &str, config: &Config) -> Result<(), ConfigError> {
        let per_step = config.run.actors as u64 * config.env.num_envs as u64;
        if !self.rollout_steps.is_multiple_of(per_step) {
            return Err(ConfigError(format!(
                "config key `{table}.rollout_steps` = {}: must be a multiple of run.actors x \
                 env.num_envs = {per_step}, so that every actor's share is whole steps",
                self.rollout_steps
            )));
        }
        on_policy_warmup(config)
    }
}

/// On-policy algorithms learn from their own policy only: no random warm-up.
pub fn on_policy_warmup(config: &Config) -> Result<(), ConfigError> {
    match config.agent.warmup_steps {
        0 => Ok(()),
        w => Err(ConfigError(format!(
            "config key `agent.warmup_steps` = {w}: an on-policy algorithm learns from its own \
             policy's actions only; set it to 0"
        ))),
    }
}

/// A value function V(s) of one signal (the reward, or a cost), its
/// GAE advantages over a rollout, and its regression toward their targets.
pub struct ValueFn {
    net: Mlp,
    adam: Adam,
    tape: Tape,
    grad: Vec<f32>,
    v: Vec<f32>,
    v_next: Vec<f32>,
    pub advantage: Vec<f32>,
    pub target: Vec<f32>,
    d_v: DMatrix<f32>,
}

impl ValueFn {
    pub fn new(spec: MlpSpec, lr: f32, rng: &mut Rng) -> Self {
        let net = Mlp::new(spec, rng);
        let n = net.num_params();
        ValueFn {
            adam: Adam::new(n, AdamConfig::lr(lr)),
            tape: net.new_tape(),
            grad: vec![0.0; n],
            net,
            v: Vec::new(),
            v_next: Vec::new(),
            advantage: Vec::new(),
            target: Vec::new(),
            d_v: DMatrix::zeros(0, 0),
        }
    }

    /// V(s) of every column of `obs` into `out`.
    fn values_into(&mut self, obs: &DMatrix<f32>, next: bool) {
        let n = obs.ncols();
        let y = self.net.forward(&mut self.tape, obs).as_slice();
        let out = if next { &mut self.v_next } else { &mut self.v };
        out.clear();
        out.extend_from_slice(&y[..n]);
    }

    /// V(s), V(s') and the GAE advantages and targets of `signal`; returns mean V(s).
    pub fn estimate(&mut self, rollout: &Rollout, signal: &[f32], gamma: f32, lambda: f32) -> f32 {
        self.values_into(&rollout.obs, false);
        self.values_into(&rollout.next_obs, true);
        gae(
            signal,
            &self.v,
            &self.v_next,
            &rollout.terminated,
            &rollout.segment_end,
            gamma,
            lambda,
            &mut self.advantage,
            &mut self.target,
        );
        (self.v.iter().map(|&v| v as f64).sum::<f64>() / self.v.len().max(1) as f64) as f32
    }

    /// One Adam step of mean((V(s) - target)^2) / 2 on minibatch `idx`
    /// (its observations in `obs`), the gradient clipped; returns the loss.
    pub fn step(&mut self, obs: &DMatrix<f32>, idx: &[usize], max_grad_norm: f32) -> f32 {
        let y = self.net.forward(&mut self.tape, obs).as_slice();
        reshape(&mut self.d_v, 1, idx.len());
        let inv = 1.0 / idx.len() as f32;
        let mut loss = 0.0f64;
        for (k, &j) in idx.iter().enumerate() {
            let e = y[k] - self.target[j];
            loss += 0.5 * (e * e) as f64;
            self.d_v[(0, k)] = e * inv;
        }
        self.net
            .backward(&mut self.tape, &self.d_v, Some(&mut self.grad), None);
        clip_norm(&mut self.grad, max_grad_norm);
        self.adam.step(self.net.params_mut(), &self.grad);
        (loss * inv as f64) as f32
    }

    pub fn visit(&mut self, name: &str, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net(name, &mut self.net)?;
        self.adam.visit(&format!("{name}_adam"), v)
    }

    pub fn spec(&self) -> &MlpSpec {
        self.net.spec()
    }
}

pub struct Ppo {
    policy: Mlp,
    pub(crate) value: ValueFn,
    policy_adam: Adam,
    pub(crate) cfg: PpoConfig,
    pub(crate) gamma: f32,
    act_dim: usize,
    // Scratch, reused every update.
    policy_tape: Tape,
    policy_grad: Vec<f32>,
    order: Vec<usize>,
    d_out: DMatrix<f32>,
}

impl Algorithm for Ppo {
    const NAME: &'static str = "ppo";
    const DOC: &'static str =
        "PPO (Schulman et al. 2017): clipped surrogate, GAE, squashed-Gaussian policy, value network";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = PpoConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &PpoConfig,
        rng: &mut Rng,
    ) -> Self {
        let spec =
            |out, output| MlpSpec::layered(obs_dim, &agent.hidden, out, agent.activation, output);
        let policy = gaussian_policy(obs_dim, act_dim, agent, cfg.init_log_std, rng);
        let value = ValueFn::new(spec(1, Activation::Identity), agent.critic_lr, rng);
        let np = policy.num_params();
        Ppo {
            policy_adam: Adam::new(np, AdamConfig::lr(agent.actor_lr)),
            policy_tape: policy.new_tape(),
            policy_grad: vec![0.0; np],
            policy,
            value,
            cfg: cfg.clone(),
            gamma: agent.gamma as f32,
            act_dim,
            order: Vec::new(),
            d_out: DMatrix::zeros(0, 0),
        }
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

/// A squashed-Gaussian policy network, outputs [mean; raw log-std]. SB3
/// starts it near its mean action 0 (output gain 0.01), every dimension at
/// the log-std `init_log_std`.
pub fn gaussian_policy(
    obs_dim: usize,
    act_dim: usize,
    agent: &AgentConfig,
    init_log_std: f32,
    rng: &mut Rng,
) -> Mlp {
    let spec = MlpSpec::layered(
        obs_dim,
        &agent.hidden,
        2 * act_dim,
        agent.activation,
        Activation::Identity,
    );
    let mut policy = Mlp::new(spec, rng);
    let last = policy.spec().layers() - 1;
    let (w, b) = policy.spec().offsets(last);
    let p = policy.params_mut();
    for x in &mut p[w..b] {
        *x *= 0.01;
    }
    for i in 0..act_dim {
        p[b + i] *= 0.01;
        p[b + act_dim + i] = init_log_std;
    }
    policy
}

/// log pi(a|s) of one action under the squashed Gaussian with outputs
/// (mean, raw log-std), and its gradient with respect to those outputs.
pub fn log_prob(
    mean: &[f32],
    raw_log_std: &[f32],
    a: &[f32],
    ls_min: f32,
    ls_max: f32,
    d_mean: &mut [f32],
    d_raw_log_std: &mut [f32],
) -> f32 {
    let mut logp = 0.0f32;
    let bound = 1.0 - SQUASH_EPS as f32;
    for i in 0..a.len() {
        let ai = a[i].clamp(-bound, bound);
        let u = ai.atanh();
        let ls = raw_log_std[i].clamp(ls_min, ls_max);
        let z = (u - mean[i]) * (-ls).exp();
        logp += -0.5 * z * z - ls - HALF_LOG_2PI as f32 - (1.0 - ai * ai + SQUASH_EPS as f32).ln();
        d_mean[i] = z * (-ls).exp();
        let inside = raw_log_std[i] > ls_min && raw_log_std[i] < ls_max;
        d_raw_log_std[i] = if inside { z * z - 1.0 } else { 0.0 };
    }
    logp
}

fn clip_norm(g: &mut [f32], max: f32) {
    let norm = g
        .iter()
        .map(|&x| (x as f64) * (x as f64))
        .sum::<f64>()
        .sqrt() as f32;
    if norm > max {
        let s = max / (norm + 1e-6);
        g.iter_mut().for_each(|x| *x *= s);
    }
}

impl Ppo {
    /// The clipped-surrogate loss and its gradient on the policy outputs
    /// for minibatch `idx` (advantages already normalised): returns
    /// (loss, approximate KL, clipped fraction).
    fn surrogate(
        &mut self,
        rollout: &Rollout,
        idx: &[usize],
        adv: &[f32],
        grad: bool,
    ) -> (f32, f32, f32) {
        let (ad, n) = (self.act_dim, idx.len());
        let od = rollout.obs.nrows();
        let x = self.policy_tape.input_mut(self.policy.spec(), n);
        for (k, &j) in idx.iter().enumerate() {
            x.as_mut_slice()[k * od..(k + 1) * od]
                .copy_from_slice(&rollout.obs.as_slice()[j * od..(j + 1) * od]);
        }
        let out = self.policy.forward_tape(&mut self.policy_tape).as_slice();
        reshape(&mut self.d_out, 2 * ad, n);
        let eps = self.cfg.clip;
        let (mut loss, mut kl, mut clipped) = (0.0f64, 0.0f64, 0usize);
        for (k, &j) in idx.iter().enumerate() {
            let o = &out[k * 2 * ad..(k + 1) * 2 * ad];
            let d = &mut self.d_out.as_mut_slice()[k * 2 * ad..(k + 1) * 2 * ad];
            let (d_mean, d_ls) = d.split_at_mut(ad);
            let a = &rollout.action.as_slice()[j * ad..(j + 1) * ad];
            let logp = log_prob(
                &o[..ad],
                &o[ad..],
                a,
                self.cfg.log_std_min,
                self.cfg.log_std_max,
                d_mean,
                d_ls,
            );
            let log_ratio = logp - rollout.behaviour_logp[j];
            let r = log_ratio.exp();
            let (unclipped, clip) = (r * adv[k], r.clamp(1.0 - eps, 1.0 + eps) * adv[k]);
            loss -= unclipped.min(clip) as f64;
            // SB3's estimator of KL(old || new): (r - 1) - log r.
            kl += ((r - 1.0) - log_ratio) as f64;
            let active = unclipped <= clip; // the min picks the unclipped term
            if (r - 1.0).abs() > eps {
                clipped += 1;
            }
            // d(-min)/dlogp = -A r where the unclipped term is the min, else 0.
            let dl_dlogp = if active { -adv[k] * r / n as f32 } else { 0.0 };
            if grad {
                d_mean.iter_mut().for_each(|g| *g *= dl_dlogp);
                d_ls.iter_mut().for_each(|g| *g *= dl_dlogp);
            }
        }
        let inv = 1.0 / n as f64;
        (
            (loss * inv) as f32,
            (kl * inv) as f32,
            clipped as f32 / n as f32,
        )
    }
}

impl OnPolicyAgent for Ppo {
    fn rollout_steps(&self) -> u64 {
        self.cfg.rollout_steps
    }

    fn update(&mut self, rollout: &Rollout, rng: &mut Rng) -> UpdateStats {
        // 1. Advantages and value targets under the rollout's policy.
        let v_mean = self
            .value
            .estimate(rollout, &rollout.reward, self.gamma, self.cfg.gae_lambda);
        let advantage = std::mem::take(&mut self.value.advantage);
        let normalize = self.cfg.normalize_advantage;
        let mut stats = self.improve(rollout, &advantage, normalize, &mut [], rng);
        self.value.advantage = advantage;
        stats.q_mean = v_mean;
        stats
    }
}

impl Ppo {
    /// Step 2 on the advantages `advantage` (normalised per minibatch when
    /// `normalize`): the policy, the value function and `others` (further
    /// value functions, targets already estimated) step on every minibatch.
    pub fn improve(
        &mut self,
        rollout: &Rollout,
        advantage: &[f32],
        normalize: bool,
        others: &mut [&mut ValueFn],
        rng: &mut Rng,
    ) -> UpdateStats {
        let n = rollout.len();
        let mb = self.cfg.minibatch_size.min(n.max(1));
        let (mut policy_loss, mut value_loss, mut kl, mut clip_frac) = (0.0, 0.0, 0.0, 0.0);
        let mut adv = Vec::with_capacity(mb);
        for _ in 0..self.cfg.epochs {
            self.order.clear();
            self.order.extend(0..n);
            rng.shuffle(&mut self.order);
            let order = std::mem::take(&mut self.order);
            for idx in order.chunks(mb) {
                // a. Advantages of the minibatch, normalised.
                adv.clear();
                adv.extend(idx.iter().map(|&j| advantage[j]));
                if normalize && adv.len() > 1 {
                    let m = adv.iter().sum::<f32>() / adv.len() as f32;
                    let var =
                        adv.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / (adv.len() - 1) as f32;
                    let s = var.sqrt() + 1e-8;
                    adv.iter_mut().for_each(|a| *a = (*a - m) / s);
                }
                // b. Policy.
                let (l, k, c) = self.surrogate(rollout, idx, &adv, true);
                (policy_loss, kl, clip_frac) = (l, k, c);
                self.policy.backward(
                    &mut self.policy_tape,
                    &self.d_out,
                    Some(&mut self.policy_grad),
                    None,
                );
                clip_norm(&mut self.policy_grad, self.cfg.max_grad_norm);
                self.policy_adam
                    .step(self.policy.params_mut(), &self.policy_grad);
                // c. Values, on the observations the policy step gathered.
                let obs = self.policy_tape.input();
                value_loss = self.value.step(obs, idx, self.cfg.max_grad_norm);
                for o in others.iter_mut() {
                    o.step(obs, idx, self.cfg.max_grad_norm);
                }
            }
            self.order = order;
        }
        let entropy = -rollout
            .behaviour_logp
            .iter()
            .map(|&l| l as f64)
            .sum::<f64>()
            / n as f64;
        UpdateStats {
            critic_loss: value_loss,
            actor_loss: Some(policy_loss),
            entropy: Some(entropy as f32),
            approx_kl: Some(kl),
            clip_fraction: Some(clip_frac),
            ..Default::default()
        }
    }
}

impl Agent for Ppo {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.policy,
            PolicyHead::SquashedGaussian {
                log_std_min: self.cfg.log_std_min,
                log_std_max: self.cfg.log_std_max,
            },
        )
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.policy)?;
        self.value.visit("value", v)?;
        self.policy_adam.visit("policy_adam", v)
    }

    fn flops_per_update(&self, _batch: usize) -> f64 {
        // Forward, backward (about twice a forward) of both networks on
        // every transition of every epoch, plus the values before the epochs.
        let n = self.cfg.rollout_steps as f64;
        let fwd = (self.policy.spec().forward_flops_per_sample()
            + self.value.spec().forward_flops_per_sample()) as f64;
        let value_fwd = self.value.spec().forward_flops_per_sample() as f64;
        n * (3.0 * fwd * self.cfg.epochs as f64 + 2.0 * value_fwd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(rollout_steps: u64) -> (Ppo, Rng) {
        let mut rng = Rng::new(3);
        let agent: AgentConfig =
            toml::from_str("algo = \"ppo\"\nhidden = [8]\nactivation = \"tanh\"").unwrap();
        let cfg = PpoConfig {
            rollout_steps,
            minibatch_size: 4,
            epochs: 2,
            init_log_std: -0.5,
            ..Default::default()
        };
        (Ppo::new(3, 2, &agent, &cfg, &mut rng), rng)
    }

    /// A rollout drawn from the agent's own policy, as an actor draws it.
    fn rollout_of(ppo: &Ppo, n: usize, rng: &mut Rng) -> Rollout {
        let (net, head) = ppo.policy();
        let mut policy = saferl_core::policy::Policy::new(net.clone(), head, 1).expect("a policy");
        let mut r = Rollout::default();
        reshape(&mut r.obs, 3, n);
        reshape(&mut r.action, 2, n);
        reshape(&mut r.next_obs, 3, n);
        rng.fill_normal(r.obs.as_mut_slice(), 1.0);
        rng.fill_normal(r.next_obs.as_mut_slice(), 1.0);
        r.behaviour_logp = vec![0.0; n];
        let obs = r.obs.as_slice().to_vec();
        assert!(policy.act_logp(&obs, rng, r.action.as_mut_slice(), &mut r.behaviour_logp));
        r.reward = (0..n).map(|i| (i % 3) as f32 - 1.0).collect();
        r.cost = vec![0.0; n];
        r.terminated = (0..n).map(|i| (i == n - 1) as u8 as f32).collect();
        r.segment_end = (0..n).map(|i| i % 5 == 4 || i == n - 1).collect();
        r
    }

    #[test]
    fn the_ratio_at_the_behaviour_policy_is_one() {
        // The actor's log-density (wire) and the learner's at u = atanh(a) agree.
        let (mut ppo, mut rng) = tiny(16);
        let r = rollout_of(&ppo, 16, &mut rng);
        let idx: Vec<usize> = (0..16).collect();
        let adv = vec![1.0; 16];
        let (_, kl, clipped) = ppo.surrogate(&r, &idx, &adv, false);
        assert!(kl.abs() < 1e-6, "approximate KL {kl}");
        assert_eq!(clipped, 0.0);
    }

    #[test]
    fn surrogate_gradient_matches_finite_differences() {
        let (mut ppo, mut rng) = tiny(12);
        let mut r = rollout_of(&ppo, 12, &mut rng);
        // Move the behaviour densities so that some ratios clip.
        for (j, l) in r.behaviour_logp.iter_mut().enumerate() {
            *l += [0.0, 0.1, -0.3, 0.5][j % 4];
        }
        let idx: Vec<usize> = (0..12).collect();
        let adv: Vec<f32> = (0..12).map(|j| [1.0, -0.7, 0.4, -1.2][j % 4]).collect();
        ppo.surrogate(&r, &idx, &adv, true);
        let mut grad = vec![0.0; ppo.policy.num_params()];
        ppo.policy
            .backward(&mut ppo.policy_tape, &ppo.d_out, Some(&mut grad), None);
        let h = 1e-3f32;
        let mut checked = 0;
        for p in (0..grad.len()).step_by(3) {
            let x0 = ppo.policy.params()[p];
            ppo.policy.params_mut()[p] = x0 + h;
            let (lp, _, _) = ppo.surrogate(&r, &idx, &adv, false);
            ppo.policy.params_mut()[p] = x0 - h;
            let (lm, _, _) = ppo.surrogate(&r, &idx, &adv, false);
            ppo.policy.params_mut()[p] = x0;
            let fd = (lp - lm) / (2.0 * h);
            assert!(
                (fd - grad[p]).abs() < 2e-3 + 2e-2 * grad[p].abs(),
                "param {p}: finite difference {fd}, backward {}",
                grad[p]
            );
            checked += 1;
        }
        assert!(checked > 10);
    }

    #[test]
    fn an_update_raises_the_surrogate_and_fits_the_values() {
        let (mut ppo, mut rng) = tiny(32);
        let r = rollout_of(&ppo, 32, &mut rng);
        // The advantages and targets the update starts from, normalised once.
        ppo.value.estimate(&r, &r.reward, 0.99, 0.95);
        let (adv, target) = (ppo.value.advantage.clone(), ppo.value.target.clone());
        let m = adv.iter().sum::<f32>() / 32.0;
        let s = (adv.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / 31.0).sqrt();
        let norm: Vec<f32> = adv.iter().map(|a| (a - m) / s).collect();
        let idx: Vec<usize> = (0..32).collect();
        let value_error = |ppo: &mut Ppo| {
            ppo.value.values_into(&r.obs, false);
            ppo.value
                .v
                .iter()
                .zip(&target)
                .map(|(v, y)| (v - y) * (v - y))
                .sum::<f32>()
        };
        let (loss_before, _, _) = ppo.surrogate(&r, &idx, &norm, false);
        let err_before = value_error(&mut ppo);
        let stats = ppo.update(&r, &mut rng);
        let (loss_after, _, _) = ppo.surrogate(&r, &idx, &norm, false);
        let err_after = value_error(&mut ppo);
        assert!(
            loss_after < loss_before - 1e-3,
            "{loss_before} -> {loss_after}"
        );
        assert!(err_after < err_before, "{err_before} -> {err_after}");
        assert!(stats.approx_kl.unwrap() > 0.0);
    }
}
