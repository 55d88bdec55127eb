//! Reward learning beside an off-policy agent (f-IRL, and the IRL
//! baselines): a reward model trained on its own schedule from the expert's
//! data and the agent's recent trajectories, published as `weights/reward`;
//! every minibatch the agent samples has its rewards relabelled with the
//! newest reward, r(s') of each transition's next state.

use saferl_core::state::{StateRestorer, StateSaver, StateVisitor};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use nalgebra::DMatrix;
use saferl_bus::Board;
use saferl_core::config::{Config, ConfigError};
use saferl_core::divergence::knn_kl;
use saferl_core::nn::{reshape, Activation, Adam, AdamConfig, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_wire::{Metrics, ModelState, PolicyHead, TransitionBatch, Weights};

use crate::agent::Params;
use crate::dynamics::BesideModel;
use crate::expert::{project_columns, Expert};
use crate::replay::{Batch, ReplayBuffer};
use crate::sac::SacConfig;

/// What an inverse-RL algorithm supplies: its reward and how it learns it.
pub trait RewardModel: Send {
    /// Env steps between reward updates (an IRL iteration).
    fn every(&self) -> u64;
    /// One reward update from the expert's data and the agent's (its
    /// recent trajectories, its transitions, its policy); diagnostics as
    /// metric name and value.
    fn update(&mut self, data: &RewardData, rng: &mut Rng) -> Vec<(&'static str, f64)>;
    /// The rewards of a sampled minibatch whose next states, on the
    /// expert's coordinates, are `next_states`, into `out` (a state-only
    /// reward: r(s')).
    fn minibatch_rewards(
        &mut self,
        _batch: &Batch,
        next_states: &DMatrix<f32>,
        out: &mut Vec<f32>,
    ) {
        self.reward(next_states, out);
    }
    /// r(s) for every column of `states`.
    fn reward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>);
    /// The mean reward over the states of these trajectories (row-major,
    /// `obs_dim` each), for the record.
    fn mean_reward(&mut self, trajectories: &[&[f32]], obs_dim: usize) -> f64 {
        let (mut x, mut owner, mut out) = (DMatrix::zeros(0, 0), Vec::new(), Vec::new());
        stack_states(trajectories, obs_dim, &mut x, &mut owner);
        if owner.is_empty() {
            return 0.0;
        }
        self.reward(&x, &mut out);
        out.iter().map(|&r| r as f64).sum::<f64>() / out.len() as f64
    }
    /// Floating-point operations of one update (GEMM work: a layer's
    /// forward 2 m k n, its backward twice that) when every trajectory has
    /// `horizon` states.
    fn flops_per_update(&self, horizon: usize) -> f64;
    /// Agent trajectories the learner keeps for its updates, at least.
    fn trajectories_kept(&self) -> usize {
        0
    }
    /// The reward network, as published.
    fn net(&self) -> &Mlp;
    /// Its networks and optimisers, for checkpoints and resumes.
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String>;
}

/// What a reward update learns from.
pub struct RewardData<'a> {
    pub expert: &'a Expert,
    /// The agent's recent complete trajectories (on the expert's coordinates).
    pub agent: &'a Trajectories,
    /// Every transition the agent has learnt from.
    pub replay: &'a ReplayBuffer,
    /// The agent's current policy.
    pub policy: (&'a Mlp, PolicyHead),
}

/// A learner's side where there is none (tests, the reward benchmark):
/// an empty replay buffer and a small squashed-Gaussian policy.
pub struct StandIn {
    replay: ReplayBuffer,
    policy: Mlp,
}

impl StandIn {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        let spec = MlpSpec::layered(
            obs_dim,
            &[8],
            2 * act_dim,
            Activation::Relu,
            Activation::Identity,
        );
        StandIn {
            replay: ReplayBuffer::new(obs_dim, act_dim, 1),
            policy: Mlp::new(spec, &mut Rng::new(0)),
        }
    }

    /// With these transitions in its buffer.
    pub fn with_transitions(mut self, batches: &[TransitionBatch], capacity: usize) -> Self {
        let b = &batches[0];
        self.replay = ReplayBuffer::new(b.obs_dim, b.act_dim, capacity);
        batches.iter().for_each(|b| self.replay.extend(b));
        self
    }

    pub fn data<'a>(&'a self, expert: &'a Expert, agent: &'a Trajectories) -> RewardData<'a> {
        RewardData {
            expert,
            agent,
            replay: &self.replay,
            policy: (
                &self.policy,
                PolicyHead::SquashedGaussian {
                    log_std_min: -20.0,
                    log_std_max: 2.0,
                },
            ),
        }
    }
}

/// The inner SAC of f-IRL and its baselines: the authors' fixed
/// temperature 0.2, otherwise SAC's defaults.
pub fn inner_sac() -> SacConfig {
    SacConfig {
        init_alpha: 0.2,
        autotune: false,
        ..Default::default()
    }
}

/// The inner SAC's checks, its keys named under the algorithm's `table`.
pub fn check_inner_sac(sac: &SacConfig, table: &str) -> Result<(), ConfigError> {
    sac.check()
        .map_err(|e| ConfigError(e.0.replace("`sac.", &format!("`{table}.sac."))))
}

/// `check_run` of an algorithm that learns from expert data (`what` names it).
pub fn require_expert(config: &Config, what: &str) -> Result<(), ConfigError> {
    match (&config.expert.path, &config.expert.density) {
        (None, None) => Err(ConfigError(format!(
            "config key `expert.path`: {what} learns from expert data; name an expert \
             recording (`saferl expert CHECKPOINT --out FILE`, then --expert FILE) or \
             give `[expert.density]`"
        ))),
        _ => Ok(()),
    }
}

/// The input size of a reward model: the expert density's coordinates, or
/// the whole observation.
pub fn reward_dim(config: &Config, obs_dim: usize) -> usize {
    config
        .expert
        .density
        .as_ref()
        .map_or(obs_dim, |d| d.coords.len())
}

/// A hidden-layer list: at least one layer, none empty (`key` names it).
pub fn check_hidden(key: &str, hidden: &[usize]) -> Result<(), ConfigError> {
    if hidden.is_empty() || hidden.contains(&0) {
        return Err(ConfigError(format!(
            "config key `{key}`: at least one layer, each at least 1 wide"
        )));
    }
    Ok(())
}

/// A state-only reward r(s): an MLP (ReLU hidden layers) clamped to
/// +-`clamp`, with its Adam optimiser (f-IRL's and MaxEnt IRL's reward).
pub struct RewardNet {
    pub net: Mlp,
    adam: Adam,
    tape: Tape,
    /// The last [`Self::gradient`].
    pub grad: Vec<f32>,
    clamp: f32,
    /// The raw outputs of the last forward pass.
    raw: Vec<f32>,
    d_out: DMatrix<f32>,
}

impl RewardNet {
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        adam: AdamConfig,
        clamp: f32,
        rng: &mut Rng,
    ) -> Self {
        let net = Mlp::new(
            MlpSpec::layered(obs_dim, hidden, 1, Activation::Relu, Activation::Identity),
            rng,
        );
        RewardNet {
            adam: Adam::new(net.num_params(), adam),
            tape: net.new_tape(),
            grad: vec![0.0; net.num_params()],
            clamp,
            raw: Vec::new(),
            d_out: DMatrix::zeros(0, 0),
            net,
        }
    }

    /// r(s) of every column of `states`, clamped, into `out` (kept for
    /// [`Self::gradient`]).
    pub fn forward(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        let c = self.clamp;
        self.raw.clear();
        self.raw
            .extend(self.net.forward(&mut self.tape, states).iter());
        out.clear();
        out.extend(self.raw.iter().map(|r| r.clamp(-c, c)));
    }

    /// The parameter gradient of a loss whose derivative in each reward of
    /// the last forward pass is `d_reward` (none where the clamp held).
    pub fn gradient(&mut self, d_reward: &[f64]) {
        let n = d_reward.len();
        reshape(&mut self.d_out, 1, n);
        for (k, (&raw, &d)) in self.raw.iter().zip(d_reward).enumerate() {
            let inside = raw.abs() < self.clamp;
            self.d_out[(0, k)] = if inside { d as f32 } else { 0.0 };
        }
        self.net
            .backward(&mut self.tape, &self.d_out, Some(&mut self.grad), None);
    }

    /// One Adam step along the last [`Self::gradient`].
    pub fn step(&mut self) {
        self.adam.step(self.net.params_mut(), &self.grad);
    }

    /// Forward FLOPs per state.
    pub fn forward_flops(&self) -> f64 {
        self.net.spec().forward_flops_per_sample() as f64
    }

    pub fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.visit_as("reward", v)
    }

    /// Its state under another name (a second net of the same kind).
    pub fn visit_as(&mut self, name: &str, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net(name, &mut self.net)?;
        self.adam.visit(&format!("{name}.adam"), v)
    }
}

/// A discriminator D(s) of expert (1) against agent (0) states, trained by
/// binary cross-entropy: its logit, clamped to +-`clamp`, estimates
/// log(rho_E / rho_agent) (f-IRL's density ratio, eq. 3.21; GAIL's and
/// f-MAX's reward). A tanh MLP with its Adam optimiser.
pub struct StateDiscriminator {
    pub net: Mlp,
    adam: Adam,
    tape: Tape,
    grad: Vec<f32>,
    clamp: f32,
    steps: usize,
    batch: usize,
    x: DMatrix<f32>,
    d_out: DMatrix<f32>,
}

impl StateDiscriminator {
    /// `steps` BCE steps of `batch` states per class at each [`Self::fit`].
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        adam: AdamConfig,
        clamp: f32,
        steps: usize,
        batch: usize,
        rng: &mut Rng,
    ) -> Self {
        let net = Mlp::new(
            MlpSpec::layered(obs_dim, hidden, 1, Activation::Tanh, Activation::Identity),
            rng,
        );
        StateDiscriminator {
            adam: Adam::new(net.num_params(), adam),
            tape: net.new_tape(),
            grad: vec![0.0; net.num_params()],
            clamp,
            steps,
            batch,
            x: DMatrix::zeros(0, 0),
            d_out: DMatrix::zeros(0, 0),
            net,
        }
    }

    /// The clamped logits log(rho_E / rho_agent) of the columns of
    /// `states`, into `out`.
    pub fn logits(&mut self, states: &DMatrix<f32>, out: &mut Vec<f32>) {
        let c = self.clamp;
        out.clear();
        out.extend(
            self.net
                .forward(&mut self.tape, states)
                .iter()
                .map(|z| z.clamp(-c, c)),
        );
    }

    /// The BCE steps on the expert's states (1) against `agent` states (0,
    /// row-major), minibatches drawn uniformly from each. Returns the last
    /// step's loss.
    pub fn fit(&mut self, expert: &ExpertStates, agent: &[f32], rng: &mut Rng) -> f32 {
        let od = expert.dim();
        let n_agent = agent.len() / od;
        let (b, c) = (self.batch, self.clamp);
        let mut loss = 0.0;
        let mut weight = vec![1.0f32; b];
        for _ in 0..self.steps {
            reshape(&mut self.x, od, 2 * b);
            for (k, w) in weight.iter_mut().enumerate() {
                let (s, sw) = expert.draw(rng);
                *w = sw;
                self.x.as_mut_slice()[k * od..(k + 1) * od].copy_from_slice(s);
                let j = rng.below(n_agent as u64) as usize;
                self.x.as_mut_slice()[(b + k) * od..(b + k + 1) * od]
                    .copy_from_slice(&agent[j * od..(j + 1) * od]);
            }
            let z = self.net.forward(&mut self.tape, &self.x);
            reshape(&mut self.d_out, 1, 2 * b);
            let mut l = 0.0f64;
            for k in 0..2 * b {
                let (y, w) = if k < b { (1.0, weight[k]) } else { (0.0, 1.0) };
                let zk = z[k].clamp(-c, c);
                l += (w * (softplus(zk) - y * zk)) as f64;
                // The clamp passes no gradient outside its bounds.
                let inside = z[k].abs() < c;
                self.d_out[(0, k)] = if inside {
                    w * (sigmoid(zk) - y) / (2 * b) as f32
                } else {
                    0.0
                };
            }
            loss = (l / (2 * b) as f64) as f32;
            self.net
                .backward(&mut self.tape, &self.d_out, Some(&mut self.grad), None);
            self.adam.step(self.net.params_mut(), &self.grad);
        }
        loss
    }

    /// FLOPs of one [`Self::fit`] (forward and backward of every step).
    pub fn fit_flops(&self) -> f64 {
        (self.steps * 2 * self.batch) as f64 * 3.0 * self.forward_flops()
    }

    /// Forward FLOPs per state.
    pub fn forward_flops(&self) -> f64 {
        self.net.spec().forward_flops_per_sample() as f64
    }

    pub fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.net("discriminator", &mut self.net)?;
        self.adam.visit("discriminator.adam", v)
    }
}

/// The expert's side of an expectation over rho_E: its own states, equally
/// weighted, or (an expert density, which has no trajectories) the agent's
/// states importance-weighted by rho_E / rho_agent, rho_agent their KDE
/// (thesis eq. 3.42-3.43).
pub enum ExpertStates<'a> {
    Recorded(&'a Expert),
    Weighted {
        states: &'a [f32],
        weights: Vec<f32>,
        dim: usize,
    },
}

impl<'a> ExpertStates<'a> {
    /// For `expert`, given the agent's states (row-major, the expert's
    /// coordinates).
    pub fn of(expert: &'a Expert, agent: &'a [f32]) -> Self {
        match expert.density() {
            None => ExpertStates::Recorded(expert),
            Some(d) => {
                let mut weights = Vec::new();
                d.weights(agent, agent, &mut weights);
                ExpertStates::Weighted {
                    states: agent,
                    weights,
                    dim: expert.dim,
                }
            }
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            ExpertStates::Recorded(e) => e.dim,
            ExpertStates::Weighted { dim, .. } => *dim,
        }
    }

    /// One state drawn uniformly, and its weight.
    pub fn draw(&self, rng: &mut Rng) -> (&[f32], f32) {
        match self {
            ExpertStates::Recorded(e) => (e.sample_state(rng), 1.0),
            ExpertStates::Weighted {
                states,
                weights,
                dim,
            } => {
                let i = rng.below(weights.len() as u64) as usize;
                (&states[i * dim..(i + 1) * dim], weights[i])
            }
        }
    }
}

pub fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The columns of a matrix holding these trajectories' states one after
/// another, and each column's trajectory.
pub fn stack_states(
    trajectories: &[&[f32]],
    od: usize,
    x: &mut DMatrix<f32>,
    owner: &mut Vec<usize>,
) {
    let n: usize = trajectories.iter().map(|t| t.len() / od).sum();
    reshape(x, od, n);
    owner.clear();
    let mut col = 0;
    for (i, t) in trajectories.iter().enumerate() {
        x.as_mut_slice()[col * od..col * od + t.len()].copy_from_slice(t);
        col += t.len() / od;
        owner.extend(std::iter::repeat_n(i, t.len() / od));
    }
}

/// The agent's `m` newest trajectories.
pub fn newest(agent: &Trajectories, m: usize) -> Vec<&[f32]> {
    let mut trajectories: Vec<&[f32]> = agent.all().collect();
    let skip = trajectories.len().saturating_sub(m);
    trajectories.drain(..skip);
    trajectories
}

/// The agent's `m` newest trajectories and `m` of the expert's resampled
/// with replacement (eq. 3.23's mixture; MaxEnt IRL's two expectations).
pub fn newest_and_expert<'a>(
    agent: &'a Trajectories,
    expert: &'a Expert,
    m: usize,
    rng: &mut Rng,
) -> (Vec<&'a [f32]>, usize) {
    let mut trajectories = newest(agent, m);
    let n_agent = trajectories.len();
    for _ in 0..n_agent {
        let k = rng.below(expert.episodes() as u64) as usize;
        trajectories.push(expert.episode(k));
    }
    (trajectories, n_agent)
}

/// The agent's most recent complete trajectories, as states s_1..s_T (the
/// next states of each transition, on the expert's coordinates), kept as
/// batches arrive.
pub struct Trajectories {
    obs_dim: usize,
    /// The observation coordinates kept (all: `None`).
    coords: Option<Vec<usize>>,
    keep: usize,
    done: VecDeque<Vec<f32>>,
    open: BTreeMap<(u32, u64), Vec<f32>>,
}

impl Trajectories {
    pub fn new(obs_dim: usize, keep: usize) -> Self {
        Trajectories {
            obs_dim,
            coords: None,
            keep,
            done: VecDeque::new(),
            open: BTreeMap::new(),
        }
    }

    /// Keeping only the observation coordinates `coords` of each state
    /// (`None`: all of them, [`Expert::projection`]).
    pub fn on_coords(mut self, coords: Option<&[usize]>) -> Self {
        self.coords = coords.map(<[usize]>::to_vec);
        self
    }

    pub fn observe(&mut self, b: &TransitionBatch) {
        let od = b.obs_dim;
        for i in 0..b.len() {
            let key = (b.actor, b.episode[i]);
            let states = self.open.entry(key).or_default();
            let s = &b.next_obs[i * od..(i + 1) * od];
            match &self.coords {
                None => states.extend_from_slice(s),
                Some(coords) => states.extend(coords.iter().map(|&c| s[c])),
            }
            if b.terminated[i] || b.truncated[i] {
                let states = self.open.remove(&key).unwrap_or_default();
                self.done.push_back(states);
                if self.done.len() > self.keep {
                    self.done.pop_front();
                }
            }
        }
    }

    /// Every kept trajectory's states, one after another, into `out`.
    pub fn states_into(&self, out: &mut Vec<f32>) {
        out.clear();
        for t in self.all() {
            out.extend_from_slice(t);
        }
    }

    /// The kept trajectories, oldest first, each row-major states.
    pub fn all(&self) -> impl DoubleEndedIterator<Item = &[f32]> {
        self.done.iter().map(Vec::as_slice)
    }

    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    /// The dimension of the kept states.
    pub fn dim(&self) -> usize {
        self.coords.as_ref().map_or(self.obs_dim, Vec::len)
    }
}

/// At most this many states of each side enter [`state_marginal_kl`]
/// (the agent's: its newest trajectories up to this many), and at least
/// this few.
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

/// A learnt reward, fixed: the reward net of a reward-learning run's
/// checkpoint (`agent.reward_from`), relabelling every minibatch with
/// r(s') clamped to +-`clamp` (on the expert density's coordinates where
/// the net was learnt on those).
pub struct FixedReward {
    net: Mlp,
    tape: Tape,
    clamp: f32,
    coords: Option<Vec<usize>>,
    states: DMatrix<f32>,
}

impl FixedReward {
    /// From the checkpoint folder `path` (or a run folder: its newest).
    pub fn load(config: &Config, obs_dim: usize) -> Result<Option<Self>> {
        let Some(path) = &config.agent.reward_from else {
            return Ok(None);
        };
        let key = "config key `agent.reward_from`";
        let (dir, _) = saferl_core::checkpoint::newest_checkpoint(std::path::Path::new(path))
            .map_err(|e| anyhow!("{key}: {e}"))?;
        let ck =
            saferl_core::checkpoint::Checkpoint::load(&dir).map_err(|e| anyhow!("{key}: {e}"))?;
        let net = ck.nets.get("reward").cloned().ok_or_else(|| {
            anyhow!(
                "{key}: {} holds no learnt reward (f-IRL, MaxEnt IRL and AIRL learn one;                  GAIL and f-MAX-RKL a discriminator)",
                dir.display()
            )
        })?;
        let input = net.spec().sizes[0];
        let coords = match &config.expert.density {
            _ if input == obs_dim => None,
            Some(d) if d.coords.len() == input && d.coords.iter().all(|&c| c < obs_dim) => {
                Some(d.coords.clone())
            }
            _ => {
                return Err(anyhow!(
                    "{key}: its reward takes {input} inputs, the environment's observation has                      {obs_dim} (a reward on some coordinates needs `expert.density.coords`)"
                ))
            }
        };
        tracing::info!("learning on the reward of {}", dir.display());
        Ok(Some(FixedReward {
            tape: net.new_tape(),
            net,
            clamp: config.agent.reward_clamp,
            coords,
            states: DMatrix::zeros(0, 0),
        }))
    }
}

impl BesideModel for FixedReward {
    fn due(&self, _consumed: u64) -> bool {
        false
    }

    fn train(&mut self, _: &ReplayBuffer, _: (&Mlp, PolicyHead), _: u64) -> Result<()> {
        Ok(())
    }

    fn progress(&self) -> (u64, Duration) {
        (0, Duration::ZERO)
    }

    fn push_metrics(&self, _m: &mut Metrics) {}

    fn relabel(&mut self, batch: &mut Batch) {
        let input = match &self.coords {
            None => &batch.next_obs,
            Some(coords) => {
                project_columns(&batch.next_obs, coords, &mut self.states);
                &self.states
            }
        };
        let c = self.clamp;
        let r = self.net.forward(&mut self.tape, input);
        for (out, r) in batch.reward.iter_mut().zip(r.iter()) {
            *out = r.clamp(-c, c);
        }
    }

    fn visit_state(&mut self, _v: &mut dyn StateVisitor) -> Result<(), String> {
        Ok(())
    }

    fn republish(&self) -> Result<()> {
        Ok(())
    }
}

/// The learner's reward stream (discriminator minibatches, resampled expert trajectories).
pub const REWARD_STREAM: u64 = 0x12E7;

/// Complete agent trajectories a reward learner keeps, at least (its model uses the newest).
const KEPT_TRAJECTORIES: usize = 100;

/// A reward model on its schedule: every `every()` consumed env steps from
/// the first complete agent trajectory, one update, published with a new version.
pub struct RewardLearner {
    model: Box<dyn RewardModel>,
    expert: Arc<Expert>,
    agent: Trajectories,
    rng: Rng,
    /// Where it publishes `weights/reward` (none for a replica that follows
    /// a reward learner in its own process: that one publishes).
    out: Option<Board<Weights>>,
    next_update: u64,
    version: u64,
    trained_steps: u64,
    time: Duration,
    last: Vec<(String, f64)>,
    rewards: Vec<f32>,
    /// The observation coordinates the expert's states are made of, where
    /// they are not the whole observation.
    project: Option<Vec<usize>>,
    /// Relabelled states on the expert's coordinates (scratch).
    states: DMatrix<f32>,
}

impl RewardLearner {
    pub fn new(
        model: Box<dyn RewardModel>,
        expert: Option<Arc<Expert>>,
        obs_dim: usize,
        seed: u64,
        out: Option<Board<Weights>>,
    ) -> Result<Self> {
        let expert = expert.ok_or_else(|| {
            anyhow!(
                "this algorithm learns a reward from expert data: set `expert.path` (or --expert)"
            )
        })?;
        if expert.density().is_none() && expert.dim != obs_dim {
            return Err(anyhow!(
                "the expert's states have {} dimensions; the environment's {obs_dim}",
                expert.dim
            ));
        }
        if let Some(c) = expert.coords().iter().find(|&&c| c >= obs_dim) {
            return Err(anyhow!(
                "config key `expert.density.coords`: coordinate {c} is outside the \
                 environment's {obs_dim}-dimensional observation"
            ));
        }
        let every = model.every();
        let project = expert.projection(obs_dim).map(<[usize]>::to_vec);
        let agent = Trajectories::new(obs_dim, KEPT_TRAJECTORIES.max(model.trajectories_kept()))
            .on_coords(project.as_deref());
        Ok(RewardLearner {
            model,
            expert,
            agent,
            project,
            states: DMatrix::zeros(0, 0),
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
        let Some(out) = &self.out else {
            return Ok(());
        };
        out.publish(&self.weights("reward", self.model.net()))
    }

    /// One of its networks as a message, under its version.
    fn weights(&self, name: &str, net: &Mlp) -> Weights {
        let (v, steps) = (self.version, self.trained_steps);
        crate::role::weights(name, v, net, None, steps, v)
    }

    /// Whether it has a complete agent trajectory to learn from.
    pub fn has_trajectory(&self) -> bool {
        !self.agent.is_empty()
    }

    /// Env steps between its updates.
    pub fn every(&self) -> u64 {
        self.model.every()
    }

    /// Its version (updates so far) and the env steps of its next update.
    pub fn schedule(&self) -> (u64, u64) {
        (self.version, self.next_update)
    }

    /// Its whole state (what a checkpoint holds of it) and the last
    /// update's diagnostics, for a replica to follow.
    pub fn state(&mut self) -> Result<ModelState> {
        let mut saved = StateSaver::default();
        self.visit_state(&mut saved).map_err(|e| anyhow!(e))?;
        Ok(ModelState {
            model: "reward".into(),
            version: self.version,
            trained_steps: self.trained_steps,
            nets: (saved.nets.iter())
                .map(|(name, net)| self.weights(name, net))
                .collect(),
            tensors: saved.tensors.into_iter().collect(),
            metrics: self.last.clone(),
            fit_s: self.time.as_secs_f64(),
        })
    }

    /// Become the reward learner whose [`Self::state`] this is. The state
    /// must have this learner's shape (names and sizes; the follower checks
    /// it on arrival): one that does not may leave it partly restored.
    pub fn follow(&mut self, s: &ModelState) -> Result<(), String> {
        let mut nets = BTreeMap::new();
        for w in &s.nets {
            nets.insert(
                w.net.clone(),
                Mlp::from_params(w.spec.clone(), w.params.clone())?,
            );
        }
        let tensors: BTreeMap<String, Vec<f32>> = s.tensors.iter().cloned().collect();
        self.visit_state(&mut StateRestorer {
            nets: &nets,
            tensors: &tensors,
        })?;
        self.last.clone_from(&s.metrics);
        self.time = Duration::from_secs_f64(s.fit_s);
        Ok(())
    }
}

impl BesideModel for RewardLearner {
    fn observe(&mut self, batch: &TransitionBatch) {
        self.agent.observe(batch);
    }

    fn due(&self, consumed: u64) -> bool {
        consumed >= self.next_update && !self.agent.is_empty()
    }

    fn train(
        &mut self,
        replay: &ReplayBuffer,
        policy: (&Mlp, PolicyHead),
        consumed: u64,
    ) -> Result<()> {
        let t = Instant::now();
        let data = RewardData {
            expert: &self.expert,
            agent: &self.agent,
            replay,
            policy,
        };
        self.last = (self.model.update(&data, &mut self.rng).into_iter())
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        self.time += t.elapsed();
        // Every IRL run's metric (thesis section 3.6): how far the agent's
        // state marginal (its newest trajectories, the stochastic training
        // policy's) is from the expert's, both ways.
        let dim = self.expert.dim;
        let mut agent: Vec<f32> = Vec::new();
        for t in self.agent.all().rev() {
            if agent.len() >= KL_POINTS * dim {
                break;
            }
            agent.extend_from_slice(t);
        }
        let (fkl, rkl) = state_marginal_kl(self.expert.states(), &agent, dim);
        self.last.extend(fkl.map(|v| ("state_fkl".into(), v)));
        self.last.extend(rkl.map(|v| ("state_rkl".into(), v)));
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
        let next = match &self.project {
            None => &batch.next_obs,
            Some(coords) => {
                project_columns(&batch.next_obs, coords, &mut self.states);
                &self.states
            }
        };
        self.model.minibatch_rewards(batch, next, &mut self.rewards);
        let n = batch.reward.len();
        batch.reward.copy_from_slice(&self.rewards[..n]);
    }

    fn progress(&self) -> (u64, Duration) {
        (self.version, self.time)
    }

    fn push_metrics(&self, m: &mut Metrics) {
        m.push("reward_version", self.version as f64);
        m.push("reward_fit_s", self.time.as_secs_f64());
        for (k, v) in &self.last {
            m.push(k, *v);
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
