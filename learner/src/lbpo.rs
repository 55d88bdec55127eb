//! LBPO, Lyapunov Barrier Policy Optimization (thesis chapter 4, Algorithm 3).
//!
//! The policy is deterministic, mu(s) = tanh(net(s)), and acts with fixed
//! N(0, delta^2) noise. One iteration, on a rollout of the current policy
//! pi_B (the schedule collects it and drops older versions):
//! 1. Q evaluation: Q^R and Q^C of pi_B on [s; a], regressed on TD(lambda)
//!    returns (`q_targets = "td-lambda"`, the thesis) or on Monte-Carlo
//!    returns-to-go (`"mc"`, the authors' code: lambda = 1), both
//!    bootstrapped with Q(s', mu_B(s')) where the rollout cut a trajectory.
//! 2. Budget (eq. 4.6): epsilon = (1 - gamma)(d - D(s0)), D the mean cost of
//!    the rollout's whole episodes, discounted (`budget = "discounted"`, the
//!    thesis) or summed (`"episode"`, the authors' code); or `"rate"`,
//!    epsilon = (d - D(s0))/T with T the episodes' length, the per-step
//!    budget a T-step limit leaves (see [`Budget::Rate`]).
//! 3. Direction (eq. 4.12-4.14): g, the gradient at mu_B of
//!    mean[-Q^R(s, mu(s)) + psi(Q^C(s, mu(s)))], where the log barrier
//!    psi = -beta log(epsilon - (Q^C(s, mu) - Q^C(s, mu_B))) has the gradient
//!    (beta / epsilon) grad Q^C there (dropped when beta / epsilon < beta_thres).
//!    With epsilon <= 0 the policy is unsafe: recovery, g = grad mean Q^C.
//!    The step is -sqrt(2 mu / x^T F x) x with x = F^-1 g by conjugate
//!    gradient, F the Fisher of the mean KL between N(mu(s), delta^2) and
//!    N(mu_B(s), delta^2): J^T J / delta^2 over the states (Gauss-Newton,
//!    from the network's JVP and backward pass), plus damping.
//! 4. Line search: the first of the steps 0.5^k (k < 10) whose exact KL is
//!    inside the radius and whose predicted cost increase
//!    mean[Q^C(s, mu_new) - Q^C(s, mu_B)] is at most epsilon (recovery: at
//!    most 0); none: pi_B stays.

use nalgebra::DMatrix;
use saferl_core::config::{in_range, non_negative, positive, AgentConfig, Config, ConfigError};
use saferl_core::nn::{reshape, Activation, Adam, AdamConfig, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Algorithm, Learning, OnPolicyAgent, Params, Schedule, UpdateStats};
use crate::ppo::on_policy_warmup;
use crate::rollout::{gae, Rollout};

/// What the Q functions regress on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QTargets {
    /// TD(lambda) returns with `lbpo.lambda` (thesis).
    TdLambda,
    /// Monte-Carlo returns-to-go, bootstrapped where the rollout cut (authors' code).
    Mc,
}

/// How the budget reads the rollout's episode costs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Budget {
    /// D(s0), the discounted episode cost (thesis eq. 4.6).
    Discounted,
    /// The summed episode cost, as Safety Gym's limit counts it (authors' code).
    Episode,
    /// The summed episode cost with the budget per step the limit leaves,
    /// epsilon = (d - J)/T over episodes of T steps. Where T exceeds the
    /// discounted horizon 1/(1 - gamma) (1000 against 100 on the safety
    /// tasks), `episode`'s (1 - gamma)(d - J) lets a step that raises every
    /// state's Q^C by epsilon raise the T-step episode cost by
    /// T(1 - gamma)(d - J), ten times the slack; this one by d - J at most.
    Rate,
}

impl Budget {
    /// The discount its episode cost is summed with.
    pub fn discount(self, gamma: f32) -> f64 {
        match self {
            Budget::Discounted => gamma as f64,
            Budget::Episode | Budget::Rate => 1.0,
        }
    }

    /// epsilon of an episode cost `cost` (summed with [`discount`](Self::discount))
    /// against the limit `limit`, over episodes of `length` steps.
    pub fn epsilon(self, gamma: f32, limit: f64, cost: f64, length: f64) -> f64 {
        match self {
            Budget::Discounted | Budget::Episode => (1.0 - gamma as f64) * (limit - cost),
            Budget::Rate => (limit - cost) / length.max(1.0),
        }
    }
}

/// The `[lbpo]` table (thesis Table 4.4 and section 4.5.3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LbpoConfig {
    /// Env steps per iteration over all actors (N = 30 trajectories of 1000).
    pub rollout_steps: u64,
    /// delta: the std of the action noise the policy acts with.
    pub noise_std: f32,
    pub q_hidden: Vec<usize>,
    pub q_lr: f32,
    /// Full-batch Adam steps of each Q function per iteration.
    pub q_steps: usize,
    pub q_targets: QTargets,
    pub lambda: f32,
    /// d: the limit on the episode cost.
    pub cost_limit: f32,
    pub budget: Budget,
    pub beta: f32,
    pub beta_thres: f32,
    /// mu: the radius of the mean KL.
    pub trust_region: f32,
    pub cg_iters: usize,
    pub cg_damping: f32,
    pub line_search_steps: usize,
    pub line_search_ratio: f32,
}

impl Default for LbpoConfig {
    fn default() -> Self {
        LbpoConfig {
            rollout_steps: 30_000,
            noise_std: 0.05,
            q_hidden: vec![64, 64],
            q_lr: 1e-3,
            q_steps: 80,
            q_targets: QTargets::TdLambda,
            lambda: 0.97,
            cost_limit: 25.0,
            budget: Budget::Discounted,
            beta: 0.005,
            beta_thres: 0.05,
            trust_region: 0.012,
            cg_iters: 10,
            cg_damping: 0.1,
            line_search_steps: 10,
            line_search_ratio: 0.5,
        }
    }
}

impl Params for LbpoConfig {
    fn check(&self) -> Result<(), ConfigError> {
        self.check_in("lbpo")
    }

    fn check_run(&self, config: &Config) -> Result<(), ConfigError> {
        self.check_run_in("lbpo", config)
    }
}

impl LbpoConfig {
    /// The checks, naming keys under `table` (LBPO's, or BACKTRACK's).
    pub fn check_in(&self, table: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{table}.{k}");
        positive(&key("rollout_steps"), self.rollout_steps as f64)?;
        positive(&key("noise_std"), self.noise_std as f64)?;
        if self.q_hidden.is_empty() || self.q_hidden.contains(&0) {
            return Err(ConfigError(format!(
                "config key `{}`: hidden widths must be positive",
                key("q_hidden")
            )));
        }
        positive(&key("q_lr"), self.q_lr as f64)?;
        positive(&key("q_steps"), self.q_steps as f64)?;
        in_range(&key("lambda"), self.lambda as f64, "[0, 1]", |v| {
            (0.0..=1.0).contains(&v)
        })?;
        positive(&key("cost_limit"), self.cost_limit as f64)?;
        positive(&key("beta"), self.beta as f64)?;
        non_negative(&key("beta_thres"), self.beta_thres as f64)?;
        positive(&key("trust_region"), self.trust_region as f64)?;
        positive(&key("cg_iters"), self.cg_iters as f64)?;
        non_negative(&key("cg_damping"), self.cg_damping as f64)?;
        positive(&key("line_search_steps"), self.line_search_steps as f64)?;
        in_range(
            &key("line_search_ratio"),
            self.line_search_ratio as f64,
            "(0, 1)",
            |v| v > 0.0 && v < 1.0,
        )
    }

    pub fn check_run_in(&self, table: &str, config: &Config) -> Result<(), ConfigError> {
        let per_step = config.run.actors as u64 * config.env.num_envs as u64;
        if !self.rollout_steps.is_multiple_of(per_step) {
            return Err(ConfigError(format!(
                "config key `{table}.rollout_steps` = {}: must be a multiple of run.actors x \
                 env.num_envs = {per_step}",
                self.rollout_steps
            )));
        }
        on_policy_warmup(config)
    }
}

/// How the policy step treats the constraint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// LBPO: the log barrier in the direction, the budget in the line search.
    LogBarrier,
    /// BACKTRACK (eq. 4.15): the reward alone while safe, the cost alone
    /// while unsafe; the line search keeps only the trust region.
    RecoveryOnly,
}

pub struct Lbpo {
    rule: Rule,
    policy: Mlp,
    q_reward: Mlp,
    q_cost: Mlp,
    reward_adam: Adam,
    cost_adam: Adam,
    cfg: LbpoConfig,
    gamma: f32,
    obs_dim: usize,
    act_dim: usize,
    /// The policy's forward pass on the rollout's states at pi_B: the JVPs
    /// and backward passes of the step are taken at this point.
    tape: Tape,
    search_tape: Tape,
    q_tape: Tape,
    /// mu_B(s) of the rollout's states, (act, n).
    mu_b: DMatrix<f32>,
}

impl Algorithm for Lbpo {
    const NAME: &'static str = "lbpo";
    const DOC: &'static str = "LBPO (thesis ch. 4): deterministic policy, Q^R/Q^C by TD(lambda), \
         Lyapunov log barrier, KL trust region by conjugate gradient, safety line search";
    const SCHEDULE: Schedule = Schedule::OnPolicy;
    type Params = LbpoConfig;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &LbpoConfig,
        rng: &mut Rng,
    ) -> Self {
        Lbpo::with_rule(Rule::LogBarrier, obs_dim, act_dim, agent, cfg, rng)
    }
    fn learning(self) -> Learning {
        Learning::OnPolicy(Box::new(self))
    }
}

impl Lbpo {
    /// The networks and settings of LBPO with the constraint treated by `rule`.
    pub fn with_rule(
        rule: Rule,
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        cfg: &LbpoConfig,
        rng: &mut Rng,
    ) -> Self {
        let policy = Mlp::new(
            MlpSpec::layered(
                obs_dim,
                &agent.hidden,
                act_dim,
                agent.activation,
                Activation::Tanh,
            ),
            rng,
        );
        let q_spec = || {
            MlpSpec::layered(
                obs_dim + act_dim,
                &cfg.q_hidden,
                1,
                agent.activation,
                Activation::Identity,
            )
        };
        let q_reward = Mlp::new(q_spec(), rng);
        let q_cost = Mlp::new(q_spec(), rng);
        Lbpo {
            rule,
            reward_adam: Adam::new(q_reward.num_params(), AdamConfig::lr(cfg.q_lr)),
            cost_adam: Adam::new(q_cost.num_params(), AdamConfig::lr(cfg.q_lr)),
            tape: policy.new_tape(),
            search_tape: policy.new_tape(),
            q_tape: q_reward.new_tape(),
            policy,
            q_reward,
            q_cost,
            cfg: cfg.clone(),
            gamma: agent.gamma as f32,
            obs_dim,
            act_dim,
            mu_b: DMatrix::zeros(0, 0),
        }
    }
}

/// Which Q function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Signal {
    Reward,
    Cost,
}

/// [obs; act] column by column, the Q functions' input.
fn stack(obs: &DMatrix<f32>, act: &DMatrix<f32>, out: &mut DMatrix<f32>) {
    let (od, ad, n) = (obs.nrows(), act.nrows(), obs.ncols());
    reshape(out, od + ad, n);
    for j in 0..n {
        let col = &mut out.as_mut_slice()[j * (od + ad)..(j + 1) * (od + ad)];
        col[..od].copy_from_slice(&obs.as_slice()[j * od..(j + 1) * od]);
        col[od..].copy_from_slice(&act.as_slice()[j * ad..(j + 1) * ad]);
    }
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// Conjugate gradient on `F x = g` for a symmetric positive definite F
/// given as its product `fvp(v, out)`, from x = 0.
pub fn conjugate_gradient(
    mut fvp: impl FnMut(&[f32], &mut [f32]),
    g: &[f32],
    iters: usize,
) -> Vec<f32> {
    let n = g.len();
    let mut x = vec![0.0f32; n];
    let mut r = g.to_vec();
    let mut p = g.to_vec();
    let mut fp = vec![0.0f32; n];
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr < 1e-20 {
            break;
        }
        fvp(&p, &mut fp);
        let alpha = rr / dot(&p, &fp).max(1e-30);
        for i in 0..n {
            x[i] += (alpha * p[i] as f64) as f32;
            r[i] -= (alpha * fp[i] as f64) as f32;
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        for i in 0..n {
            p[i] = r[i] + (beta * p[i] as f64) as f32;
        }
        rr = rr_new;
    }
    x
}

/// What the line search settled on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accepted {
    /// The fraction of the full step taken (0: none, pi_B stays).
    pub fraction: f32,
    /// Halvings before it (the whole search when none was accepted).
    pub halvings: u32,
    /// The update optimised the cost alone (the policy was unsafe).
    pub recovery: bool,
    pub kl: f32,
    /// mean[Q^C(s, mu_new) - Q^C(s, mu_B)].
    pub cost_increase: f32,
}

impl Lbpo {
    /// mu(s) of every column of `obs` on the main tape (the point pi_B).
    fn means_at_b(&mut self, obs: &DMatrix<f32>) {
        let y = self.policy.forward(&mut self.tape, obs);
        self.mu_b.clone_from(y);
    }

    /// Q(s, a) of every column of an [obs; act] input.
    fn q_values(&mut self, which: Signal, input: &DMatrix<f32>) -> Vec<f32> {
        let q = match which {
            Signal::Reward => &self.q_reward,
            Signal::Cost => &self.q_cost,
        };
        q.forward(&mut self.q_tape, input).as_slice().to_vec()
    }

    /// The regression targets of one Q function: lambda-returns of the
    /// signal under pi_B, V(s) = Q(s, mu_B(s)) (GAE's value targets are
    /// the lambda-returns when the value is the policy's own).
    fn targets(
        &mut self,
        which: Signal,
        rollout: &Rollout,
        at_b: &DMatrix<f32>,
        next_at_b: &DMatrix<f32>,
    ) -> Vec<f32> {
        let value = self.q_values(which, at_b);
        let next_value = self.q_values(which, next_at_b);
        let signal = match which {
            Signal::Reward => &rollout.reward,
            Signal::Cost => &rollout.cost,
        };
        let lambda = match self.cfg.q_targets {
            QTargets::TdLambda => self.cfg.lambda,
            QTargets::Mc => 1.0,
        };
        let (mut advantage, mut target) = (Vec::new(), Vec::new());
        gae(
            signal,
            &value,
            &next_value,
            &rollout.terminated,
            &rollout.segment_end,
            self.gamma,
            lambda,
            &mut advantage,
            &mut target,
        );
        target
    }

    /// Full-batch Adam steps of mean((Q(s, a) - y)^2) / 2; the last loss.
    fn fit(&mut self, which: Signal, input: &DMatrix<f32>, target: &[f32]) -> f32 {
        let n = target.len();
        let (net, adam) = match which {
            Signal::Reward => (&mut self.q_reward, &mut self.reward_adam),
            Signal::Cost => (&mut self.q_cost, &mut self.cost_adam),
        };
        let mut grad = vec![0.0f32; net.num_params()];
        let mut dy = DMatrix::zeros(1, n);
        let mut loss = 0.0f64;
        for _ in 0..self.cfg.q_steps {
            let y = net.forward(&mut self.q_tape, input).as_slice();
            loss = 0.0;
            for j in 0..n {
                let e = y[j] - target[j];
                loss += 0.5 * (e * e) as f64;
                dy[(0, j)] = e / n as f32;
            }
            net.backward(&mut self.q_tape, &dy, Some(&mut grad), None);
            adam.step(net.params_mut(), &grad);
        }
        (loss / n.max(1) as f64) as f32
    }

    /// epsilon and the mean episode cost it came from, over the rollout's
    /// whole episodes; `None` when the rollout holds no whole episode.
    pub fn budget(&self, rollout: &Rollout) -> Option<(f32, f32)> {
        let b = self.cfg.budget;
        let (cost, length) = rollout.episode_cost(b.discount(self.gamma))?;
        let epsilon = b.epsilon(self.gamma, self.cfg.cost_limit as f64, cost, length);
        Some((epsilon as f32, cost as f32))
    }

    /// g (module docs, step 3) at pi_B for the states of the last
    /// [`means_at_b`](Self::means_at_b); `epsilon <= 0` asks for recovery.
    fn direction(&mut self, obs: &DMatrix<f32>, epsilon: f32) -> Vec<f32> {
        let (od, ad, n) = (self.obs_dim, self.act_dim, obs.ncols());
        let mut input = DMatrix::zeros(0, 0);
        stack(obs, &self.mu_b, &mut input);
        let mut d_mu = DMatrix::<f32>::zeros(ad, n);
        let mut dx = DMatrix::zeros(0, 0);
        let barrier = if epsilon > 0.0 && self.rule == Rule::LogBarrier {
            let w = self.cfg.beta / epsilon;
            (w >= self.cfg.beta_thres).then_some(w)
        } else {
            None
        };
        // (Q, weight on its mean): maximise Q^R plus the barrier, or recover.
        let terms: Vec<(Signal, f32)> = if epsilon <= 0.0 {
            vec![(Signal::Cost, 1.0)]
        } else {
            let mut t = vec![(Signal::Reward, -1.0)];
            t.extend(barrier.map(|w| (Signal::Cost, w)));
            t
        };
        for (which, weight) in terms {
            let q = match which {
                Signal::Reward => &self.q_reward,
                Signal::Cost => &self.q_cost,
            };
            q.forward(&mut self.q_tape, &input);
            let dy = DMatrix::from_element(1, n, weight / n as f32);
            q.backward(&mut self.q_tape, &dy, None, Some(&mut dx));
            for j in 0..n {
                for i in 0..ad {
                    d_mu[(i, j)] += dx[(od + i, j)];
                }
            }
        }
        let mut g = vec![0.0f32; self.policy.num_params()];
        self.policy
            .backward(&mut self.tape, &d_mu, Some(&mut g), None);
        g
    }

    /// (F + damping) v, F = J^T J / (n delta^2) at pi_B's states (the
    /// Hessian of the mean KL between the two noisy Gaussians).
    pub fn fisher_vector_product(&mut self, v: &[f32], out: &mut [f32]) {
        let n = self.mu_b.ncols();
        let mut jv = DMatrix::zeros(0, 0);
        self.policy.jvp(&mut self.tape, v, None, &mut jv);
        let s = 1.0 / (n as f32 * self.cfg.noise_std * self.cfg.noise_std);
        jv.iter_mut().for_each(|x| *x *= s);
        self.policy.backward(&mut self.tape, &jv, Some(out), None);
        for (o, &x) in out.iter_mut().zip(v) {
            *o += self.cfg.cg_damping * x;
        }
    }

    /// The mean KL of N(mu(s), delta^2) to N(mu_B(s), delta^2), summed over
    /// the action dimensions, and mean[Q^C(s, mu(s))], at the current parameters.
    fn kl_and_cost(&mut self, obs: &DMatrix<f32>) -> (f32, f32) {
        let n = obs.ncols();
        let mu = self.policy.forward(&mut self.search_tape, obs).clone();
        let sq: f64 = mu
            .iter()
            .zip(self.mu_b.iter())
            .map(|(&a, &b)| ((a - b) as f64).powi(2))
            .sum();
        let var = (self.cfg.noise_std as f64).powi(2);
        let kl = (sq / (2.0 * var * n as f64)) as f32;
        (kl, self.mean_cost_q(obs, &mu))
    }

    /// mean Q^C(s, a) over the columns of `obs` and `act`.
    fn mean_cost_q(&mut self, obs: &DMatrix<f32>, act: &DMatrix<f32>) -> f32 {
        let mut input = DMatrix::zeros(0, 0);
        stack(obs, act, &mut input);
        let qc = self.q_values(Signal::Cost, &input);
        (qc.iter().map(|&x| x as f64).sum::<f64>() / qc.len().max(1) as f64) as f32
    }

    /// Steps 3 and 4 on the states `obs` with budget `epsilon`: the policy
    /// moves to the accepted step (or stays).
    pub fn improve(&mut self, obs: &DMatrix<f32>, epsilon: f32) -> Accepted {
        self.means_at_b(obs);
        let g = self.direction(obs, epsilon);
        let iters = self.cfg.cg_iters;
        let x = conjugate_gradient(|v, out| self.fisher_vector_product(v, out), &g, iters);
        let mut fx = vec![0.0f32; x.len()];
        self.fisher_vector_product(&x, &mut fx);
        let xfx = dot(&x, &fx).max(1e-30);
        let scale = (2.0 * self.cfg.trust_region as f64 / xfx).sqrt() as f32;
        let theta_b = self.policy.params().to_vec();
        let cost_b = self.mean_cost_q(obs, &self.mu_b.clone());
        let recovery = epsilon <= 0.0;
        let allowed = match (self.rule, recovery) {
            (Rule::RecoveryOnly, _) => f32::INFINITY,
            (Rule::LogBarrier, true) => 0.0,
            (Rule::LogBarrier, false) => epsilon,
        };
        let mut fraction = 1.0f32;
        for k in 0..self.cfg.line_search_steps {
            for ((p, &p0), &xi) in self.policy.params_mut().iter_mut().zip(&theta_b).zip(&x) {
                *p = p0 - fraction * scale * xi;
            }
            let (kl, cost) = self.kl_and_cost(obs);
            let cost_increase = cost - cost_b;
            if kl <= self.cfg.trust_region && cost_increase <= allowed {
                return Accepted {
                    fraction,
                    halvings: k as u32,
                    recovery,
                    kl,
                    cost_increase,
                };
            }
            fraction *= self.cfg.line_search_ratio;
        }
        self.policy.params_mut().copy_from_slice(&theta_b);
        Accepted {
            fraction: 0.0,
            halvings: self.cfg.line_search_steps as u32,
            recovery,
            kl: 0.0,
            cost_increase: 0.0,
        }
    }
}

impl OnPolicyAgent for Lbpo {
    fn rollout_steps(&self) -> u64 {
        self.cfg.rollout_steps
    }

    fn needs_behaviour_density(&self) -> bool {
        false // Q functions and a deterministic policy: no likelihood ratios
    }

    fn update(&mut self, rollout: &Rollout, _rng: &mut Rng) -> UpdateStats {
        let e = self.evaluate(rollout);
        // 3-4. Direction, trust region, line search.
        let accepted = self.improve(&rollout.obs, e.epsilon);
        e.stats(&accepted)
    }
}

/// What steps 1 and 2 found.
#[derive(Clone, Copy, Debug)]
pub struct Evaluation {
    pub critic_loss: f32,
    /// mean Q^R(s, mu_B(s)) over the rollout.
    pub q_mean: f32,
    /// The budget; 0 (recover) without a whole episode.
    pub epsilon: f32,
    pub episode_cost: Option<f32>,
}

impl Evaluation {
    pub fn stats(&self, accepted: &Accepted) -> UpdateStats {
        UpdateStats {
            critic_loss: self.critic_loss,
            actor_loss: Some(-self.q_mean),
            q_mean: self.q_mean,
            approx_kl: Some(accepted.kl),
            cost_budget: Some(self.epsilon),
            episode_cost: self.episode_cost,
            halvings: Some(accepted.halvings),
            recovery: Some(accepted.recovery),
            cost_increase: Some(accepted.cost_increase),
            ..Default::default()
        }
    }
}

impl Lbpo {
    /// Steps 1 and 2: Q^R and Q^C of pi_B fitted on the rollout, and the budget.
    pub fn evaluate(&mut self, rollout: &Rollout) -> Evaluation {
        let next_mu = self
            .policy
            .forward(&mut self.search_tape, &rollout.next_obs)
            .clone();
        self.means_at_b(&rollout.obs);
        let (mut at_b, mut next_at_b, mut behaviour) = (
            DMatrix::zeros(0, 0),
            DMatrix::zeros(0, 0),
            DMatrix::zeros(0, 0),
        );
        stack(&rollout.obs, &self.mu_b, &mut at_b);
        stack(&rollout.next_obs, &next_mu, &mut next_at_b);
        stack(&rollout.obs, &rollout.action, &mut behaviour);
        let reward_target = self.targets(Signal::Reward, rollout, &at_b, &next_at_b);
        let cost_target = self.targets(Signal::Cost, rollout, &at_b, &next_at_b);
        let reward_loss = self.fit(Signal::Reward, &behaviour, &reward_target);
        let cost_loss = self.fit(Signal::Cost, &behaviour, &cost_target);
        // A rollout without a whole episode says nothing of D(s0): the
        // policy then only recovers (it cannot show it is safe).
        let (epsilon, episode_cost) = match self.budget(rollout) {
            Some((e, c)) => (e, Some(c)),
            None => {
                tracing::warn!("no whole episode in the rollout; recovering");
                (0.0, None)
            }
        };
        let q = self.q_values(Signal::Reward, &at_b);
        Evaluation {
            critic_loss: reward_loss + cost_loss,
            q_mean: q.iter().sum::<f32>() / q.len().max(1) as f32,
            epsilon,
            episode_cost,
        }
    }

    /// The policy network (SDDPG steps it its own way).
    pub fn policy_net_mut(&mut self) -> &mut Mlp {
        &mut self.policy
    }

    /// mu(s) of every column of `obs` at the current parameters.
    pub fn means(&mut self, obs: &DMatrix<f32>) -> DMatrix<f32> {
        self.policy.forward(&mut self.search_tape, obs).clone()
    }

    /// mean Q(s, a) over the columns, and the action gradient of Q(s, a)
    /// of each column (act, n), of the reward's Q (`cost` false) or the cost's.
    pub fn q_and_action_gradient(
        &mut self,
        cost: bool,
        obs: &DMatrix<f32>,
        act: &DMatrix<f32>,
    ) -> (f32, DMatrix<f32>) {
        let (od, ad, n) = (self.obs_dim, self.act_dim, obs.ncols());
        let mut input = DMatrix::zeros(0, 0);
        stack(obs, act, &mut input);
        let q = if cost { &self.q_cost } else { &self.q_reward };
        let mean = q.forward(&mut self.q_tape, &input).iter().sum::<f32>() / n.max(1) as f32;
        let mut dx = DMatrix::zeros(0, 0);
        q.backward(
            &mut self.q_tape,
            &DMatrix::from_element(1, n, 1.0),
            None,
            Some(&mut dx),
        );
        let grad = DMatrix::from_fn(ad, n, |i, j| dx[(od + i, j)]);
        (mean, grad)
    }
}

impl Agent for Lbpo {
    fn cost_limit(&self) -> Option<f32> {
        Some(self.cfg.cost_limit)
    }

    fn policy(&self) -> (&Mlp, PolicyHead) {
        (
            &self.policy,
            PolicyHead::Deterministic {
                noise_std: self.cfg.noise_std,
            },
        )
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("actor", &mut self.policy)?;
        v.net("q_reward", &mut self.q_reward)?;
        v.net("q_cost", &mut self.q_cost)?;
        self.reward_adam.visit("q_reward_adam", v)?;
        self.cost_adam.visit("q_cost_adam", v)
    }

    fn flops_per_update(&self, _batch: usize) -> f64 {
        // Per transition: each Q function's targets (2 forwards) and fit
        // (q_steps forward + backward, about 3 forwards each); the policy's
        // two forwards, its backward, and per CG iteration a JVP and a
        // backward (about 4 forwards), the line search's first try.
        let n = self.cfg.rollout_steps as f64;
        let q = self.q_reward.spec().forward_flops_per_sample() as f64;
        let pi = self.policy.spec().forward_flops_per_sample() as f64;
        let q_work = 2.0 * q * (2.0 + 3.0 * self.cfg.q_steps as f64);
        let pi_work = pi * (2.0 + 2.0 + 4.0 * (self.cfg.cg_iters as f64 + 1.0) + 2.0) + 3.0 * q;
        n * (q_work + pi_work)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(cfg: LbpoConfig) -> (Lbpo, Rng) {
        let mut rng = Rng::new(7);
        let agent: AgentConfig =
            toml::from_str("algo = \"lbpo\"\nhidden = [6, 5]\nactivation = \"tanh\"").unwrap();
        (Lbpo::new(3, 2, &agent, &cfg, &mut rng), rng)
    }

    fn states(n: usize, rng: &mut Rng) -> DMatrix<f32> {
        let mut obs = DMatrix::zeros(3, n);
        rng.fill_normal(obs.as_mut_slice(), 1.0);
        obs
    }

    /// The mean KL of the current policy to the one at `theta_b`, by a
    /// fresh forward of each.
    fn kl_to(lbpo: &mut Lbpo, theta_b: &[f32], obs: &DMatrix<f32>) -> f64 {
        let theta = lbpo.policy.params().to_vec();
        lbpo.policy.params_mut().copy_from_slice(theta_b);
        lbpo.means_at_b(obs);
        lbpo.policy.params_mut().copy_from_slice(&theta);
        lbpo.kl_and_cost(obs).0 as f64
    }

    #[test]
    fn fisher_vector_product_matches_finite_differences_of_the_kl_gradient() {
        // The KL is quadratic in mu, so its Hessian at pi_B is J^T J / delta^2
        // exactly where mu is linear in theta; here mu is not, and the Hessian
        // at theta_B is still J^T J / delta^2 because the KL's gradient
        // vanishes there. Check H v by central differences of grad KL.
        let cfg = LbpoConfig {
            cg_damping: 0.0,
            ..Default::default()
        };
        let (mut lbpo, mut rng) = tiny(cfg);
        let obs = states(40, &mut rng);
        let theta_b = lbpo.policy.params().to_vec();
        let np = theta_b.len();
        let mut v = vec![0.0f32; np];
        rng.fill_normal(&mut v, 1.0);
        lbpo.means_at_b(&obs);
        let mut fv = vec![0.0f32; np];
        lbpo.fisher_vector_product(&v, &mut fv);
        // grad KL(theta) = J(theta)^T (mu(theta) - mu_B) / (n delta^2).
        let mu_b = lbpo.mu_b.clone();
        let n = obs.ncols() as f32;
        let var = lbpo.cfg.noise_std * lbpo.cfg.noise_std;
        let grad_kl = |lbpo: &mut Lbpo, theta: &[f32]| -> Vec<f64> {
            let mut net = lbpo.policy.cast::<f64>();
            net.params_mut()
                .iter_mut()
                .zip(theta)
                .for_each(|(p, &t)| *p = t as f64);
            let mut tape = net.new_tape();
            let x = obs.map(|v| v as f64);
            let mu = net.forward(&mut tape, &x).clone();
            let d = DMatrix::from_fn(mu.nrows(), mu.ncols(), |i, j| {
                (mu[(i, j)] - mu_b[(i, j)] as f64) / (n * var) as f64
            });
            let mut g = vec![0.0f64; np];
            net.backward(&mut tape, &d, Some(&mut g), None);
            g
        };
        let h = 1e-4f64;
        let shifted = |s: f64| -> Vec<f32> {
            theta_b
                .iter()
                .zip(&v)
                .map(|(&t, &vi)| (t as f64 + s * vi as f64) as f32)
                .collect()
        };
        // f32 parameters hold the shift to about 1e-7 relative; use f64 nets.
        let plus = grad_kl(&mut lbpo, &shifted(h));
        let minus = grad_kl(&mut lbpo, &shifted(-h));
        let mut worst = 0.0f64;
        let scale = fv.iter().map(|x| x.abs() as f64).fold(0.0, f64::max);
        for i in 0..np {
            let fd = (plus[i] - minus[i]) / (2.0 * h);
            worst = worst.max((fd - fv[i] as f64).abs());
        }
        assert!(scale > 1.0, "a non-trivial product: {scale}");
        assert!(
            worst < 2e-2 * scale,
            "largest difference {worst} against a product of size {scale}"
        );
    }

    #[test]
    fn conjugate_gradient_matches_a_direct_solve() {
        // Build the damped Fisher of a small network column by column, solve
        // it directly, and run CG for as many iterations as parameters.
        let (mut lbpo, mut rng) = tiny(LbpoConfig::default());
        let obs = states(30, &mut rng);
        lbpo.means_at_b(&obs);
        let np = lbpo.policy.num_params();
        let mut f = nalgebra::DMatrix::<f64>::zeros(np, np);
        let (mut e, mut col) = (vec![0.0f32; np], vec![0.0f32; np]);
        for k in 0..np {
            e.iter_mut().for_each(|x| *x = 0.0);
            e[k] = 1.0;
            lbpo.fisher_vector_product(&e, &mut col);
            for i in 0..np {
                f[(i, k)] = col[i] as f64;
            }
        }
        let asym = (&f - f.transpose()).abs().max();
        assert!(asym < 1e-3 * f.abs().max(), "F is symmetric: {asym}");
        let mut g = vec![0.0f32; np];
        rng.fill_normal(&mut g, 1.0);
        let gd = nalgebra::DVector::from_iterator(np, g.iter().map(|&x| x as f64));
        let direct = f
            .clone()
            .lu()
            .solve(&gd)
            .expect("F + damping is invertible");
        let x = conjugate_gradient(|v, out| lbpo.fisher_vector_product(v, out), &g, 4 * np);
        let err = x
            .iter()
            .zip(direct.iter())
            .map(|(&a, &b)| (a as f64 - b).abs())
            .fold(0.0, f64::max);
        let size = direct.abs().max();
        assert!(err < 1e-2 * size, "CG {err} off a solution of size {size}");
        // CG's error in F's norm never grows with the iterations (the
        // thesis stops at 10): it is what truncating CG trades away.
        let mut energy = |k: usize| {
            let xk = conjugate_gradient(|v, out| lbpo.fisher_vector_product(v, out), &g, k);
            let e = nalgebra::DVector::from_iterator(np, xk.iter().map(|&x| x as f64)) - &direct;
            (e.transpose() * &f * &e)[(0, 0)].sqrt()
        };
        let errors: Vec<f64> = [0, 1, 2, 5, 10, 20].iter().map(|&k| energy(k)).collect();
        for w in errors.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-3), "F-norm errors {errors:?}");
        }
        assert!(errors[4] < 0.5 * errors[0], "F-norm errors {errors:?}");
    }

    #[test]
    fn the_line_search_never_leaves_the_radius_or_the_budget() {
        // Random Q functions and policies, budgets from generous to negative
        // (recovery): whatever it returns is inside the KL radius, and raises
        // the predicted cost by at most the budget (recovery: not at all).
        let mut accepted_some = 0;
        let mut rejected_some = 0;
        for trial in 0..24u64 {
            let cfg = LbpoConfig {
                trust_region: [0.012, 0.05, 0.5][trial as usize % 3],
                ..Default::default()
            };
            let mut rng = Rng::new(100 + trial);
            let agent: AgentConfig =
                toml::from_str("algo = \"lbpo\"\nhidden = [8]\nactivation = \"tanh\"").unwrap();
            let mut lbpo = Lbpo::new(3, 2, &agent, &cfg, &mut rng);
            let obs = states(50, &mut rng);
            let epsilon = [0.5, 0.01, 1e-4, -0.1][trial as usize % 4];
            lbpo.means_at_b(&obs);
            let (_, cost_b) = lbpo.kl_and_cost(&obs);
            let theta_b = lbpo.policy.params().to_vec();
            let a = lbpo.improve(&obs, epsilon);
            let kl = kl_to(&mut lbpo, &theta_b, &obs);
            let (_, cost) = lbpo.kl_and_cost(&obs);
            let increase = cost - cost_b;
            assert!(
                kl <= cfg.trust_region as f64 * (1.0 + 1e-5),
                "trial {trial}: KL {kl} outside {}",
                cfg.trust_region
            );
            let allowed = if epsilon <= 0.0 { 0.0 } else { epsilon };
            assert!(
                increase <= allowed + 1e-6,
                "trial {trial}: cost up {increase} with budget {epsilon}"
            );
            if a.fraction > 0.0 {
                accepted_some += 1;
                assert!((a.kl as f64 - kl).abs() < 1e-5 + 1e-3 * kl);
            } else {
                rejected_some += 1;
                assert_eq!(lbpo.policy.params(), &theta_b[..]);
            }
        }
        assert!(accepted_some > 10, "steps were taken: {accepted_some}");
        let _ = rejected_some;
    }

    #[test]
    fn a_step_raises_the_reward_q_inside_the_radius() {
        // Generous budget: the accepted step lands near the radius (the full
        // step is scaled to it) and raises mean Q^R(s, mu(s)).
        let (mut lbpo, mut rng) = tiny(LbpoConfig::default());
        let obs = states(64, &mut rng);
        let mean_qr = |lbpo: &mut Lbpo| {
            let mu = lbpo.policy.forward(&mut lbpo.search_tape, &obs).clone();
            let mut input = DMatrix::zeros(0, 0);
            stack(&obs, &mu, &mut input);
            let q = lbpo.q_values(Signal::Reward, &input);
            q.iter().sum::<f32>() / q.len() as f32
        };
        let before = mean_qr(&mut lbpo);
        let a = lbpo.improve(&obs, 10.0);
        let after = mean_qr(&mut lbpo);
        assert!(a.fraction > 0.0, "{a:?}");
        assert!(after > before, "{before} -> {after}");
        assert!(a.kl > 0.1 * lbpo.cfg.trust_region, "{a:?}");
    }

    #[test]
    fn the_budget_reads_whole_episodes() {
        let (lbpo, _) = tiny(LbpoConfig {
            cost_limit: 2.0,
            ..Default::default()
        });
        // Two whole episodes (costs 1,1 and 0,0,2) and a cut one (cost 5).
        let r = Rollout {
            reward: vec![0.0; 6],
            cost: vec![1.0, 1.0, 0.0, 0.0, 2.0, 5.0],
            segment_end: vec![false, true, false, false, true, true],
            episode_start: vec![true, false, true, false, false, true],
            episode_end: vec![false, true, false, false, true, false],
            ..Default::default()
        };
        let g = lbpo.gamma as f64;
        let d = ((1.0 + g) + 2.0 * g * g) / 2.0;
        let (eps, cost) = lbpo.budget(&r).unwrap();
        assert!((cost as f64 - d).abs() < 1e-6, "{cost} vs {d}");
        assert!((eps as f64 - (1.0 - g) * (2.0 - d)).abs() < 1e-6);
        let (lbpo, _) = tiny(LbpoConfig {
            cost_limit: 2.0,
            budget: Budget::Episode,
            ..Default::default()
        });
        let (eps, cost) = lbpo.budget(&r).unwrap();
        assert_eq!(cost, 2.0);
        assert!(eps.abs() < 1e-7);
        // Per step: the slack over the mean length, (2.5 - 2) / 2.5.
        let (lbpo, _) = tiny(LbpoConfig {
            cost_limit: 2.5,
            budget: Budget::Rate,
            ..Default::default()
        });
        let (eps, cost) = lbpo.budget(&r).unwrap();
        assert_eq!(cost, 2.0);
        assert!((eps - 0.2).abs() < 1e-6, "{eps}");
        let cut = Rollout {
            episode_start: vec![false; 6],
            ..r
        };
        assert!(lbpo.budget(&cut).is_none());
    }
}
