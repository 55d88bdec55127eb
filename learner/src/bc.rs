//! Behaviour cloning, f-IRL's first baseline (thesis section 3.6.2): "we use
//! the expert state-action pairs to learn a stochastic policy that maximizes
//! the likelihood on expert data. The policy network is same as the one used
//! in SAC". The policy is SAC's tanh-squashed Gaussian, so it acts,
//! evaluates and checkpoints as SAC's does. Each update, on a minibatch of
//! the expert's recorded pairs (s, a) (the imitation schedule draws them;
//! the actors' own transitions train nothing), with u = atanh(a):
//!
//!   loss = -mean log pi(a | s)
//!        = -mean sum_i [log N(u_i; mu_i(s), sigma_i(s)^2) - log(1 - a_i^2)],
//!
//! d loss / d mu_i = -(u_i - mu_i) / sigma_i^2 and d loss / d log sigma_i =
//! 1 - (u_i - mu_i)^2 / sigma_i^2 (over the batch size), one Adam step.
//! The actors roll the policy out as it learns: their returns are its
//! training curve; `eval` its deterministic action tanh(mu).

use nalgebra::DMatrix;
use saferl_core::config::{AgentConfig, Config, ConfigError};
use saferl_core::nn::{reshape, Adam, AdamConfig, Mlp, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OffPolicyAgent, Params, Schedule, UpdateStats};
use crate::replay::Batch;
use crate::sac::{squashed_gaussian_actor, squashed_log_prob};

const TABLE: &str = "bc";

/// The `[bc]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    /// Bounds on the policy's log standard deviation. The floor is -3
    /// where SAC's is -20: a deterministic expert's likelihood grows without
    /// bound as sigma -> 0, and on pendulum's deterministic expert (16
    /// episodes, -163) sigma fell to e^-5.4, the fit went unstable and the
    /// clone scored -931; with floors -2 and -3 it scores -186.
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Expert actions are clipped to +-this before atanh (a saturated
    /// tanh policy records +-1, whose atanh is infinite).
    pub action_bound: f32,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            log_std_min: -3.0,
            log_std_max: 2.0,
            action_bound: 0.999,
        }
    }
}

impl Params for BcConfig {
    fn check(&self) -> Result<(), ConfigError> {
        if self.log_std_min >= self.log_std_max {
            return Err(ConfigError(
                "config keys `bc.log_std_min` and `bc.log_std_max`: min must be below max".into(),
            ));
        }
        if !(self.action_bound > 0.0 && self.action_bound < 1.0) {
            return Err(ConfigError(format!(
                "config key `bc.action_bound`: {} is outside (0, 1)",
                self.action_bound
            )));
        }
        Ok(())
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        if config.expert.path.is_none() {
            return Err(ConfigError(
                "config key `expert.path`: behaviour cloning learns from an expert recording's \
                 state-action pairs (`saferl expert CHECKPOINT --out FILE`, then --expert FILE)"
                    .into(),
            ));
        }
        Ok(())
    }
}

pub struct Bc {
    actor: Mlp,
    adam: Adam,
    tape: Tape,
    grad: Vec<f32>,
    cfg: BcConfig,
    act_dim: usize,
    d_out: DMatrix<f32>,
}

impl Algorithm for Bc {
    const NAME: &'static str = TABLE;
    const DOC: &'static str =
        "behaviour cloning: SAC's squashed-Gaussian policy by maximum likelihood on the expert's state-action pairs (f-IRL's baseline)";
    const SCHEDULE: Schedule = Schedule::Imitation;
    type Params = BcConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &BcConfig,
        rng: &mut Rng,
    ) -> Self {
        let actor = squashed_gaussian_actor(obs_dim, act_dim, agent, rng);
        let n = actor.num_params();
        Bc {
            adam: Adam::new(n, AdamConfig::lr(agent.actor_lr)),
            tape: actor.new_tape(),
            grad: vec![0.0; n],
            cfg: cfg.clone(),
            act_dim,
            d_out: DMatrix::zeros(0, 0),
            actor,
        }
    }
    fn learning(self) -> Learning {
        Learning::Imitation(Box::new(self))
    }
}

impl Bc {
    /// The negative log-likelihood of `batch`'s actions and its gradient in
    /// the actor's outputs, into `self.d_out`; returns (loss, mean log std).
    fn nll(&mut self, batch: &Batch) -> (f32, f32) {
        let (ad, n) = (self.act_dim, batch.obs.ncols());
        let (lo, hi, bound) = (
            self.cfg.log_std_min,
            self.cfg.log_std_max,
            self.cfg.action_bound,
        );
        let out = self.actor.forward(&mut self.tape, &batch.obs);
        reshape(&mut self.d_out, 2 * ad, n);
        let (mut loss, mut log_std) = (0.0f64, 0.0f64);
        for j in 0..n {
            let (mean, raw) = out.as_slice()[j * 2 * ad..(j + 1) * 2 * ad].split_at(ad);
            let a = &batch.action.as_slice()[j * ad..(j + 1) * ad];
            // d log pi straight into this column of d_out, then scaled to
            // d loss = -d log pi / n.
            let d = &mut self.d_out.as_mut_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            let (d_mean, d_ls) = d.split_at_mut(ad);
            loss -= squashed_log_prob(mean, raw, a, (lo, hi), bound, Some((d_mean, d_ls))) as f64;
            d.iter_mut().for_each(|g| *g /= -(n as f32));
            log_std += raw.iter().map(|r| r.clamp(lo, hi) as f64).sum::<f64>();
        }
        ((loss / n as f64) as f32, (log_std / (n * ad) as f64) as f32)
    }
}

impl OffPolicyAgent for Bc {
    fn update(&mut self, batch: &Batch, _rng: &mut Rng) -> UpdateStats {
        let (loss, log_std) = self.nll(batch);
        self.actor
            .backward(&mut self.tape, &self.d_out, Some(&mut self.grad), None);
        self.adam.step(self.actor.params_mut(), &self.grad);
        UpdateStats {
            actor_loss: Some(loss),
            // The policy's mean log std, where SAC logs its entropy.
            entropy: Some(log_std),
            ..Default::default()
        }
    }
}

impl Agent for Bc {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.actor,
            PolicyHead::SquashedGaussian {
                log_std_min: self.cfg.log_std_min,
                log_std_max: self.cfg.log_std_max,
            },
        )
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.actor)?;
        self.adam.visit("actor.adam", v)
    }

    fn flops_per_update(&self, batch: usize) -> f64 {
        // The actor's forward, and its backward with weight gradients.
        3.0 * (self.actor.spec().forward_flops_per_sample() * batch) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(obs: &[f32], act: &[f32], od: usize, ad: usize) -> Batch {
        let n = obs.len() / od;
        let mut b = Batch::new();
        b.obs = DMatrix::from_column_slice(od, n, obs);
        b.action = DMatrix::from_column_slice(ad, n, act);
        b
    }

    fn bc(od: usize, ad: usize, lr: f32) -> Bc {
        let agent: AgentConfig =
            toml::from_str(&format!("algo = \"bc\"\nhidden = [16]\nactor_lr = {lr}")).unwrap();
        Bc::new(od, ad, &agent, &BcConfig::default(), &mut Rng::new(1))
    }

    /// The gradient is the negative log-likelihood's, by finite differences.
    #[test]
    fn the_gradient_is_the_likelihoods() {
        let mut m = bc(3, 2, 1e-3);
        let mut rng = Rng::new(2);
        let obs: Vec<f32> = (0..3 * 8).map(|_| rng.normal_f32()).collect();
        let act: Vec<f32> = (0..2 * 8).map(|_| rng.uniform_f32(-0.95, 0.95)).collect();
        let b = batch(&obs, &act, 3, 2);
        m.nll(&b);
        m.actor
            .backward(&mut m.tape, &m.d_out, Some(&mut m.grad), None);
        let grad = m.grad.clone();
        let h = 2e-3f32;
        for (p, &g) in grad.iter().enumerate() {
            let x0 = m.actor.params()[p];
            m.actor.params_mut()[p] = x0 + h;
            let (lp, _) = m.nll(&b);
            m.actor.params_mut()[p] = x0 - h;
            let (lm, _) = m.nll(&b);
            m.actor.params_mut()[p] = x0;
            let fd = (lp - lm) / (2.0 * h);
            assert!(
                (fd - g).abs() < 2e-3 + 2e-2 * g.abs(),
                "param {p}: finite difference {fd}, backward {g}"
            );
        }
    }

    /// On an expert whose action is a known function of the state plus
    /// noise, a = tanh(0.8 s + 0.3 eps), the fit recovers the mean and the
    /// spread: the maximum-likelihood squashed Gaussian.
    #[test]
    fn cloning_recovers_the_experts_policy() {
        let mut m = bc(1, 1, 3e-3);
        let mut rng = Rng::new(3);
        let (mut obs, mut act) = (Vec::new(), Vec::new());
        for _ in 0..4000 {
            let s = rng.uniform_f32(-1.0, 1.0);
            obs.push(s);
            act.push((0.8 * s + 0.3 * rng.normal_f32()).tanh());
        }
        for step in 0..3000 {
            let k = (step * 64) % 4000;
            let end = (k + 64).min(4000);
            let b = batch(&obs[k..end], &act[k..end], 1, 1);
            m.update(&b, &mut rng);
        }
        let probe = batch(&[-0.5, 0.0, 0.5], &[0.0, 0.0, 0.0], 1, 1);
        let out = m.actor.forward(&mut m.tape, &probe.obs).clone();
        for (j, s) in [-0.5f32, 0.0, 0.5].iter().enumerate() {
            let (mu, ls) = (out[(0, j)], out[(1, j)]);
            assert!((mu - 0.8 * s).abs() < 0.05, "mean at {s}: {mu}");
            assert!((ls.exp() - 0.3).abs() < 0.03, "std at {s}: {}", ls.exp());
        }
    }
}
