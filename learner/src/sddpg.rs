//! SDDPG with the a-projection (Chow et al. 2019), as the thesis ran it
//! (section 4.4, 4.5.3): LBPO's collection and Q evaluation, then
//! 1. while unsafe (epsilon <= 0), LBPO's recovery: minimise Q^C in the trust region;
//! 2. else a DDPG step: `policy_steps` Adam steps on mean[-Q^R(s, mu(s))];
//! 3. the a-projection of each new action onto the linearised Lyapunov
//!    constraint around pi_B: with g = grad_a Q^C(s, mu_B(s)),
//!    a_safe = a - max(0, (g.(a - mu_B(s)) - epsilon) / g.g) g,
//!    the nearest action with g.(a - mu_B(s)) <= epsilon;
//! 4. behaviour cloning of the projected actions into the network
//!    (`bc_steps` full-batch Adam steps, lr `bc_lr`: the distillation);
//! 5. a line search in parameter space, theta_B + 0.5^k (theta - theta_B),
//!    to the first point with mean[Q^C(s, mu(s)) - Q^C(s, mu_B(s))] <= epsilon
//!    (none: pi_B stays).

use nalgebra::DMatrix;
use saferl_core::config::{positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{Adam, AdamConfig, Mlp};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::lbpo::{Accepted, Budget, Lbpo, LbpoConfig, QTargets, Rule};
use crate::rollout::Rollout;

/// The `[sddpg]` table: LBPO's evaluation and recovery keys, and the
/// projection's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SddpgConfig {
    pub rollout_steps: u64,
    pub noise_std: f32,
    pub q_hidden: Vec<usize>,
    pub q_lr: f32,
    pub q_steps: usize,
    pub q_targets: QTargets,
    pub lambda: f32,
    pub cost_limit: f32,
    pub budget: Budget,
    /// The recovery's trust region (LBPO's).
    pub trust_region: f32,
    /// Adam steps of the DDPG objective per iteration, and their rate
    /// (thesis Table 4.4's policy learning rate).
    pub policy_steps: usize,
    pub policy_lr: f32,
    /// The distillation (thesis 4.5.3: 100 iterations at 1e-3).
    pub bc_steps: usize,
    pub bc_lr: f32,
    pub line_search_steps: usize,
    pub line_search_ratio: f32,
}

impl Default for SddpgConfig {
    fn default() -> Self {
        let l = LbpoConfig::default();
        SddpgConfig {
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
            policy_steps: 10,
            policy_lr: 3e-4,
            bc_steps: 100,
            bc_lr: 1e-3,
            line_search_steps: l.line_search_steps,
            line_search_ratio: l.line_search_ratio,
        }
    }
}

impl SddpgConfig {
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
            line_search_steps: self.line_search_steps,
            line_search_ratio: self.line_search_ratio,
            ..LbpoConfig::default()
        }
    }
}

impl Params for SddpgConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.lbpo().check_in(Sddpg::NAME)?;
        positive("sddpg.policy_steps", self.policy_steps as f64)?;
        positive("sddpg.policy_lr", self.policy_lr as f64)?;
        positive("sddpg.bc_steps", self.bc_steps as f64)?;
        positive("sddpg.bc_lr", self.bc_lr as f64)
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        self.lbpo().check_run_in(Sddpg::NAME, config)
    }
}

pub struct Sddpg {
    lbpo: Lbpo,
    cfg: SddpgConfig,
}

impl Algorithm for Sddpg {
    const NAME: &'static str = "sddpg";
    const DOC: &'static str = "SDDPG with the a-projection (Chow et al. 2019): DDPG step, actions \
         projected onto the linearised Lyapunov constraint, behaviour-cloned, parameter line search";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = SddpgConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &SddpgConfig,
        rng: &mut Rng,
    ) -> Self {
        let lbpo = Lbpo::with_rule(Rule::LogBarrier, obs_dim, act_dim, agent, &cfg.lbpo(), rng);
        Sddpg {
            lbpo,
            cfg: cfg.clone(),
        }
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

/// Step 3 for every column: `a` projected onto g.(a - a_b) <= epsilon,
/// then into the tanh's open range.
pub fn project(
    a: &DMatrix<f32>,
    a_b: &DMatrix<f32>,
    g: &DMatrix<f32>,
    epsilon: f32,
) -> DMatrix<f32> {
    let mut out = a.clone();
    for j in 0..a.ncols() {
        let (gj, aj, bj) = (g.column(j), a.column(j), a_b.column(j));
        let gg = gj.dot(&gj);
        let excess = gj.dot(&(aj - bj)) - epsilon;
        if excess > 0.0 && gg > 1e-12 {
            let lam = excess / gg;
            for i in 0..a.nrows() {
                out[(i, j)] = aj[i] - lam * gj[i];
            }
        }
    }
    let bound = 1.0 - 1e-3;
    out.iter_mut().for_each(|x| *x = x.clamp(-bound, bound));
    out
}

impl Sddpg {
    /// Steps 2-5 with budget `epsilon > 0` on the states `obs`.
    pub fn improve_safely(&mut self, obs: &DMatrix<f32>, epsilon: f32) -> Accepted {
        let n = obs.ncols();
        let theta_b = self.lbpo.policy_net_mut().params().to_vec();
        let mu_b = self.lbpo.means(obs);
        let (cost_b, g_c) = self.lbpo.q_and_action_gradient(true, obs, &mu_b);
        // 2. DDPG.
        let np = theta_b.len();
        let mut adam = Adam::new(np, AdamConfig::lr(self.cfg.policy_lr));
        let mut grad = vec![0.0f32; np];
        let mut tape = self.lbpo.policy_net_mut().new_tape();
        for _ in 0..self.cfg.policy_steps {
            let mu = self.lbpo.policy_net_mut().forward(&mut tape, obs).clone();
            let (_, dq) = self.lbpo.q_and_action_gradient(false, obs, &mu);
            let d = dq.map(|x| -x / n as f32);
            let net = self.lbpo.policy_net_mut();
            net.backward(&mut tape, &d, Some(&mut grad), None);
            adam.step(net.params_mut(), &grad);
        }
        // 3. The a-projection around pi_B.
        let target = project(&self.lbpo.means(obs), &mu_b, &g_c, epsilon);
        // 4. Distillation.
        let mut adam = Adam::new(np, AdamConfig::lr(self.cfg.bc_lr));
        for _ in 0..self.cfg.bc_steps {
            let net = self.lbpo.policy_net_mut();
            let y = net.forward(&mut tape, obs).clone();
            let d = (y - &target).map(|e| e / n as f32);
            net.backward(&mut tape, &d, Some(&mut grad), None);
            adam.step(net.params_mut(), &grad);
        }
        // 5. Line search in parameter space.
        let theta = self.lbpo.policy_net_mut().params().to_vec();
        let mut fraction = 1.0f32;
        for k in 0..self.cfg.line_search_steps {
            for ((p, &t), &t0) in self
                .lbpo
                .policy_net_mut()
                .params_mut()
                .iter_mut()
                .zip(&theta)
                .zip(&theta_b)
            {
                *p = t0 + fraction * (t - t0);
            }
            let mu = self.lbpo.means(obs);
            let (cost, _) = self.lbpo.q_and_action_gradient(true, obs, &mu);
            if cost - cost_b <= epsilon {
                let var = self.cfg.noise_std * self.cfg.noise_std;
                let kl = (&mu - &mu_b).iter().map(|x| x * x).sum::<f32>() / (2.0 * var * n as f32);
                return Accepted {
                    fraction,
                    halvings: k as u32,
                    recovery: false,
                    kl,
                    cost_increase: cost - cost_b,
                };
            }
            fraction *= self.cfg.line_search_ratio;
        }
        self.lbpo
            .policy_net_mut()
            .params_mut()
            .copy_from_slice(&theta_b);
        Accepted {
            fraction: 0.0,
            halvings: self.cfg.line_search_steps as u32,
            recovery: false,
            kl: 0.0,
            cost_increase: 0.0,
        }
    }
}

impl OnPolicyAgent for Sddpg {
    fn rollout_steps(&self) -> u64 {
        self.cfg.rollout_steps
    }
    fn needs_behaviour_density(&self) -> bool {
        false
    }
    fn update(&mut self, rollout: &Rollout, _rng: &mut Rng) -> UpdateStats {
        let e = self.lbpo.evaluate(rollout);
        let accepted = if e.epsilon <= 0.0 {
            self.lbpo.improve(&rollout.obs, e.epsilon) // 1. recovery
        } else {
            self.improve_safely(&rollout.obs, e.epsilon)
        };
        e.stats(&accepted)
    }
}

impl Agent for Sddpg {
    fn policy(&self) -> (&Mlp, PolicyHead) {
        self.lbpo.policy()
    }
    fn cost_limit(&self) -> Option<f32> {
        self.lbpo.cost_limit()
    }
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.lbpo.visit_state(v)
    }
    fn flops_per_update(&self, batch: usize) -> f64 {
        // LBPO's evaluation (about its whole update) plus the policy's
        // DDPG and cloning steps (a forward and backward each, ~3 forwards).
        let n = self.cfg.rollout_steps as f64;
        let pi = self.lbpo.policy().0.spec().forward_flops_per_sample() as f64;
        let steps = (self.cfg.policy_steps + self.cfg.bc_steps) as f64;
        self.lbpo.flops_per_update(batch) + n * pi * 3.0 * steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_projection_is_the_nearest_action_inside_the_linearised_constraint() {
        let mut rng = Rng::new(2);
        let (ad, n) = (3, 200);
        let mut m = |scale: f32| {
            let mut x = DMatrix::zeros(ad, n);
            rng.fill_normal(x.as_mut_slice(), scale);
            x
        };
        // Small actions and gradients: the tanh range's clamp stays out of it.
        let (a, a_b, g) = (m(0.1), m(0.1), m(1.0));
        let eps = 0.05;
        let p = project(&a, &a_b, &g, eps);
        for j in 0..n {
            let (gj, pj, aj, bj) = (g.column(j), p.column(j), a.column(j), a_b.column(j));
            let inside = gj.dot(&(aj - bj)) <= eps;
            if inside {
                assert_eq!(pj, aj, "an action inside stays");
            } else {
                // On the boundary, moved along g only.
                assert!((gj.dot(&(pj - bj)) - eps).abs() < 1e-4);
                let moved = pj - aj;
                let along = moved.dot(&gj) / gj.norm();
                assert!((moved.norm() - along.abs()).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn a_safe_update_never_leaves_the_budget() {
        let agent: AgentConfig =
            toml::from_str("algo = \"sddpg\"\nhidden = [8]\nactivation = \"tanh\"").unwrap();
        let mut moved = 0;
        for seed in 0..12 {
            let mut rng = Rng::new(seed);
            let mut s = Sddpg::new(3, 2, &agent, &SddpgConfig::default(), &mut rng);
            let mut obs = DMatrix::zeros(3, 64);
            rng.fill_normal(obs.as_mut_slice(), 1.0);
            let eps = [1e-3, 1e-2, 0.1][seed as usize % 3];
            let mu_b = s.lbpo.means(&obs);
            let (cost_b, _) = s.lbpo.q_and_action_gradient(true, &obs, &mu_b);
            let a = s.improve_safely(&obs, eps);
            let mu = s.lbpo.means(&obs);
            let (cost, _) = s.lbpo.q_and_action_gradient(true, &obs, &mu);
            assert!(
                cost - cost_b <= eps + 1e-6,
                "seed {seed}: {} > {eps}",
                cost - cost_b
            );
            moved += (a.fraction > 0.0) as usize;
        }
        assert!(moved > 6, "steps were taken: {moved}");
    }
}
