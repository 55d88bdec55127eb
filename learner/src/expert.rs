//! The expert's data for inverse RL and imitation: the states its episodes
//! visit, read from an expert recording (`saferl expert`), or a known
//! state density on a few observation coordinates (`[expert.density]`,
//! thesis section 3.6.1) with states drawn from it for the KL metric.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, Result};
use nalgebra::DMatrix;
use saferl_core::nn::reshape;
use saferl_core::state::StateVisitor;
use saferl_wire::Metrics;

use crate::dynamics::BesideModel;
use crate::replay::{Batch, ReplayBuffer};

use saferl_core::config::{DensityConfig, DensityKind};
use saferl_core::density::{Kde, Target};
use saferl_core::rng::Rng;
use saferl_wire::TransitionBatch;

pub struct Expert {
    /// The dimension of the expert's states: `coords.len()`.
    pub dim: usize,
    /// The observation coordinates its states are made of (all of them for
    /// a recording); rewards and discriminators see only these.
    coords: Vec<usize>,
    /// Every visited state s_1..s_T of every episode, row-major, episode
    /// after episode (a density's draws: one episode).
    states: Vec<f32>,
    /// Episode k's states are rows `starts[k]..starts[k + 1]`.
    starts: Vec<usize>,
    density: Option<ExpertDensity>,
    /// A recording's state-action pairs (s_t, a_t): observations and
    /// actions, row-major (behaviour cloning's data).
    pair_obs: Vec<f32>,
    pair_act: Vec<f32>,
    /// Whether pair k's transition ended the MDP (its next state is
    /// `states` row k).
    pair_terminated: Vec<bool>,
    act_dim: usize,
}

/// A known expert density, and the agent density estimate beside it.
pub struct ExpertDensity {
    pub target: Target,
    /// The Epanechnikov KDE's bandwidth for the agent's states.
    pub bandwidth: f64,
}

/// Bound on log(rho_E / rho_agent) from a density: finite where the
/// target's density underflows.
pub const LOG_RATIO_BOUND: f32 = 50.0;

/// Draws of the target kept per draw tried, at least (else the support
/// misses the target).
const MIN_ACCEPTANCE: usize = 100;

impl ExpertDensity {
    /// The importance weights rho_E / rho_agent at every state of `at`, as
    /// [`Self::log_ratio`].
    pub fn weights(&self, fit: &[f32], at: &[f32], out: &mut Vec<f32>) {
        self.log_ratio(fit, at, out);
        out.iter_mut().for_each(|l| *l = l.exp());
    }

    /// log(rho_E / rho_agent) at every state of `at` (row-major), rho_agent
    /// the KDE of the agent's states `fit`, into `out`.
    pub fn log_ratio(&self, fit: &[f32], at: &[f32], out: &mut Vec<f32>) {
        let dim = self.target.dim();
        let kde = Kde::fit(fit, dim, self.bandwidth);
        out.clear();
        out.extend(at.chunks_exact(dim).map(|s| {
            let l = self.target.log_density(s) - kde.log_density(s);
            (l as f32).clamp(-LOG_RATIO_BOUND, LOG_RATIO_BOUND)
        }));
    }
}

impl Expert {
    /// The episodes of `batches` (by actor and episode id, in order), the
    /// next states of their transitions; only the first `max` episodes if given.
    pub fn from_batches(batches: &[TransitionBatch], max: Option<usize>) -> Result<Self, String> {
        let obs_dim = batches
            .first()
            .map(|b| b.obs_dim)
            .ok_or("the expert recording holds no transitions")?;
        let act_dim = batches[0].act_dim;
        // Per episode: its next states, its observations, its actions.
        type Episode = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<bool>);
        let mut episodes: BTreeMap<(u32, u64), Episode> = BTreeMap::new();
        for b in batches {
            if b.obs_dim != obs_dim || b.act_dim != act_dim {
                return Err(format!(
                    "expert transitions disagree on obs_dim/act_dim ({}/{} and {obs_dim}/{act_dim})",
                    b.obs_dim, b.act_dim
                ));
            }
            for (i, &e) in b.episode.iter().enumerate() {
                let (next, obs, act, done) = episodes.entry((b.actor, e)).or_default();
                next.extend_from_slice(&b.next_obs[i * obs_dim..(i + 1) * obs_dim]);
                obs.extend_from_slice(&b.obs[i * obs_dim..(i + 1) * obs_dim]);
                act.extend_from_slice(&b.action[i * act_dim..(i + 1) * act_dim]);
                done.push(b.terminated[i]);
            }
        }
        let take = max.unwrap_or(usize::MAX);
        if take == 0 {
            return Err("config key `expert.trajectories`: must be at least 1".into());
        }
        let (mut states, mut pair_obs, mut pair_act) = (Vec::new(), Vec::new(), Vec::new());
        let mut pair_terminated = Vec::new();
        let mut starts = vec![0];
        for (next, obs, act, done) in episodes.into_values().take(take) {
            states.extend_from_slice(&next);
            pair_obs.extend_from_slice(&obs);
            pair_act.extend_from_slice(&act);
            pair_terminated.extend(done);
            starts.push(states.len() / obs_dim);
        }
        Ok(Expert {
            dim: obs_dim,
            coords: (0..obs_dim).collect(),
            states,
            starts,
            density: None,
            pair_obs,
            pair_act,
            pair_terminated,
            act_dim,
        })
    }

    /// The density `cfg` names, with `cfg.samples` states drawn from it
    /// inside the support (seeded by `seed`).
    pub fn from_density(cfg: &DensityConfig, seed: u64) -> Result<Self, String> {
        let target = match cfg.kind {
            DensityKind::Gaussian | DensityKind::Mixture => Target::Mixture {
                means: cfg.means.clone(),
                std: cfg.std.unwrap_or(1.0),
                weights: if cfg.weights.is_empty() {
                    vec![1.0; cfg.means.len()]
                } else {
                    cfg.weights.clone()
                },
            },
            DensityKind::Uniform => Target::Uniform {
                low: cfg.low.clone(),
                high: cfg.high.clone(),
            },
        };
        let dim = cfg.coords.len();
        let mut rng = Rng::new(seed);
        let mut states = Vec::with_capacity(cfg.samples * dim);
        let mut x = vec![0.0f32; dim];
        let mut tried = 0;
        while states.len() < cfg.samples * dim {
            target.sample(&mut rng, &mut x);
            tried += 1;
            let inside = cfg
                .support_radius
                .is_none_or(|r| x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() <= r * r);
            if inside {
                states.extend_from_slice(&x);
            } else if tried > MIN_ACCEPTANCE * cfg.samples {
                return Err(format!(
                    "config key `expert.density.support_radius`: fewer than 1 in {MIN_ACCEPTANCE} \
                     of the density's draws fall inside it"
                ));
            }
        }
        Ok(Expert {
            dim,
            coords: cfg.coords.clone(),
            states,
            starts: vec![0, cfg.samples],
            density: Some(ExpertDensity {
                target,
                bandwidth: cfg.bandwidth,
            }),
            pair_obs: Vec::new(),
            pair_act: Vec::new(),
            pair_terminated: Vec::new(),
            act_dim: 0,
        })
    }

    /// The known density, for an expert given as one.
    pub fn density(&self) -> Option<&ExpertDensity> {
        self.density.as_ref()
    }

    /// The observation coordinates of the expert's states.
    pub fn coords(&self) -> &[usize] {
        &self.coords
    }

    /// The coordinates to pick out of an `obs_dim` observation, or `None`
    /// where they are the whole observation, in order.
    pub fn projection(&self, obs_dim: usize) -> Option<&[usize]> {
        let whole =
            self.coords.len() == obs_dim && self.coords.iter().enumerate().all(|(i, &c)| i == c);
        (!whole).then_some(self.coords.as_slice())
    }

    pub fn episodes(&self) -> usize {
        self.starts.len() - 1
    }

    pub fn num_states(&self) -> usize {
        self.states.len() / self.dim
    }

    /// Every state of every episode, row-major.
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// Episode `k`'s states, row-major.
    pub fn episode(&self, k: usize) -> &[f32] {
        &self.states[self.starts[k] * self.dim..self.starts[k + 1] * self.dim]
    }

    /// The recorded state-action pairs: how many, and pair `k`'s
    /// observation and action.
    pub fn num_pairs(&self) -> usize {
        self.pair_obs.len().checked_div(self.dim).unwrap_or(0)
    }

    pub fn pair(&self, k: usize) -> (&[f32], &[f32]) {
        let (od, ad) = (self.dim, self.act_dim);
        (
            &self.pair_obs[k * od..(k + 1) * od],
            &self.pair_act[k * ad..(k + 1) * ad],
        )
    }

    /// Pair `k`'s whole transition: (s, a, s', terminated).
    pub fn transition(&self, k: usize) -> (&[f32], &[f32], &[f32], bool) {
        let (s, a) = self.pair(k);
        let od = self.dim;
        (
            s,
            a,
            &self.states[k * od..(k + 1) * od],
            self.pair_terminated[k],
        )
    }

    /// One state drawn uniformly from all the expert's states.
    pub fn sample_state(&self, rng: &mut Rng) -> &[f32] {
        let i = rng.below(self.num_states() as u64) as usize;
        &self.states[i * self.dim..(i + 1) * self.dim]
    }
}

/// Rows `coords` of every column of `x`, into `out` (a minibatch's
/// observations on the expert's coordinates).
pub fn project_columns(x: &DMatrix<f32>, coords: &[usize], out: &mut DMatrix<f32>) {
    let n = x.ncols();
    reshape(out, coords.len(), n);
    for j in 0..n {
        for (i, &c) in coords.iter().enumerate() {
            out[(i, j)] = x[(c, j)];
        }
    }
}

/// The imitation schedule's minibatches: every minibatch the agent is
/// handed has its observations and actions replaced by expert pairs drawn
/// uniformly with replacement.
pub struct ExpertMinibatches {
    expert: Arc<Expert>,
    rng: Rng,
}

/// The stream of the expert minibatches' draws.
pub const EXPERT_STREAM: u64 = 0xB0C1;

impl ExpertMinibatches {
    pub fn new(expert: Arc<Expert>, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        if expert.num_pairs() == 0 {
            return Err(anyhow!(
                "config key `expert.path`: imitation learns from a recording's state-action \
                 pairs (an expert density has none)"
            ));
        }
        if (expert.dim, expert.act_dim) != (obs_dim, act_dim) {
            return Err(anyhow!(
                "the expert's pairs have obs/act dimensions {}/{}; the environment's {obs_dim}/{act_dim}",
                expert.dim,
                expert.act_dim
            ));
        }
        Ok(ExpertMinibatches {
            expert,
            rng: Rng::derive(seed, EXPERT_STREAM),
        })
    }
}

impl BesideModel for ExpertMinibatches {
    fn due(&self, _consumed: u64) -> bool {
        false
    }

    fn train(
        &mut self,
        _data: &ReplayBuffer,
        _policy: (&saferl_core::nn::Mlp, saferl_wire::PolicyHead),
        _consumed: u64,
    ) -> Result<()> {
        Ok(())
    }

    fn progress(&self) -> (u64, Duration) {
        (0, Duration::ZERO)
    }

    fn push_metrics(&self, _m: &mut Metrics) {}

    fn relabel(&mut self, batch: &mut Batch) {
        let n = self.expert.num_pairs() as u64;
        for j in 0..batch.obs.ncols() {
            let (obs, act) = self.expert.pair(self.rng.below(n) as usize);
            batch.obs.column_mut(j).copy_from_slice(obs);
            batch.action.column_mut(j).copy_from_slice(act);
        }
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.rng("expert_minibatches", &mut self.rng)
    }

    fn republish(&self) -> Result<()> {
        Ok(())
    }
}

#[cfg(test)]
pub mod tests {
    use super::*;

    /// An expert density on two coordinates: N(mean, 0.05^2) inside the
    /// disc of radius 0.21 (the reacher fingertip's reach).
    pub fn gaussian_expert(mean: [f64; 2], coords: [usize; 2]) -> Expert {
        let cfg = DensityConfig {
            kind: DensityKind::Gaussian,
            coords: coords.to_vec(),
            means: vec![mean.to_vec()],
            std: Some(0.05),
            weights: vec![],
            low: vec![],
            high: vec![],
            support_radius: Some(0.21),
            samples: 10_000,
            bandwidth: 0.02,
        };
        Expert::from_density(&cfg, 1).unwrap()
    }

    /// `n` points uniform in the disc of radius 0.21, row-major.
    pub fn uniform_disc(n: usize, rng: &mut Rng) -> Vec<f32> {
        let mut out = Vec::with_capacity(2 * n);
        while out.len() < 2 * n {
            let (x, y) = (rng.uniform_f32(-0.21, 0.21), rng.uniform_f32(-0.21, 0.21));
            if x * x + y * y <= 0.21 * 0.21 {
                out.extend([x, y]);
            }
        }
        out
    }

    /// Trajectories of `horizon` states each (2-D) from `states`.
    pub fn trajectories_of(states: &[f32], horizon: usize) -> crate::reward::Trajectories {
        let mut t = crate::reward::Trajectories::new(2, states.len() / (2 * horizon));
        let mut b = TransitionBatch::new(0, 2, 1);
        for (k, s) in states.chunks(2).enumerate() {
            let episode = (k / horizon) as u64;
            let last = k % horizon == horizon - 1;
            b.push(s, &[0.0], 0.0, 0.0, s, false, last, episode, 0);
        }
        t.observe(&b);
        t
    }

    /// The density tests' setting: the expert N((-0.1, 0.05), 0.05^2) on
    /// the reacher's disc, 100 agent trajectories of 30 states uniform on it.
    pub fn density_fixture() -> (Expert, crate::reward::Trajectories, Rng) {
        let expert = gaussian_expert([-0.1, 0.05], [0, 1]);
        let mut rng = Rng::new(4);
        let agent = trajectories_of(&uniform_disc(3000, &mut rng), 30);
        (expert, agent, rng)
    }

    /// Each net's value at the expert density's mean (-0.1, 0.05) and at
    /// the far side of the disc (0.15, -0.1).
    pub fn at_expert_and_far(
        f: &mut dyn FnMut(&nalgebra::DMatrix<f32>, &mut Vec<f32>),
    ) -> (f32, f32) {
        let x = nalgebra::DMatrix::from_column_slice(2, 2, &[-0.1, 0.05, 0.15, -0.1]);
        let mut out = Vec::new();
        f(&x, &mut out);
        (out[0], out[1])
    }

    #[test]
    fn a_density_expert_draws_inside_its_support_or_says_it_cannot() {
        let e = gaussian_expert([-0.21, 0.0], [0, 1]);
        assert_eq!(
            (e.dim, e.num_states(), e.coords()),
            (2, 10_000, &[0, 1][..])
        );
        let r2 = |s: &[f32]| (s[0] * s[0] + s[1] * s[1]) as f64;
        assert!(e.states().chunks(2).all(|s| r2(s) <= 0.21 * 0.21 + 1e-9));
        // About half the Gaussian at the rim is inside: the draws' mean x
        // lies inside the disc, right of the centre.
        let mean_x: f64 = e.states().chunks(2).map(|s| s[0] as f64).sum::<f64>() / 1e4;
        assert!(mean_x > -0.21 + 0.01 && mean_x < -0.15, "{mean_x}");
        let far = DensityConfig {
            support_radius: Some(0.01),
            ..gaussian_cfg([1.0, 1.0])
        };
        let err = Expert::from_density(&far, 1).err().unwrap();
        assert!(err.contains("expert.density.support_radius"), "{err}");
    }

    fn gaussian_cfg(mean: [f64; 2]) -> DensityConfig {
        DensityConfig {
            kind: DensityKind::Gaussian,
            coords: vec![0, 1],
            means: vec![mean.to_vec()],
            std: Some(0.05),
            weights: vec![],
            low: vec![],
            high: vec![],
            support_radius: None,
            samples: 1000,
            bandwidth: 0.02,
        }
    }

    /// Importance weights rho_E / rho_agent from the KDE turn an
    /// expectation over the agent's states into one over the expert's:
    /// the agent uniform on the reacher's disc (30,000 states, as the
    /// thesis's KDE), the expert N((-0.1, 0.05), 0.05^2) inside it.
    #[test]
    fn the_log_ratio_importance_weights_agent_states_into_expert_ones() {
        let e = gaussian_expert([-0.1, 0.05], [0, 1]);
        let mut rng = Rng::new(3);
        let agent = uniform_disc(30_000, &mut rng);
        let mut l = Vec::new();
        e.density().unwrap().log_ratio(&agent, &agent, &mut l);
        let n = l.len() as f64;
        let w: Vec<f64> = l.iter().map(|&l| (l as f64).exp()).collect();
        let mass = w.iter().sum::<f64>() / n;
        let mean = |k: usize| {
            w.iter()
                .zip(agent.chunks(2))
                .map(|(w, s)| w * s[k] as f64)
                .sum::<f64>()
                / n
        };
        // The expert's mass inside the disc is 1 (to 1e-3); its mean (-0.1, 0.05).
        assert!((mass - 1.0).abs() < 0.05, "mass {mass}");
        assert!((mean(0) + 0.1).abs() < 0.01, "mean x {}", mean(0));
        assert!((mean(1) - 0.05).abs() < 0.01, "mean y {}", mean(1));
        // And the log ratio is the exact one where the agent's density is
        // known (1 / (pi 0.21^2)), to the KDE's noise.
        let exact = |s: &[f32]| {
            let target = &e.density().unwrap().target;
            target.log_density(s) + (std::f64::consts::PI * 0.21 * 0.21).ln()
        };
        let centre = [-0.1f32, 0.05];
        let mut at = Vec::new();
        e.density().unwrap().log_ratio(&agent, &centre, &mut at);
        assert!(
            (at[0] as f64 - exact(&centre)).abs() < 0.15,
            "{} against {}",
            at[0],
            exact(&centre)
        );
    }
}
