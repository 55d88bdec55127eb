//! Soft Actor-Critic (Haarnoja et al. 2018) with automatic temperature,
//! in the order Stable-Baselines3 performs one gradient step, so that
//! results compare side by side:
//!
//! 1. sample a ~ pi(.|s) by reparameterisation, a = tanh(mu + sigma * eps);
//! 2. temperature: minimise -log(alpha) * (log pi(a|s) + target_entropy);
//! 3. critics: y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s'));
//! 4. actor: minimise alpha log pi(a|s) - min_k Q_k(s, a), with the updated critics;
//! 5. Polyak-average the target critics.
//!
//! Truncated transitions bootstrap (only `terminated` zeroes the target).

use nalgebra::DMatrix;
use saferl_core::config::{AgentConfig, ConfigError};
use saferl_core::nn::{reshape, Activation, Adam, AdamConfig, Float, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::{PolicyHead, HALF_LOG_2PI, SQUASH_EPS};
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OffPolicyAgent, Params, Schedule, UpdateStats};
use crate::critic::TwinCritic;
use crate::replay::Batch;
use saferl_core::config::positive;

/// a = tanh(mean + exp(clamp(raw_log_std)) * eps); returns log pi(a).
pub fn squash_forward<T: Float>(
    mean: &[T],
    raw_log_std: &[T],
    eps: &[T],
    ls_min: T,
    ls_max: T,
    a: &mut [T],
) -> T {
    let mut logp = T::ZERO;
    for i in 0..mean.len() {
        let ls = raw_log_std[i].max(ls_min).min(ls_max);
        let u = mean[i] + ls.exp() * eps[i];
        a[i] = u.tanh();
        logp += T::from_f64(-0.5) * eps[i] * eps[i]
            - ls
            - T::from_f64(HALF_LOG_2PI)
            - (T::ONE - a[i] * a[i] + T::from_f64(SQUASH_EPS)).ln();
    }
    logp
}

/// Backward of [`squash_forward`] for a loss with dL/da = `dl_da` and
/// dL/dlogp = `dl_dlogp`: writes dL/dmean and dL/draw_log_std.
#[allow(clippy::too_many_arguments)]
pub fn squash_backward<T: Float>(
    raw_log_std: &[T],
    eps: &[T],
    a: &[T],
    ls_min: T,
    ls_max: T,
    dl_da: &[T],
    dl_dlogp: T,
    d_mean: &mut [T],
    d_raw_log_std: &mut [T],
) {
    for i in 0..a.len() {
        let one_minus = T::ONE - a[i] * a[i];
        // d/du of -log(1 - tanh(u)^2 + eps) = 2 a (1 - a^2) / (1 - a^2 + eps).
        let dlogp_du = T::from_f64(2.0) * a[i] * one_minus / (one_minus + T::from_f64(SQUASH_EPS));
        let dl_du = dl_da[i] * one_minus + dl_dlogp * dlogp_du;
        d_mean[i] = dl_du;
        let inside = raw_log_std[i] > ls_min && raw_log_std[i] < ls_max;
        d_raw_log_std[i] = if inside {
            let std = raw_log_std[i].exp();
            dl_du * std * eps[i] - dl_dlogp
        } else {
            T::ZERO
        };
    }
}

/// log pi(a) of a given action `a` under the squashed Gaussian of `mean`
/// and `raw_log_std` (the density [`squash_forward`] draws from: u =
/// atanh(a), `a` clipped to +-`bound` first), and with `grad`, d log pi /
/// d mean and d log pi / d raw_log_std written into it (zero where the
/// clamp to `ls` holds).
pub fn squashed_log_prob(
    mean: &[f32],
    raw_log_std: &[f32],
    a: &[f32],
    ls: (f32, f32),
    bound: f32,
    mut grad: Option<(&mut [f32], &mut [f32])>,
) -> f32 {
    let mut logp = 0.0;
    for i in 0..mean.len() {
        let ai = a[i].clamp(-bound, bound);
        let l = raw_log_std[i].clamp(ls.0, ls.1);
        let z = (ai.atanh() - mean[i]) * (-l).exp();
        logp += -0.5 * z * z - l - HALF_LOG_2PI as f32 - (1.0 - ai * ai + SQUASH_EPS as f32).ln();
        if let Some((d_mean, d_ls)) = grad.as_mut() {
            d_mean[i] = z * (-l).exp();
            let inside = raw_log_std[i] > ls.0 && raw_log_std[i] < ls.1;
            d_ls[i] = if inside { z * z - 1.0 } else { 0.0 };
        }
    }
    logp
}

/// SAC's actor network: [mean; raw log-std] of each action dimension.
pub fn squashed_gaussian_actor(
    obs_dim: usize,
    act_dim: usize,
    agent: &AgentConfig,
    rng: &mut Rng,
) -> Mlp {
    Mlp::new(
        MlpSpec::layered(
            obs_dim,
            &agent.hidden,
            2 * act_dim,
            agent.activation,
            Activation::Identity,
        ),
        rng,
    )
}

/// The `[sac]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Initial entropy temperature.
    pub init_alpha: f64,
    /// Learn the temperature towards `target_entropy`; else keep `init_alpha`.
    pub autotune: bool,
    /// Entropy target; default -|A|.
    pub target_entropy: Option<f64>,
    pub alpha_lr: f32,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            init_alpha: 1.0,
            autotune: true,
            target_entropy: None,
            alpha_lr: 1e-3,
            log_std_min: -20.0,
            log_std_max: 2.0,
        }
    }
}

impl Params for SacConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive("sac.init_alpha", self.init_alpha)?;
        positive("sac.alpha_lr", self.alpha_lr as f64)?;
        if self.log_std_min >= self.log_std_max {
            return Err(ConfigError(
                "config keys `sac.log_std_min` and `sac.log_std_max`: min must be below max".into(),
            ));
        }
        Ok(())
    }
}

impl Algorithm for Sac {
    const NAME: &'static str = "sac";
    const DOC: &'static str =
        "Soft Actor-Critic (Haarnoja et al. 2018): squashed-Gaussian actor, twin critics, learnt temperature";
    const SCHEDULE: Schedule = Schedule::OffPolicy;
    fn learning(self) -> Learning {
        Learning::OffPolicy(Box::new(self))
    }
    type Params = SacConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        sac: &SacConfig,
        rng: &mut Rng,
    ) -> Self {
        let actor = squashed_gaussian_actor(obs_dim, act_dim, agent, rng);
        let critic = TwinCritic::new(
            obs_dim,
            act_dim,
            &agent.hidden,
            agent.activation,
            agent.critic_lr,
            rng,
        );
        let n = actor.num_params();
        Sac {
            actor_adam: Adam::new(n, AdamConfig::lr(agent.actor_lr)),
            actor_grad: vec![0.0; n],
            actor_tape: actor.new_tape(),
            next_tape: actor.new_tape(),
            actor,
            critic,
            log_alpha: sac.init_alpha.ln() as f32,
            alpha_adam: sac
                .autotune
                .then(|| Adam::new(1, AdamConfig::lr(sac.alpha_lr))),
            target_entropy: sac.target_entropy.unwrap_or(-(act_dim as f64)) as f32,
            gamma: agent.gamma as f32,
            train_actor: agent.train_actor,
            tau: agent.tau as f32,
            ls_min: sac.log_std_min,
            ls_max: sac.log_std_max,
            act_dim,
            eps: Vec::new(),
            next_eps: Vec::new(),
            a_pi: DMatrix::zeros(0, 0),
            logp_pi: Vec::new(),
            next_a: DMatrix::zeros(0, 0),
            next_logp: Vec::new(),
            q_next: Vec::new(),
            y: Vec::new(),
            dq_da: DMatrix::zeros(0, 0),
            d_out: DMatrix::zeros(0, 0),
        }
    }
}

pub struct Sac {
    actor: Mlp,
    critic: TwinCritic,
    actor_adam: Adam,
    actor_grad: Vec<f32>,
    actor_tape: Tape,
    next_tape: Tape,
    log_alpha: f32,
    alpha_adam: Option<Adam>,
    target_entropy: f32,
    gamma: f32,
    /// False keeps the initial (random) actor: the critics then learn its Q
    /// (LOOP's "Q of a random policy" ablation, `agent.train_actor`).
    train_actor: bool,
    tau: f32,
    ls_min: f32,
    ls_max: f32,
    act_dim: usize,
    // Scratch, reused every update.
    eps: Vec<f32>,
    next_eps: Vec<f32>,
    a_pi: DMatrix<f32>,
    logp_pi: Vec<f32>,
    next_a: DMatrix<f32>,
    next_logp: Vec<f32>,
    q_next: Vec<f32>,
    y: Vec<f32>,
    dq_da: DMatrix<f32>,
    d_out: DMatrix<f32>,
}

impl Sac {
    pub fn alpha(&self) -> f32 {
        self.log_alpha.exp()
    }

    /// Forward the actor on a tape's input and sample actions, noise and
    /// log-probs (`next` selects the s' buffers, else the s buffers).
    fn sample(&mut self, next: bool, rng: &mut Rng) {
        let ad = self.act_dim;
        let (tape, a, logp, eps) = if next {
            (
                &mut self.next_tape,
                &mut self.next_a,
                &mut self.next_logp,
                &mut self.next_eps,
            )
        } else {
            (
                &mut self.actor_tape,
                &mut self.a_pi,
                &mut self.logp_pi,
                &mut self.eps,
            )
        };
        let n = tape.batch();
        let out = self.actor.forward_tape(tape).as_slice();
        reshape(a, ad, n);
        logp.resize(n, 0.0);
        eps.resize(n * ad, 0.0);
        rng.fill_normal(eps, 1.0);
        for b in 0..n {
            let (mean, ls) = out[b * 2 * ad..(b + 1) * 2 * ad].split_at(ad);
            logp[b] = squash_forward(
                mean,
                ls,
                &eps[b * ad..(b + 1) * ad],
                self.ls_min,
                self.ls_max,
                &mut a.as_mut_slice()[b * ad..(b + 1) * ad],
            );
        }
    }
}

impl OffPolicyAgent for Sac {
    fn update(&mut self, batch: &Batch, rng: &mut Rng) -> UpdateStats {
        let n = batch.len();
        let ad = self.act_dim;
        // 1. a ~ pi(.|s).
        self.actor_tape
            .input_mut(self.actor.spec(), n)
            .as_mut_slice()
            .copy_from_slice(batch.obs.as_slice());
        self.sample(false, rng);
        // 2. Temperature (the step uses the value before this update, as SB3 does).
        let alpha = self.log_alpha.exp();
        let mean_logp = self.logp_pi.iter().map(|&l| l as f64).sum::<f64>() / n as f64;
        if let Some(adam) = &mut self.alpha_adam {
            let g = -(mean_logp as f32 + self.target_entropy);
            let mut p = [self.log_alpha];
            adam.step(&mut p, &[g]);
            self.log_alpha = p[0];
        }
        // 3. Critics.
        self.next_tape
            .input_mut(self.actor.spec(), n)
            .as_mut_slice()
            .copy_from_slice(batch.next_obs.as_slice());
        self.sample(true, rng);
        self.critic
            .target_min(&batch.next_obs, &self.next_a, &mut self.q_next);
        self.y.clear();
        for b in 0..n {
            let soft = self.q_next[b] - alpha * self.next_logp[b];
            self.y
                .push(batch.reward[b] + self.gamma * (1.0 - batch.terminated[b]) * soft);
        }
        let (critic_loss, q_mean) = self.critic.update(&batch.obs, &batch.action, &self.y, 0.5);
        // 4. Actor, through the updated critics.
        let q_pi = self
            .critic
            .action_gradient(&batch.obs, &self.a_pi, true, &mut self.dq_da);
        reshape(&mut self.d_out, 2 * ad, n);
        let out = self.actor_tape.output().as_slice();
        let inv_n = 1.0 / n as f32;
        // dL/da of the mean over samples of -min Q, in place.
        for v in self.dq_da.as_mut_slice() {
            *v *= -inv_n;
        }
        for b in 0..n {
            let ls = &out[b * 2 * ad + ad..(b + 1) * 2 * ad];
            let d = &mut self.d_out.as_mut_slice()[b * 2 * ad..(b + 1) * 2 * ad];
            let (d_mean, d_ls) = d.split_at_mut(ad);
            squash_backward(
                ls,
                &self.eps[b * ad..(b + 1) * ad],
                &self.a_pi.as_slice()[b * ad..(b + 1) * ad],
                self.ls_min,
                self.ls_max,
                &self.dq_da.as_slice()[b * ad..(b + 1) * ad],
                alpha * inv_n,
                d_mean,
                d_ls,
            );
        }
        self.actor.backward(
            &mut self.actor_tape,
            &self.d_out,
            Some(&mut self.actor_grad),
            None,
        );
        if self.train_actor {
            self.actor_adam
                .step(self.actor.params_mut(), &self.actor_grad);
        }
        // 5. Targets.
        self.critic.update_targets(self.tau);
        UpdateStats {
            critic_loss,
            actor_loss: Some(alpha * mean_logp as f32 - q_pi),
            q_mean,
            alpha: Some(alpha),
            entropy: Some(-mean_logp as f32),
            ..Default::default()
        }
    }
}

impl Agent for Sac {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.actor,
            PolicyHead::SquashedGaussian {
                log_std_min: self.ls_min,
                log_std_max: self.ls_max,
            },
        )
    }

    fn critics(&self) -> Option<[&Mlp; 2]> {
        Some([&self.critic.q[0], &self.critic.q[1]])
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.actor)?;
        self.actor_adam.visit("actor.adam", v)?;
        self.critic.visit_state(v)?;
        v.floats("log_alpha", std::slice::from_mut(&mut self.log_alpha))?;
        if let Some(adam) = self.alpha_adam.as_mut() {
            adam.visit("log_alpha.adam", v)?;
        }
        Ok(())
    }

    fn flops_per_update(&self, batch: usize) -> f64 {
        let fa = self.actor.spec().forward_flops_per_sample() as f64;
        let fq = self.critic.spec().forward_flops_per_sample() as f64;
        // Forwards: actor on s and s', 2 target Qs, 2 Qs to train, 2 Qs for the actor.
        // Backwards: 2 Qs with weight and input gradients (~2x forward each, the
        // first layer's input gradient skipped), 2 Qs with input gradients only,
        // the actor with weight gradients.
        let forward = 2.0 * fa + 6.0 * fq;
        let backward = 2.0 * 2.0 * fq + 2.0 * fq + 2.0 * fa;
        (forward + backward) * batch as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The training-side sample and the acting side's head give one action.
    #[test]
    fn squash_forward_acts_like_the_policy_head() {
        let mut rng = Rng::new(4);
        let head = PolicyHead::SquashedGaussian {
            log_std_min: -5.0,
            log_std_max: 2.0,
        };
        for _ in 0..200 {
            let (m, ls, z) = (
                rng.normal_f32() * 2.0,
                rng.normal_f32() * 4.0,
                rng.normal_f32(),
            );
            let mut a = [0.0f32];
            squash_forward(&[m], &[ls], &[z], -5.0, 2.0, &mut a);
            assert!(
                (a[0] - head.act(m, ls, Some(z))).abs() < 1e-6,
                "{m} {ls} {z}"
            );
        }
    }

    /// The squashed-Gaussian backward against central differences (f64).
    #[test]
    fn squash_backward_matches_finite_differences() {
        let mut rng = Rng::new(21);
        for _ in 0..20 {
            let ad = 3;
            let mean: Vec<f64> = (0..ad).map(|_| rng.normal()).collect();
            let ls: Vec<f64> = (0..ad).map(|_| rng.uniform_range(-3.0, 1.5)).collect();
            let eps: Vec<f64> = (0..ad).map(|_| rng.normal()).collect();
            let w: Vec<f64> = (0..ad).map(|_| rng.normal()).collect();
            let c = 0.7; // L = w . a + c * logp
            let loss = |m: &[f64], l: &[f64]| {
                let mut a = vec![0.0; ad];
                let logp = squash_forward(m, l, &eps, -5.0, 2.0, &mut a);
                w.iter().zip(&a).map(|(x, y)| x * y).sum::<f64>() + c * logp
            };
            let mut a = vec![0.0; ad];
            squash_forward(&mean, &ls, &eps, -5.0, 2.0, &mut a);
            let (mut dm, mut dl) = (vec![0.0; ad], vec![0.0; ad]);
            squash_backward(&ls, &eps, &a, -5.0, 2.0, &w, c, &mut dm, &mut dl);
            let h = 1e-6;
            for i in 0..ad {
                let mut up = mean.clone();
                up[i] += h;
                let mut down = mean.clone();
                down[i] -= h;
                let fd = (loss(&up, &ls) - loss(&down, &ls)) / (2.0 * h);
                assert!(
                    (fd - dm[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "mean {i}: {fd} vs {}",
                    dm[i]
                );
                let mut up = ls.clone();
                up[i] += h;
                let mut down = ls.clone();
                down[i] -= h;
                let fd = (loss(&mean, &up) - loss(&mean, &down)) / (2.0 * h);
                assert!(
                    (fd - dl[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "log_std {i}: {fd} vs {}",
                    dl[i]
                );
            }
        }
    }

    /// In 1-D, pi(a) is the Gaussian density of u over |da/du| (change of variables).
    /// The log-density of a given action is the one the sampler reports.
    #[test]
    fn squashed_log_prob_of_a_sample_is_its_log_prob() {
        let mut rng = Rng::new(6);
        for _ in 0..50 {
            let (mean, ls, eps) = (
                [0.3f32, -0.7],
                [-0.5f32, 0.2],
                [rng.normal_f32(), rng.normal_f32()],
            );
            let mut a = [0.0f32; 2];
            let logp = squash_forward(&mean, &ls, &eps, -5.0, 2.0, &mut a);
            let again = squashed_log_prob(&mean, &ls, &a, (-5.0, 2.0), 1.0 - 1e-7, None);
            assert!(
                (logp - again).abs() < 2e-3 * (1.0 + logp.abs()),
                "{logp} against {again}"
            );
        }
    }

    #[test]
    fn log_prob_is_the_change_of_variables_density() {
        let (mean, ls, eps) = ([0.3f64], [-0.4f64], [0.8f64]);
        let mut a = [0.0];
        let logp = squash_forward(&mean, &ls, &eps, -20.0, 2.0, &mut a);
        let std = ls[0].exp();
        let u = mean[0] + std * eps[0];
        let gauss = (-0.5 * eps[0] * eps[0]).exp() / (std * (2.0 * std::f64::consts::PI).sqrt());
        let jac = 1.0 - u.tanh().powi(2);
        assert!((logp - (gauss / jac).ln()).abs() < 1e-5);
    }

    /// Saved state restores into another SAC exactly: its networks,
    /// optimiser moments, temperature and step counts past 2^24.
    #[test]
    fn state_restores_exactly_with_counters_past_2_pow_24() {
        use saferl_core::state::{StateRestorer, StateSaver};
        let agent: AgentConfig = toml::from_str("algo = \"sac\"\nhidden = [4]").unwrap();
        let mut sac = Sac::new(2, 1, &agent, &SacConfig::default(), &mut Rng::new(1));
        let count = (1u64 << 40) + 3;
        let ones = vec![0.5; sac.actor.num_params()];
        sac.actor_adam.restore(count, &ones, &ones);
        sac.log_alpha = -0.25;
        let mut saved = StateSaver::default();
        sac.visit_state(&mut saved).unwrap();
        let mut other = Sac::new(2, 1, &agent, &SacConfig::default(), &mut Rng::new(2));
        other
            .visit_state(&mut StateRestorer {
                nets: &saved.nets,
                tensors: &saved.tensors,
            })
            .unwrap();
        let mut again = StateSaver::default();
        other.visit_state(&mut again).unwrap();
        assert_eq!(again.tensors, saved.tensors);
        for (name, net) in &saved.nets {
            assert_eq!(again.nets[name].params(), net.params(), "{name}");
        }
        assert_eq!(other.actor_adam.state().0, count);
        assert_eq!(other.log_alpha, -0.25);
    }
}
