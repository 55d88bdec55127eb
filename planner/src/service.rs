//! The planner role: a zenoh queryable on `saferl/<run>/plan`.
//!
//! - Queries (`PlanRequest`) are decoded and checked in zenoh's callback
//!   and queued; the planning thread takes every queued query (up to
//!   `max_batch`, waiting up to `linger` for more after the first) and
//!   plans them in one ensemble pass, then replies to each (`PlanReply`).
//! - Weights arrive on `weights/dynamics` (`ModelWeights`), `weights/actor`
//!   and `weights/q1` (and `weights/q2` with two value heads). Each
//!   subscriber decodes, checks dimensions and packs the network in its own
//!   callback, then swaps a pointer; the planning thread picks the newest
//!   pointers up between batches, so a weights update never stalls a query.
//!   At start the planner also asks for the current weights (late join).
//! - Without a dynamics model yet, a query is answered with no reply at
//!   all (zenoh finalises it at once), so actors fall back immediately.
//! - A malformed or wrong-sized request, a full queue, or weights that do
//!   not fit the environment are counted and dropped, never fatal.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use saferl_bus::{declare_alive, decode_counted, Latest, Learners, Outbox, Rejects, Stamped};
use saferl_core::nn::ensemble::PackedEnsemble;
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{
    self as wire, Message, Metrics, ModelWeights, PlanReply, PlanRequest, TransitionBatch, Weights,
    WireError,
};
use serde::Serialize;
use zenoh::query::Query as ZQuery;
use zenoh::{Session, Wait};

use crate::config::PlannerConfig;
use crate::nets::{ActorNet, Dynamics, PackedPolicy, PackedValue, ValueNet};
use crate::plan::{imagined_row, Known, Nets, Plan, Planner, PlannerStats, Query};

/// Imagined transitions go to the learner in batches of this many.
const IMAGINED_BATCH: usize = 256;

pub struct PlannerOptions {
    pub planner: PlannerConfig,
    /// The registered environment: its sizes, and `is_terminal` on predicted observations.
    pub env: String,
    pub keys: Keys,
    pub id: u32,
    pub stop: Arc<AtomicBool>,
    /// After the first queued query, wait this long for more to batch (zero: plan what is queued).
    pub linger: Duration,
    /// Sent once every subscription and the queryable are declared.
    pub ready: Option<std::sync::mpsc::Sender<()>>,
    /// End once every learner has been gone this long (`run.learner_gone_s`).
    pub learner_gone: Duration,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct PlannerReport {
    pub queries: u64,
    pub replies: u64,
    pub batches: u64,
    pub largest_batch: usize,
    /// Queries left unanswered because no dynamics model had arrived.
    pub no_model: u64,
    /// Queries dropped because the queue was full.
    pub dropped: u64,
    /// Payloads (queries or weights) that did not decode or fit.
    pub rejected: u64,
    pub rejected_by_cause: BTreeMap<&'static str, u64>,
    pub model_version: u64,
    pub policy_version: u64,
    pub value_version: u64,
    pub wall_s: f64,
    /// Time spent planning, seconds.
    pub plan_s: f64,
    pub gflops: f64,
    /// Over every plan: the fraction of sequences under the cost threshold
    /// (1 when unconstrained), and the elites' predicted cost.
    pub safe_fraction_mean: f64,
    pub predicted_cost_mean: f64,
}

fn dims(
    what: &str,
    got: (usize, usize),
    want: (usize, usize),
) -> std::result::Result<(), WireError> {
    if got == want {
        Ok(())
    } else {
        Err(WireError::Dimensions(format!(
            "{what} has obs_dim {} act_dim {}, the environment {} and {}",
            got.0, got.1, want.0, want.1
        )))
    }
}

/// The newest network of a kind from the run's learners, packed.
type Newest<N> = Latest<Stamped<Arc<N>>>;

/// Run the planner role until `stop` (or a `control/stop` message).
pub fn run_planner(session: &Session, opts: PlannerOptions) -> Result<PlannerReport> {
    let cfg = opts.planner.clone();
    cfg.validate().map_err(|e| anyhow!(e))?;
    let env = saferl_envs::make(&opts.env).map_err(|e| anyhow!(e))?;
    let spec = env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let keys = &opts.keys;
    let rejects = Rejects::new();
    let start = Instant::now();

    // The newest networks, packed in the subscribers' callbacks and swapped
    // by pointer between batches (late joiners ask for the current ones),
    // taken only from the run's learners.
    let learners = Learners::watch(session, &keys.alive_any(Role::Learner))?;
    let model = Latest::built(
        session,
        keys.weights("dynamics"),
        rejects.clone(),
        {
            let learners = learners.clone();
            move |_, w: ModelWeights| {
                dims(
                    "the dynamics model",
                    (w.spec.obs_dim, w.spec.act_dim),
                    (od, ad),
                )?;
                let m: Arc<dyn Dynamics> =
                    Arc::new(PackedEnsemble::from_weights(&w).map_err(WireError::Dimensions)?);
                learners.stamp(w.learner, w.version, m)
            }
        },
        Stamped::replaces,
    )?;
    let sampling = cfg.actor_sampling;
    let actor = Latest::built(
        session,
        keys.weights("actor"),
        rejects.clone(),
        {
            let learners = learners.clone();
            move |_, w: Weights| {
                let p = PackedPolicy::from_weights(&w, od, sampling)
                    .map_err(|e| WireError::Dimensions(e.to_string()))?;
                if p.act_dim() != ad {
                    return Err(WireError::Dimensions(format!(
                        "the actor acts in {} dims, the environment in {ad}",
                        p.act_dim()
                    )));
                }
                learners.stamp(w.learner, w.version, Arc::new(p) as Arc<dyn ActorNet>)
            }
        },
        Stamped::replaces,
    )?;
    let critic = |name: &str| {
        let learners = learners.clone();
        Latest::built(
            session,
            keys.weights(name),
            rejects.clone(),
            move |_, w: Weights| {
                let v = PackedValue::from_weights(&w, od, ad)
                    .map_err(|e| WireError::Dimensions(e.to_string()))?;
                learners.stamp(w.learner, w.version, Arc::new(v) as Arc<dyn ValueNet>)
            },
            Stamped::replaces,
        )
    };
    let q1 = critic("q1")?;
    let q2 = if cfg.value_heads == 2 {
        Some(critic("q2")?)
    } else {
        None
    };
    learners.ask_on_join(&model);
    learners.ask_on_join(&actor);
    learners.ask_on_join(&q1);
    if let Some(q2) = &q2 {
        learners.ask_on_join(q2);
    }
    // A learner that leaves takes its versions with it: its successor
    // (restarted, or resumed from a checkpoint) is heard whatever they are.
    let learner_alive = keys.alive_any(Role::Learner);
    let _forget = (
        model.forget_when_gone(&learner_alive)?,
        actor.forget_when_gone(&learner_alive)?,
        q1.forget_when_gone(&learner_alive)?,
        q2.as_ref()
            .map(|q| q.forget_when_gone(&learner_alive))
            .transpose()?,
    );

    // Queries: decoded and checked in zenoh's callback, queued for the planning thread.
    let capacity = 4 * cfg.max_batch;
    let (tx, rx) = sync_channel::<(ZQuery, PlanRequest)>(capacity);
    let dropped = Arc::new(AtomicU64::new(0));
    let (r, d) = (rejects.clone(), dropped.clone());
    let _queryable = session
        .declare_queryable(keys.plan())
        .callback(move |query| {
            let key = query.key_expr().as_str().to_string();
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let check = move |_: &str, q: &PlanRequest| {
                if q.obs.len() == od {
                    Ok(())
                } else {
                    Err(WireError::Dimensions(format!(
                        "plan request with {} observations, the environment has {od}",
                        q.obs.len()
                    )))
                }
            };
            if let Some(req) = decode_counted::<PlanRequest>(&key, &bytes, &r, &check) {
                // A full queue drops the query: the actor falls back to its policy.
                if let Err(TrySendError::Full(_)) = tx.try_send((query, req)) {
                    d.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!("declare the plan queryable: {e}"))?;
    let stop_msg = learners.stop_latest(session, keys.stop(), rejects.clone())?;
    let metrics_out: Outbox<Metrics> = Outbox::new(session, keys.metrics(Role::Planner, opts.id))?;
    let imagined_out = match cfg.imagined_per_iteration {
        0 => None,
        _ => Some(Imagined {
            out: Outbox::new(session, keys.imagined(opts.id))?,
            rows: Vec::new(),
            batch: TransitionBatch::new(opts.id, od, ad),
            seq: 0,
        }),
    };
    let _alive = declare_alive(session, keys.alive(Role::Planner, opts.id))?;
    if let Some(ready) = &opts.ready {
        let _ = ready.send(());
    }

    let env_name = opts.env.clone();
    let known = move || Known::of_env(&env_name);
    let mut planner = Planners::new(&cfg, od, ad, &known)?;
    let result = serve(
        &opts,
        &cfg,
        &rx,
        &mut planner,
        &model,
        &actor,
        [Some(&q1), q2.as_ref()],
        &metrics_out,
        &rejects,
        &dropped,
        &|| stop_msg.with(|m| m.is_some()) || learners.gone_for_longer_than(opts.learner_gone),
        imagined_out,
        start,
    );
    result
}

/// Training and evaluation queries plan on separate planners (their own
/// random streams and warm starts): the evaluator's queries never change
/// what training samples, so a seeded lockstep run stays bit-identical
/// with evaluations on the way.
struct Planners {
    training: Planner,
    evaluation: Planner,
    groups: [Vec<usize>; 2],
    plans: [Vec<Plan>; 2],
}

impl Planners {
    fn new(cfg: &PlannerConfig, od: usize, ad: usize, known: &dyn Fn() -> Known) -> Result<Self> {
        let eval_cfg = PlannerConfig {
            seed: cfg.seed ^ EVALUATION_STREAM,
            ..cfg.clone()
        };
        Ok(Planners {
            training: Planner::new(cfg.clone(), od, ad, known).map_err(|e| anyhow!(e))?,
            evaluation: Planner::new(eval_cfg, od, ad, known).map_err(|e| anyhow!(e))?,
            groups: [Vec::new(), Vec::new()],
            plans: [
                vec![Plan::default(); cfg.max_batch],
                vec![Plan::default(); cfg.max_batch],
            ],
        })
    }

    /// Plan every query, each on its kind's planner, answers in query order.
    fn plan(&mut self, nets: &Nets, queries: &[Query], out: &mut [Plan]) {
        for g in &mut self.groups {
            g.clear();
        }
        for (i, q) in queries.iter().enumerate() {
            self.groups[usize::from(!q.explore)].push(i);
        }
        // One kind only (the usual batch): plan it as it came, no copies.
        if self.groups[1].is_empty() {
            return self.training.plan(nets, queries, out);
        }
        if self.groups[0].is_empty() {
            return self.evaluation.plan(nets, queries, out);
        }
        for (k, planner) in [&mut self.training, &mut self.evaluation]
            .into_iter()
            .enumerate()
        {
            if self.groups[k].is_empty() {
                continue;
            }
            let qs: Vec<Query> = self.groups[k].iter().map(|&i| queries[i]).collect();
            planner.plan(nets, &qs, &mut self.plans[k]);
            for (j, &i) in self.groups[k].iter().enumerate() {
                std::mem::swap(&mut out[i], &mut self.plans[k][j]);
            }
        }
    }

    fn stats(&self) -> PlannerStats {
        let (t, e) = (self.training.stats(), self.evaluation.stats());
        PlannerStats {
            batches: t.batches + e.batches,
            queries: t.queries + e.queries,
            flops: t.flops + e.flops,
        }
    }
}

/// The evaluation planner's seed is the training one's with these bits flipped.
const EVALUATION_STREAM: u64 = 0xE7A1_0000;

#[allow(clippy::too_many_arguments)]
fn serve(
    opts: &PlannerOptions,
    cfg: &PlannerConfig,
    rx: &Receiver<(ZQuery, PlanRequest)>,
    planner: &mut Planners,
    model: &Newest<dyn Dynamics>,
    actor: &Newest<dyn ActorNet>,
    values: [Option<&Newest<dyn ValueNet>>; 2],
    metrics_out: &Outbox<Metrics>,
    rejects: &Rejects,
    dropped: &AtomicU64,
    // The learner's stop came, or every learner has been gone too long.
    run_over: &dyn Fn() -> bool,
    mut imagined: Option<Imagined>,
    start: Instant,
) -> Result<PlannerReport> {
    let mut report = PlannerReport::default();
    let mut batch: Vec<(ZQuery, PlanRequest)> = Vec::with_capacity(cfg.max_batch);
    let mut plans: Vec<Plan> = vec![Plan::default(); cfg.max_batch];
    let mut last_metrics = Instant::now();
    let mut window = Window::default();
    let (mut safe_sum, mut cost_sum) = (0.0, 0.0);
    loop {
        if opts.stop.load(Ordering::Relaxed) || run_over() {
            break;
        }
        let Ok(first) = rx.recv_timeout(Duration::from_millis(50)) else {
            publish_metrics(
                &mut last_metrics,
                &mut window,
                &report,
                opts,
                metrics_out,
                rejects,
                dropped,
                start,
            )?;
            continue;
        };
        batch.push(first);
        let deadline = Instant::now() + opts.linger;
        while batch.len() < cfg.max_batch {
            let next = if opts.linger.is_zero() {
                rx.try_recv().ok()
            } else {
                let now = Instant::now();
                if now >= deadline {
                    rx.try_recv().ok()
                } else {
                    rx.recv_timeout(deadline - now).ok()
                }
            };
            match next {
                Some(q) => batch.push(q),
                None => break,
            }
        }
        report.queries += batch.len() as u64;
        // The newest networks, by pointer (packed in the subscribers' callbacks).
        let Some(m) = model.value() else {
            report.no_model += batch.len() as u64;
            batch.clear(); // dropping a query finalises it with no reply
            continue;
        };
        let nets = Nets {
            model: m,
            actor: actor.value(),
            values: values.map(|v| v.and_then(Latest::value)),
        };
        let queries: Vec<Query> = batch
            .iter()
            .map(|(_, r)| Query {
                actor: r.actor,
                env_index: r.env_index,
                episode: r.episode,
                step: r.step,
                obs: &r.obs,
                explore: r.explore,
            })
            .collect();
        let t = Instant::now();
        let flops_before = planner.stats().flops;
        planner.plan(&nets, &queries, &mut plans);
        let dt = t.elapsed().as_secs_f64();
        drop(queries);
        report.plan_s += dt;
        report.batches += 1;
        report.largest_batch = report.largest_batch.max(batch.len());
        report.model_version = nets.model.version();
        report.policy_version = nets.actor.as_ref().map_or(0, |a| a.version());
        report.value_version = nets.values[0].as_ref().map_or(0, |v| v.version());
        window.add(
            &plans[..batch.len()],
            dt,
            planner.stats().flops - flops_before,
        );
        for p in &plans[..batch.len()] {
            safe_sum += p.safe_fraction as f64;
            cost_sum += p.predicted_cost as f64;
        }
        for ((query, _), plan) in batch.drain(..).zip(plans.iter_mut()) {
            // The action vector travels in the reply and comes back (no copy).
            let mut reply = PlanReply {
                planner: opts.id,
                action: std::mem::take(&mut plan.action),
                predicted_return: finite_or_zero(plan.predicted_return),
                actor_elite_fraction: plan.actor_elite_fraction,
                actor_distance: finite_or_zero(plan.actor_distance),
                model_version: report.model_version,
                policy_version: report.policy_version,
                value_version: report.value_version,
            };
            let bytes = reply.validate().is_ok().then(|| wire::encode(&reply));
            plan.action = std::mem::take(&mut reply.action);
            let Some(bytes) = bytes else {
                // A diverged model gave a non-finite action: no reply, the actor falls back.
                tracing::warn!("planner: non-finite plan, not answered");
                continue;
            };
            match query.reply(query.key_expr().clone(), bytes).wait() {
                Ok(()) => report.replies += 1,
                Err(e) => tracing::warn!("plan reply failed: {e}"),
            }
        }
        if let Some(im) = imagined.as_mut() {
            im.send(&mut planner.training, report.model_version)?;
        }
        publish_metrics(
            &mut last_metrics,
            &mut window,
            &report,
            opts,
            metrics_out,
            rejects,
            dropped,
            start,
        )?;
    }
    report.dropped = dropped.load(Ordering::Relaxed);
    report.rejected = rejects.total();
    report.rejected_by_cause = rejects.by_cause();
    report.wall_s = start.elapsed().as_secs_f64();
    report.gflops = planner.stats().flops / report.plan_s.max(1e-9) / 1e9;
    let planned = planner.stats().queries.max(1) as f64;
    report.safe_fraction_mean = safe_sum / planned;
    report.predicted_cost_mean = cost_sum / planned;
    Ok(report)
}

/// LOOP's replay augmentation: the planner's imagined transitions, sent to
/// the learner in batches (actor id = planner id, episode 0, the model's
/// version as the policy version).
struct Imagined {
    out: Outbox<TransitionBatch>,
    rows: Vec<f32>,
    batch: TransitionBatch,
    seq: u64,
}

impl Imagined {
    fn send(&mut self, planner: &mut Planner, model_version: u64) -> Result<()> {
        planner.drain_imagined(&mut self.rows);
        let (od, ad) = planner.dims();
        let row = imagined_row(od, ad);
        if self.rows.len() < IMAGINED_BATCH * row {
            return Ok(());
        }
        self.batch.clear();
        for r in self.rows.chunks_exact(row) {
            let (s, rest) = r.split_at(od);
            let (a, rest) = rest.split_at(ad);
            let next = &rest[1..1 + od];
            self.batch.push(
                s,
                a,
                rest[0],
                0.0,
                next,
                rest[1 + od] == 1.0,
                false,
                0,
                model_version,
            );
        }
        self.rows.clear();
        self.batch.seq = self.seq;
        self.seq += 1;
        // Non-finite model outputs fail validation: dropped here, never sent.
        if self.batch.validate().is_ok() {
            self.out.send(&self.batch)?;
        }
        Ok(())
    }
}

fn finite_or_zero(x: f32) -> f32 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

/// Diagnostics averaged over the plans since the last metrics message.
#[derive(Default)]
struct Window {
    plans: u64,
    batches: u64,
    plan_s: f64,
    flops: f64,
    ret: f64,
    cost: f64,
    actor_frac: f64,
    actor_dist: f64,
    safe: f64,
}

impl Window {
    fn add(&mut self, plans: &[Plan], dt: f64, flops: f64) {
        self.batches += 1;
        self.plan_s += dt;
        self.flops += flops;
        for p in plans {
            self.plans += 1;
            self.ret += p.predicted_return as f64;
            self.cost += p.predicted_cost as f64;
            self.actor_frac += p.actor_elite_fraction as f64;
            self.actor_dist += p.actor_distance as f64;
            self.safe += p.safe_fraction as f64;
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn publish_metrics(
    last: &mut Instant,
    w: &mut Window,
    report: &PlannerReport,
    opts: &PlannerOptions,
    out: &Outbox<Metrics>,
    rejects: &Rejects,
    dropped: &AtomicU64,
    start: Instant,
) -> Result<()> {
    if last.elapsed() < Duration::from_secs(1) {
        return Ok(());
    }
    *last = Instant::now();
    let mut m = Metrics {
        role: "planner".into(),
        id: opts.id,
        env_steps: 0,
        updates: report.batches,
        wall_s: start.elapsed().as_secs_f64(),
        values: Vec::new(),
    };
    m.push("queries", report.queries as f64);
    m.push("replies", report.replies as f64);
    m.push("no_model", report.no_model as f64);
    m.push("dropped", dropped.load(Ordering::Relaxed) as f64);
    m.push("rejected", rejects.total() as f64);
    m.push("model_version", report.model_version as f64);
    m.push("policy_version", report.policy_version as f64);
    m.push("value_version", report.value_version as f64);
    if w.plans > 0 {
        let n = w.plans as f64;
        m.push("batch_mean", n / w.batches as f64);
        m.push("ms_per_batch", 1e3 * w.plan_s / w.batches as f64);
        m.push("gflops", w.flops / w.plan_s.max(1e-9) / 1e9);
        m.push("predicted_return", w.ret / n);
        m.push("predicted_cost", w.cost / n);
        m.push("actor_elite_fraction", w.actor_frac / n);
        m.push("actor_distance", w.actor_dist / n);
        m.push("safe_fraction", w.safe / n);
    }
    *w = Window::default();
    out.send(&m)
}
