//! The evaluator role: deterministic evaluations on its own environment,
//! so that the learner never stops updating to evaluate.
//!
//! The learner sends an [`EvalRequest`] (`control/eval`) carrying exactly
//! the weights to evaluate; the evaluator runs `eval.episodes` seeded
//! episodes with them (through the planner for LOOP, with the actor alone
//! beside it) and answers with an [`Evaluation`] (`eval/<id>`) and the
//! evaluation metrics (`metrics/evaluator/<id>`). Requests are served in
//! order. Without an evaluator in the run the learner evaluates inline, with
//! the same function and the same seeds, so the numbers are the same.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use saferl_bus::{declare_alive, wait_for_liveliness, Inbox, Learners, Outbox, Rejects};
use saferl_core::config::Config;
use saferl_core::planning::{PlanClient, PlannedPolicy};
use saferl_core::policy::Policy;
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{EvalRequest, Evaluation, Metrics};
use zenoh::Session;

use crate::eval::{evaluate, EvalResult};

/// Evaluation queries to the planner carry this actor id (warm starts are per actor).
pub const EVAL_ACTOR: u32 = u32::MAX - 1;

/// Evaluations of one policy: the acting policy, and with LOOP the MPC
/// policy (the planner, with the actor where it does not answer).
#[derive(Clone, Debug, Default)]
pub struct Evals {
    /// What the run is judged by: the MPC policy with LOOP, else the actor.
    pub main: EvalResult,
    /// With LOOP: the parameterised actor alone.
    pub actor_only: Option<EvalResult>,
    /// With LOOP: evaluation steps the planner did not answer in time.
    pub fallbacks: u64,
    /// The evaluator that ran it; `None`: inline, by the learner.
    pub evaluator: Option<u32>,
}

impl Evals {
    /// The evaluation metrics, as the learner and the evaluator publish them.
    pub fn push_metrics(&self, m: &mut Metrics) {
        m.push("eval_return_mean", self.main.return_mean());
        m.push("eval_return_std", self.main.return_std());
        m.push("eval_cost_mean", self.main.cost_mean());
        if let Some(a) = &self.actor_only {
            m.push("eval_actor_return_mean", a.return_mean());
            m.push("eval_plan_fallbacks", self.fallbacks as f64);
        }
    }

    fn to_message(&self, evaluator: u32, req: &EvalRequest) -> Evaluation {
        Evaluation {
            evaluator,
            env_steps: req.env_steps,
            updates: req.updates,
            weights_version: req.weights.version,
            last: req.last,
            returns: self.main.returns.clone(),
            costs: self.main.costs.clone(),
            lengths: self.main.lengths.clone(),
            actor_returns: self
                .actor_only
                .as_ref()
                .map_or(Vec::new(), |a| a.returns.clone()),
            plan_fallbacks: self.fallbacks,
        }
    }

    pub fn from_message(e: &Evaluation, plans: bool) -> Self {
        Evals {
            main: EvalResult {
                returns: e.returns.clone(),
                costs: e.costs.clone(),
                lengths: e.lengths.clone(),
            },
            actor_only: plans.then(|| EvalResult {
                returns: e.actor_returns.clone(),
                ..Default::default()
            }),
            fallbacks: e.plan_fallbacks,
            evaluator: Some(e.evaluator),
        }
    }
}

/// Evaluate `policy` on `env`: `eval.episodes` seeded episodes; with LOOP
/// through the planner as well.
pub fn evaluate_policy(
    session: &Session,
    keys: &Keys,
    cfg: &Config,
    mut policy: Policy,
    env: &mut dyn saferl_envs::Env,
) -> Result<Evals> {
    let (episodes, seed) = (cfg.eval.episodes, cfg.run.seed);
    let Some(l) = &cfg.mpc else {
        return Ok(Evals {
            main: evaluate(env, &mut policy, episodes, seed),
            actor_only: None,
            fallbacks: 0,
            evaluator: None,
        });
    };
    let actor_only = evaluate(env, &mut policy, episodes, seed);
    let client = PlanClient::new(
        session,
        keys,
        Duration::from_secs_f64(l.plan_timeout_ms / 1e3),
        env.spec().act_dim,
        Rejects::new(),
    )?;
    let mut planned = PlannedPolicy::new(client, policy, EVAL_ACTOR);
    let main = evaluate(env, &mut planned, episodes, seed);
    Ok(Evals {
        main,
        actor_only: Some(actor_only),
        fallbacks: planned.client.fallbacks,
        evaluator: None,
    })
}

pub struct EvaluatorOptions {
    pub config: Config,
    pub keys: Keys,
    pub id: u32,
    /// Set to stop (the run is over); the learner's `control/stop` stops it too.
    pub stop: Arc<AtomicBool>,
    /// Told once the evaluator listens (so that `saferl run` starts it first).
    pub ready: Option<std::sync::mpsc::Sender<()>>,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct EvaluatorReport {
    pub evaluations: u64,
    pub episodes: u64,
    pub eval_s: f64,
    pub rejected: u64,
}

pub fn run_evaluator(session: &Session, opts: EvaluatorOptions) -> Result<EvaluatorReport> {
    let cfg = &opts.config;
    let keys = &opts.keys;
    let mut env =
        saferl_envs::make_repeated(&cfg.env.name, cfg.env.action_repeat).map_err(|e| anyhow!(e))?;
    let (od, ad) = (env.spec().obs_dim, env.spec().act_dim);
    let rejects = Rejects::new();
    let requests: Inbox<EvalRequest> = Inbox::new(
        session,
        keys.eval_requests(),
        1024,
        rejects.clone(),
        move |_, r: &EvalRequest| r.weights.check_policy(od, ad),
    )?;
    let learners = Learners::watch(session, &keys.alive_any(Role::Learner))?;
    let stop_msg = learners.stop_latest(session, keys.stop(), rejects.clone())?;
    let learner_gone = Duration::from_secs_f64(cfg.run.learner_gone_s);
    let answers: Outbox<Evaluation> = Outbox::new(session, keys.evaluation(opts.id))?;
    let metrics_out: Outbox<Metrics> =
        Outbox::new(session, keys.metrics(Role::Evaluator, opts.id))?;
    let _alive = declare_alive(session, keys.alive(Role::Evaluator, opts.id))?;
    if let Some(tx) = &opts.ready {
        let _ = tx.send(());
    }
    let start = Instant::now();
    let mut report = EvaluatorReport::default();
    // The learner's stop can be lost when its process exits right after
    // sending it: an evaluator left idle that long also asks whether the
    // learner is still there, as an actor does (a resumed one comes back).
    let learner_alive = keys.alive_any(Role::Learner);
    let patience = Duration::from_secs_f64(cfg.actor.wait_timeout_s);
    let mut idle_since = Instant::now();
    loop {
        if opts.stop.load(Ordering::Relaxed)
            || stop_msg.with(|m| m.is_some())
            || learners.gone_for_longer_than(learner_gone)
        {
            break;
        }
        let Some(req) = requests.recv_timeout(Duration::from_millis(50)) else {
            if idle_since.elapsed() >= patience {
                if !wait_for_liveliness(session, &learner_alive, Duration::from_secs(2))? {
                    tracing::warn!(
                        "the learner left without a stop reaching this evaluator; stopping"
                    );
                    break;
                }
                idle_since = Instant::now();
            }
            continue;
        };
        idle_since = Instant::now();
        let req = req.msg;
        let policy = Policy::from_weights(&req.weights)?;
        let t = Instant::now();
        let evals = evaluate_policy(session, keys, cfg, policy, env.as_mut())?;
        report.eval_s += t.elapsed().as_secs_f64();
        report.evaluations += 1;
        report.episodes += evals.main.returns.len() as u64;
        answers.send(&evals.to_message(opts.id, &req))?;
        let mut m = Metrics {
            role: Role::Evaluator.to_string(),
            id: opts.id,
            env_steps: req.env_steps,
            updates: req.updates,
            wall_s: start.elapsed().as_secs_f64(),
            values: Vec::new(),
        };
        evals.push_metrics(&mut m);
        m.push("weights_version", req.weights.version as f64);
        metrics_out.send(&m)?;
        tracing::info!(
            "evaluation at {} env steps (weights v{}): return {:.1}, cost {:.1}",
            req.env_steps,
            req.weights.version,
            evals.main.return_mean(),
            evals.main.cost_mean()
        );
    }
    report.rejected = rejects.total();
    Ok(report)
}
