//! Reward learning beside an off-policy agent (f-IRL, and the IRL
//! baselines): a reward model trained on its own schedule from the expert's
//! data and the agent's recent trajectories, published as `weights/reward`;
//! every minibatch the agent samples has its rewards relabelled with the
//! newest reward, r(s') of each transition's next state.

use saferl_core::state::StateVisitor;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use nalgebra::DMatrix;
use saferl_bus::Board;
use saferl_core::divergence::knn_kl;
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_wire::{Metrics, TransitionBatch, Weights};

use crate::dynamics::BesideModel;
use crate::expert::Expert;
use crate::replay::{Batch, ReplayBuffer};

/// What an inverse-RL algorithm supplies: its reward and how it learns it.
pub trait RewardModel: Send {
    /// Env steps between reward updates (an IRL iteration).
    fn every(&self) -> u64;
    /// One reward update from the expert's data and the agent's recent
    /// trajectories; diagnostics as metric name and value.
    fn update(
        &mut self,
        expert: &Expert,
        agent: &Trajectories,
        rng: &mut Rng,
    ) -> Vec<(&'static str, f64)>;
    /// r(s) for every column of `states`.
    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>);
    /// The reward network, as published.
    fn net(&self) -> &Mlp;
    /// Its networks and optimisers, for checkpoints and resumes.
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String>;
}

/// The agent's most recent complete trajectories, as states s_1..s_T (the
/// next states of each transition), kept as batches arrive.
pub struct Trajectories {
    obs_dim: usize,
    keep: usize,
    done: VecDeque<Vec<f32>>,
    open: BTreeMap<(u32, u64), Vec<f32>>,
}

impl Trajectories {
    pub fn new(obs_dim: usize, keep: usize) -> Self {
        Trajectories {
            obs_dim,
            keep,
            done: VecDeque::new(),
            open: BTreeMap::new(),
        }
    }

    pub fn observe(&mut self, b: &TransitionBatch) {
        let od = self.obs_dim;
        for i in 0..b.len() {
            let key = (b.actor, b.episode[i]);
            let states = self.open.entry(key).or_default();
            states.extend_from_slice(&b.next_obs[i * od..(i + 1) * od]);
            if b.terminated[i] || b.truncated[i] {
                let states = self.open.remove(&key).unwrap_or_default();
                self.done.push_back(states);
                if self.done.len() > self.keep {
                    self.done.pop_front();
                }
            }
        }
    }

    /// The kept trajectories, oldest first, each row-major states.
    pub fn all(&self) -> impl Iterator<Item = &[f32]> {
        self.done.iter().map(Vec::as_slice)
    }

    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
}

/// The agent's newest trajectories that the logged KLs compare with the expert's.
const KL_TRAJECTORIES: usize = 20;

/// At most this many states of each side enter [`state_marginal_kl`], and
/// at least this few.
const KL_POINTS: usize = 10_000;
const KL_MIN_POINTS: usize = 100;

/// KL(expert || agent) and KL(agent || expert) between two sets of states
/// (row-major, `dim` each) by the k-nearest-neighbour estimator (k = 3,
/// Chebyshev distance, `saferl_num::divergence`), each set thinned to
/// every j-th state when larger than [`KL_POINTS`]; `None` where a set has
/// fewer than [`KL_MIN_POINTS`].
pub fn state_marginal_kl(expert: &[f32], agent: &[f32], dim: usize) -> (Option<f64>, Option<f64>) {
    if expert.len().min(agent.len()) < KL_MIN_POINTS * dim {
        return (None, None);
    }
    let thin = |x: &[f32]| -> Vec<f32> {
        let n = x.len() / dim;
        let stride = n.div_ceil(KL_POINTS).max(1);
        x.chunks_exact(dim)
            .step_by(stride)
            .flatten()
            .copied()
            .collect()
    };
    let (e, a) = (thin(expert), thin(agent));
    (knn_kl(&e, &a, dim, 3).ok(), knn_kl(&a, &e, dim, 3).ok())
}

/// The learner's reward stream (discriminator minibatches, resampled expert trajectories).
pub const REWARD_STREAM: u64 = 0x12E7;

/// A reward model on its schedule: every `every()` consumed env steps from
/// the first complete agent trajectory, one update, published with a new version.
pub struct RewardLearner {
    model: Box<dyn RewardModel>,
    expert: Arc<Expert>,
    agent: Trajectories,
    rng: Rng,
    out: Board<Weights>,
    next_update: u64,
    version: u64,
    trained_steps: u64,
    time: Duration,
    last: Vec<(&'static str, f64)>,
    rewards: Vec<f32>,
}

impl RewardLearner {
    pub fn new(
        model: Box<dyn RewardModel>,
        expert: Option<Arc<Expert>>,
        obs_dim: usize,
        keep: usize,
        seed: u64,
        out: Board<Weights>,
    ) -> Result<Self> {
        let expert = expert.ok_or_else(|| {
            anyhow!(
                "this algorithm learns a reward from expert data: set `expert.path` (or --expert)"
            )
        })?;
        if expert.obs_dim != obs_dim {
            return Err(anyhow!(
                "the expert's states have {} dimensions; the environment's {obs_dim}",
                expert.obs_dim
            ));
        }
        let every = model.every();
        Ok(RewardLearner {
            model,
            expert,
            agent: Trajectories::new(obs_dim, keep),
            rng: Rng::derive(seed, REWARD_STREAM),
            out,
            next_update: every,
            version: 0,
            trained_steps: 0,
            time: Duration::ZERO,
            last: Vec::new(),
            rewards: Vec::new(),
        })
    }

    fn publish(&self) -> Result<()> {
        let net = self.model.net();
        self.out.publish(&Weights {
            net: "reward".into(),
            version: self.version,
            spec: net.spec().clone(),
            params: net.params().to_vec(),
            head: None,
            trained_steps: self.trained_steps,
            updates: self.version,
        })
    }
}

impl BesideModel for RewardLearner {
    fn observe(&mut self, batch: &TransitionBatch) {
        self.agent.observe(batch);
    }

    fn due(&self, consumed: u64) -> bool {
        consumed >= self.next_update && !self.agent.is_empty()
    }

    fn train(&mut self, _data: &ReplayBuffer, consumed: u64) -> Result<()> {
        let t = Instant::now();
        self.last = self.model.update(&self.expert, &self.agent, &mut self.rng);
        self.time += t.elapsed();
        // Every IRL run's metric (thesis section 3.6): how far the agent's
        // state marginal (its newest trajectories, the stochastic training
        // policy's) is from the expert's, both ways.
        let kept: Vec<&[f32]> = self.agent.all().collect();
        let recent = &kept[kept.len().saturating_sub(KL_TRAJECTORIES)..];
        let agent: Vec<f32> = recent.concat();
        let (fkl, rkl) = state_marginal_kl(self.expert.states(), &agent, self.expert.obs_dim);
        self.last.extend(fkl.map(|v| ("state_fkl", v)));
        self.last.extend(rkl.map(|v| ("state_rkl", v)));
        self.version += 1;
        self.trained_steps = consumed;
        self.publish()?;
        while self.next_update <= consumed {
            self.next_update += self.model.every();
        }
        Ok(())
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.model.visit_state(v)?;
        v.rng("reward", &mut self.rng)?;
        v.counter("reward.next_update", &mut self.next_update)?;
        v.counter("reward.version", &mut self.version)?;
        v.counter("reward.trained_steps", &mut self.trained_steps)
    }

    fn republish(&self) -> Result<()> {
        if self.version > 0 {
            self.publish()?;
        }
        Ok(())
    }

    fn relabel(&mut self, batch: &mut Batch) {
        self.model.reward(&batch.next_obs, &mut self.rewards);
        let n = batch.reward.len();
        batch.reward.copy_from_slice(&self.rewards[..n]);
    }

    fn progress(&self) -> (u64, Duration) {
        (self.version, self.time)
    }

    fn push_metrics(&self, m: &mut Metrics) {
        m.push("reward_version", self.version as f64);
        m.push("reward_fit_s", self.time.as_secs_f64());
        for &(k, v) in &self.last {
            m.push(k, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_marginal_kl_thins_large_sets_and_skips_tiny_ones() {
        let mut rng = Rng::new(4);
        let mut normal = |n: usize, mean: f32| -> Vec<f32> {
            (0..2 * n).map(|_| mean + rng.normal_f32()).collect()
        };
        // 30,000 expert states (thinned to every third), 5,000 agent states,
        // means (0, 0) and (1, 1): both KLs are 1.
        let (expert, agent) = (normal(30_000, 0.0), normal(5_000, 1.0));
        let (fkl, rkl) = state_marginal_kl(&expert, &agent, 2);
        for kl in [fkl.unwrap(), rkl.unwrap()] {
            assert!((kl - 1.0).abs() < 0.1, "{kl}");
        }
        assert_eq!(state_marginal_kl(&expert, &agent[..198], 2), (None, None));
    }
}
