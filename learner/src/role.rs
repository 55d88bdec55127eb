//! The learner role: transitions in, gradient updates, weights and metrics out.
//!
//! Schedule: after warm-up, the learner owes `updates_per_step` updates per
//! consumed env step. After each batch it performs the updates it owes, then
//! acknowledges the batch (`control/ack/<actor>`) with the current weights
//! version. A lockstep actor waits for that acknowledgement, which makes a
//! seeded run bit-identical; an async actor only stays within
//! `run.max_lag_steps` of it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use saferl_bus::{any, declare_alive, wait_for_liveliness, Board, Inbox, Outbox, Rejects};
use saferl_core::checkpoint::{Checkpoint, CheckpointMeta};
use saferl_core::config::Config;
use saferl_core::nn::ensemble::{Ensemble, FitReport};
use saferl_core::policy::Policy;
use saferl_core::rng::Rng;
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{
    Control, EnvSpec, EpisodeSummary, EvalRequest, Evaluation, Metrics, ModelWeights,
    TransitionBatch, Weights,
};
use zenoh::Session;

use crate::agent::{make_agent, Agent, UpdateStats};
use crate::eval::EvalResult;
use crate::evaluator::{evaluate_policy, Evals};
use crate::replay::{Batch, ReplayBuffer};

/// The learner's random stream (minibatches, policy noise), apart from the actors'.
pub const LEARNER_STREAM: u64 = 0x1EA2;

pub struct LearnerOptions {
    pub config: Config,
    pub keys: Keys,
    /// The run folder: checkpoints go to `<run_dir>/checkpoints/`.
    pub run_dir: PathBuf,
    /// Set to stop early (Ctrl-C); the learner still checkpoints and evaluates.
    pub stop: Arc<AtomicBool>,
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
    /// Achieved GFLOP/s of the update work (GEMM FLOPs over update time).
    pub update_gflops: f64,
    /// With LOOP: the actor alone (`eval` is then the MPC policy's).
    pub eval_actor: Option<EvalResult>,
    pub eval_fallbacks: u64,
    pub model_version: u64,
    pub model_fit_s: f64,
    /// Imagined transitions received from planners (replay augmentation).
    pub imagined: u64,
}

pub fn run_learner(session: &Session, opts: LearnerOptions) -> Result<LearnerReport> {
    let cfg = &opts.config;
    let keys = &opts.keys;
    let mut eval_env =
        saferl_envs::make_repeated(&cfg.env.name, cfg.env.action_repeat).map_err(|e| anyhow!(e))?;
    let spec: EnvSpec = eval_env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let mut rng = Rng::derive(cfg.run.seed, LEARNER_STREAM);
    let mut agent = make_agent(cfg, od, ad, &mut rng).map_err(|e| anyhow!(e))?;
    let mut buffer = ReplayBuffer::new(od, ad, cfg.agent.buffer_capacity);
    let mut batch = Batch::new();

    let rejects = Rejects::new();
    let exp: Inbox<TransitionBatch> = Inbox::new(
        session,
        keys.exps(),
        64,
        rejects.clone(),
        move |key, b: &TransitionBatch| {
            Keys::check_actor(key, b.actor)?;
            b.check_dims(od, ad)
        },
    )?;
    let episodes: Inbox<EpisodeSummary> = Inbox::new(
        session,
        keys.episodes(),
        4096,
        rejects.clone(),
        |key, e: &EpisodeSummary| Keys::check_actor(key, e.actor),
    )?;
    // LOOP's replay augmentation: the planners' imagined transitions.
    let augment = cfg.mpc.as_ref().filter(|l| l.augment);
    let imagined: Option<Inbox<TransitionBatch>> = match augment {
        Some(_) => Some(Inbox::new(
            session,
            keys.all_imagined(),
            64,
            rejects.clone(),
            move |_, b: &TransitionBatch| b.check_dims(od, ad),
        )?),
        None => None,
    };
    let mut imagined_buffer = augment.map(|l| ReplayBuffer::new(od, ad, l.augment_capacity.max(1)));
    let weights_out: Board<Weights> = Board::new(session, keys.weights("actor"))?;
    // LOOP: the planner's terminal value (twin critics) and dynamics ensemble.
    let mut model = if cfg.plans() {
        let mut model_rng = Rng::derive(cfg.run.seed, MODEL_STREAM);
        let ensemble = Ensemble::new(od, ad, spec.has_cost, cfg.dynamics(), &mut model_rng);
        Some(ModelTrainer {
            ensemble,
            rng: model_rng,
            out: Board::new(session, keys.weights("dynamics"))?,
            next_fit: cfg.agent.warmup_steps.max(1),
            every: cfg.mpc.as_ref().map_or(250, |l| l.model_train_every),
            version: 0,
            last: None,
            fit_time: Duration::ZERO,
        })
    } else {
        None
    };
    let metrics_out: Outbox<Metrics> = Outbox::new(session, keys.metrics(Role::Learner, 0))?;
    let stop_out: Outbox<Control> = Outbox::new(session, keys.stop())?;
    let mut acks: HashMap<u32, Outbox<Control>> = HashMap::new();

    let _alive = declare_alive(session, keys.alive(Role::Learner, 0))?;

    // LOOP's planner takes the twin critics as its terminal value.
    let critics_out: Option<[Board<Weights>; 2]> = if cfg.plans() {
        Some([
            Board::new(session, keys.weights("q1"))?,
            Board::new(session, keys.weights("q2"))?,
        ])
    } else {
        None
    };
    // Every publication round gives each published network the same, new version.
    let mut published_version = 0u64;
    let mut publish = |agent: &dyn Agent, consumed: u64, updates: u64| -> Result<Weights> {
        let (net, head) = agent.policy();
        published_version += 1;
        let weights = |name: &str, net: &saferl_core::nn::Mlp, head| Weights {
            net: name.into(),
            version: published_version,
            spec: net.spec().clone(),
            params: net.params().to_vec(),
            head,
            trained_steps: consumed,
            updates,
        };
        let actor = weights("actor", net, Some(head));
        weights_out.publish(&actor)?;
        if let Some(boards) = &critics_out {
            let critics = agent
                .critics()
                .ok_or_else(|| anyhow!("LOOP needs an algorithm with twin critics"))?;
            for ((board, q), name) in boards.iter().zip(critics).zip(["q1", "q2"]) {
                board.publish(&weights(name, q, None))?;
            }
        }
        Ok(actor)
    };
    // The last published actor weights: their version is the one acks name.
    let mut published = publish(agent.as_ref(), 0, 0)?;
    let evaluations = Evaluations {
        session,
        opts: &opts,
        requests: Outbox::new(session, keys.eval_requests())?,
    };

    let start = Instant::now();
    let mut consumed: BTreeMap<u32, u64> = BTreeMap::new();
    let mut updates: u64 = 0;
    let mut stats = Stats {
        start,
        last: UpdateStats::default(),
        recent_returns: Default::default(),
        rejects: rejects.clone(),
        update_time: Duration::ZERO,
        flops_per_update: agent.flops_per_update(cfg.agent.batch_size),
        imagined: 0,
    };
    let mut last_metrics = Instant::now();
    let mut next_eval = if cfg.eval.every_steps > 0 {
        cfg.eval.every_steps
    } else {
        u64::MAX
    };
    let budget = cfg.run.env_steps;
    let mut last_data = Instant::now();

    let total = |c: &BTreeMap<u32, u64>| c.values().sum::<u64>();
    loop {
        while let Some(ep) = episodes.try_recv() {
            stats.recent_returns.push_back(ep.msg.ret);
            if stats.recent_returns.len() > 100 {
                stats.recent_returns.pop_front();
            }
        }
        if opts.stop.load(Ordering::Relaxed) {
            tracing::info!("learner stopping early at {} env steps", total(&consumed));
            break;
        }
        let Some(received) = exp.recv_timeout(Duration::from_millis(50)) else {
            if total(&consumed) >= budget {
                break;
            }
            if last_data.elapsed() > Duration::from_secs_f64(cfg.actor.wait_timeout_s * 2.0)
                && !consumed.is_empty()
            {
                tracing::warn!("no transitions for a while; finishing with what arrived");
                break;
            }
            continue;
        };
        last_data = Instant::now();
        let b = received.msg;
        buffer.extend(&b);
        let c = consumed.entry(b.actor).or_default();
        *c = (*c).max(b.env_steps);
        let now_consumed = total(&consumed);
        let due = if now_consumed > cfg.agent.warmup_steps {
            (cfg.agent.updates_per_step * (now_consumed - cfg.agent.warmup_steps) as f64) as u64
        } else {
            0
        };
        if let Some(m) = model.as_mut() {
            if now_consumed >= m.next_fit {
                m.fit(&buffer, now_consumed)?;
                tracing::info!(
                    "dynamics v{} fitted on {} transitions: {} epochs, holdout mse {:.4}",
                    m.version,
                    buffer.len(),
                    m.last.as_ref().map_or(0, |r| r.epochs),
                    m.holdout_mse()
                );
            }
        }
        let t0 = Instant::now();
        if let (Some(inbox), Some(m)) = (&imagined, imagined_buffer.as_mut()) {
            while let Some(b) = inbox.try_recv() {
                m.extend(&b.msg);
                stats.imagined += b.msg.len() as u64;
            }
        }
        let mix = imagined_buffer
            .as_ref()
            .zip(augment)
            .map(|(m, l)| (m, l.augment_fraction));
        while updates < due && !buffer.is_empty() {
            buffer.sample_mixed(mix, cfg.agent.batch_size, &mut rng, &mut batch);
            stats.last = agent.update(&batch, &mut rng);
            updates += 1;
            if updates.is_multiple_of(cfg.agent.publish_every) {
                published = publish(agent.as_ref(), now_consumed, updates)?;
            }
            if cfg.checkpoint.every_updates > 0
                && updates.is_multiple_of(cfg.checkpoint.every_updates)
            {
                let dir = opts
                    .run_dir
                    .join("checkpoints")
                    .join(format!("update-{updates}"));
                save_checkpoint(
                    agent.as_ref(),
                    cfg,
                    &spec,
                    &dir,
                    now_consumed,
                    updates,
                    published.version,
                )?;
            }
            if opts.stop.load(Ordering::Relaxed) {
                break;
            }
        }
        stats.update_time += t0.elapsed();
        // LOOP: the planner's actor and critics lag the learner by one batch
        // of updates at most, whatever `publish_every` says.
        if cfg.plans() && published.updates != updates {
            published = publish(agent.as_ref(), now_consumed, updates)?;
        }
        let ack = acks.entry(b.actor).or_insert_with(|| {
            Outbox::new(session, keys.ack(b.actor)).expect("declare ack publisher")
        });
        ack.send(&Control::Ack {
            actor: b.actor,
            consumed_steps: b.env_steps,
            weights_version: published.version,
        })?;
        if now_consumed >= next_eval && now_consumed < budget {
            next_eval += cfg.eval.every_steps;
            // Evaluate what the agent is now: publish it first if it moved on.
            if published.updates != updates {
                published = publish(agent.as_ref(), now_consumed, updates)?;
            }
            let r = evaluations.evaluate(
                &published,
                now_consumed,
                updates,
                false,
                eval_env.as_mut(),
            )?;
            let mut m = stats.metrics(now_consumed, updates);
            if let Some(r) = r {
                r.push_metrics(&mut m);
            }
            model_metrics(model.as_ref(), &mut m);
            metrics_out.send(&m)?;
        } else if last_metrics.elapsed() > Duration::from_secs(1) {
            last_metrics = Instant::now();
            let mut m = stats.metrics(now_consumed, updates);
            model_metrics(model.as_ref(), &mut m);
            metrics_out.send(&m)?;
        }
        if now_consumed >= budget && updates >= due {
            break;
        }
    }

    // Finish: final weights, checkpoint, deterministic evaluation, stop.
    let consumed_total = total(&consumed);
    if published.updates != updates {
        published = publish(agent.as_ref(), consumed_total, updates)?;
    }
    let ck_dir = opts.run_dir.join("checkpoints").join("final");
    save_checkpoint(
        agent.as_ref(),
        cfg,
        &spec,
        &ck_dir,
        consumed_total,
        updates,
        published.version,
    )?;
    let evals = evaluations
        .evaluate(&published, consumed_total, updates, true, eval_env.as_mut())?
        .expect("the last evaluation is waited for");
    let mut m = stats.metrics(consumed_total, updates);
    if evals.evaluator.is_none() {
        evals.push_metrics(&mut m); // (else the evaluator published them)
    }
    model_metrics(model.as_ref(), &mut m);
    metrics_out.send(&m)?;
    let eval = evals.main;
    stop_out.send(&Control::Stop {
        reason: "learner finished".into(),
    })?;
    let wall_s = start.elapsed().as_secs_f64();
    Ok(LearnerReport {
        env_steps: consumed_total,
        updates,
        wall_s,
        weights_version: published.version,
        eval,
        checkpoint: ck_dir,
        rejected: stats.rejects.total(),
        update_gflops: stats.gflops(updates),
        eval_actor: evals.actor_only,
        eval_fallbacks: evals.fallbacks,
        model_version: model.as_ref().map_or(0, |m| m.version),
        imagined: stats.imagined,
        model_fit_s: model.as_ref().map_or(0.0, |m| m.fit_time.as_secs_f64()),
    })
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
        let key = format!("{}/alive/{}/*", self.opts.keys.prefix(), Role::Evaluator);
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
            )))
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

/// The learner's model stream (member initialisation, holdout split, minibatches).
pub const MODEL_STREAM: u64 = 0xD1A6;

/// LOOP's dynamics ensemble: refit on the whole buffer every
/// `loop.model_train_every` consumed env steps, published with a new version.
struct ModelTrainer {
    ensemble: Ensemble,
    rng: Rng,
    out: Board<ModelWeights>,
    next_fit: u64,
    every: u64,
    version: u64,
    last: Option<FitReport>,
    fit_time: Duration,
}

impl ModelTrainer {
    fn fit(&mut self, buffer: &ReplayBuffer, consumed: u64) -> Result<()> {
        let t = Instant::now();
        let report = self.ensemble.fit(&buffer.model_data(), &mut self.rng);
        self.fit_time += t.elapsed();
        self.version += 1;
        self.out
            .publish(&self.ensemble.to_weights(self.version, consumed))?;
        self.last = Some(report);
        while self.next_fit <= consumed {
            self.next_fit += self.every;
        }
        Ok(())
    }

    /// Mean holdout MSE of the elites.
    fn holdout_mse(&self) -> f64 {
        let mse = self.ensemble.holdout_mse();
        let e = self.ensemble.elites();
        e.iter().map(|&i| mse[i] as f64).sum::<f64>() / e.len().max(1) as f64
    }
}

fn model_metrics(model: Option<&ModelTrainer>, m: &mut Metrics) {
    if let Some(t) = model {
        m.push("model_version", t.version as f64);
        m.push("model_fit_s", t.fit_time.as_secs_f64());
        if t.last.is_some() {
            m.push("model_holdout_mse", t.holdout_mse());
        }
    }
}

/// What the learner reports about itself, gathered as it goes.
struct Stats {
    start: Instant,
    last: UpdateStats,
    recent_returns: std::collections::VecDeque<f64>,
    rejects: Arc<Rejects>,
    update_time: Duration,
    flops_per_update: f64,
    /// Imagined transitions received (replay augmentation).
    imagined: u64,
}

impl Stats {
    fn gflops(&self, updates: u64) -> f64 {
        if self.update_time.is_zero() {
            0.0
        } else {
            self.flops_per_update * updates as f64 / self.update_time.as_secs_f64() / 1e9
        }
    }

    fn metrics(&self, env_steps: u64, updates: u64) -> Metrics {
        let mut m = Metrics {
            role: "learner".into(),
            id: 0,
            env_steps,
            updates,
            wall_s: self.start.elapsed().as_secs_f64(),
            values: Vec::new(),
        };
        let s = &self.last;
        m.push(
            "updates_per_s",
            updates as f64 / self.update_time.as_secs_f64().max(1e-9),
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
        if !self.recent_returns.is_empty() {
            let n = self.recent_returns.len() as f64;
            m.push("recent_return", self.recent_returns.iter().sum::<f64>() / n);
        }
        m.push("rejected", self.rejects.total() as f64);
        m.push("update_gflops", self.gflops(updates));
        if self.imagined > 0 {
            m.push("imagined_transitions", self.imagined as f64);
        }
        m
    }
}

/// Write the agent's networks and state as a checkpoint folder.
pub fn save_checkpoint(
    agent: &dyn Agent,
    cfg: &Config,
    env: &EnvSpec,
    dir: &Path,
    env_steps: u64,
    updates: u64,
    version: u64,
) -> Result<PathBuf> {
    let (_, head) = agent.policy();
    let nets: BTreeMap<String, saferl_core::nn::Mlp> = agent
        .nets()
        .into_iter()
        .map(|(n, m)| (n, m.clone()))
        .collect();
    let ck = Checkpoint {
        meta: CheckpointMeta {
            saferl_version: env!("CARGO_PKG_VERSION").into(),
            algo: cfg.agent.algo.clone(),
            env: env.clone(),
            nets: nets
                .iter()
                .map(|(n, m)| (n.clone(), m.spec().clone()))
                .collect(),
            policy_net: "actor".into(),
            policy_head: head,
            env_steps,
            updates,
            weights_version: version,
            config: cfg.to_toml(),
        },
        nets,
        extra: agent.extra_state().into_iter().collect(),
    };
    ck.save(dir)
}
