//! The planner: CEM (thesis eq. 2.4), CEM-AG and cost-constrained CEM over a
//! probabilistic ensemble with a terminal value, for a batch of queries.
//!
//! One call to [`Planner::plan`] answers a batch of queries (one per actor
//! environment) in these steps:
//!
//! 1. Start each query's sampling distribution over H x A action sequences:
//!    the mean is the previous plan of the same (actor, env, episode) shifted
//!    by the steps since (warm start) or zero; the variance is reset to
//!    ((high - low)^2) / 16 = 0.25 in the unit action box, as the authors do.
//! 2. CEM-AG: roll the actor's own trajectories through the model once
//!    (pi_phi in the loop, each trajectory on one elite member); their action
//!    sequences join every iteration's population.
//! 3. Each iteration samples `population` sequences (truncated normal within
//!    2 sigma, variance capped by the distance to the bounds, clipped),
//!    rolls every sequence's trajectories through the ensemble, scores them
//!    `sum_t gamma^t r_t + gamma^H Q(s_H, pi(s_H))` (rewards after the first
//!    predicted termination, and the terminal value, are zeroed), averages
//!    over its trajectories (its cost is the max over them), and refits the
//!    distribution: elite CEM (eq. 2.4), or the authors' MPPI weighting; the
//!    cost constraint picks among safe sequences, or minimises cost when too
//!    few are safe.
//! 4. The action is the first of the final mean (or, MPPI in training, of a
//!    sequence sampled by weight); the plan is kept for the warm start.
//!
//! All queries of the batch go through the ensemble together: for each
//! member, one GEMM chain over every trajectory of every query on it. The
//! population is split into contiguous shards, one per thread; the calling
//! thread runs shard 0. After the buffers have grown to a batch size
//! nothing is allocated per call (a first query from a new (actor, env)
//! pair inserts one warm-start entry).

use std::collections::HashMap;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use saferl_core::nn::packed::{computed_cols, padded_ld, LANES};
use saferl_core::rng::Rng;

use crate::config::{CostSource, Optimizer, PlannerConfig, Propagation, TerminalValue};
use crate::nets::{ActorNet, Dynamics, Scratch, ValueNet};
use crate::noise::NormalStream;

/// Actions live in the unit box (policies act in [-1, 1]; envs scale).
const LOW: f32 = -1.0;
const HIGH: f32 = 1.0;
/// Warm-start entries kept at most (least recently used go first).
const MAX_WARM: usize = 65_536;

/// Termination as a function of a (predicted) observation.
pub type TerminalFn = Box<dyn FnMut(&[f32]) -> bool + Send>;
/// A constraint cost as a function of a (predicted) observation.
pub type CostFn = Box<dyn FnMut(&[f32]) -> f32 + Send>;

/// What the environment knows as functions of an observation alone; the
/// planner calls them on predicted states, one set per thread.
#[derive(Default)]
pub struct Known {
    /// Predicted termination: later rewards and the terminal value are zeroed.
    pub terminal: Option<TerminalFn>,
    /// The cost Safe LOOP constrains with `planner.cost = "observed"`.
    pub cost: Option<CostFn>,
}

impl Known {
    /// A registered environment's `is_terminal` and `observed_cost` (the
    /// latter where the environment has one).
    pub fn of_env(name: &str) -> Known {
        let (Ok(for_terminal), Ok(for_cost)) = (saferl_envs::make(name), saferl_envs::make(name))
        else {
            return Known::default();
        };
        let probe = vec![0.0; for_cost.spec().obs_dim];
        let cost = for_cost.observed_cost(&probe).is_some().then(|| {
            Box::new(move |obs: &[f32]| for_cost.observed_cost(obs).unwrap_or(0.0)) as CostFn
        });
        Known {
            terminal: Some(Box::new(move |obs: &[f32]| for_terminal.is_terminal(obs))),
            cost,
        }
    }

    /// Whether `cfg`'s cost rule can be applied with these functions: an
    /// observed cost needs the environment to have one.
    pub fn check(&self, cfg: &PlannerConfig) -> Result<(), String> {
        if cfg.cost_threshold.is_some() && cfg.cost == CostSource::Observed && self.cost.is_none() {
            return Err(
                "config key `planner.cost`: \"observed\" needs an environment whose \
                 cost is known from the observation, and this one has none; allowed: \
                 \"learned\" (the dynamics model's cost output)"
                    .into(),
            );
        }
        Ok(())
    }
}

/// What a batch is planned with. Cloning copies pointers only.
#[derive(Clone)]
pub struct Nets {
    pub model: Arc<dyn Dynamics>,
    pub actor: Option<Arc<dyn ActorNet>>,
    /// Q1, and Q2 for the min of twin critics.
    pub values: [Option<Arc<dyn ValueNet>>; 2],
}

/// One planning query.
#[derive(Clone, Copy, Debug)]
pub struct Query<'a> {
    pub actor: u32,
    pub env_index: u32,
    pub episode: u64,
    pub step: u64,
    pub obs: &'a [f32],
    /// Training (sample the executed MPPI sequence) rather than evaluation.
    pub explore: bool,
}

/// A planned action and its diagnostics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Plan {
    /// In [-1, 1]^A.
    pub action: Vec<f32>,
    /// Mean predicted return of the final elites (MPPI: weighted mean).
    pub predicted_return: f32,
    /// The same for the predicted cost.
    pub predicted_cost: f32,
    /// Thesis figure 2.7: the fraction of the actor-proposed sequences that
    /// make the elites, averaged over the iterations (MPPI: the top
    /// `elites` by return).
    pub actor_elite_fraction: f32,
    /// L2 distance between the planned action and pi_phi(s_0); 0 without an actor.
    pub actor_distance: f32,
    /// Fraction of the final population under the cost threshold (1 when unconstrained).
    pub safe_fraction: f32,
}

/// Totals since construction.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PlannerStats {
    pub batches: u64,
    pub queries: u64,
    /// GEMM FLOPs done (the networks' multiply-adds x 2, padding not counted).
    pub flops: f64,
}

struct Warm {
    episode: u64,
    step: u64,
    plan: Vec<f32>,
    used: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Job {
    Actor,
    Iterate,
    /// Nothing, answered late: the pool's first blocking waits happen at
    /// its creation (see [`Pool::new`]).
    Prime,
    Exit,
}

struct Worker {
    jobs: SyncSender<Job>,
    done: Receiver<()>,
    handle: Option<JoinHandle<()>>,
}

/// A member's block of columns in a shard: `n` valid columns from `start`,
/// padded to whole vectors.
#[derive(Clone, Copy, Debug, Default)]
struct Block {
    start: usize,
    n: usize,
}

/// One thread's share of the population: contiguous (query, sequence)
/// indices `lo..hi` of the batch, with every buffer its rollouts need.
struct Shard {
    cfg: PlannerConfig,
    obs_dim: usize,
    act_dim: usize,
    known: Known,
    nets: Option<Nets>,
    /// This shard's (query, sequence) indices of the batch: `lo..hi`.
    lo: usize,
    hi: usize,
    /// Every query's observation, (query, feature).
    start_obs: Vec<f32>,
    /// Sampling mean and std per (query, t, a), written by the coordinator.
    mean: Vec<f32>,
    std: Vec<f32>,
    /// Training queries of the batch (only their rollouts feed the augmentation).
    explore: Vec<bool>,
    /// Trajectories per sequence this batch.
    slots: usize,
    /// This iteration's member of each trajectory: slot j of local sequence
    /// i is on `slot_member[i * slots + j]` for the whole horizon.
    slot_member: Vec<usize>,
    member_perm: Vec<usize>,
    /// The local sequence of every computed column (padding columns repeat
    /// a valid one); columns are grouped by member into `blocks`.
    col_seq: Vec<usize>,
    member_fill: Vec<usize>,
    blocks: Vec<Block>,
    total_cols: usize,
    /// Action sequences of the local sequences, (i, t, a).
    actions: Vec<f32>,
    /// Per local sequence: the mean return over its trajectories, the max cost.
    seq_return: Vec<f32>,
    seq_cost: Vec<f32>,
    /// The rollout matrix, feature-major: rows [state; action], one column
    /// per trajectory, `cols_ld` apart.
    cols_ld: usize,
    state_action: Vec<f32>,
    /// Per column: the model's reward and cost of the current step, the
    /// discounted return and summed cost so far, 1 until a predicted
    /// termination, and the critics' values of the last state.
    step_reward: Vec<f32>,
    step_cost: Vec<f32>,
    traj_return: Vec<f32>,
    traj_cost: Vec<f32>,
    alive: Vec<f32>,
    q_values: [Vec<f32>; 2],
    /// Standard normals for the model's sampled next states.
    model_eps: Vec<f32>,
    /// One column's observation, for the environment's known functions.
    one_obs: Vec<f32>,
    /// CEM-AG: (local sequence, query, sampled?) of each actor trajectory;
    /// their rollout matrix (`actor_ld` apart), its columns gathered by
    /// member, rewards and costs, policy noise, and each one's member.
    actor_seqs: Vec<(usize, usize, bool)>,
    actor_ld: usize,
    actor_state_action: Vec<f32>,
    member_state_action: Vec<f32>,
    actor_reward: Vec<f32>,
    actor_cost: Vec<f32>,
    actor_eps: Vec<f32>,
    actor_member: Vec<usize>,
    member_cols: Vec<usize>,
    scratch: Scratch,
    /// Its place in the pool: its streams are keyed by it.
    id: usize,
    rng: Rng,
    noise: NormalStream,
    normals: Vec<f32>,
    normal_at: usize,
    flops: f64,
    /// CPU time this shard's thread spent in its phases, seconds.
    cpu_s: f64,
    /// Section 2.5.4: model transitions met during the rollouts, rows of
    /// [s, a, r, s', terminated] (see [`Planner::drain_imagined`]).
    imagined: Vec<f32>,
    /// This iteration's picks: (model step, block, column), the columns
    /// they are drawn from, their rows and whether the trajectory was still
    /// alive there.
    picks: Vec<(usize, usize, usize)>,
    eligible: Vec<(usize, usize)>,
    pick_rows: Vec<f32>,
    pick_ok: Vec<bool>,
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

impl Shard {
    fn new(cfg: &PlannerConfig, od: usize, ad: usize, id: usize, known: Known) -> Self {
        Shard {
            id,
            cfg: cfg.clone(),
            obs_dim: od,
            act_dim: ad,
            known,
            nets: None,
            lo: 0,
            hi: 0,
            start_obs: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            explore: Vec::new(),
            slots: 0,
            slot_member: Vec::new(),
            member_perm: Vec::new(),
            col_seq: Vec::new(),
            member_fill: Vec::new(),
            blocks: Vec::new(),
            total_cols: 0,
            actions: Vec::new(),
            seq_return: Vec::new(),
            seq_cost: Vec::new(),
            cols_ld: 0,
            state_action: Vec::new(),
            step_reward: Vec::new(),
            step_cost: Vec::new(),
            traj_return: Vec::new(),
            traj_cost: Vec::new(),
            alive: Vec::new(),
            q_values: [Vec::new(), Vec::new()],
            model_eps: Vec::new(),
            one_obs: vec![0.0; od],
            actor_seqs: Vec::new(),
            actor_ld: 0,
            actor_state_action: Vec::new(),
            member_state_action: Vec::new(),
            actor_reward: Vec::new(),
            actor_cost: Vec::new(),
            actor_eps: Vec::new(),
            actor_member: Vec::new(),
            member_cols: Vec::new(),
            scratch: Scratch::default(),
            // Keyed anew by every plan (`rekey`).
            rng: Rng::new(0),
            noise: NormalStream::new(0),
            normals: vec![0.0; 1024],
            normal_at: 1024,
            flops: 0.0,
            cpu_s: 0.0,
            imagined: Vec::new(),
            picks: Vec::new(),
            eligible: Vec::new(),
            pick_rows: Vec::new(),
            pick_ok: Vec::new(),
        }
    }

    /// Key this shard's streams by a batch of queries (see [`Planner::plan`]).
    fn rekey(&mut self, key: u64) {
        let seed = Rng::keyed(self.cfg.seed, &[0x91A7 + self.id as u64, key]).next_u64();
        self.rng = Rng::new(seed);
        self.noise = NormalStream::new(seed ^ 0xA5A5);
        self.normal_at = self.normals.len();
    }

    fn n_local(&self) -> usize {
        self.hi - self.lo
    }

    /// A standard normal from a buffered fast stream.
    fn normal(&mut self) -> f32 {
        if self.normal_at == self.normals.len() {
            self.noise.fill(&mut self.normals);
            self.normal_at = 0;
        }
        self.normal_at += 1;
        self.normals[self.normal_at - 1]
    }

    /// Draw this iteration's member of every trajectory and lay out one
    /// block of columns per member. All members: the `particles` of a
    /// sequence on every member. TS-infinity (PETS): each sequence's particles
    /// on members drawn for that sequence, without replacement while members
    /// last.
    fn layout(&mut self) {
        let members = self.nets.as_ref().unwrap().model.members();
        let (n_local, k) = (self.n_local(), self.slots);
        self.slot_member.clear();
        match self.cfg.propagation {
            Propagation::AllMembers => {
                for _ in 0..n_local {
                    for g in 0..members {
                        self.slot_member
                            .extend(std::iter::repeat_n(g, self.cfg.particles));
                    }
                }
            }
            Propagation::TsInf => {
                self.member_perm.clear();
                self.member_perm.extend(0..members);
                for _ in 0..n_local {
                    for j in 0..k {
                        if j % members == 0 {
                            for i in (1..members).rev() {
                                let r = self.rng.below(i as u64 + 1) as usize;
                                self.member_perm.swap(i, r);
                            }
                        }
                        self.slot_member.push(self.member_perm[j % members]);
                    }
                }
            }
        }
        // Counting sort of the trajectories by member.
        self.member_fill.clear();
        self.member_fill.resize(members, 0);
        for &g in &self.slot_member {
            self.member_fill[g] += 1;
        }
        self.blocks.clear();
        let mut start = 0;
        for g in 0..members {
            let n = self.member_fill[g];
            self.blocks.push(Block { start, n });
            self.member_fill[g] = start;
            start += computed_cols(n);
        }
        self.total_cols = start;
        // Buffers take the largest layout any TS-infinity draw can give
        // (every block padded by a vector) at once, so that no later draw
        // allocates; with all members the layout is always the same.
        let most = match self.cfg.propagation {
            Propagation::AllMembers => start,
            Propagation::TsInf => n_local * k + members * LANES,
        };
        self.col_seq.reserve(most);
        self.col_seq.clear();
        self.col_seq.resize(start, 0);
        for (t, &g) in self.slot_member.iter().enumerate() {
            self.col_seq[self.member_fill[g]] = t / k;
            self.member_fill[g] += 1;
        }
        for blk in &self.blocks {
            for c in blk.n..computed_cols(blk.n) {
                self.col_seq[blk.start + c] = self.col_seq[blk.start];
            }
        }
        self.cols_ld = self.cols_ld.max(padded_ld(most.max(1)));
        let (ld, din) = (self.cols_ld, self.obs_dim + self.act_dim);
        grow(&mut self.state_action, din * ld);
        for b in [
            &mut self.step_reward,
            &mut self.step_cost,
            &mut self.traj_return,
            &mut self.traj_cost,
            &mut self.alive,
        ] {
            grow(b, ld);
        }
        for v in self.q_values.iter_mut() {
            grow(v, ld);
        }
        let d = self.nets.as_ref().unwrap().model.noise_dim();
        grow(&mut self.model_eps, d * (n_local * k).max(1));
    }

    fn run(&mut self, job: Job) {
        let t = thread_cpu_s();
        match job {
            Job::Actor => self.actor_phase(),
            Job::Iterate => self.iterate(),
            Job::Prime | Job::Exit => {}
        }
        self.cpu_s += thread_cpu_s() - t;
    }

    /// CEM-AG: the actor's trajectories through the model, once per batch
    /// (pi_phi in the loop on one member per trajectory).
    /// Only their action sequences are kept; each iteration re-scores them.
    fn actor_phase(&mut self) {
        let nets = self.nets.clone().unwrap();
        let Some(actor) = nets.actor.clone() else {
            return;
        };
        let (od, ad, h) = (self.obs_dim, self.act_dim, self.cfg.horizon);
        let s_per_q = self.cfg.sequences();
        let pop = self.cfg.population;
        self.actor_seqs.clear();
        for i in 0..self.n_local() {
            let f = self.lo + i;
            let (q, s) = (f / s_per_q, f % s_per_q);
            if s >= pop {
                // The first actor sequence of a query is deterministic; the
                // others sample the policy when actor_sampling is on.
                let sample = self.cfg.actor_sampling && s > pop;
                self.actor_seqs.push((i, q, sample));
            }
        }
        let na = self.actor_seqs.len();
        if na == 0 {
            return;
        }
        let model = nets.model.clone();
        let members = model.members();
        let d = model.noise_dim();
        let din = od + ad;
        self.actor_ld = padded_ld(na).max(self.actor_ld);
        let ald = self.actor_ld;
        grow(&mut self.actor_state_action, din * ald);
        grow(&mut self.member_state_action, din * ald);
        grow(&mut self.actor_reward, ald);
        grow(&mut self.actor_cost, ald);
        grow(&mut self.actor_eps, ad * ald);
        grow(&mut self.model_eps, d * ald);
        self.actor_member.resize(na, 0);
        for (c, &(_, q, _)) in self.actor_seqs.iter().enumerate() {
            for f in 0..od {
                self.actor_state_action[f * ald + c] = self.start_obs[q * od + f];
            }
        }
        let any_sampled = self.actor_seqs.iter().any(|s| s.2);
        // Each actor trajectory stays on one member for the whole horizon, as
        // the sampled ones do: with all members the actor proposes on each
        // member in turn, with TS-infinity on a member drawn per trajectory.
        for c in 0..na {
            let nth = (self.lo + self.actor_seqs[c].0) % s_per_q - pop;
            self.actor_member[c] = match self.cfg.propagation {
                Propagation::AllMembers => nth % members,
                Propagation::TsInf => self.rng.below(members as u64) as usize,
            };
        }
        for t in 0..h {
            // a_t = pi(s_t): written into the action rows and kept.
            if any_sampled {
                for a in 0..ad {
                    for c in 0..na {
                        self.actor_eps[a * na + c] = if self.actor_seqs[c].2 {
                            self.normal()
                        } else {
                            0.0
                        };
                    }
                }
            }
            let (obs, acts) = self.actor_state_action.split_at_mut(od * ald);
            actor.act(
                obs,
                ald,
                na,
                any_sampled.then_some(&self.actor_eps[..ad * na]),
                acts,
                ald,
                &mut self.scratch,
            );
            for (c, &(i, _, _)) in self.actor_seqs.iter().enumerate() {
                for a in 0..ad {
                    self.actions[(i * h + t) * ad + a] =
                        self.actor_state_action[(od + a) * ald + c];
                }
            }
            self.flops += (na * actor.flops_per_sample()) as f64;
            if t + 1 == h {
                break;
            }
            // s_{t+1} on each trajectory's member (gathered by member).
            for g in 0..members {
                self.member_cols.clear();
                self.member_cols
                    .extend((0..na).filter(|&c| self.actor_member[c] == g));
                let ng = self.member_cols.len();
                if ng == 0 {
                    continue;
                }
                for f in 0..din {
                    for (j, &c) in self.member_cols.iter().enumerate() {
                        self.member_state_action[f * ald + j] =
                            self.actor_state_action[f * ald + c];
                    }
                }
                let eps = if self.cfg.model_noise {
                    self.noise.fill(&mut self.model_eps[..d * ng]);
                    Some(&self.model_eps[..d * ng])
                } else {
                    None
                };
                model.step(
                    g,
                    &mut self.member_state_action,
                    ald,
                    0,
                    ng,
                    eps,
                    &mut self.actor_reward,
                    &mut self.actor_cost,
                    &mut self.scratch,
                );
                for f in 0..od {
                    for (j, &c) in self.member_cols.iter().enumerate() {
                        self.actor_state_action[f * ald + c] =
                            self.member_state_action[f * ald + j];
                    }
                }
                self.flops += (ng * model.flops_per_sample()) as f64;
            }
        }
    }

    /// Sample this shard's population, roll every trajectory out, score it.
    fn iterate(&mut self) {
        let nets = self.nets.clone().unwrap();
        let model = nets.model.clone();
        let (od, ad, h) = (self.obs_dim, self.act_dim, self.cfg.horizon);
        let s_per_q = self.cfg.sequences();
        let pop = self.cfg.population;
        let actor_ok = nets.actor.is_some();
        self.layout();
        let (ld, n_local) = (self.cols_ld, self.n_local());

        // 1. Sample: a = clip(mu + sigma z), z standard normal, truncated at
        //    2 sigma when asked (sigma already capped by the coordinator).
        for i in 0..n_local {
            let f = self.lo + i;
            let (q, s) = (f / s_per_q, f % s_per_q);
            if s >= pop && actor_ok {
                continue; // an actor-proposed sequence, fixed for the batch
            }
            for t in 0..h {
                for a in 0..ad {
                    let at = (q * h + t) * ad + a;
                    let z = loop {
                        let z = self.normal();
                        if !self.cfg.truncated_sampling || z.abs() <= 2.0 {
                            break z;
                        }
                    };
                    let v = self.mean[at] + self.std[at] * z;
                    self.actions[(i * h + t) * ad + a] = v.clamp(LOW, HIGH);
                }
            }
        }

        // 2. Roll out, every column from its sequence's query state (padding
        //    columns copy a valid one: finite values, ignored).
        for b in 0..self.blocks.len() {
            let blk = self.blocks[b];
            for c in 0..computed_cols(blk.n) {
                let col = blk.start + c;
                let q = (self.lo + self.col_seq[col]) / s_per_q;
                for f in 0..od {
                    self.state_action[f * ld + col] = self.start_obs[q * od + f];
                }
                self.traj_return[col] = 0.0;
                self.traj_cost[col] = 0.0;
                self.alive[col] = if c < blk.n { 1.0 } else { 0.0 };
            }
        }
        let steps = match self.cfg.terminal_value {
            TerminalValue::LastAction => h - 1,
            _ => h,
        };
        let gamma = self.cfg.discount() as f32;
        let mut disc = 1.0f32;
        self.pick_imagined(steps);
        let row = imagined_row(od, self.act_dim);
        for t in 0..steps {
            self.write_actions(t);
            for b in 0..self.blocks.len() {
                let blk = self.blocks[b];
                if blk.n == 0 {
                    continue;
                }
                for (k, &(pt, pb, pc)) in self.picks.iter().enumerate() {
                    if pt == t && pb == b {
                        self.pick_ok[k] = self.alive[pc] == 1.0;
                        for f in 0..od + self.act_dim {
                            self.pick_rows[k * row + f] = self.state_action[f * ld + pc];
                        }
                    }
                }
                let d = model.noise_dim();
                let eps = if self.cfg.model_noise {
                    self.noise.fill(&mut self.model_eps[..d * blk.n]);
                    Some(&self.model_eps[..d * blk.n])
                } else {
                    None
                };
                model.step(
                    b,
                    &mut self.state_action,
                    ld,
                    blk.start,
                    blk.n,
                    eps,
                    &mut self.step_reward,
                    &mut self.step_cost,
                    &mut self.scratch,
                );
                self.flops += (blk.n * model.flops_per_sample()) as f64;
                let r = blk.start..blk.start + blk.n;
                // Rewards count until (and including) the step into the first
                // predicted termination; costs likewise.
                for c in r.clone() {
                    self.traj_return[c] += disc * self.alive[c] * self.step_reward[c];
                }
                let observed_cost = match self.cfg.cost {
                    CostSource::Observed => self.known.cost.as_mut(),
                    CostSource::Learned => None,
                };
                if observed_cost.is_none() && model.has_cost() {
                    for c in r.clone() {
                        self.traj_cost[c] += self.alive[c] * self.step_cost[c];
                    }
                }
                // The known functions of the predicted observation.
                let mut terminal = self.known.terminal.as_mut();
                if terminal.is_some() || observed_cost.is_some() {
                    let mut observed_cost = observed_cost;
                    for c in r {
                        if self.alive[c] == 0.0 {
                            continue;
                        }
                        for f in 0..od {
                            self.one_obs[f] = self.state_action[f * ld + c];
                        }
                        if let Some(cost) = observed_cost.as_mut() {
                            self.traj_cost[c] += cost(&self.one_obs);
                        }
                        if terminal.as_mut().is_some_and(|term| term(&self.one_obs)) {
                            self.alive[c] = 0.0;
                        }
                    }
                }
                for (k, &(pt, pb, pc)) in self.picks.iter().enumerate() {
                    if pt == t && pb == b && self.pick_ok[k] {
                        let r = &mut self.pick_rows[k * row..(k + 1) * row];
                        let base = od + self.act_dim;
                        r[base] = self.step_reward[pc];
                        for f in 0..od {
                            r[base + 1 + f] = self.state_action[f * ld + pc];
                        }
                        r[row - 1] = if self.alive[pc] == 0.0 { 1.0 } else { 0.0 };
                    }
                }
            }
            disc *= gamma;
        }
        for k in 0..self.picks.len() {
            if self.pick_ok[k] {
                self.imagined
                    .extend_from_slice(&self.pick_rows[k * row..(k + 1) * row]);
            }
        }

        // 3. Terminal value over every column at once (one network pass).
        let cols = self.total_cols;
        let heads = self.cfg.value_heads;
        let have_values = nets.values[0].is_some() && (heads == 1 || nets.values[1].is_some());
        let tv = match self.cfg.terminal_value {
            TerminalValue::Policy if have_values && actor_ok => true,
            TerminalValue::LastAction if have_values => true,
            _ => false,
        };
        if tv && cols > 0 {
            match self.cfg.terminal_value {
                TerminalValue::Policy => {
                    let actor = nets.actor.as_ref().unwrap();
                    let (obs, acts) = self.state_action.split_at_mut(od * ld);
                    actor.act(obs, ld, cols, None, acts, ld, &mut self.scratch);
                    self.flops += self.valid_cols() as f64 * actor.flops_per_sample() as f64;
                }
                _ => self.write_actions(h - 1),
            }
            for (k, v) in nets.values.iter().take(heads).enumerate() {
                let v = v.as_ref().unwrap();
                v.value(
                    &self.state_action,
                    ld,
                    cols,
                    &mut self.q_values[k],
                    &mut self.scratch,
                );
                self.flops += self.valid_cols() as f64 * v.flops_per_sample() as f64;
            }
            for c in 0..cols {
                let mut q = self.q_values[0][c];
                if heads == 2 {
                    q = q.min(self.q_values[1][c]);
                }
                self.traj_return[c] += disc * self.alive[c] * q;
            }
        }

        // 4. Per sequence: mean return over its trajectories, max cost.
        for i in 0..n_local {
            self.seq_return[i] = 0.0;
            self.seq_cost[i] = f32::NEG_INFINITY;
        }
        for blk in &self.blocks {
            for c in blk.start..blk.start + blk.n {
                let i = self.col_seq[c];
                self.seq_return[i] += self.traj_return[c];
                self.seq_cost[i] = self.seq_cost[i].max(self.traj_cost[c]);
            }
        }
        for i in 0..n_local {
            self.seq_return[i] /= self.slots as f32;
        }
    }

    /// Choose `imagined_per_iteration` (model step, column) pairs uniformly
    /// among this iteration's trajectories of training queries (none by
    /// default; section 2.5.4 augments with training-time search only).
    fn pick_imagined(&mut self, steps: usize) {
        self.picks.clear();
        let m = self.cfg.imagined_per_iteration;
        if m == 0 || steps == 0 {
            return;
        }
        self.eligible.clear();
        // Room for every column at once: a later draw never allocates.
        self.eligible.reserve(self.n_local() * self.slots);
        let s_per_q = self.cfg.sequences();
        for (b, blk) in self.blocks.iter().enumerate() {
            for c in blk.start..blk.start + blk.n {
                if self.explore[(self.lo + self.col_seq[c]) / s_per_q] {
                    self.eligible.push((b, c));
                }
            }
        }
        if self.eligible.is_empty() {
            return;
        }
        for _ in 0..m {
            let (b, c) = self.eligible[self.rng.below(self.eligible.len() as u64) as usize];
            let t = self.rng.below(steps as u64) as usize;
            self.picks.push((t, b, c));
        }
        grow(
            &mut self.pick_rows,
            m * imagined_row(self.obs_dim, self.act_dim),
        );
        self.pick_ok.clear();
        self.pick_ok.resize(m, false);
    }

    fn valid_cols(&self) -> usize {
        self.blocks.iter().map(|b| b.n).sum()
    }

    /// Step t's actions into the action rows of every valid column.
    fn write_actions(&mut self, t: usize) {
        let (od, ad, h, ld) = (self.obs_dim, self.act_dim, self.cfg.horizon, self.cols_ld);
        for blk in &self.blocks {
            for c in blk.start..blk.start + blk.n {
                let i = self.col_seq[c];
                let act = &self.actions[(i * h + t) * ad..(i * h + t + 1) * ad];
                for (a, &v) in act.iter().enumerate() {
                    self.state_action[(od + a) * ld + c] = v;
                }
            }
        }
    }
}

/// Floats per imagined transition: [s, a, r, s', terminated].
pub fn imagined_row(obs_dim: usize, act_dim: usize) -> usize {
    2 * obs_dim + act_dim + 2
}

/// The planner: configuration, shards (one per thread), per-query
/// distributions and the warm-start memory.
pub struct Planner {
    cfg: PlannerConfig,
    od: usize,
    ad: usize,
    pool: Pool,
    ranges: Vec<(usize, usize)>,
    mean: Vec<f32>,
    var: Vec<f32>,
    std: Vec<f32>,
    actions: Vec<f32>,
    scores: Vec<f32>,
    costs: Vec<f32>,
    order: Vec<u32>,
    weights: Vec<f64>,
    pi0: Vec<f32>,
    s0buf: Vec<f32>,
    scratch: Scratch,
    warm: WarmStarts,
    rng: Rng,
    stats: PlannerStats,
    /// The environment gives Safe LOOP's cost (`planner.cost = "observed"`).
    observed_cost: bool,
}

impl Planner {
    /// `known` makes the environment's functions of an observation, once per
    /// thread ([`Known::of_env`]; `Known::default`: none, e.g. the
    /// benchmark's synthetic task).
    pub fn new(
        cfg: PlannerConfig,
        obs_dim: usize,
        act_dim: usize,
        known: &dyn Fn() -> Known,
    ) -> Result<Self, String> {
        cfg.validate()?;
        let shards: Vec<Known> = (0..cfg.threads).map(|_| known()).collect();
        shards[0].check(&cfg)?;
        let observed_cost = shards[0].cost.is_some();
        let shards: Vec<Arc<Mutex<Shard>>> = shards
            .into_iter()
            .enumerate()
            .map(|(w, k)| Arc::new(Mutex::new(Shard::new(&cfg, obs_dim, act_dim, w, k))))
            .collect();
        Ok(Planner {
            od: obs_dim,
            ad: act_dim,
            pool: Pool::new(shards),
            ranges: Vec::new(),
            mean: Vec::new(),
            var: Vec::new(),
            std: Vec::new(),
            actions: Vec::new(),
            scores: Vec::new(),
            costs: Vec::new(),
            order: Vec::new(),
            weights: Vec::new(),
            pi0: Vec::new(),
            s0buf: Vec::new(),
            scratch: Scratch::default(),
            warm: WarmStarts::default(),
            // Keyed anew by every plan (see `plan`).
            rng: Rng::new(0),
            stats: PlannerStats::default(),
            observed_cost: observed_cost && cfg.cost == CostSource::Observed,
            cfg,
        })
    }

    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }
    /// (obs_dim, act_dim).
    pub fn dims(&self) -> (usize, usize) {
        (self.od, self.ad)
    }
    pub fn stats(&self) -> PlannerStats {
        self.stats
    }
    /// CPU seconds each shard's thread has spent in rollouts so far (shard 0
    /// runs on the calling thread).
    pub fn shard_cpu_seconds(&self) -> Vec<f64> {
        self.pool
            .shards
            .iter()
            .map(|s| s.lock().unwrap().cpu_s)
            .collect()
    }

    /// Move the model transitions picked during planning (section 2.5.4,
    /// `imagined_per_iteration` per iteration and thread) onto `out`: rows of
    /// [s (obs_dim), a (act_dim), r, s' (obs_dim), terminated (0 or 1)].
    pub fn drain_imagined(&mut self, out: &mut Vec<f32>) {
        for s in &self.pool.shards {
            let mut s = s.lock().unwrap();
            out.extend_from_slice(&s.imagined);
            s.imagined.clear();
        }
    }

    /// The starting mean of a query (the middle of the box without warm starts).
    fn warm_mean(&self, query: &Query, m: &mut [f32]) {
        m.fill(0.5 * (LOW + HIGH));
        if self.cfg.warm_start {
            self.warm.start(query, self.ad, m);
        }
    }

    #[cfg(test)]
    fn start_mean(&self, query: &Query) -> Vec<f32> {
        let mut m = vec![0.0; self.cfg.horizon * self.ad];
        self.warm_mean(query, &mut m);
        m
    }

    /// Trajectories per sequence for a model with `members` members.
    fn slots(&self, members: usize) -> usize {
        match self.cfg.propagation {
            Propagation::AllMembers => self.cfg.particles * members,
            Propagation::TsInf => self.cfg.particles,
        }
    }

    fn run_phase(&mut self, job: Job) {
        self.pool.run(job);
    }

    /// Plan one action per query. `out` must hold at least `queries.len()`
    /// plans; their action vectors are reused. Every random draw of a plan
    /// comes from streams keyed by its queries (actor, copy, episode, step),
    /// so a plan depends on what was asked, not on the plans before it: a
    /// planner restarted mid-run plans as the old one would have.
    pub fn plan(&mut self, nets: &Nets, queries: &[Query], out: &mut [Plan]) {
        let (od, ad, h) = (self.od, self.ad, self.cfg.horizon);
        let nq = queries.len();
        assert!(nq <= self.cfg.max_batch, "batch of {nq} over max_batch");
        assert!(out.len() >= nq);
        assert_eq!(nets.model.obs_dim(), od, "model obs_dim");
        assert_eq!(nets.model.act_dim(), ad, "model act_dim");
        if nq == 0 {
            return;
        }
        let s_per_q = self.cfg.sequences();
        let members = nets.model.members();
        let k_total = self.slots(members);
        let hw = h * ad;
        grow(&mut self.mean, nq * hw);
        grow(&mut self.var, nq * hw);
        grow(&mut self.std, nq * hw);
        grow(&mut self.actions, nq * s_per_q * hw);
        grow(&mut self.scores, nq * s_per_q);
        grow(&mut self.costs, nq * s_per_q);
        self.weights.resize(s_per_q, 0.0);

        // 1. Starting distributions: warm start or zero mean, variance reset.
        let var0 = (HIGH - LOW) * (HIGH - LOW) / 16.0;
        for (q, query) in queries.iter().enumerate() {
            assert_eq!(query.obs.len(), od, "query obs width");
            let mut m = std::mem::take(&mut self.mean);
            self.warm_mean(query, &mut m[q * hw..(q + 1) * hw]);
            self.mean = m;
            self.var[q * hw..(q + 1) * hw].fill(var0);
        }

        // pi(s_0) for the actor-distance diagnostic: one pass over the queries.
        if let Some(actor) = &nets.actor {
            let ld0 = padded_ld(nq);
            grow(&mut self.s0buf, od * ld0);
            grow(&mut self.pi0, ad * ld0);
            for (q, query) in queries.iter().enumerate() {
                for f in 0..od {
                    self.s0buf[f * ld0 + q] = query.obs[f];
                }
            }
            actor.act(
                &self.s0buf,
                ld0,
                nq,
                None,
                &mut self.pi0,
                ld0,
                &mut self.scratch,
            );
        }

        // 2. Shards: contiguous ranges of the nq x S sequences, cut where
        //    every member block stays a whole number of vectors when possible.
        let total = nq * s_per_q;
        let w_count = self.pool.shards.len();
        let per_member = match self.cfg.propagation {
            Propagation::AllMembers => self.cfg.particles,
            Propagation::TsInf => 1,
        };
        let align = LANES / gcd(LANES, per_member);
        self.ranges.clear();
        let mut lo = 0;
        for w in 0..w_count {
            let hi = if w + 1 == w_count {
                total
            } else {
                let target = total * (w + 1) / w_count;
                ((target + align / 2) / align * align).clamp(lo, total)
            };
            self.ranges.push((lo, hi));
            lo = hi;
        }
        let key = queries_key(queries);
        self.rng = Rng::keyed(self.cfg.seed, &[0x9A77, key]);
        for (w, shard) in self.pool.shards.iter().enumerate() {
            let mut s = shard.lock().unwrap();
            s.rekey(key);
            let (lo, hi) = self.ranges[w];
            s.nets = Some(nets.clone());
            s.lo = lo;
            s.hi = hi;
            grow(&mut s.start_obs, nq * od);
            for (q, query) in queries.iter().enumerate() {
                s.start_obs[q * od..(q + 1) * od].copy_from_slice(query.obs);
            }
            grow(&mut s.actions, (hi - lo) * hw);
            grow(&mut s.seq_return, hi - lo);
            grow(&mut s.seq_cost, hi - lo);
            grow(&mut s.mean, nq * hw);
            grow(&mut s.std, nq * hw);
            s.slots = k_total;
            s.explore.clear();
            s.explore.extend(queries.iter().map(|q| q.explore));
            s.flops = 0.0;
        }
        let actor_ok = nets.actor.is_some() && self.cfg.actor_trajectories > 0;
        if actor_ok {
            self.run_phase(Job::Actor);
        }

        // 3. Iterations. Each plan's actor_elite_fraction counts the actor's
        //    elites over the iterations until the last one turns it into the fraction.
        for plan in out[..nq].iter_mut() {
            plan.actor_elite_fraction = 0.0;
        }
        let costed = self.observed_cost || nets.model.has_cost();
        let safe_rule = self.cfg.cost_threshold.filter(|_| costed);
        for it in 0..self.cfg.iterations {
            // Sampling std: sqrt(var), capped by half the distance to each
            // bound so that 2 sigma stays inside (truncated sampling).
            for i in 0..nq * hw {
                let mut v = self.var[i];
                if self.cfg.truncated_sampling {
                    let (lb, ub) = (self.mean[i] - LOW, HIGH - self.mean[i]);
                    v = v.min((lb / 2.0).powi(2)).min((ub / 2.0).powi(2));
                }
                self.std[i] = v.max(0.0).sqrt();
            }
            for shard in &self.pool.shards {
                let mut s = shard.lock().unwrap();
                s.mean[..nq * hw].copy_from_slice(&self.mean[..nq * hw]);
                s.std[..nq * hw].copy_from_slice(&self.std[..nq * hw]);
            }
            self.run_phase(Job::Iterate);
            for (w, shard) in self.pool.shards.iter().enumerate() {
                let s = shard.lock().unwrap();
                let (lo, hi) = self.ranges[w];
                self.scores[lo..hi].copy_from_slice(&s.seq_return[..hi - lo]);
                self.costs[lo..hi].copy_from_slice(&s.seq_cost[..hi - lo]);
                self.actions[lo * hw..hi * hw].copy_from_slice(&s.actions[..(hi - lo) * hw]);
            }
            let last = it + 1 == self.cfg.iterations;
            for (q, query) in queries.iter().enumerate() {
                let scores = &self.scores[q * s_per_q..(q + 1) * s_per_q];
                let costs = &self.costs[q * s_per_q..(q + 1) * s_per_q];
                let acts = &self.actions[q * s_per_q * hw..(q + 1) * s_per_q * hw];
                let mean = &mut self.mean[q * hw..(q + 1) * hw];
                let var = &mut self.var[q * hw..(q + 1) * hw];
                let candidates = Candidates {
                    actions: acts,
                    scores,
                    costs,
                    hw,
                };
                let refit = match self.cfg.optimizer {
                    Optimizer::Cem => refit_cem(
                        &self.cfg,
                        &candidates,
                        safe_rule,
                        &mut self.order,
                        mean,
                        var,
                    ),
                    Optimizer::Mppi => refit_mppi(
                        &self.cfg,
                        &candidates,
                        safe_rule,
                        &mut self.order,
                        &mut self.weights,
                        mean,
                        var,
                    ),
                };
                let plan = &mut out[q];
                plan.actor_elite_fraction += refit.actor_elites as f32;
                plan.safe_fraction = refit.safe_fraction;
                if last {
                    plan.predicted_return = refit.predicted_return;
                    plan.predicted_cost = refit.predicted_cost;
                    // 4. The executed sequence: the mean, or in MPPI training a
                    //    population member drawn by weight.
                    if self.cfg.optimizer == Optimizer::Mppi && query.explore {
                        let pick = pick_by_weight(&self.weights, self.rng.uniform());
                        mean.copy_from_slice(&acts[pick * hw..(pick + 1) * hw]);
                    }
                    plan.action.clear();
                    plan.action.extend_from_slice(&mean[..ad]);
                    // Figure 2.7: the fraction of actor-proposed sequences that
                    // make the elites, averaged over the iterations.
                    plan.actor_elite_fraction = if actor_ok {
                        plan.actor_elite_fraction
                            / (self.cfg.actor_trajectories * self.cfg.iterations) as f32
                    } else {
                        0.0
                    };
                    plan.actor_distance = match &nets.actor {
                        Some(_) => {
                            let ld0 = padded_ld(nq);
                            (0..ad)
                                .map(|a| (plan.action[a] - self.pi0[a * ld0 + q]).powi(2))
                                .sum::<f32>()
                                .sqrt()
                        }
                        None => 0.0,
                    };
                }
            }
        }

        // Keep each plan for the warm start.
        if self.cfg.warm_start {
            for (q, query) in queries.iter().enumerate() {
                self.warm.keep(query, &self.mean[q * hw..(q + 1) * hw]);
            }
        }
        self.stats.batches += 1;
        self.stats.queries += nq as u64;
        for shard in &self.pool.shards {
            self.stats.flops += shard.lock().unwrap().flops;
        }
        if let Some(actor) = &nets.actor {
            self.stats.flops += (nq * actor.flops_per_sample()) as f64;
        }
    }
}

/// The shards and the threads that run them: shard 0 on the calling
/// thread, shard w on worker w.
struct Pool {
    shards: Vec<Arc<Mutex<Shard>>>,
    workers: Vec<Worker>,
}

impl Pool {
    fn new(shards: Vec<Arc<Mutex<Shard>>>) -> Pool {
        let workers = shards[1..]
            .iter()
            .enumerate()
            .map(|(w, shard)| {
                let (jobs, rx) = sync_channel::<Job>(1);
                let (done_tx, done) = sync_channel::<()>(1);
                let shard = shard.clone();
                let handle = std::thread::Builder::new()
                    .name(format!("planner-{}", w + 1))
                    .spawn(move || {
                        while let Ok(job) = rx.recv() {
                            if job == Job::Exit {
                                break;
                            }
                            if job == Job::Prime {
                                std::thread::sleep(std::time::Duration::from_millis(2));
                            }
                            shard.lock().unwrap().run(job);
                            if done_tx.send(()).is_err() {
                                break;
                            }
                        }
                    })
                    .expect("spawn a planner thread");
                Worker {
                    jobs,
                    done,
                    handle: Some(handle),
                }
            })
            .collect();
        let pool = Pool { shards, workers };
        // A thread's first blocking wait allocates its waiting context, and
        // a channel's first waiter its waker entry. Wait on every worker now,
        // not in the first plan whose workers happen to finish after this
        // thread (on a loaded machine): planning then allocates nothing.
        pool.run(Job::Prime);
        pool
    }

    /// Run one phase on every shard and wait for all of them.
    fn run(&self, job: Job) {
        for w in &self.workers {
            w.jobs.send(job).expect("planner thread alive");
        }
        self.shards[0].lock().unwrap().run(job);
        for w in &self.workers {
            w.done.recv().expect("planner thread alive");
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        for w in &mut self.workers {
            let _ = w.jobs.send(Job::Exit);
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// The last plan of every (actor, env) pair, to start its next query from.
/// A key of a batch of queries: what a plan's streams are keyed by.
fn queries_key(queries: &[Query]) -> u64 {
    let mix = |h: u64, x: u64| (h ^ x).wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(29);
    queries.iter().fold(queries.len() as u64, |h, q| {
        let h = mix(h, q.actor as u64);
        let h = mix(h, q.env_index as u64);
        let h = mix(h, q.episode);
        let h = mix(h, q.step);
        mix(h, q.explore as u64)
    })
}

#[derive(Default)]
struct WarmStarts {
    entries: HashMap<(u32, u32), Warm>,
    uses: u64,
}

impl WarmStarts {
    /// Shift the same actor, env and episode's last plan by the steps since
    /// (its last action repeated) into `m`; leave `m` where there is none.
    fn start(&self, query: &Query, ad: usize, m: &mut [f32]) {
        let h = m.len() / ad;
        if let Some(w) = self.entries.get(&(query.actor, query.env_index)) {
            let shift = query.step.wrapping_sub(w.step) as usize;
            if w.episode == query.episode && (1..h).contains(&shift) {
                for t in 0..h {
                    let from = (t + shift).min(h - 1);
                    m[t * ad..(t + 1) * ad].copy_from_slice(&w.plan[from * ad..(from + 1) * ad]);
                }
            }
        }
    }

    /// Keep `plan` as the query's pair's latest (least recently used pairs
    /// go first beyond `MAX_WARM`).
    fn keep(&mut self, query: &Query, plan: &[f32]) {
        self.uses += 1;
        let key = (query.actor, query.env_index);
        if !self.entries.contains_key(&key) && self.entries.len() >= MAX_WARM {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, w)| w.used)
                .map(|(k, _)| *k);
            if let Some(k) = oldest {
                self.entries.remove(&k);
            }
        }
        let w = self.entries.entry(key).or_insert_with(|| Warm {
            episode: query.episode,
            step: query.step,
            plan: Vec::with_capacity(plan.len()),
            used: 0,
        });
        w.episode = query.episode;
        w.step = query.step;
        w.used = self.uses;
        w.plan.clear();
        w.plan.extend_from_slice(plan);
    }
}

/// One query's candidates after an iteration: sequence s has the actions
/// `actions[s * hw..(s + 1) * hw]`, the mean return `scores[s]` over its
/// trajectories and the cost `costs[s]` (the max over them). Sequences from
/// `population` on are the actor's.
struct Candidates<'a> {
    actions: &'a [f32],
    scores: &'a [f32],
    costs: &'a [f32],
    hw: usize,
}

/// What one refit of a query's distribution reports.
struct Refit {
    /// Of the elites (MPPI: weighted).
    predicted_return: f32,
    predicted_cost: f32,
    /// Actor sequences among the elites (MPPI: the top `elites` by return).
    actor_elites: usize,
    /// Sequences under the cost threshold (1 when unconstrained).
    safe_fraction: f32,
}

impl Candidates<'_> {
    fn len(&self) -> usize {
        self.scores.len()
    }
    /// Safe LOOP's rule: a sequence is safe under the threshold; with fewer
    /// than `min_safe` safe ones the refit minimises cost instead.
    fn safety(&self, threshold: Option<f64>, min_safe: usize) -> (usize, bool) {
        let n_safe = (0..self.len()).filter(|&s| self.safe(s, threshold)).count();
        (n_safe, threshold.is_some() && n_safe < min_safe)
    }
    fn safe(&self, s: usize, threshold: Option<f64>) -> bool {
        threshold.is_none_or(|c| (self.costs[s] as f64) < c)
    }
    fn actor_count(&self, set: &[u32], population: usize) -> usize {
        set.iter().filter(|&&s| s as usize >= population).count()
    }
}

/// Thesis eq. 2.4: the elites are the top `elites` by return among the safe
/// sequences (or the cheapest when too few are safe); mu <- alpha
/// mean(elites) + (1 - alpha) mu, the variance likewise.
fn refit_cem(
    cfg: &PlannerConfig,
    c: &Candidates,
    threshold: Option<f64>,
    order: &mut Vec<u32>,
    mean: &mut [f32],
    var: &mut [f32],
) -> Refit {
    let (n_safe, minimise_cost) = c.safety(threshold, cfg.min_safe);
    let e = cfg.elites;
    order.clear();
    if minimise_cost {
        order.extend(0..c.len() as u32);
        top_k(order, e, |s| -c.costs[s as usize]);
        order.truncate(e);
    } else {
        order.extend((0..c.len() as u32).filter(|&s| c.safe(s as usize, threshold)));
        let k = e.min(order.len());
        top_k(order, k, |s| c.scores[s as usize]);
        order.truncate(k);
    }
    let ne = order.len() as f32;
    let alpha = cfg.alpha as f32;
    for x in 0..c.hw {
        let at = |s: u32| c.actions[s as usize * c.hw + x];
        let m = order.iter().map(|&s| at(s)).sum::<f32>() / ne;
        let v = order.iter().map(|&s| (at(s) - m).powi(2)).sum::<f32>() / ne;
        mean[x] = alpha * m + (1.0 - alpha) * mean[x];
        var[x] = alpha * v + (1.0 - alpha) * var[x];
    }
    Refit {
        predicted_return: order.iter().map(|&s| c.scores[s as usize]).sum::<f32>() / ne,
        predicted_cost: order.iter().map(|&s| c.costs[s as usize]).sum::<f32>() / ne,
        actor_elites: c.actor_count(order, cfg.population),
        safe_fraction: n_safe as f32 / c.len() as f32,
    }
}

/// The authors' MPPI: weights w = exp(kappa (R - max R)) over the safe
/// sequences (scoring -cost over all when too few are safe); mu is the
/// weighted mean, the variance `mppi_keep` old + the rest weighted. Leaves
/// the weights in `weights` (the executed sequence is drawn from them).
fn refit_mppi(
    cfg: &PlannerConfig,
    c: &Candidates,
    threshold: Option<f64>,
    order: &mut Vec<u32>,
    weights: &mut [f64],
    mean: &mut [f32],
    var: &mut [f32],
) -> Refit {
    let n = c.len();
    let (n_safe, minimise_cost) = c.safety(threshold, cfg.min_safe);
    let value = |s: usize| -> f64 {
        if minimise_cost {
            -(c.costs[s] as f64)
        } else {
            c.scores[s] as f64
        }
    };
    let candidate = |s: usize| minimise_cost || c.safe(s, threshold);
    let best = (0..n)
        .filter(|&s| candidate(s))
        .map(value)
        .filter(|v| !v.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
    let mut total_w = 0.0;
    for (s, w) in weights.iter_mut().enumerate().take(n) {
        let v = value(s);
        *w = if candidate(s) && v.is_finite() && best.is_finite() {
            (cfg.kappa * (v - best)).exp()
        } else {
            0.0
        };
        total_w += *w;
    }
    if total_w <= 0.0 {
        // Every score non-finite: keep the distribution.
        weights.iter_mut().for_each(|w| *w = 1.0 / n as f64);
        total_w = 1.0;
    }
    let norm = total_w + 1e-10;
    let keep = cfg.mppi_keep as f32;
    for x in 0..c.hw {
        let at = |s: usize| c.actions[s * c.hw + x] as f64;
        let m = (0..n).map(|s| weights[s] * at(s)).sum::<f64>() / norm;
        let v = (0..n)
            .map(|s| weights[s] * (at(s) - m).powi(2))
            .sum::<f64>()
            / total_w;
        mean[x] = m as f32;
        var[x] = keep * var[x] + (1.0 - keep) * v as f32;
    }
    let weighted =
        |f: &[f32]| ((0..n).map(|s| weights[s] * f[s] as f64).sum::<f64>() / total_w) as f32;
    // Actor usage: actor sequences among the top `elites` by return.
    order.clear();
    order.extend(0..n as u32);
    let e = cfg.elites.min(n);
    top_k(order, e, |s| c.scores[s as usize]);
    order.truncate(e);
    Refit {
        predicted_return: weighted(c.scores),
        predicted_cost: weighted(c.costs),
        actor_elites: c.actor_count(order, cfg.population),
        safe_fraction: n_safe as f32 / n as f32,
    }
}

/// The index drawn by weight with `u` uniform in [0, 1).
fn pick_by_weight(weights: &[f64], u: f64) -> usize {
    let total: f64 = weights.iter().sum();
    let mut u = u * total;
    for (s, &w) in weights.iter().enumerate() {
        if u < w {
            return s;
        }
        u -= w;
    }
    weights.len() - 1
}

/// The calling thread's CPU time, seconds (it does not advance while
/// another process holds the core, unlike wall time).
pub fn thread_cpu_s() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into `t`.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Reorder `idx` so that its first `k` entries are those with the largest
/// `key` (NaN counts as the smallest), in no particular order.
fn top_k(idx: &mut [u32], k: usize, key: impl Fn(u32) -> f32) {
    if k == 0 || k >= idx.len() {
        return;
    }
    let val = |s: u32| {
        let v = key(s);
        if v.is_nan() {
            f32::NEG_INFINITY
        } else {
            v
        }
    };
    idx.select_nth_unstable_by(k - 1, |&a, &b| val(b).total_cmp(&val(a)).then(a.cmp(&b)));
}

#[cfg(test)]
mod tests {
    use super::*;

    type StepFn = dyn Fn(usize, &[f32], &[f32], &mut [f32]) -> (f32, f32) + Send + Sync;

    /// An exact model: member g maps (s, a) to (s', reward, cost).
    struct Analytic {
        od: usize,
        ad: usize,
        members: usize,
        cost: bool,
        f: Box<StepFn>,
    }

    impl Dynamics for Analytic {
        fn obs_dim(&self) -> usize {
            self.od
        }
        fn act_dim(&self) -> usize {
            self.ad
        }
        fn members(&self) -> usize {
            self.members
        }
        fn has_cost(&self) -> bool {
            self.cost
        }
        fn noise_dim(&self) -> usize {
            self.od + 2
        }
        fn version(&self) -> u64 {
            7
        }
        fn step(
            &self,
            g: usize,
            xa: &mut [f32],
            ld: usize,
            c0: usize,
            n: usize,
            _eps: Option<&[f32]>,
            reward: &mut [f32],
            cost: &mut [f32],
            _scratch: &mut Scratch,
        ) {
            let (mut s, mut a, mut next) =
                (vec![0.0; self.od], vec![0.0; self.ad], vec![0.0; self.od]);
            for c in c0..c0 + n {
                for f in 0..self.od {
                    s[f] = xa[f * ld + c];
                }
                for f in 0..self.ad {
                    a[f] = xa[(self.od + f) * ld + c];
                }
                let (r, k) = (self.f)(g, &s, &a, &mut next);
                for f in 0..self.od {
                    xa[f * ld + c] = next[f];
                }
                reward[c] = r;
                cost[c] = k;
            }
        }
    }

    struct ConstActor(Vec<f32>);
    impl ActorNet for ConstActor {
        fn act_dim(&self) -> usize {
            self.0.len()
        }
        fn version(&self) -> u64 {
            3
        }
        fn act(
            &self,
            _: &[f32],
            _: usize,
            n: usize,
            _: Option<&[f32]>,
            out: &mut [f32],
            ldo: usize,
            _: &mut Scratch,
        ) {
            for (a, &v) in self.0.iter().enumerate() {
                out[a * ldo..a * ldo + n].fill(v);
            }
        }
    }

    /// Q(s, a) = f(s) (the value of the state reached).
    type ValueFn = dyn Fn(&[f32]) -> f32 + Send + Sync;
    struct StateValue(Box<ValueFn>, usize);
    impl ValueNet for StateValue {
        fn version(&self) -> u64 {
            5
        }
        fn value(&self, xa: &[f32], ld: usize, n: usize, out: &mut [f32], _: &mut Scratch) {
            let mut s = vec![0.0; self.1];
            for (c, o) in out.iter_mut().enumerate().take(n) {
                for (f, v) in s.iter_mut().enumerate() {
                    *v = xa[f * ld + c];
                }
                *o = (self.0)(&s);
            }
        }
    }

    fn nets(model: Analytic) -> Nets {
        Nets {
            model: Arc::new(model),
            actor: None,
            values: [None, None],
        }
    }

    fn query(obs: &[f32]) -> Query<'_> {
        Query {
            actor: 0,
            env_index: 0,
            episode: 0,
            step: 0,
            obs,
            explore: false,
        }
    }

    fn plan_one(cfg: PlannerConfig, nets: &Nets, obs: &[f32]) -> Plan {
        let (od, ad) = (nets.model.obs_dim(), nets.model.act_dim());
        let mut p = Planner::new(cfg, od, ad, &Known::default).unwrap();
        let mut out = vec![Plan::default()];
        p.plan(nets, &[query(obs)], &mut out);
        out.pop().unwrap()
    }

    /// r_t = -|a_t - c_t|^2 (the state counts the steps): the optimum is c.
    fn quadratic(targets: Vec<[f32; 2]>) -> Analytic {
        Analytic {
            od: 1,
            ad: 2,
            members: 1,
            cost: false,
            f: Box::new(move |_, s, a, next| {
                let t = (s[0] as usize).min(targets.len() - 1);
                next[0] = s[0] + 1.0;
                let c = targets[t];
                (-(a[0] - c[0]).powi(2) - (a[1] - c[1]).powi(2), 0.0)
            }),
        }
    }

    #[test]
    fn cem_finds_the_optimum_of_a_quadratic() {
        let targets = vec![[0.3f32, -0.5], [0.7, 0.1], [-0.2, 0.4]];
        let n = nets(quadratic(targets.clone()));
        for threads in [1, 2] {
            let cfg = PlannerConfig {
                horizon: 3,
                iterations: 40,
                actor_trajectories: 0,
                particles: 1,
                model_noise: false,
                terminal_value: TerminalValue::None,
                threads,
                seed: 11,
                ..Default::default()
            };
            let plan = plan_one(cfg, &n, &[0.0]);
            for a in 0..2 {
                assert!(
                    (plan.action[a] - targets[0][a]).abs() < 0.02,
                    "threads {threads}: action {:?} vs {:?}",
                    plan.action,
                    targets[0]
                );
            }
            // The final elites score near the optimum (0).
            assert!(plan.predicted_return > -0.01, "{plan:?}");
        }
        // The authors' MPPI weighting finds it too (kappa sharpened for a
        // small scale), less precisely: its mean lands within about 0.05 of
        // the optimum for half the seeds and farther for some (30 seeds:
        // median 0.05, worst 0.37; more iterations do not change that), so
        // the median over seeds is checked (a guess in the box is ~0.5 off).
        let mut errors: Vec<f32> = (0..15)
            .map(|seed| {
                let cfg = PlannerConfig {
                    optimizer: Optimizer::Mppi,
                    kappa: 200.0,
                    horizon: 3,
                    iterations: 20,
                    actor_trajectories: 0,
                    particles: 1,
                    model_noise: false,
                    terminal_value: TerminalValue::None,
                    seed,
                    ..Default::default()
                };
                let plan = plan_one(cfg, &n, &[0.0]);
                (plan.action[0] - 0.3)
                    .abs()
                    .max((plan.action[1] + 0.5).abs())
            })
            .collect();
        errors.sort_by(f32::total_cmp);
        assert!(errors[7] < 0.1, "MPPI's errors over 15 seeds: {errors:?}");
    }

    #[test]
    fn imagined_transitions_are_the_models_steps() {
        let targets = vec![[0.3f32, -0.5], [0.7, 0.1], [-0.2, 0.4]];
        let n = nets(quadratic(targets.clone()));
        for threads in [1, 2] {
            let cfg = PlannerConfig {
                horizon: 3,
                iterations: 4,
                actor_trajectories: 0,
                particles: 2,
                terminal_value: TerminalValue::None,
                imagined_per_iteration: 7,
                threads,
                ..Default::default()
            };
            let mut p = Planner::new(cfg, 1, 2, &Known::default).unwrap();
            let mut out = vec![Plan::default(), Plan::default()];
            let train = Query {
                explore: true,
                ..query(&[0.0])
            };
            p.plan(&n, &[train], &mut out);
            let mut rows = Vec::new();
            p.drain_imagined(&mut rows);
            let row = imagined_row(1, 2);
            assert_eq!(rows.len(), 7 * 4 * threads * row, "threads {threads}");
            for r in rows.chunks_exact(row) {
                let (s, a, rew, next, done) = (r[0], [r[1], r[2]], r[3], r[4], r[5]);
                let c = targets[s as usize];
                assert_eq!(next, s + 1.0);
                let want = -(a[0] - c[0]).powi(2) - (a[1] - c[1]).powi(2);
                assert!((rew - want).abs() < 1e-5, "{rew} vs {want}");
                assert_eq!(done, 0.0);
            }
            rows.clear();
            p.drain_imagined(&mut rows);
            assert!(rows.is_empty(), "drained once");

            // Evaluation queries (explore = false, here from s = 10) feed
            // nothing, alone or batched with a training query.
            let eval = Query {
                env_index: 1,
                ..query(&[10.0])
            };
            p.plan(&n, &[eval], &mut out);
            p.drain_imagined(&mut rows);
            assert!(rows.is_empty(), "an evaluation query fed the augmentation");
            p.plan(&n, &[eval, train], &mut out);
            p.drain_imagined(&mut rows);
            assert!(!rows.is_empty());
            assert!(
                rows.chunks_exact(row).all(|r| r[0] < 10.0),
                "a transition from the evaluation query"
            );
        }
    }

    /// A two-step trap with a perfect model and a known Q: s' = a, r(s, a) =
    /// a - 10 relu(s - 0.5). Greedily a = 1 pays 1 now and -5 at the next
    /// step; Q^pi of the policy pi = 0 is Q(s, pi(s)) = -10 relu(s - 0.5).
    /// Horizon 1 without a terminal value walks in; with it the planner
    /// stops at the edge, a = 0.5.
    #[test]
    fn the_terminal_value_avoids_a_trap_a_short_horizon_falls_into() {
        let trap = || Analytic {
            od: 1,
            ad: 1,
            members: 1,
            cost: false,
            f: Box::new(|_, s, a, next| {
                next[0] = a[0];
                (a[0] - 10.0 * (s[0] - 0.5).max(0.0), 0.0)
            }),
        };
        let q = |s: &[f32]| -10.0 * (s[0] - 0.5).max(0.0);
        let mut with_value = nets(trap());
        with_value.actor = Some(Arc::new(ConstActor(vec![0.0])));
        with_value.values[0] = Some(Arc::new(StateValue(Box::new(q), 1)));
        let base = PlannerConfig {
            horizon: 1,
            iterations: 20,
            actor_trajectories: 0,
            particles: 1,
            model_noise: false,
            seed: 3,
            ..Default::default()
        };
        let myopic = plan_one(
            PlannerConfig {
                terminal_value: TerminalValue::None,
                ..base.clone()
            },
            &with_value,
            &[0.0],
        );
        assert!(myopic.action[0] > 0.85, "horizon 1, no value: {myopic:?}");
        let loop_ = plan_one(base.clone(), &with_value, &[0.0]);
        assert!(
            (loop_.action[0] - 0.5).abs() < 0.1,
            "with the terminal value: {loop_:?}"
        );
        // A horizon of 2 sees the trap through the model alone (the Q is consistent).
        let h2 = plan_one(
            PlannerConfig {
                horizon: 2,
                terminal_value: TerminalValue::None,
                ..base
            },
            &with_value,
            &[0.0],
        );
        assert!((h2.action[0] - 0.5).abs() < 0.15, "horizon 2: {h2:?}");
    }

    /// Predicted terminations zero later rewards and the terminal value.
    #[test]
    fn rewards_and_value_after_a_predicted_termination_are_zeroed() {
        // s' = s + 1, r = 1 per step, Q = 100; termination once s >= 2.
        let model = Analytic {
            od: 1,
            ad: 1,
            members: 1,
            cost: false,
            f: Box::new(|_, s, _, next| {
                next[0] = s[0] + 1.0;
                (1.0, 0.0)
            }),
        };
        let mut n = nets(model);
        n.actor = Some(Arc::new(ConstActor(vec![0.0])));
        n.values[0] = Some(Arc::new(StateValue(Box::new(|_| 100.0), 1)));
        let cfg = PlannerConfig {
            horizon: 4,
            iterations: 1,
            actor_trajectories: 0,
            particles: 1,
            gamma: Some(1.0),
            model_noise: false,
            ..Default::default()
        };
        let term = || Known {
            terminal: Some(Box::new(|s: &[f32]| s[0] >= 2.0)),
            cost: None,
        };
        let mut p = Planner::new(cfg.clone(), 1, 1, &term).unwrap();
        let mut out = vec![Plan::default()];
        p.plan(&n, &[query(&[0.0])], &mut out);
        // Steps into s = 1 and s = 2 (terminal) count; nothing after, no Q.
        assert!((out[0].predicted_return - 2.0).abs() < 1e-5, "{:?}", out[0]);
        let mut p = Planner::new(cfg, 1, 1, &Known::default).unwrap();
        p.plan(&n, &[query(&[0.0])], &mut out);
        assert!(
            (out[0].predicted_return - 104.0).abs() < 1e-4,
            "{:?}",
            out[0]
        );
    }

    /// Member g adds g + 1 to the state and pays g + 1: after H steps a
    /// trajectory's state and return name its member, so any switch shows.
    #[test]
    fn ts_infinity_particles_stay_on_their_member() {
        let members = 3;
        let h = 4;
        for propagation in [Propagation::TsInf, Propagation::AllMembers] {
            let model = Analytic {
                od: 1,
                ad: 1,
                members,
                cost: false,
                f: Box::new(|g, s, _, next| {
                    next[0] = s[0] + (g + 1) as f32;
                    ((g + 1) as f32, 0.0)
                }),
            };
            let n = nets(model);
            let cfg = PlannerConfig {
                horizon: h,
                iterations: 1,
                population: 10,
                elites: 5,
                actor_trajectories: 0,
                particles: 2,
                propagation,
                gamma: Some(1.0),
                terminal_value: TerminalValue::None,
                ..Default::default()
            };
            let mut p = Planner::new(cfg, 1, 1, &Known::default).unwrap();
            let mut out = vec![Plan::default()];
            let s0 = 0.5f32;
            p.plan(&n, &[query(&[s0])], &mut out);
            let shard = p.pool.shards[0].lock().unwrap();
            let slots = shard.slots;
            let want_slots = match propagation {
                Propagation::TsInf => 2,
                Propagation::AllMembers => 2 * members,
            };
            assert_eq!(slots, want_slots);
            assert_eq!(shard.slot_member.len(), 10 * slots);
            // Every column's end state and return name the member of its block.
            let mut on_member = vec![vec![0usize; members]; 10];
            for (g, blk) in shard.blocks.iter().enumerate() {
                for c in blk.start..blk.start + blk.n {
                    let fin = shard.state_action[c]; // obs row 0
                    assert!(
                        (fin - (s0 + (h * (g + 1)) as f32)).abs() < 1e-5,
                        "{propagation:?}: column {c} of member {g} ended at {fin}"
                    );
                    assert!((shard.traj_return[c] - (h * (g + 1)) as f32).abs() < 1e-5);
                    on_member[shard.col_seq[c]][g] += 1;
                }
            }
            let mut pairs = std::collections::BTreeSet::new();
            for (i, counts) in on_member.iter().enumerate() {
                // The columns of sequence i are its drawn slots, member for member.
                let drawn = &shard.slot_member[i * slots..(i + 1) * slots];
                for (g, &n) in counts.iter().enumerate() {
                    assert_eq!(n, drawn.iter().filter(|&&m| m == g).count());
                }
                if propagation == Propagation::TsInf {
                    // Two particles on two different members, drawn per sequence.
                    assert_ne!(drawn[0], drawn[1]);
                    pairs.insert((drawn[0].min(drawn[1]), drawn[0].max(drawn[1])));
                }
                // A sequence's return is the mean over its trajectories.
                let want = drawn.iter().map(|&g| (h * (g + 1)) as f32).sum::<f32>() / slots as f32;
                assert!((shard.seq_return[i] - want).abs() < 1e-4);
            }
            if propagation == Propagation::TsInf {
                assert!(pairs.len() > 1, "every sequence drew the same members");
            }
        }
    }

    /// Safe LOOP: reward a, cost relu(a) per step. With threshold 0.3 the
    /// planner keeps to safe sequences (a below 0.3) although reward pulls to 1;
    /// when no sequence can be safe it minimises cost.
    #[test]
    fn the_cost_constraint_picks_safe_sequences() {
        // The learned cost is the model's output; the observed one the same
        // function of the next state s' = (offset, a), as the environment
        // would know it.
        let model = |offset: f32, cost: bool| Analytic {
            od: 2,
            ad: 1,
            members: 1,
            cost,
            f: Box::new(move |_, _, a, next| {
                next[0] = offset;
                next[1] = a[0];
                (a[0], offset + a[0].max(0.0))
            }),
        };
        let observed = || Known {
            terminal: None,
            cost: Some(Box::new(|s: &[f32]| s[0] + s[1].max(0.0))),
        };
        let plan_with = |cfg: PlannerConfig, offset: f32| {
            let source = cfg.cost;
            let n = nets(model(offset, source == CostSource::Learned));
            let mut p = match source {
                CostSource::Learned => Planner::new(cfg, 2, 1, &Known::default).unwrap(),
                CostSource::Observed => Planner::new(cfg, 2, 1, &observed).unwrap(),
            };
            let mut out = vec![Plan::default()];
            p.plan(&n, &[query(&[0.0, 0.0])], &mut out);
            out.pop().unwrap()
        };
        let sources = [CostSource::Learned, CostSource::Observed];
        for (optimizer, cost) in [Optimizer::Cem, Optimizer::Mppi]
            .into_iter()
            .flat_map(|o| sources.map(|c| (o, c)))
        {
            let base = PlannerConfig {
                cost,
                optimizer,
                kappa: 20.0,
                horizon: 1,
                iterations: 15,
                actor_trajectories: 0,
                particles: 1,
                model_noise: false,
                terminal_value: TerminalValue::None,
                ..Default::default()
            };
            let free = plan_with(base.clone(), 0.0);
            assert!(
                free.action[0] > 0.8,
                "{optimizer:?} {cost:?} unconstrained: {free:?}"
            );
            let safe_cfg = PlannerConfig {
                cost_threshold: Some(0.3),
                ..base.clone()
            };
            let safe = plan_with(safe_cfg.clone(), 0.0);
            assert!(
                safe.action[0] < 0.3 && safe.action[0] > 0.05,
                "{optimizer:?} {cost:?} constrained: {safe:?}"
            );
            assert!(safe.predicted_cost < 0.3);
            // Every sequence costs at least 1: minimise cost (a <= 0) instead.
            let hopeless = plan_with(safe_cfg, 1.0);
            assert_eq!(hopeless.safe_fraction, 0.0);
            assert!(
                hopeless.action[0] < 0.05,
                "{optimizer:?} {cost:?} minimising cost: {hopeless:?}"
            );
        }
        // An observed cost the environment does not have is a clear error.
        let cfg = PlannerConfig {
            cost_threshold: Some(0.3),
            ..Default::default()
        };
        let e = Planner::new(cfg, 1, 1, &Known::default).err().unwrap();
        assert!(e.contains("planner.cost") && e.contains("learned"), "{e}");
    }

    /// CEM-AG: a good actor's sequences make the elites and pull the plan;
    /// the diagnostics say so.
    #[test]
    fn actor_trajectories_join_the_population() {
        // r = -(a - 0.9)^2: the actor proposes exactly 0.9.
        let model = Analytic {
            od: 1,
            ad: 1,
            members: 2,
            cost: false,
            f: Box::new(|_, s, a, next| {
                next[0] = s[0];
                (-(a[0] - 0.9).powi(2), 0.0)
            }),
        };
        let mut n = nets(model);
        n.actor = Some(Arc::new(ConstActor(vec![0.9])));
        let cfg = PlannerConfig {
            horizon: 2,
            iterations: 1,
            population: 40,
            actor_trajectories: 5,
            elites: 5,
            terminal_value: TerminalValue::None,
            model_noise: false,
            ..Default::default()
        };
        let plan = plan_one(cfg, &n, &[0.0]);
        // Five perfect actor sequences: they are the five elites.
        assert!((plan.actor_elite_fraction - 1.0).abs() < 1e-6, "{plan:?}");
        // With alpha 0.25 the mean moves a quarter of the way to 0.9.
        assert!((plan.action[0] - 0.225).abs() < 1e-4, "{plan:?}");
        assert!((plan.actor_distance - 0.675).abs() < 1e-4, "{plan:?}");

        // Figure 2.7 counts the actor's sequences that make the elites, not
        // the elites that are the actor's: with 20 elites and three
        // iterations the five perfect sequences are elites every time (1.0,
        // where the share of the elites would be 0.25).
        let cfg = PlannerConfig {
            horizon: 2,
            iterations: 3,
            population: 40,
            actor_trajectories: 5,
            elites: 20,
            terminal_value: TerminalValue::None,
            model_noise: false,
            ..Default::default()
        };
        let plan = plan_one(cfg, &n, &[0.0]);
        assert!((plan.actor_elite_fraction - 1.0).abs() < 1e-6, "{plan:?}");
    }

    /// The previous plan, shifted by the steps elapsed, starts the next one
    /// (same actor, env and episode only).
    #[test]
    fn warm_start_shifts_the_previous_plan() {
        let targets = vec![[0.3f32, -0.5], [0.7, 0.1], [-0.2, 0.4]];
        let n = nets(quadratic(targets));
        let cfg = PlannerConfig {
            horizon: 3,
            iterations: 40,
            actor_trajectories: 0,
            particles: 1,
            model_noise: false,
            terminal_value: TerminalValue::None,
            ..Default::default()
        };
        let mut p = Planner::new(cfg, 1, 2, &Known::default).unwrap();
        let mut out = vec![Plan::default()];
        p.plan(&n, &[query(&[0.0])], &mut out);
        let plan = p.warm.entries[&(0, 0)].plan.clone();
        let mut q = query(&[1.0]);
        q.step = 1;
        let start = p.start_mean(&q);
        assert_eq!(&start[..4], &plan[2..6], "shifted by one step");
        assert_eq!(&start[4..6], &plan[4..6], "last action repeated");
        q.episode = 1;
        assert!(
            p.start_mean(&q).iter().all(|&v| v == 0.0),
            "a new episode starts from zero"
        );
        q.episode = 0;
        q.step = 5;
        assert!(
            p.start_mean(&q).iter().all(|&v| v == 0.0),
            "too old a plan is not used"
        );
    }
}
