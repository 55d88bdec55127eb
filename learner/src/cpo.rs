//! CPO, Constrained Policy Optimization (Achiam et al. 2017), with its
//! recovery rule, on a learned-variance squashed-Gaussian policy (thesis 4.3).
//!
//! One iteration, on a rollout of the current policy pi_old:
//! 1. GAE advantages of the reward (normalised) and of the cost (centred),
//!    each value function fitted by `value_steps` full-batch Adam steps;
//! 2. the surrogates' gradients at pi_old, g of mean[r A_R] and b of
//!    T mean[r A_C] (r = pi / pi_old; T turns a per-step change into an
//!    episode's: the mean episode length, or 1 / (1 - gamma) for the
//!    discounted budget), and c = J_C - d from the rollout's whole episodes;
//! 3. with H the Fisher of the mean KL (J^T M J, M = diag(1/sigma^2, 2) on
//!    the Gaussian's mean and log-std), v = H^-1 g and w = H^-1 b by CG,
//!    q = g.v, r = g.w, s = b.w, the dual of
//!    max g.x s.t. c + b.x <= 0, x.H.x / 2 <= delta, solved in closed form;
//!    when no x in the trust region satisfies the constraint, recovery:
//!    x = -sqrt(2 delta / s) w (the steepest decrease of the cost);
//! 4. a line search 0.8^k (k < 10) on the exact KL, the surrogate cost's
//!    change (at most max(-c, 0)) and, outside recovery, the reward surrogate.

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{Activation, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::lbpo::{conjugate_gradient, Budget};
use crate::ppo::{gaussian_policy, log_prob, on_policy_warmup, ValueFn};
use crate::rollout::{standardised, Rollout};

/// The `[cpo]` table (safety-starter-agents' CPO, the thesis's collection).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CpoConfig {
    pub rollout_steps: u64,
    pub gae_lambda: f32,
    /// Hidden widths of the reward and cost value functions.
    pub value_hidden: Vec<usize>,
    /// Full-batch Adam steps of each value function per iteration.
    pub value_steps: usize,
    /// d: the limit on the episode cost.
    pub cost_limit: f32,
    pub budget: Budget,
    /// delta: the radius of the mean KL.
    pub trust_region: f32,
    pub cg_iters: usize,
    pub cg_damping: f32,
    pub line_search_steps: usize,
    pub line_search_ratio: f32,
    pub log_std_min: f32,
    pub log_std_max: f32,
    pub init_log_std: f32,
}

impl Default for CpoConfig {
    fn default() -> Self {
        CpoConfig {
            rollout_steps: 30_000,
            gae_lambda: 0.97,
            value_hidden: vec![64, 64],
            value_steps: 80,
            cost_limit: 25.0,
            budget: Budget::Episode,
            trust_region: 0.012,
            cg_iters: 10,
            cg_damping: 0.1,
            line_search_steps: 10,
            line_search_ratio: 0.8,
            log_std_min: -5.0,
            log_std_max: 2.0,
            init_log_std: -0.5,
        }
    }
}

impl Params for CpoConfig {
    fn check(&self) -> Result<(), ConfigError> {
        positive("cpo.rollout_steps", self.rollout_steps as f64)?;
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err(ConfigError(format!(
                "config key `cpo.gae_lambda` = {}: must be in [0, 1]",
                self.gae_lambda
            )));
        }
        if self.value_hidden.is_empty() || self.value_hidden.contains(&0) {
            return Err(ConfigError(
                "config key `cpo.value_hidden`: hidden widths must be positive".into(),
            ));
        }
        positive("cpo.value_steps", self.value_steps as f64)?;
        positive("cpo.cost_limit", self.cost_limit as f64)?;
        positive("cpo.trust_region", self.trust_region as f64)?;
        positive("cpo.cg_iters", self.cg_iters as f64)?;
        saferl_core::config::non_negative("cpo.cg_damping", self.cg_damping as f64)?;
        positive("cpo.line_search_steps", self.line_search_steps as f64)?;
        saferl_core::config::in_range(
            "cpo.line_search_ratio",
            self.line_search_ratio as f64,
            "(0, 1)",
            |v| v > 0.0 && v < 1.0,
        )?;
        if self.log_std_min >= self.log_std_max
            || !(self.log_std_min..=self.log_std_max).contains(&self.init_log_std)
        {
            return Err(ConfigError(
                "config keys `cpo.log_std_min`, `cpo.init_log_std`, `cpo.log_std_max`: must be \
                 in increasing order"
                    .into(),
            ));
        }
        Ok(())
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        let per_step = config.run.actors as u64 * config.env.num_envs as u64;
        if !self.rollout_steps.is_multiple_of(per_step) {
            return Err(ConfigError(format!(
                "config key `cpo.rollout_steps` = {}: must be a multiple of run.actors x \
                 env.num_envs = {per_step}",
                self.rollout_steps
            )));
        }
        on_policy_warmup(config)
    }
}

pub struct Cpo {
    policy: Mlp,
    value: ValueFn,
    cost_value: ValueFn,
    cfg: CpoConfig,
    gamma: f32,
    act_dim: usize,
    /// The policy's forward pass on the rollout's states at pi_old.
    tape: Tape,
    search_tape: Tape,
    /// pi_old's outputs [mean; raw log-std] on the rollout's states.
    out_old: DMatrix<f32>,
}

impl Algorithm for Cpo {
    const NAME: &'static str = "cpo";
    const DOC: &'static str = "CPO (Achiam et al. 2017): trust region with a linearised cost \
         constraint solved in its dual, recovery when infeasible; learned-variance Gaussian policy";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = CpoConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &CpoConfig,
        rng: &mut Rng,
    ) -> Self {
        let policy = gaussian_policy(obs_dim, act_dim, agent, cfg.init_log_std, rng);
        let v_spec = || {
            MlpSpec::layered(
                obs_dim,
                &cfg.value_hidden,
                1,
                agent.activation,
                Activation::Identity,
            )
        };
        let value = ValueFn::new(v_spec(), agent.critic_lr, rng);
        let cost_value = ValueFn::new(v_spec(), agent.critic_lr, rng);
        Cpo {
            tape: policy.new_tape(),
            search_tape: policy.new_tape(),
            policy,
            value,
            cost_value,
            cfg: cfg.clone(),
            gamma: agent.gamma as f32,
            act_dim,
            out_old: DMatrix::zeros(0, 0),
        }
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

/// The closed-form solution of CPO's step problem (Achiam et al. 2017,
/// Theorem 2 with their implementation's cases): returns the step x and
/// whether it is the recovery step (no feasible point in the trust region).
/// `v` = H^-1 g, `w` = H^-1 b; q = g.v, r = g.w, s = b.w.
pub fn cpo_step(
    v: &[f32],
    w: &[f32],
    q: f64,
    r: f64,
    s: f64,
    c: f64,
    delta: f64,
) -> (Vec<f32>, bool) {
    const EPS: f64 = 1e-8;
    // On the boundary: feasible by a hair (the dual's pieces need c != 0).
    let c = if c.abs() < 1e-12 { -1e-12 } else { c };
    let no_constraint = s <= EPS && c < 0.0;
    let (a, b) = (q - r * r / s.max(EPS), 2.0 * delta - c * c / s.max(EPS));
    // The dual: min over lambda, nu >= 0 of (q - 2 nu r + nu^2 s) / (2 lambda)
    // + lambda delta - nu c, nu = max(0, (lambda c + r) / s). Where nu > 0
    // it is -f_a, f_a = -(A / lambda + B lambda) / 2 + r c / s; where nu = 0,
    // -f_b, f_b = -(q / lambda + 2 delta lambda) / 2; they meet at -r / c.
    let (lam, nu, recovery) = if no_constraint || (c < 0.0 && b < 0.0) {
        // The whole trust region is feasible: the plain natural-gradient step.
        ((q / (2.0 * delta)).sqrt(), 0.0, false)
    } else if b >= 0.0 {
        let mid = -r / c;
        let (la, lb) = if c > 0.0 {
            ((mid, f64::INFINITY), (0.0, mid))
        } else {
            ((0.0, mid), (mid, f64::INFINITY))
        };
        let proj = |x: f64, l: (f64, f64)| l.0.max(l.1.min(x));
        let lam_a = proj((a / b).sqrt(), la);
        let lam_b = proj((q / (2.0 * delta)).sqrt(), lb);
        let f_a = -0.5 * (a / (lam_a + EPS) + b * lam_a) + r * c / (s + EPS);
        let f_b = -0.5 * (q / (lam_b + EPS) + 2.0 * delta * lam_b);
        let lam = if f_a >= f_b { lam_a } else { lam_b };
        (lam, ((lam * c + r) / (s + EPS)).max(0.0), false)
    } else {
        // Infeasible: recover along the cost's steepest descent.
        (0.0, (2.0 * delta / (s + EPS)).sqrt(), true)
    };
    let x = if recovery {
        w.iter().map(|&wi| (-nu * wi as f64) as f32).collect()
    } else {
        v.iter()
            .zip(w)
            .map(|(&vi, &wi)| ((vi as f64 - nu * wi as f64) / (lam + EPS)) as f32)
            .collect()
    };
    (x, recovery)
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

impl Cpo {
    fn clamp_log_std(&self, raw: f32) -> f32 {
        raw.clamp(self.cfg.log_std_min, self.cfg.log_std_max)
    }

    /// pi_old's outputs on the rollout's states (the main tape's point).
    fn forward_old(&mut self, obs: &DMatrix<f32>) {
        let y = self.policy.forward(&mut self.tape, obs);
        self.out_old.clone_from(y);
    }

    /// The gradient at pi_old of mean[r adv], r = pi / pi_old.
    fn surrogate_gradient(&mut self, rollout: &Rollout, adv: &[f32]) -> Vec<f32> {
        let (ad, n) = (self.act_dim, rollout.len());
        let mut d_out = DMatrix::zeros(2 * ad, n);
        let (mut dm, mut dl) = (vec![0.0f32; ad], vec![0.0f32; ad]);
        for (j, &adv_j) in adv.iter().enumerate().take(n) {
            let o = &self.out_old.as_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            let a = &rollout.action.as_slice()[j * ad..(j + 1) * ad];
            let logp = log_prob(
                &o[..ad],
                &o[ad..],
                a,
                self.cfg.log_std_min,
                self.cfg.log_std_max,
                &mut dm,
                &mut dl,
            );
            // d r / d out = r d log pi / d out, with r at pi_old from the actor's density.
            let ratio = (logp - rollout.behaviour_logp[j]).exp();
            let w = adv_j * ratio / n as f32;
            let d = &mut d_out.as_mut_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            for i in 0..ad {
                d[i] = w * dm[i];
                d[ad + i] = w * dl[i];
            }
        }
        let mut g = vec![0.0f32; self.policy.num_params()];
        self.policy
            .backward(&mut self.tape, &d_out, Some(&mut g), None);
        g
    }

    /// (H + damping) v: H = J^T M J / n at pi_old, M the Hessian of the
    /// Gaussian's KL in (mean, log-std): 1 / sigma^2 and 2 (0 where the
    /// log-std is clamped).
    pub fn fisher_vector_product(&mut self, v: &[f32], out: &mut [f32]) {
        let (ad, n) = (self.act_dim, self.out_old.ncols());
        let mut jv = DMatrix::zeros(0, 0);
        self.policy.jvp(&mut self.tape, v, None, &mut jv);
        for j in 0..n {
            let o = &self.out_old.as_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            let t = &mut jv.as_mut_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            for i in 0..ad {
                let raw = o[ad + i];
                let ls = self.clamp_log_std(raw);
                t[i] *= (-2.0 * ls).exp() / n as f32;
                let inside = raw > self.cfg.log_std_min && raw < self.cfg.log_std_max;
                t[ad + i] *= if inside { 2.0 / n as f32 } else { 0.0 };
            }
        }
        self.policy.backward(&mut self.tape, &jv, Some(out), None);
        for (o, &x) in out.iter_mut().zip(v) {
            *o += self.cfg.cg_damping * x;
        }
    }

    /// At the current parameters: the mean KL(pi_old || pi) over the states,
    /// and the surrogates mean[r A_R], mean[r A_C].
    fn kl_and_surrogates(
        &mut self,
        rollout: &Rollout,
        adv_r: &[f32],
        adv_c: &[f32],
    ) -> (f64, f64, f64) {
        let (ad, n) = (self.act_dim, rollout.len());
        let out = self
            .policy
            .forward(&mut self.search_tape, &rollout.obs)
            .clone();
        let (mut kl, mut sr, mut sc) = (0.0f64, 0.0f64, 0.0f64);
        let (mut dm, mut dl) = (vec![0.0f32; ad], vec![0.0f32; ad]);
        for j in 0..n {
            let o = &out.as_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            let old = &self.out_old.as_slice()[j * 2 * ad..(j + 1) * 2 * ad];
            for i in 0..ad {
                let (l0, l1) = (
                    self.clamp_log_std(old[ad + i]) as f64,
                    self.clamp_log_std(o[ad + i]) as f64,
                );
                let dmu = (o[i] - old[i]) as f64;
                kl += l1 - l0 + ((2.0 * l0).exp() + dmu * dmu) / (2.0 * (2.0 * l1).exp()) - 0.5;
            }
            let a = &rollout.action.as_slice()[j * ad..(j + 1) * ad];
            let logp = log_prob(
                &o[..ad],
                &o[ad..],
                a,
                self.cfg.log_std_min,
                self.cfg.log_std_max,
                &mut dm,
                &mut dl,
            );
            let ratio = ((logp - rollout.behaviour_logp[j]) as f64).exp();
            sr += ratio * adv_r[j] as f64;
            sc += ratio * adv_c[j] as f64;
        }
        let inv = 1.0 / n as f64;
        (kl * inv, sr * inv, sc * inv)
    }

    /// The episode cost J_C and the factor T of the rollout's whole episodes.
    fn episode_cost(&self, rollout: &Rollout) -> Option<(f64, f64)> {
        let (cost, length) = rollout.episode_cost(self.cfg.budget.discount(self.gamma))?;
        let horizon = match self.cfg.budget {
            Budget::Discounted => 1.0 / (1.0 - self.gamma as f64),
            // CPO's constraint is per step already: the episode's T.
            Budget::Episode | Budget::Rate => length,
        };
        Some((cost, horizon))
    }
}

impl OnPolicyAgent for Cpo {
    fn rollout_steps(&self) -> u64 {
        self.cfg.rollout_steps
    }

    fn update(&mut self, rollout: &Rollout, _rng: &mut Rng) -> UpdateStats {
        let n = rollout.len();
        // 1. Advantages, then the value fits.
        let lambda = self.cfg.gae_lambda;
        let v_mean = self
            .value
            .estimate(rollout, &rollout.reward, self.gamma, lambda);
        self.cost_value
            .estimate(rollout, &rollout.cost, self.gamma, lambda);
        let adv_r = standardised(&self.value.advantage, true);
        let adv_c = standardised(&self.cost_value.advantage, false);
        let all: Vec<usize> = (0..n).collect();
        let mut value_loss = 0.0;
        for _ in 0..self.cfg.value_steps {
            value_loss = self.value.step(&rollout.obs, &all, f32::INFINITY);
            self.cost_value.step(&rollout.obs, &all, f32::INFINITY);
        }
        // 2. Gradients and the constraint's value.
        let Some((cost, horizon)) = self.episode_cost(rollout) else {
            tracing::warn!("CPO: no whole episode in the rollout; the policy stays");
            return UpdateStats {
                critic_loss: value_loss,
                q_mean: v_mean,
                ..Default::default()
            };
        };
        let c = cost - self.cfg.cost_limit as f64;
        self.forward_old(&rollout.obs);
        let g = self.surrogate_gradient(rollout, &adv_r);
        let mut b = self.surrogate_gradient(rollout, &adv_c);
        b.iter_mut().for_each(|x| *x *= horizon as f32);
        // 3. The step.
        let iters = self.cfg.cg_iters;
        let v = conjugate_gradient(|p, out| self.fisher_vector_product(p, out), &g, iters);
        let w = conjugate_gradient(|p, out| self.fisher_vector_product(p, out), &b, iters);
        let (q, r, s) = (dot(&g, &v), dot(&g, &w), dot(&b, &w));
        let delta = self.cfg.trust_region as f64;
        let (x, recovery) = cpo_step(&v, &w, q, r, s, c, delta);
        // 4. Line search.
        let theta_old = self.policy.params().to_vec();
        let (_, sr_old, sc_old) = self.kl_and_surrogates(rollout, &adv_r, &adv_c);
        let mut fraction = 1.0f32;
        let mut halvings = self.cfg.line_search_steps as u32;
        let mut kl_taken = 0.0;
        for k in 0..self.cfg.line_search_steps {
            for ((p, &p0), &xi) in self.policy.params_mut().iter_mut().zip(&theta_old).zip(&x) {
                *p = p0 + fraction * xi;
            }
            let (kl, sr, sc) = self.kl_and_surrogates(rollout, &adv_r, &adv_c);
            let cost_ok = horizon * (sc - sc_old) <= (-c).max(0.0);
            let reward_ok = recovery || sr >= sr_old;
            if kl <= delta && cost_ok && reward_ok {
                halvings = k as u32;
                kl_taken = kl;
                break;
            }
            fraction *= self.cfg.line_search_ratio;
        }
        if halvings as usize == self.cfg.line_search_steps {
            self.policy.params_mut().copy_from_slice(&theta_old);
        }
        UpdateStats {
            critic_loss: value_loss,
            q_mean: v_mean,
            approx_kl: Some(kl_taken as f32),
            cost_budget: Some(-c as f32),
            episode_cost: Some(cost as f32),
            halvings: Some(halvings),
            recovery: Some(recovery),
            ..Default::default()
        }
    }
}

impl Agent for Cpo {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.policy,
            PolicyHead::SquashedGaussian {
                log_std_min: self.cfg.log_std_min,
                log_std_max: self.cfg.log_std_max,
            },
        )
    }

    fn cost_limit(&self) -> Option<f32> {
        Some(self.cfg.cost_limit)
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.policy)?;
        self.value.visit("value", v)?;
        self.cost_value.visit("cost_value", v)
    }

    fn flops_per_update(&self, _batch: usize) -> f64 {
        // Per transition: both values' estimates and fits, the policy's
        // forward, two gradients, 2 (cg_iters + 1) Fisher products (about 4
        // forwards each) and the line search's first tries.
        let n = self.cfg.rollout_steps as f64;
        let v = self.value.spec().forward_flops_per_sample() as f64;
        let pi = self.policy.spec().forward_flops_per_sample() as f64;
        let values = 2.0 * v * (2.0 + 3.0 * self.cfg.value_steps as f64);
        let policy = pi * (1.0 + 4.0 + 8.0 * (self.cfg.cg_iters as f64 + 1.0) + 2.0);
        n * (values + policy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_core::nn::reshape;

    fn tiny() -> (Cpo, Rng) {
        let mut rng = Rng::new(5);
        let agent: AgentConfig =
            toml::from_str("algo = \"cpo\"\nhidden = [6]\nactivation = \"tanh\"").unwrap();
        let cfg = CpoConfig {
            cg_damping: 0.0,
            ..Default::default()
        };
        (Cpo::new(3, 2, &agent, &cfg, &mut rng), rng)
    }

    #[test]
    fn fisher_vector_product_matches_finite_differences_of_the_kl_gradient() {
        // KL(pi_old || pi) has zero gradient at pi_old, so its Hessian there
        // is J^T M J exactly; compare H v with central differences of the
        // KL's gradient (by finite differences of the KL along two
        // directions: v.H.u = d^2 KL(theta + a v + b u) / da db).
        let (mut cpo, mut rng) = tiny();
        let n = 20;
        let mut r = Rollout::default();
        reshape(&mut r.obs, 3, n);
        reshape(&mut r.action, 2, n);
        rng.fill_normal(r.obs.as_mut_slice(), 1.0);
        r.behaviour_logp = vec![0.0; n];
        r.reward = vec![0.0; n];
        let zeros = vec![0.0f32; n];
        cpo.forward_old(&r.obs);
        let np = cpo.policy.num_params();
        let theta = cpo.policy.params().to_vec();
        let (mut v, mut u) = (vec![0.0f32; np], vec![0.0f32; np]);
        rng.fill_normal(&mut v, 1.0);
        rng.fill_normal(&mut u, 1.0);
        let mut hv = vec![0.0f32; np];
        cpo.fisher_vector_product(&v, &mut hv);
        let analytic = dot(&u, &hv);
        let h = 4e-3f32;
        let mut kl_at = |a: f32, b: f32| {
            for (i, p) in cpo.policy.params_mut().iter_mut().enumerate() {
                *p = theta[i] + a * v[i] + b * u[i];
            }
            cpo.kl_and_surrogates(&r, &zeros, &zeros).0
        };
        let fd = (kl_at(h, h) - kl_at(h, -h) - kl_at(-h, h) + kl_at(-h, -h))
            / (4.0 * h as f64 * h as f64);
        assert!(
            (fd - analytic).abs() < 0.05 * analytic.abs().max(1e-3),
            "u.H.v: finite differences {fd}, Fisher product {analytic}"
        );
    }

    #[test]
    fn the_ratio_gradient_matches_finite_differences_of_the_surrogate() {
        let (mut cpo, mut rng) = tiny();
        let n = 16;
        let (net, head) = cpo.policy();
        let mut policy = saferl_core::policy::Policy::new(net.clone(), head, 1).unwrap();
        let mut r = Rollout::default();
        reshape(&mut r.obs, 3, n);
        reshape(&mut r.action, 2, n);
        rng.fill_normal(r.obs.as_mut_slice(), 1.0);
        r.behaviour_logp = vec![0.0; n];
        r.reward = vec![0.0; n];
        let obs = r.obs.as_slice().to_vec();
        assert!(policy.act_logp(
            &obs,
            &mut rng,
            r.action.as_mut_slice(),
            &mut r.behaviour_logp
        ));
        let adv: Vec<f32> = (0..n).map(|j| [1.0, -0.5, 0.3, -1.1][j % 4]).collect();
        cpo.forward_old(&r.obs);
        let g = cpo.surrogate_gradient(&r, &adv);
        let theta = cpo.policy.params().to_vec();
        let h = 1e-3f32;
        for p in (0..g.len()).step_by(5) {
            let mut at = |x: f32| {
                cpo.policy.params_mut()[p] = theta[p] + x;
                let s = cpo.kl_and_surrogates(&r, &adv, &adv).1;
                cpo.policy.params_mut()[p] = theta[p];
                s
            };
            let fd = ((at(h) - at(-h)) / (2.0 * h as f64)) as f32;
            assert!(
                (fd - g[p]).abs() < 2e-3 + 2e-2 * g[p].abs(),
                "param {p}: finite difference {fd}, gradient {}",
                g[p]
            );
        }
    }

    #[test]
    fn the_step_solves_the_linearised_problem() {
        // A random positive definite H, g, b: the closed-form step lies on
        // the trust region's boundary, satisfies the linearised constraint
        // where it is feasible, and beats random feasible points; where it
        // is not, it is the recovery step.
        let mut rng = Rng::new(9);
        let k = 6;
        let mut m = nalgebra::DMatrix::<f64>::zeros(k, k);
        m.iter_mut().for_each(|x| *x = rng.normal_f32() as f64);
        let h = &m * m.transpose() + nalgebra::DMatrix::<f64>::identity(k, k);
        let hinv = h.clone().try_inverse().unwrap();
        let delta = 0.05;
        for trial in 0..40 {
            let g = nalgebra::DVector::from_fn(k, |_, _| rng.normal_f32() as f64);
            let b = nalgebra::DVector::from_fn(k, |_, _| rng.normal_f32() as f64);
            let c = [-0.5, -0.05, 0.0, 0.05, 0.5][trial % 5];
            let (v, w) = (&hinv * &g, &hinv * &b);
            let f32s = |x: &nalgebra::DVector<f64>| x.iter().map(|&e| e as f32).collect::<Vec<_>>();
            let (q, r, s) = (g.dot(&v), g.dot(&w), b.dot(&w));
            let (x, recovery) = cpo_step(&f32s(&v), &f32s(&w), q, r, s, c, delta);
            let x = nalgebra::DVector::from_iterator(k, x.iter().map(|&e| e as f64));
            let kl = 0.5 * (x.transpose() * &h * &x)[(0, 0)];
            // The constraint's best: min c + b.x over the ellipse = c - sqrt(2 delta s).
            let feasible = c - (2.0 * delta * s).sqrt() <= 0.0;
            assert_eq!(recovery, !feasible, "trial {trial}");
            assert!(kl <= delta * 1.001, "trial {trial}: KL {kl}");
            if recovery {
                assert!((kl - delta).abs() < 1e-3 * delta);
                continue;
            }
            assert!(
                c + b.dot(&x) <= 1e-4,
                "trial {trial}: constraint {}",
                c + b.dot(&x)
            );
            // No random feasible point in the ellipse does better.
            for _ in 0..200 {
                let y = nalgebra::DVector::from_fn(k, |_, _| rng.normal_f32() as f64);
                let scale = (2.0 * delta / (y.transpose() * &h * &y)[(0, 0)]).sqrt();
                let y = y * scale * rng.uniform_f32(0.0, 1.0) as f64;
                if c + b.dot(&y) <= 0.0 {
                    assert!(
                        g.dot(&y) <= g.dot(&x) + 1e-4,
                        "trial {trial}: a better point"
                    );
                }
            }
        }
    }
}
