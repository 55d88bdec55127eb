//! The learner role: transitions in, gradient updates, weights and metrics out.
//!
//! Each batch of transitions goes to the algorithm's schedule
//! (`schedule.rs`), which stores it and performs the updates it owes (the
//! agent, its publication and checkpoints are the [`Trainee`]). Then the
//! learner acknowledges the batch (`control/ack/<actor>`) with the current weights
//! version. A lockstep actor waits for that acknowledgement, which makes a
//! seeded run bit-identical; an async actor only stays within
//! `run.max_lag_steps` of it.
//!
//! Checkpoints are taken between batches (every `checkpoint.every_updates`
//! or `every_steps`, at the end, and when stopped): the agent's and the
//! schedule's whole state, the learner's random stream, and where each
//! actor's data stood ([`ResumePoint`]). A resumed learner restores them,
//! refills its buffers with the data it had consumed, in its order, and
//! goes on as if it had never stopped.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use saferl_bus::{any, declare_alive, wait_for_liveliness, Board, Inbox, Members, Outbox, Rejects};
use saferl_core::checkpoint::{rotate, Checkpoint, CheckpointMeta, ResumePoint};
use saferl_core::config::{Config, Objective};
use saferl_core::policy::Policy;
use saferl_core::rng::Rng;
use saferl_core::state::{StateRestorer, StateSaver, StateVisitor};
use saferl_wire::keys::{Keys, Role};
use saferl_wire::stream::{ActorStreams, StreamPoint};
use saferl_wire::{
    Control, EnvSpec, EpisodeSummary, EvalRequest, Evaluation, Metrics, PolicyHead,
    TransitionBatch, Weights,
};
use zenoh::Session;

use crate::agent::{make_agent, Agent, Learning, UpdateStats};
use crate::eval::EvalResult;
use crate::evaluator::{evaluate_policy, Evals};
use crate::expert::Expert;
use crate::replay::Batch;
use crate::rollout::Rollout;
use crate::schedule::{schedule_for, DataSchedule, ScheduleInputs};

/// The learner's random stream (minibatches, policy noise), apart from the actors'.
pub const LEARNER_STREAM: u64 = 0x1EA2;

pub struct LearnerOptions {
    pub config: Config,
    pub keys: Keys,
    /// The run folder: checkpoints go to `<run_dir>/checkpoints/`.
    pub run_dir: PathBuf,
    /// Set to stop early (Ctrl-C); the learner still checkpoints and evaluates.
    pub stop: Arc<AtomicBool>,
    /// The expert data of a reward-learning algorithm (`expert.path`).
    pub expert: Option<Arc<Expert>>,
    /// Go on from a checkpoint (`--resume`).
    pub resume: Option<LearnerResume>,
    /// Learn from recorded transitions instead of actors (`--from`), in
    /// their recorded order.
    pub offline: Option<Vec<TransitionBatch>>,
}

/// A checkpoint to go on from, and the data the learner had consumed up
/// to it (from the run's recording or the checkpoint's own data file), in
/// any order: the checkpoint's [`ResumePoint`] orders it.
pub struct LearnerResume {
    pub checkpoint: Checkpoint,
    pub data: Vec<TransitionBatch>,
}

/// The name of the data file a checkpoint holds with `checkpoint.store_buffer`.
pub const DATA_FILE: &str = "data.bin";

/// Encode consumed batches for [`DATA_FILE`]: wire messages, each behind its length.
pub fn encode_data(batches: &[TransitionBatch]) -> Vec<u8> {
    let mut out = Vec::new();
    for b in batches {
        let bytes = saferl_wire::encode(b);
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&bytes);
    }
    out
}

/// Decode [`encode_data`]'s bytes.
pub fn decode_data(mut bytes: &[u8]) -> Result<Vec<TransitionBatch>> {
    let mut out = Vec::new();
    while !bytes.is_empty() {
        let (len, rest) = bytes
            .split_first_chunk::<8>()
            .ok_or_else(|| anyhow!("the data file ends inside a length"))?;
        let len = u64::from_le_bytes(*len) as usize;
        if rest.len() < len {
            return Err(anyhow!("the data file ends inside a batch"));
        }
        out.push(saferl_wire::decode(&rest[..len])?);
        bytes = &rest[len..];
    }
    Ok(out)
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LearnerReport {
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    pub weights_version: u64,
    pub eval: EvalResult,
    pub checkpoint: PathBuf,
    pub rejected: u64,
    pub rejected_by_cause: std::collections::BTreeMap<&'static str, u64>,
    /// Achieved GFLOP/s of the update work (GEMM FLOPs over update time).
    pub update_gflops: f64,
    /// With LOOP: the actor alone (`eval` is then the MPC policy's).
    pub eval_actor: Option<EvalResult>,
    pub eval_fallbacks: u64,
    pub model_version: u64,
    pub model_fit_s: f64,
    /// Imagined transitions received from planners (replay augmentation).
    pub imagined: u64,
    /// On-policy: transitions of an older policy version, dropped.
    pub stale: u64,
    /// The episodes the actors finished while it learnt.
    pub training: crate::training::TrainingSummary,
    /// A safe agent's updates that only lowered the cost (`None` for
    /// agents without recovery).
    pub recovery_updates: Option<u64>,
    /// Actors' batches that never arrived (sequence gaps), and their env steps.
    pub lost_batches: u64,
    pub lost_env_steps: u64,
}

/// A batch as the agent learns from it: `agent.objective` may put the
/// negated cost in the reward's place (the data recorded keeps both).
fn learnt<'b>(cfg: &Config, b: &'b TransitionBatch) -> std::borrow::Cow<'b, TransitionBatch> {
    match cfg.agent.objective {
        Objective::Reward => std::borrow::Cow::Borrowed(b),
        Objective::MinimiseCost => {
            let mut mine = b.clone();
            for (r, &c) in mine.reward.iter_mut().zip(&b.cost) {
                *r = -c;
            }
            std::borrow::Cow::Owned(mine)
        }
    }
}

pub fn run_learner(session: &Session, mut opts: LearnerOptions) -> Result<LearnerReport> {
    // The data to refill from is used once: take it rather than copy it.
    let resumed_data = opts.resume.as_mut().map(|r| std::mem::take(&mut r.data));
    let mut offline = opts.offline.take().map(std::collections::VecDeque::from);
    let cfg = &opts.config;
    let keys = &opts.keys;
    let mut eval_env =
        saferl_envs::make_repeated(&cfg.env.name, cfg.env.action_repeat).map_err(|e| anyhow!(e))?;
    let spec: EnvSpec = eval_env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let mut rng = Rng::derive(cfg.run.seed, LEARNER_STREAM);
    let learning = make_agent(cfg, od, ad, &mut rng).map_err(|e| anyhow!(e))?;
    let kind = learning.schedule();
    let (mut learning, reward) = learning.split();
    let mut point = ResumePoint::default();
    let mut restored = (0u64, 0u64); // (updates, weights version)
    if let Some(r) = &opts.resume {
        let ck = &r.checkpoint;
        let mut from = StateRestorer {
            nets: &ck.nets,
            tensors: &ck.extra,
        };
        learning
            .agent_mut()
            .visit_state(&mut from)
            .and_then(|_| from.rng("learner", &mut rng))
            .map_err(|e| anyhow!("resume: {e}"))?;
        point = ck.meta.resume.clone().unwrap_or_default();
        restored = (ck.meta.updates, ck.meta.weights_version);
    } else if let Some(init) = &cfg.agent.init {
        let newest = saferl_core::checkpoint::newest_checkpoint(std::path::Path::new(init))
            .map_err(|e| anyhow!("agent.init: {e}"))?;
        let ck = Checkpoint::load(&newest.0).map_err(|e| anyhow!("agent.init: {e}"))?;
        crate::agent::init_policy(learning.agent_mut(), ck.policy())
            .map_err(|e| anyhow!("agent.init {}: {e}", newest.0.display()))?;
        tracing::info!("policy starts from {}", newest.0.display());
    }

    // Each actor's batches must follow one another from where the run
    // stands: a resumed learner knows where each stream is; a fresh one
    // may be a restarted learner that actors which ran on join, and takes
    // each stream from its first batch (within the budget). (A forgery
    // that comes before an actor's first batch can set where it stands:
    // against that, zenoh's access control.)
    let mut streams = ActorStreams::new(
        cfg.run.actors,
        cfg.max_batch_len(),
        opts.resume.is_some(),
        cfg.run.env_steps,
    );
    for (&actor, p) in &point.actors {
        let (env_steps, next_seq) = (p.env_steps, p.next_seq);
        streams.resume(
            actor,
            StreamPoint {
                env_steps,
                next_seq,
            },
        );
    }
    let rejects = Rejects::new();
    // Room for every actor's batches within its lag limit and one more: a
    // run's own never fill it.
    let lag_batches = cfg.run.max_lag_steps / cfg.actor.batch_steps.max(1) + 2;
    let exp_capacity = (cfg.run.actors as u64 * lag_batches).clamp(64, 1 << 16) as usize;
    let exp: Inbox<TransitionBatch> = Inbox::new(
        session,
        keys.exps(),
        exp_capacity,
        rejects.clone(),
        move |key, b: &TransitionBatch| {
            Keys::check_actor(key, b.actor)?;
            b.check_dims(od, ad)
        },
    )?;
    let actors = cfg.run.actors;
    let episodes: Inbox<EpisodeSummary> = Inbox::new(
        session,
        keys.episodes(),
        4096,
        rejects.clone(),
        move |key, e: &EpisodeSummary| {
            Keys::check_actor(key, e.actor)?;
            saferl_wire::stream::check_actor(e.actor, actors)
        },
    )?;
    let metrics_out: Outbox<Metrics> = Outbox::new(session, keys.metrics(Role::Learner, 0))?;
    let stop_out: Outbox<Control> = Outbox::new(session, keys.stop())?;
    let mut acks: HashMap<u32, Outbox<Control>> = HashMap::new();

    // Drawn before the first weights go out: each carries it.
    let me = incarnation();
    let mut t = Trainee::new(session, &opts, &spec, learning, rng, restored, me)?;
    t.recovery_updates = point.recovery_updates;
    let mut schedule = schedule_for(
        kind,
        &t,
        ScheduleInputs {
            session,
            keys,
            cfg,
            spec: &spec,
            rejects: &rejects,
            reward,
            expert: opts.expert.clone(),
            offline: offline.is_some(),
        },
    )?;
    // The data it had consumed back in its buffers, its state restored
    // and what it had published out again.
    let mut history: Vec<TransitionBatch> = Vec::new();
    if let (Some(r), Some(data)) = (&opts.resume, resumed_data) {
        let data = point.replay_order(data)?;
        for b in &data {
            schedule.refill(&learnt(cfg, b));
        }
        if cfg.checkpoint.store_buffer {
            history = data;
        }
        let ck = &r.checkpoint;
        schedule
            .visit_state(&mut StateRestorer {
                nets: &ck.nets,
                tensors: &ck.extra,
            })
            .map_err(|e| anyhow!("resume: {e}"))?;
        schedule.republish()?;
        tracing::info!(
            "resumed at {} env steps, {} updates, weights version {}",
            point.env_steps(),
            t.updates,
            t.published.version
        );
    }
    // Alive once the first weights (and an on-policy request) are out.
    // A token of its own, so that receivers see this learner leave even
    // when a successor's token is already there (they forget its versions).
    let _alive = declare_alive(session, keys.alive(Role::Learner, me))?;
    let evaluations = Evaluations {
        session,
        opts: &opts,
        requests: Outbox::new(session, keys.eval_requests())?,
    };

    let mut recorders = RecorderWatch::new(session, keys)?;
    let start = Instant::now();
    let mut stats = Stats {
        start,
        recent_returns: Default::default(),
        training: Default::default(),
        rejects: rejects.clone(),
        flops_per_update: t.agent().flops_per_update(cfg.agent.batch_size),
    };
    let metrics = |stats: &Stats, t: &Trainee, schedule: &dyn DataSchedule, steps| {
        let mut m = stats.metrics(steps, t);
        schedule.push_metrics(&mut m);
        m
    };
    let mut last_metrics = Instant::now();
    let every_eval = cfg.eval.every_steps;
    let mut next_eval = match every_eval {
        0 => u64::MAX,
        e => (point.env_steps() / e + 1) * e,
    };
    let budget = cfg.run.env_steps;
    let mut last_data = Instant::now();
    let mut checkpoints = Checkpoints {
        at: (point.env_steps(), t.updates),
        history,
    };

    loop {
        while let Some(ep) = episodes.try_recv() {
            stats.episode(&ep.msg);
        }
        if t.stopping() {
            tracing::info!("learner stopping early at {} env steps", point.env_steps());
            break;
        }
        let next = match offline.as_mut() {
            Some(batches) => match batches.pop_front() {
                Some(b) if point.env_steps() < budget => Some(b),
                _ => break,
            },
            None => match exp.recv_timeout(Duration::from_millis(50)) {
                Some(r) => match streams.admit(&r.msg) {
                    Ok(()) => Some(r.msg),
                    Err(e) => {
                        rejects.reject(&r.key, &e);
                        continue;
                    }
                },
                None => None,
            },
        };
        let Some(b) = next else {
            if point.env_steps() >= budget {
                break;
            }
            if last_data.elapsed() > Duration::from_secs_f64(cfg.actor.wait_timeout_s * 2.0)
                && !point.actors.is_empty()
            {
                tracing::warn!("no transitions for a while; finishing with what arrived");
                break;
            }
            continue;
        };
        last_data = Instant::now();
        // Where each actor's data stands: what acks, evaluations and
        // checkpoints count, and what a resume goes on from.
        point.consumed(&b);
        let now_consumed = point.env_steps();
        schedule.consume(&learnt(cfg, &b), now_consumed, &mut t)?;
        if cfg.checkpoint.store_buffer {
            checkpoints.history.push(b.clone());
        }
        // LOOP: the planner's actor and critics lag the learner by one batch
        // of updates at most, whatever `publish_every` says.
        if cfg.plans() {
            t.publish_if_moved(now_consumed)?;
        }
        if offline.is_none() {
            let ack = acks.entry(b.actor).or_insert_with(|| {
                Outbox::new(session, keys.ack(b.actor)).expect("declare ack publisher")
            });
            ack.send(&Control::Ack {
                actor: b.actor,
                consumed_steps: b.env_steps,
                weights_version: t.published.version,
                learner: me,
            })?;
        }
        if now_consumed >= next_eval && now_consumed < budget {
            next_eval += cfg.eval.every_steps;
            // Evaluate what the agent is now: publish it first if it moved on.
            t.publish_if_moved(now_consumed)?;
            let r = evaluations.evaluate(
                &t.published,
                now_consumed,
                t.updates,
                false,
                eval_env.as_mut(),
            )?;
            let mut m = metrics(&stats, &t, schedule.as_ref(), now_consumed);
            if let Some(r) = r {
                r.push_metrics(&mut m);
            }
            metrics_out.send(&m)?;
        } else if last_metrics.elapsed() > Duration::from_secs(1) {
            last_metrics = Instant::now();
            metrics_out.send(&metrics(&stats, &t, schedule.as_ref(), now_consumed))?;
            recorders.check();
        }
        let boundary = !cfg.checkpoint.at_episode_end || point.at_episode_end();
        if let Some(name) = checkpoints
            .due(cfg, now_consumed, t.updates)
            .filter(|_| boundary)
        {
            match checkpoints.save(&mut t, schedule.as_mut(), &point, &name) {
                Ok(_) => rotate(
                    &opts.run_dir.join("checkpoints"),
                    "update-",
                    cfg.checkpoint.keep,
                )?,
                Err(e) => {
                    if let Some(fatal) = unless_not_written(e) {
                        return Err(fatal);
                    }
                }
            }
        }
        if now_consumed >= budget && schedule.caught_up(now_consumed, t.updates) {
            break;
        }
    }

    // Finish: final weights, checkpoint, deterministic evaluation, stop.
    let consumed_total = point.env_steps();
    t.publish_if_moved(consumed_total)?;
    let last = if t.stopping() { "stopped" } else { "final" };
    schedule.settle()?;
    // Not written, the run still finishes (evaluation, the stop) and then
    // the learner fails with why.
    let (ck_dir, not_written) = match checkpoints.save(&mut t, schedule.as_mut(), &point, last) {
        Ok(dir) => (dir, None),
        Err(e) => match e.downcast::<NotWritten>() {
            Ok(w) => {
                tracing::error!("{w}");
                (PathBuf::new(), Some(w))
            }
            Err(fatal) => return Err(fatal),
        },
    };
    let evals = evaluations
        .evaluate(
            &t.published,
            consumed_total,
            t.updates,
            true,
            eval_env.as_mut(),
        )?
        .expect("the last evaluation is waited for");
    let mut m = metrics(&stats, &t, schedule.as_ref(), consumed_total);
    if evals.evaluator.is_none() {
        evals.push_metrics(&mut m); // (else the evaluator published them)
    }
    metrics_out.send(&m)?;
    stop_out.send(&Control::Stop {
        reason: "learner finished".into(),
        learner: me,
    })?;
    while let Some(ep) = episodes.try_recv() {
        stats.episode(&ep.msg);
    }
    let limit = t.agent().cost_limit().map(f64::from);
    let mut report = LearnerReport {
        training: stats.training.summary(limit),
        env_steps: consumed_total,
        updates: t.updates,
        wall_s: start.elapsed().as_secs_f64(),
        weights_version: t.published.version,
        eval: evals.main,
        checkpoint: ck_dir,
        rejected: stats.rejects.total(),
        rejected_by_cause: stats.rejects.by_cause(),
        update_gflops: stats.gflops(&t),
        eval_actor: evals.actor_only,
        eval_fallbacks: evals.fallbacks,
        recovery_updates: t.last.recovery.map(|_| t.recovery_updates),
        lost_batches: streams.lost().0,
        lost_env_steps: streams.lost().1,
        ..Default::default()
    };
    schedule.report(&mut report);
    if let Some(w) = not_written {
        bail!(
            "{w}: the run finished ({consumed_total} env steps, {} updates) but its final \
             state is not saved",
            t.updates
        );
    }
    Ok(report)
}

/// The agent in training, whatever its schedule: it counts its updates and
/// publishes its networks every `agent.publish_every` updates (every
/// publication gives each network the same, new version).
pub struct Trainee<'a> {
    /// This learner's incarnation, stamped on every network it publishes.
    pub learner: u32,
    pub learning: Learning,
    /// The learner's stream: minibatches, then the agent's own noise.
    pub rng: Rng,
    pub updates: u64,
    /// Of those, the updates whose stats say `recovery` (counted on every
    /// update; the metrics that carry it are rate-limited).
    pub recovery_updates: u64,
    pub last: UpdateStats,
    pub update_time: Duration,
    /// The last published actor weights: their version is the one acks name.
    pub published: Weights,
    actor_out: Board<Weights>,
    /// LOOP: the planner's terminal value (twin critics).
    critics_out: Option<[Board<Weights>; 2]>,
    opts: &'a LearnerOptions,
    spec: EnvSpec,
}

impl<'a> Trainee<'a> {
    fn new(
        session: &Session,
        opts: &'a LearnerOptions,
        spec: &EnvSpec,
        learning: Learning,
        rng: Rng,
        (updates, version): (u64, u64),
        learner: u32,
    ) -> Result<Self> {
        let keys = &opts.keys;
        let critics_out = match opts.config.plans() {
            true => Some([
                Board::new(session, keys.weights("q1"))?,
                Board::new(session, keys.weights("q2"))?,
            ]),
            false => None,
        };
        let (net, head) = learning.agent().policy();
        // A resumed learner publishes again what it had published.
        let mut published = weights("actor", version.saturating_sub(1), net, Some(head), 0, 0);
        if let Some(r) = &opts.resume {
            if let Some(p) = r.checkpoint.extra.get(PUBLISHED) {
                published.params.clone_from(p);
            }
            published.trained_steps = r.checkpoint.meta.env_steps;
        }
        let mut t = Trainee {
            learner,
            published,
            learning,
            rng,
            updates,
            recovery_updates: 0,
            last: UpdateStats::default(),
            update_time: Duration::ZERO,
            actor_out: Board::new(session, keys.weights("actor"))?,
            critics_out,
            opts,
            spec: spec.clone(),
        };
        match &opts.resume {
            Some(_) => t.publish_again()?,
            None => t.publish(0)?,
        }
        Ok(t)
    }

    /// Publish `published` with the next version (a resumed learner's
    /// first publication: the weights its checkpoint had last published).
    fn publish_again(&mut self) -> Result<()> {
        let mut actor = self.published.clone();
        actor.version += 1;
        actor.updates = self.updates;
        self.publish_weights(actor)
    }

    pub fn stopping(&self) -> bool {
        self.opts.stop.load(Ordering::Relaxed)
    }

    /// What tells the learner to stop (Ctrl-C, a failed role).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.opts.stop.clone()
    }

    pub fn agent(&self) -> &dyn Agent {
        self.learning.agent()
    }

    /// One gradient step on `batch` (off-policy), then what its count makes due.
    pub fn update_minibatch(&mut self, batch: &Batch, consumed: u64) -> Result<()> {
        let Learning::OffPolicy(agent) = &mut self.learning else {
            return Err(anyhow!("a minibatch update needs an off-policy agent"));
        };
        self.last = agent.update(batch, &mut self.rng);
        self.count_update();
        if self
            .updates
            .is_multiple_of(self.opts.config.agent.publish_every)
        {
            self.publish(consumed)?;
        }
        Ok(())
    }

    /// One improvement on a rollout of the current policy (on-policy),
    /// published at once: the next rollout needs the next version.
    pub fn update_rollout(&mut self, rollout: &Rollout, consumed: u64) -> Result<()> {
        let Learning::OnPolicy(agent) = &mut self.learning else {
            return Err(anyhow!("a rollout update needs an on-policy agent"));
        };
        self.last = agent.update(rollout, &mut self.rng);
        self.count_update();
        self.publish(consumed)
    }

    fn count_update(&mut self) {
        self.updates += 1;
        if self.last.recovery == Some(true) {
            self.recovery_updates += 1;
        }
    }

    fn publish(&mut self, consumed: u64) -> Result<()> {
        let version = self.published.version + 1;
        let (net, head) = self.learning.agent().policy();
        let actor = weights("actor", version, net, Some(head), consumed, self.updates);
        self.publish_weights(actor)
    }

    /// Publish the actor and, for LOOP, the critics under its version.
    fn publish_weights(&mut self, mut actor: Weights) -> Result<()> {
        actor.learner = self.learner;
        // Non-finite weights are refused by every receiver; a learner that
        // produced them has diverged: it stops rather than go on unheard.
        if actor.params.iter().any(|x| !x.is_finite()) {
            bail!(
                "the policy's parameters are no longer finite at update {}: not published; \
                 the run stops (its newest checkpoint holds the last finite state)",
                self.updates
            );
        }
        self.actor_out.publish(&actor)?;
        if let Some(boards) = &self.critics_out {
            let critics = self
                .learning
                .agent()
                .critics()
                .ok_or_else(|| anyhow!("LOOP needs an algorithm with twin critics"))?;
            for ((board, q), name) in boards.iter().zip(critics).zip(["q1", "q2"]) {
                let mut w = weights(
                    name,
                    actor.version,
                    q,
                    None,
                    actor.trained_steps,
                    self.updates,
                );
                w.learner = self.learner;
                board.publish(&w)?;
            }
        }
        self.published = actor;
        Ok(())
    }

    /// Publish unless the published weights are the agent's current ones.
    pub fn publish_if_moved(&mut self, consumed: u64) -> Result<()> {
        if self.published.updates != self.updates {
            self.publish(consumed)?;
        }
        Ok(())
    }
}

/// A number telling this learner process from its predecessors and successors.
fn incarnation() -> u32 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos() ^ d.as_secs() as u32);
    // Never the learner that schema-3 control messages are read as from.
    (nanos ^ std::process::id().rotate_left(16)).max(saferl_wire::UNKNOWN_LEARNER + 1)
}

/// The checkpoint tensor holding the last published actor parameters
/// (with `agent.publish_every > 1` they may lag the agent's).
const PUBLISHED: &str = "published.actor";

/// When and what the learner checkpoints.
struct Checkpoints {
    /// (env steps, updates) at the last checkpoint.
    at: (u64, u64),
    /// With `checkpoint.store_buffer`: every batch consumed, in order.
    history: Vec<TransitionBatch>,
}

impl Checkpoints {
    /// The name of the periodic checkpoint due now, if one is.
    fn due(&self, cfg: &Config, env_steps: u64, updates: u64) -> Option<String> {
        let crossed = |every: u64, before: u64, now: u64| every > 0 && now / every > before / every;
        let c = &cfg.checkpoint;
        (crossed(c.every_updates, self.at.1, updates)
            || crossed(c.every_steps, self.at.0, env_steps))
        .then(|| format!("update-{updates}"))
    }

    /// Write `<run_dir>/checkpoints/<name>`: the agent, the schedule, the
    /// learner's stream, the published weights and where the data stood.
    fn save(
        &mut self,
        t: &mut Trainee,
        schedule: &mut dyn DataSchedule,
        point: &ResumePoint,
        name: &str,
    ) -> Result<PathBuf> {
        let opts = t.opts;
        let mut state = StateSaver::default();
        t.learning
            .agent_mut()
            .visit_state(&mut state)
            .and_then(|_| state.rng("learner", &mut t.rng))
            .and_then(|_| schedule.visit_state(&mut state))
            .map_err(|e| anyhow!("checkpoint: {e}"))?;
        // A diverged learner's state is not written over the last finite one.
        let bad = state
            .nets
            .iter()
            .map(|(n, m)| (n, m.params()))
            .chain(state.tensors.iter().map(|(n, v)| (n, v.as_slice())))
            .find(|(_, v)| v.iter().any(|x| !x.is_finite()));
        if let Some((what, _)) = bad {
            bail!(
                "the learner's state is no longer finite at update {} (`{what}`): checkpoint \
                 {name} not written; the newest one under {} holds its last finite state",
                t.updates,
                t.opts.run_dir.join("checkpoints").display()
            );
        }
        state
            .tensors
            .insert(PUBLISHED.into(), t.published.params.clone());
        let data = opts
            .config
            .checkpoint
            .store_buffer
            .then(|| encode_data(&self.history));
        let mut point = point.clone();
        point.recovery_updates = t.recovery_updates;
        point.data_file = data.as_ref().map(|_| DATA_FILE.to_string());
        let env_steps = point.env_steps();
        let dir = opts.run_dir.join("checkpoints").join(name);
        let files: Vec<(&str, &[u8])> = data.iter().map(|d| (DATA_FILE, d.as_slice())).collect();
        let (_, policy_head) = t.learning.agent().policy();
        let cfg = &opts.config;
        let mut ck = Checkpoint {
            meta: CheckpointMeta {
                saferl_version: env!("CARGO_PKG_VERSION").into(),
                algo: cfg.agent.algo.clone(),
                env: t.spec.clone(),
                nets: state
                    .nets
                    .iter()
                    .map(|(n, m)| (n.clone(), m.spec().clone()))
                    .collect(),
                policy_net: "actor".into(),
                policy_head,
                env_steps,
                updates: t.updates,
                weights_version: t.published.version,
                config: cfg.to_toml(),
                model_sha3_256: None,
                resume: Some(point),
            },
            nets: state.nets,
            extra: state.tensors,
        };
        // Due again at the next mark, written or not (not at every batch).
        self.at = (env_steps, t.updates);
        ck.save(&dir, &files).map_err(|e| NotWritten {
            name: name.to_string(),
            cause: format!("{e:#}"),
        })?;
        tracing::info!("checkpoint {} at {env_steps} env steps", dir.display());
        Ok(dir)
    }
}

/// The run's recorders, watched so that the learner says when the last
/// one leaves mid-run (killed, its disk full): the run goes on unrecorded.
struct RecorderWatch {
    recorders: Members,
    said: bool,
}

impl RecorderWatch {
    fn new(session: &Session, keys: &Keys) -> Result<Self> {
        Ok(RecorderWatch {
            recorders: Members::watch(session, &keys.alive_any(Role::Recorder))?,
            said: false,
        })
    }

    /// Says so once each time every recorder has left.
    fn check(&mut self) {
        let left = self.recorders.all_left();
        if left && !self.said {
            tracing::error!(
                "the recorder left the run: training goes on unrecorded (its file reads up to \
                 its last complete chunk)"
            );
        }
        self.said = left;
    }
}

/// A checkpoint whose files could not be written (a full disk, a folder
/// gone): the learner says so and goes on; the last one written stands.
#[derive(Debug)]
struct NotWritten {
    name: String,
    cause: String,
}

impl std::fmt::Display for NotWritten {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "checkpoint {} could not be written: {}",
            self.name, self.cause
        )
    }
}

impl std::error::Error for NotWritten {}

/// The error of a checkpoint save that must end the learner (a state no
/// longer finite, a bug), or `None` after saying that one was not written.
fn unless_not_written(e: anyhow::Error) -> Option<anyhow::Error> {
    match e.downcast_ref::<NotWritten>() {
        Some(w) => {
            tracing::error!("{w}; learning goes on (the newest checkpoint written stands)");
            None
        }
        None => Some(e),
    }
}

/// A network as a weights message (its publisher stamps its incarnation).
pub(crate) fn weights(
    name: &str,
    version: u64,
    net: &saferl_core::nn::Mlp,
    head: Option<PolicyHead>,
    trained_steps: u64,
    updates: u64,
) -> Weights {
    Weights {
        net: name.into(),
        version,
        learner: saferl_wire::UNKNOWN_LEARNER,
        spec: net.spec().clone(),
        params: net.params().to_vec(),
        head,
        trained_steps,
        updates,
    }
}

/// Where evaluations happen: the run's evaluator when one is alive (the
/// learner keeps updating), else inline with the same function and seeds.
struct Evaluations<'a> {
    session: &'a Session,
    opts: &'a LearnerOptions,
    requests: Outbox<EvalRequest>,
}

impl Evaluations<'_> {
    fn evaluator_alive(&self) -> Result<bool> {
        let key = self.opts.keys.alive_any(Role::Evaluator);
        wait_for_liveliness(self.session, &key, Duration::from_millis(200))
    }

    /// Evaluate the published weights `w` (the agent's current policy).
    /// Inline, or by the evaluator: then `None` unless `last`, for which
    /// the learner waits (an evaluator that leaves is replaced inline).
    fn evaluate(
        &self,
        w: &Weights,
        env_steps: u64,
        updates: u64,
        last: bool,
        env: &mut dyn saferl_envs::Env,
    ) -> Result<Option<Evals>> {
        let cfg = &self.opts.config;
        let inline = |env: &mut dyn saferl_envs::Env| -> Result<Option<Evals>> {
            let policy = Policy::from_weights(w)?;
            Ok(Some(evaluate_policy(
                self.session,
                &self.opts.keys,
                cfg,
                policy,
                env,
            )?))
        };
        if !self.evaluator_alive()? {
            return inline(env);
        }
        // Listen before asking, so that the answer cannot go by.
        let answers: Option<Inbox<Evaluation>> = match last {
            true => Some(Inbox::new(
                self.session,
                self.opts.keys.evaluations(),
                1024,
                Rejects::new(),
                any,
            )?),
            false => None,
        };
        self.requests.send(&EvalRequest {
            env_steps,
            updates,
            last,
            weights: w.clone(),
        })?;
        let Some(answers) = answers else {
            return Ok(None);
        };
        let mut last_seen = Instant::now();
        loop {
            if let Some(a) = answers.recv_timeout(Duration::from_millis(200)) {
                if a.msg.last && a.msg.weights_version == w.version {
                    return Ok(Some(Evals::from_message(&a.msg, cfg.plans())));
                }
                continue;
            }
            if self.opts.stop.load(Ordering::Relaxed) {
                return inline(env);
            }
            if last_seen.elapsed() > Duration::from_secs(5) {
                if !self.evaluator_alive()? {
                    tracing::warn!(
                        "the evaluator left before the last evaluation; evaluating here"
                    );
                    return inline(env);
                }
                last_seen = Instant::now();
            }
        }
    }
}

/// What the learner reports about itself, gathered as it goes.
struct Stats {
    start: Instant,
    recent_returns: std::collections::VecDeque<f64>,
    training: crate::training::TrainingEpisodes,
    rejects: Arc<Rejects>,
    flops_per_update: f64,
}

impl Stats {
    /// An actor finished an episode.
    fn episode(&mut self, e: &EpisodeSummary) {
        self.training.add(e.policy_version, e.ret, e.cost);
        self.recent_returns.push_back(e.ret);
        if self.recent_returns.len() > 100 {
            self.recent_returns.pop_front();
        }
    }

    fn gflops(&self, t: &Trainee) -> f64 {
        if t.update_time.is_zero() {
            0.0
        } else {
            self.flops_per_update * t.updates as f64 / t.update_time.as_secs_f64() / 1e9
        }
    }

    fn metrics(&self, env_steps: u64, t: &Trainee) -> Metrics {
        let mut m = Metrics {
            role: "learner".into(),
            id: 0,
            env_steps,
            updates: t.updates,
            wall_s: self.start.elapsed().as_secs_f64(),
            values: Vec::new(),
        };
        let s = &t.last;
        m.push(
            "updates_per_s",
            t.updates as f64 / t.update_time.as_secs_f64().max(1e-9),
        );
        m.push("critic_loss", s.critic_loss as f64);
        m.push("q_mean", s.q_mean as f64);
        if let Some(a) = s.actor_loss {
            m.push("actor_loss", a as f64);
        }
        if let Some(a) = s.alpha {
            m.push("alpha", a as f64);
        }
        if let Some(e) = s.entropy {
            m.push("entropy", e as f64);
        }
        if let Some(k) = s.approx_kl {
            m.push("approx_kl", k as f64);
        }
        if let Some(c) = s.clip_fraction {
            m.push("clip_fraction", c as f64);
        }
        if let Some(b) = s.cost_budget {
            m.push("cost_budget", b as f64);
        }
        if let Some(c) = s.episode_cost {
            m.push("rollout_episode_cost", c as f64);
        }
        if let Some(h) = s.halvings {
            m.push("line_search_halvings", h as f64);
        }
        if let Some(r) = s.recovery {
            m.push("recovery", r as u8 as f64);
            m.push("recovery_updates", t.recovery_updates as f64);
        }
        if let Some(c) = s.cost_increase {
            m.push("predicted_cost_increase", c as f64);
        }
        if let Some(l) = s.multiplier {
            m.push("lagrange_multiplier", l as f64);
        }
        if !self.recent_returns.is_empty() {
            let n = self.recent_returns.len() as f64;
            m.push("recent_return", self.recent_returns.iter().sum::<f64>() / n);
        }
        m.push("rejected", self.rejects.total() as f64);
        m.push("update_gflops", self.gflops(t));
        m
    }
}
