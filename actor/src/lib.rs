//! saferl-actor: steps a vector of environments with the latest broadcast
//! policy and publishes transitions and episode summaries.
//!
//! - Warm-up: uniform random actions in [-1, 1] for the first
//!   `agent.warmup_steps` env steps (split evenly across actors).
//! - Then the policy: SAC samples, TD3 adds Gaussian noise (the weights'
//!   head says which). New weights are swapped in between steps.
//! - Every `actor.batch_steps` env steps a batch goes out; in lockstep the
//!   actor then waits for the learner's acknowledgement and the weights it
//!   names, otherwise it only stays within `run.max_lag_steps` of the learner.
//! - Each transition carries the version of the policy that chose it and,
//!   where the actor knows it exactly, the action's log-density under the
//!   behaviour distribution (what on-policy estimators need).
//! - An on-policy learner posts collection requests (`control/collect`: N
//!   steps of version V): the actor acts with exactly V for its share of N,
//!   sends its batch and waits for the next request, so no step is stale.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};
use saferl_bus::{
    declare_alive, replaces, wait_for_liveliness, Board, Latest, Learners, Outbox, Rejects,
};
use saferl_core::checkpoint::ActorPoint;
use saferl_core::config::planner::Optimizer;
use saferl_core::config::Config;
use saferl_core::planning::PlanClient;
use saferl_core::policy::Policy;
use saferl_core::rng::Rng;
use saferl_envs::VecEnv;
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{
    ActorSpec, Control, EpisodeSummary, Metrics, PlanReply, PlanRequest, TransitionBatch, Weights,
    WireError,
};
use zenoh::Session;

/// Actor i's random stream is derived from (seed, ACTOR_STREAM + i).
pub const ACTOR_STREAM: u64 = 0xAC70;
/// The label of the actor's action stream (warm-up actions, policy noise).
const ACTION_STREAM: u64 = 1;

pub struct ActorOptions {
    pub config: Config,
    pub keys: Keys,
    pub id: u32,
    pub stop: Arc<AtomicBool>,
    /// Roles whose liveliness tokens must exist before the first step
    /// (the learner, and the recorder when recording), so nothing is lost.
    pub wait_for: Vec<Role>,
    /// Go on from where a checkpoint's learner had consumed this actor's
    /// data (`--resume`): its steps, batches and episodes; new episodes.
    pub resume: Option<ActorPoint>,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ActorReport {
    pub env_steps: u64,
    pub episodes: u64,
    pub wall_s: f64,
    pub batches: u64,
    pub rejected: u64,
    pub rejected_by_cause: std::collections::BTreeMap<&'static str, u64>,
    /// LOOP: steps acted with the planner's answer, and steps that fell back
    /// to the actor's own policy (no planner, or no reply in time).
    pub planned: u64,
    pub fallbacks: u64,
}

/// This actor's share of a total: actor 0 takes the remainder.
pub fn share(total: u64, actors: u32, id: u32) -> u64 {
    let base = total / actors as u64;
    if id == 0 {
        base + total % actors as u64
    } else {
        base
    }
}

/// The version and steps of a collection request.
fn request(c: Option<&Control>) -> Option<(u64, u64)> {
    match c {
        Some(Control::Collect {
            weights_version,
            steps,
        }) => Some((*weights_version, *steps)),
        _ => None,
    }
}

/// Wait until `ready` holds for the latest request; `false` when the run
/// stops first (Ctrl-C, the learner's stop message, or the learner gone). A
/// learner that is alive but busy (a long update) is waited for.
fn wait_or_stop(
    session: &Session,
    learner_alive: &str,
    collect: &Latest<Control>,
    mut ready: impl FnMut(Option<&Control>) -> bool,
    timeout: Duration,
    over: &dyn Fn() -> bool,
) -> Result<bool> {
    let mut deadline = Instant::now() + timeout;
    loop {
        if over() {
            return Ok(false);
        }
        if collect.wait_until(Duration::from_millis(100), &mut ready) {
            return Ok(true);
        }
        if Instant::now() >= deadline {
            if !wait_for_liveliness(session, learner_alive, Duration::from_secs(2))? {
                tracing::warn!("the learner left while this actor waited for its next request");
                return Ok(false);
            }
            deadline = Instant::now() + timeout;
        }
    }
}

pub fn run_actor(session: &Session, opts: ActorOptions) -> Result<ActorReport> {
    let cfg = &opts.config;
    let keys = &opts.keys;
    let id = opts.id;
    let seed = Rng::derive(cfg.run.seed, ACTOR_STREAM + id as u64).next_u64();
    let mut envs = VecEnv::repeated(&cfg.env.name, cfg.env.action_repeat, cfg.env.num_envs, seed)
        .map_err(|e| anyhow!(e))?;
    let spec = envs.spec().clone();
    let (od, ad, n) = (spec.obs_dim, spec.act_dim, envs.len());
    // The actor's stream is keyed by the batch it fills, so that an actor
    // resumed at a batch draws what it would have drawn there.
    let action_stream = |seq: u64| Rng::keyed(seed, &[ACTION_STREAM, seq]);
    let at = opts.resume.unwrap_or_default();
    envs.start_at(at.next_episode);
    let mut rng = action_stream(at.next_seq);

    let rejects = Rejects::new();
    // The run's learners, by their liveliness tokens: weights and stops
    // come from them or are rejected.
    let learner_alive = keys.alive_any(Role::Learner);
    let learners = Learners::watch(session, &learner_alive)?;
    let weights: Latest<Weights> = Latest::new(
        session,
        keys.weights("actor"),
        rejects.clone(),
        {
            let learners = learners.clone();
            move |_, w: &Weights| {
                w.check_policy(od, ad)?;
                learners.check_sender(w.learner)
            }
        },
        |old, new| replaces((old.learner, old.version), (new.learner, new.version)),
    )?;
    learners.ask_on_join(&weights);
    let learner_gone = Duration::from_secs_f64(cfg.run.learner_gone_s);
    // Env steps published so far: an acknowledgement of more was not
    // sent by a learner that heard this actor. (Not the learner's identity:
    // its first acknowledgement can overtake its liveliness token, and an
    // acknowledgement lost would stall a lockstep actor.)
    let sent = Arc::new(AtomicU64::new(at.env_steps));
    let ack_check = {
        let sent = sent.clone();
        move |_: &str, m: &Control| match m {
            Control::Ack {
                actor,
                consumed_steps,
                ..
            } => {
                let sent = sent.load(Ordering::SeqCst);
                if *actor != id || *consumed_steps > sent {
                    return Err(WireError::Unauthorised(format!(
                        "an acknowledgement of {consumed_steps} steps of actor {actor}, \
                         where actor {id} has sent {sent}"
                    )));
                }
                Ok(())
            }
            other => Err(WireError::Unauthorised(format!(
                "{} on the acknowledgement key",
                other.name()
            ))),
        }
    };
    let ack: Latest<Control> = Latest::new(
        session,
        keys.ack(id),
        rejects.clone(),
        ack_check,
        |old, new| match (old, new) {
            (
                Control::Ack {
                    consumed_steps: a, ..
                },
                Control::Ack {
                    consumed_steps: b, ..
                },
            ) => b > a,
            _ => false,
        },
    )?;
    let stop_msg = learners.stop_latest(session, keys.stop(), rejects.clone())?;
    // An on-policy learner's collection requests; newer versions replace older.
    let collect: Latest<Control> = Latest::new(
        session,
        keys.collect(),
        rejects.clone(),
        |_, c: &Control| match c {
            Control::Collect { .. } => Ok(()),
            _ => Err(WireError::Dimensions("not a collection request".into())),
        },
        |old, new| request(Some(new)).map(|r| r.0) > request(Some(old)).map(|r| r.0),
    )?;
    // A learner that leaves takes its versions with it: its successor
    // (restarted, or resumed from a checkpoint) is heard whatever they are.
    let _forget = [
        weights.forget_when_gone(&learner_alive)?,
        ack.forget_when_gone(&learner_alive)?,
        collect.forget_when_gone(&learner_alive)?,
    ];
    let exp_out: Outbox<TransitionBatch> = Outbox::new(session, keys.exp(id))?;
    let episode_out: Outbox<EpisodeSummary> = Outbox::new(session, keys.episode(id))?;
    let metrics_out: Outbox<Metrics> = Outbox::new(session, keys.metrics(Role::Actor, id))?;
    let _alive = declare_alive(session, keys.alive(Role::Actor, id))?;

    let timeout = Duration::from_secs_f64(cfg.actor.wait_timeout_s);
    for role in &opts.wait_for {
        let key = format!("{}/alive/{role}/*", keys.prefix());
        // In short waits, so that a stop (a role of the same run that
        // failed to start, Ctrl-C) ends the wait at once.
        let deadline = Instant::now() + timeout;
        while !wait_for_liveliness(session, &key, Duration::from_secs(1))? {
            if opts.stop.load(Ordering::Relaxed) {
                bail!(
                    "actor {id}: stopped before a {role} joined run {:?}",
                    keys.run()
                );
            }
            if Instant::now() >= deadline {
                bail!(
                    "actor {id}: no {role} joined run {:?} within {timeout:?}",
                    keys.run()
                );
            }
        }
    }
    // The learner's first weights may have gone out before this actor could
    // see it: ask again now that it is known to be there.
    weights.ask()?;
    collect.ask()?;
    let spec_board: Board<ActorSpec> = Board::new(session, keys.spec(id))?;
    spec_board.publish(&ActorSpec {
        actor: id,
        num_envs: n as u32,
        seed,
        env: spec.clone(),
    })?;

    // Latest::new already asked for the current weights (late joiners get them at once).
    let mut policy: Option<Policy> = None;
    let mut planning = cfg
        .mpc
        .as_ref()
        .map(|l| -> Result<Planning> {
            Ok(Planning {
                client: PlanClient::new(
                    session,
                    keys,
                    Duration::from_secs_f64(l.plan_timeout_ms / 1e3),
                    ad,
                    rejects.clone(),
                )?,
                // MPPI already samples the executed sequence: no noise on top of it.
                noise: match cfg.planner().optimizer {
                    Optimizer::Mppi => 0.0,
                    Optimizer::Cem => l.explore_noise,
                },
                requests: Vec::with_capacity(n),
                replies: Vec::with_capacity(n),
                window: PlanWindow::default(),
            })
        })
        .transpose()?;

    let budget = share(cfg.run.env_steps, cfg.run.actors, id);
    let warmup = share(cfg.agent.warmup_steps, cfg.run.actors, id);
    let batch_steps = cfg.actor.batch_steps;
    let mut batch = TransitionBatch::new(id, od, ad);
    let mut actions = vec![0.0f32; n * ad];
    let mut logp = vec![0.0f32; n];
    // Whether every action of the batch so far has an exact behaviour density.
    let mut batch_exact = true;
    // The version acted with, and the env steps acted with it.
    let mut acted: (u64, u64) = (0, 0);
    // Whether this actor has done its share of the latest collection request.
    let request_met = |acted: (u64, u64)| {
        collect.with(request).is_some_and(|(version, wanted)| {
            acted.0 == version && acted.1 >= share(wanted, cfg.run.actors, id)
        })
    };
    let mut obs_before = vec![0.0f32; n * od];
    let mut steps: u64 = at.env_steps;
    let mut episodes: u64 = at.episodes;
    let mut seq: u64 = at.next_seq;
    let start = Instant::now();
    let mut last_metrics = Instant::now();

    // The run is over for this actor: Ctrl-C, the learner's stop, or every
    // learner gone too long.
    let over = || {
        opts.stop.load(Ordering::Relaxed)
            || stop_msg.with(|m| m.is_some())
            || learners.gone_for_longer_than(learner_gone)
    };
    while steps < budget {
        if over() {
            break;
        }
        // An on-policy learner's request: exactly its version, for this
        // actor's share of its steps; then wait for the next request.
        if let Some((version, _)) = collect.with(request) {
            if request_met(acted) {
                let newer = |c: Option<&Control>| request(c).is_some_and(|r| r.0 > version);
                let go_on = wait_or_stop(session, &learner_alive, &collect, newer, timeout, &over)?;
                if !go_on {
                    break;
                }
                continue;
            }
            if policy.as_ref().map_or(0, |p| p.version) < version {
                let newer = |w: Option<&Weights>| w.is_some_and(|w| w.version >= version);
                match wait_for_weights(&weights, timeout, newer, &over) {
                    Some(true) => {}
                    Some(false) => break,
                    None => bail!(
                        "actor {id}: weights version {version} did not arrive within {timeout:?}"
                    ),
                }
            }
        }
        // Swap in newer weights between steps.
        weights.with(|w| -> Result<()> {
            if let Some(w) = w {
                match &mut policy {
                    // Another version: newer, or a new learner's.
                    Some(p) if w.version != p.version => p.update_from(w)?,
                    None => policy = Some(Policy::from_weights(w)?),
                    _ => {}
                }
            }
            Ok(())
        })?;
        let version = policy.as_ref().map_or(0, |p| p.version);
        obs_before.copy_from_slice(envs.obs());
        let exact = if steps < warmup {
            for a in actions.iter_mut() {
                *a = rng.uniform_f32(-1.0, 1.0);
            }
            logp.fill(-(ad as f32) * std::f32::consts::LN_2);
            true
        } else {
            let p = match policy.as_mut() {
                Some(p) => p,
                None => match wait_for_weights(&weights, timeout, |w| w.is_some(), &over) {
                    Some(true) => continue,
                    Some(false) => break,
                    None => bail!("actor {id}: no policy weights within {timeout:?}"),
                },
            };
            let exact = p.act_logp(&obs_before, &mut rng, &mut actions, &mut logp);
            match planning.as_mut() {
                Some(pl) => {
                    pl.act(id, &envs, &obs_before, &mut rng, &mut actions)?;
                    false
                }
                None => exact,
            }
        };
        if !exact && batch_exact {
            batch_exact = false;
            batch.behaviour_logp.clear();
        }
        envs.step_unit(&actions);
        let (results, next) = (envs.results(), envs.next_obs());
        for (i, r) in results.iter().enumerate() {
            batch.push(
                &obs_before[i * od..(i + 1) * od],
                &actions[i * ad..(i + 1) * ad],
                r.step.reward,
                r.step.cost,
                &next[i * od..(i + 1) * od],
                r.step.terminated,
                r.step.truncated,
                r.episode,
                version,
            );
            if batch_exact {
                batch.behaviour_logp.push(logp[i]);
            }
        }
        steps += n as u64;
        if acted.0 != version {
            acted = (version, 0);
        }
        acted.1 += n as u64;
        for (i, r) in results.iter().enumerate() {
            if let Some((ret, cost, length)) = r.finished {
                episodes += 1;
                episode_out.send(&EpisodeSummary {
                    actor: id,
                    episode: r.episode,
                    env_index: i as u32,
                    ret,
                    cost,
                    length,
                    env_steps: steps,
                    policy_version: version,
                    terminated: r.step.terminated,
                })?;
            }
        }
        if batch.len() as u64 >= batch_steps || steps >= budget || request_met(acted) {
            batch.seq = seq;
            batch.env_steps = steps;
            sent.store(steps, Ordering::SeqCst);
            exp_out.send(&batch)?;
            batch.clear();
            batch_exact = true;
            seq += 1;
            rng = action_stream(seq);
            let acked = wait_for_learner(session, &learner_alive, &ack, cfg, steps, timeout, &over)
                .map_err(|e| anyhow!("actor {id}: {e}"))?;
            if cfg.run.lockstep && policy.as_ref().map_or(0, |p| p.version) < acked {
                // Act with exactly the weights the learner acknowledged.
                let acked_weights = |w: Option<&Weights>| w.is_some_and(|w| w.version >= acked);
                match wait_for_weights(&weights, timeout, acked_weights, &over) {
                    Some(true) => {}
                    Some(false) => break,
                    None => bail!(
                        "actor {id}: weights version {acked} did not arrive within {timeout:?}"
                    ),
                }
                weights.with(|w| -> Result<()> {
                    match (w, policy.as_mut()) {
                        (Some(w), Some(p)) => p.update_from(w)?,
                        (Some(w), None) => policy = Some(Policy::from_weights(w)?),
                        _ => {}
                    }
                    Ok(())
                })?;
            }
        }
        if last_metrics.elapsed() > Duration::from_secs(1) {
            last_metrics = Instant::now();
            let mut m = Metrics {
                role: "actor".into(),
                id,
                env_steps: steps,
                updates: 0,
                wall_s: start.elapsed().as_secs_f64(),
                values: Vec::new(),
            };
            m.push("steps_per_s", steps as f64 / start.elapsed().as_secs_f64());
            m.push("episodes", episodes as f64);
            m.push("policy_version", version as f64);
            m.push("rejected", rejects.total() as f64);
            if let Some(pl) = planning.as_mut() {
                pl.metrics(&mut m);
            }
            metrics_out.send(&m)?;
        }
    }
    if !batch.is_empty() {
        batch.seq = seq;
        batch.env_steps = steps;
        sent.store(steps, Ordering::SeqCst);
        exp_out.send(&batch)?;
    }
    Ok(ActorReport {
        env_steps: steps,
        episodes,
        wall_s: start.elapsed().as_secs_f64(),
        batches: seq,
        rejected: rejects.total(),
        rejected_by_cause: rejects.by_cause(),
        planned: planning.as_ref().map_or(0, |p| p.client.answered),
        fallbacks: planning.as_ref().map_or(0, |p| p.client.fallbacks),
    })
}

/// LOOP mode: every step asks the planner for each copy's action (one query
/// per copy, all in flight together so the planner batches them).
struct Planning {
    client: PlanClient,
    noise: f32,
    requests: Vec<PlanRequest>,
    replies: Vec<Option<PlanReply>>,
    window: PlanWindow,
}

/// Diagnostics since the last metrics message (thesis figures 2.4 and 2.7).
#[derive(Default)]
struct PlanWindow {
    replies: u64,
    actor_distance: f64,
    actor_elite_fraction: f64,
    predicted_return: f64,
    model_version: u64,
}

impl Planning {
    /// `actions` holds the policy's actions on entry; copies the planner
    /// answers get the planned action (plus exploration noise) instead.
    fn act(
        &mut self,
        actor: u32,
        envs: &VecEnv,
        obs: &[f32],
        rng: &mut Rng,
        actions: &mut [f32],
    ) -> Result<()> {
        let od = envs.spec().obs_dim;
        let ad = envs.spec().act_dim;
        self.requests.clear();
        for i in 0..envs.len() {
            let (episode, step) = envs.episode_of(i);
            self.requests.push(PlanRequest {
                actor,
                env_index: i as u32,
                episode,
                step,
                obs: obs[i * od..(i + 1) * od].to_vec(),
                explore: true,
            });
        }
        self.client.plan(&self.requests, &mut self.replies)?;
        for (i, reply) in self.replies.iter().enumerate() {
            let Some(r) = reply else { continue };
            for (a, p) in actions[i * ad..(i + 1) * ad].iter_mut().zip(&r.action) {
                *a = if self.noise > 0.0 {
                    (p + self.noise * rng.normal_f32()).clamp(-1.0, 1.0)
                } else {
                    *p
                };
            }
            let w = &mut self.window;
            w.replies += 1;
            w.actor_distance += r.actor_distance as f64;
            w.actor_elite_fraction += r.actor_elite_fraction as f64;
            w.predicted_return += r.predicted_return as f64;
            w.model_version = w.model_version.max(r.model_version);
        }
        Ok(())
    }

    fn metrics(&mut self, m: &mut Metrics) {
        m.push("planned_steps", self.client.answered as f64);
        m.push("plan_fallbacks", self.client.fallbacks as f64);
        let w = std::mem::take(&mut self.window);
        if w.replies > 0 {
            let n = w.replies as f64;
            m.push("plan_actor_distance", w.actor_distance / n);
            m.push("plan_actor_elite_fraction", w.actor_elite_fraction / n);
            m.push("plan_predicted_return", w.predicted_return / n);
            m.push("plan_model_version", w.model_version as f64);
        }
    }
}

/// Wait up to `timeout` for weights that are `ready`, in slices so that the
/// run's end is seen: `Some(true)` when they came, `Some(false)` when the
/// run ended first, `None` when neither happened in time.
fn wait_for_weights(
    weights: &Latest<Weights>,
    timeout: Duration,
    mut ready: impl FnMut(Option<&Weights>) -> bool,
    over: &dyn Fn() -> bool,
) -> Option<bool> {
    let deadline = Instant::now() + timeout;
    loop {
        if weights.wait_until(Duration::from_millis(200), &mut ready) {
            return Some(true);
        }
        if over() {
            return Some(false);
        }
        if Instant::now() >= deadline {
            return None;
        }
    }
}

/// Block until the learner has consumed enough: all of `steps` in lockstep,
/// all but `max_lag_steps` otherwise. Returns the weights version the
/// learner acknowledged with. Gives up after `timeout` only if the learner's
/// liveliness token is gone too: a learner that is busy (a long evaluation
/// of a planning policy, a model fit) is waited for.
fn wait_for_learner(
    session: &Session,
    learner_alive: &str,
    ack: &Latest<Control>,
    cfg: &Config,
    steps: u64,
    timeout: Duration,
    over: &dyn Fn() -> bool,
) -> Result<u64> {
    let lag = if cfg.run.lockstep {
        0
    } else {
        cfg.run.max_lag_steps
    };
    let needed = steps.saturating_sub(lag);
    if needed == 0 {
        return Ok(0);
    }
    let mut deadline = Instant::now() + timeout;
    let mut acked_version = 0;
    loop {
        let ok = ack.wait_until(Duration::from_millis(200), |m| match m {
            Some(Control::Ack {
                consumed_steps,
                weights_version,
                ..
            }) => {
                acked_version = *weights_version;
                *consumed_steps >= needed
            }
            _ => false,
        });
        if ok {
            return Ok(acked_version);
        }
        if over() {
            return Ok(0);
        }
        // The learner left and another came (restarted or resumed): it
        // never heard what this actor sent before it, so waiting for those
        // acknowledgements would wait for ever. Go on; it acknowledges what
        // it hears from now on.
        if ack.forgotten() > 0
            && ack.with(|m| m.is_none())
            && wait_for_liveliness(session, learner_alive, Duration::from_millis(500))?
        {
            tracing::info!("a new learner joined the run; going on without older acknowledgements");
            return Ok(0);
        }
        if Instant::now() >= deadline {
            if wait_for_liveliness(session, learner_alive, Duration::from_secs(2))? {
                tracing::debug!("the learner is busy; waiting on");
                deadline = Instant::now() + timeout;
                continue;
            }
            bail!("the learner acknowledged no batch up to step {needed} within {timeout:?} and has left the run");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::share;

    #[test]
    fn shares_add_up() {
        for total in [0u64, 1, 999, 1000, 15_000] {
            for actors in 1..5u32 {
                let sum: u64 = (0..actors).map(|i| share(total, actors, i)).sum();
                assert_eq!(sum, total);
            }
        }
    }
}
