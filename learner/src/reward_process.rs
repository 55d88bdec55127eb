//! A reward learner in its own process (`run.reward_learner = "separate"`,
//! `saferl learner --only reward`), so that reward updates and policy
//! updates overlap on two cores.
//!
//! Both sides keep the same [`RewardLearner`]: the reward learner trains
//! it, the policy learner keeps a replica that relabels its minibatches.
//! The policy learner forwards every batch it consumes (`consumed`), in its
//! order, refills after a resume included: the reward learner sees exactly
//! its data (an actor's batches published while gossip still links the
//! actor to a third peer can miss it). The two meet at each reward update,
//! counted alike on both sides (every `every()` consumed env steps from the
//! first complete trajectory):
//!
//! 1. the policy learner sends its current policy (`weights/reward-policy`,
//!    version k for the k-th update: AIRL's discriminator reads it);
//! 2. the reward learner, due at the same count, waits for policy k, updates,
//!    and sends the reward learner's whole state (`state/reward`, version k);
//! 3. in lockstep the policy learner waits for state k before its next
//!    minibatch, which makes the two processes bit-identical to one;
//!    otherwise it goes on with the newest state it has and takes newer ones
//!    as they come.
//!
//! The replica's state is the reward learner's, so the policy learner's
//! checkpoints are those of a one-process learner: either mode resumes
//! from them.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use saferl_bus::{declare_alive, wait_for_liveliness, Board, Inbox, Latest, Learners, Rejects};
use saferl_core::checkpoint::{Checkpoint, ResumePoint};
use saferl_core::config::{Config, RewardLearnerPlace};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_core::state::{StateRestorer, StateVisitor};
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{Control, Metrics, ModelState, PolicyHead, TransitionBatch, Weights, WireError};
use zenoh::Session;

use crate::agent::{make_agent, Schedule};
use crate::dynamics::BesideModel;
use crate::expert::Expert;
use crate::replay::{Batch, ReplayBuffer};
use crate::reward::RewardLearner;
use crate::role::{weights, LEARNER_STREAM};

/// The names and sizes of a model's state: what a state sent to follow it must have.
struct StateShape {
    nets: Vec<(String, saferl_core::nn::MlpSpec)>,
    tensors: Vec<(String, usize)>,
}

impl StateShape {
    fn of(learner: &mut RewardLearner) -> Result<Self> {
        let s = learner.state()?;
        Ok(StateShape {
            nets: s.nets.into_iter().map(|w| (w.net, w.spec)).collect(),
            tensors: s.tensors.into_iter().map(|(n, t)| (n, t.len())).collect(),
        })
    }

    fn check(&self, s: &ModelState) -> Result<(), WireError> {
        let nets = s.nets.iter().map(|w| (&w.net, &w.spec));
        let tensors = s.tensors.iter().map(|(n, t)| (n, t.len()));
        if s.model != "reward"
            || !nets.eq(self.nets.iter().map(|(n, spec)| (n, spec)))
            || !tensors.eq(self.tensors.iter().map(|(n, len)| (n, *len)))
        {
            return Err(WireError::Dimensions(format!(
                "a {:?} state (version {}) that is not this reward model's",
                s.model, s.version
            )));
        }
        Ok(())
    }
}

/// The key of the policy the policy learner sends at each reward update.
const POLICY_NET: &str = "reward-policy";

/// The policy learner's side: a replica of the reward learner that
/// follows its states.
pub struct RewardFollower {
    /// The policy learner's incarnation, stamped on the policies it sends.
    learner: u32,
    replica: RewardLearner,
    session: Session,
    keys: Keys,
    /// The reward learner's liveliness key.
    alive: String,
    policy_out: Board<Weights>,
    forward: saferl_bus::Outbox<TransitionBatch>,
    /// A batch that could not be forwarded (reported at the next update).
    forward_failed: Option<anyhow::Error>,
    states: Latest<ModelState>,
    rejects: Arc<Rejects>,
    lockstep: bool,
    stop: Arc<AtomicBool>,
    /// How long to wait for a state before asking whether the reward learner is there.
    patience: Duration,
    /// Reward updates due so far (policies sent), and the env steps of the next.
    sent: u64,
    next_due: u64,
    /// Whether it has said that the reward learner left.
    warned_gone: bool,
}

impl RewardFollower {
    pub fn new(
        mut replica: RewardLearner,
        session: &Session,
        keys: &Keys,
        cfg: &Config,
        rejects: &Arc<Rejects>,
        stop: Arc<AtomicBool>,
        learner: u32,
    ) -> Result<Self> {
        // Only a state of the replica's own shape is taken (every network
        // and vector by name and size), so that following never fails.
        let shape = StateShape::of(&mut replica)?;
        let states = Latest::new(
            session,
            keys.model_state("reward"),
            rejects.clone(),
            move |_, s: &ModelState| shape.check(s),
            |old: &ModelState, new: &ModelState| new.version > old.version,
        )?;
        let next_due = replica.every();
        // Nothing is forwarded before the reward learner listens.
        let alive = keys.alive_any(Role::RewardLearner);
        let patience = Duration::from_secs_f64(cfg.actor.wait_timeout_s * 2.0);
        if !wait_for_liveliness(session, &alive, patience)? {
            return Err(anyhow!(
                "run.reward_learner = \"separate\": no reward learner joined run {:?} within \
                 {patience:?} (start `saferl learner --only reward` with the same config)",
                keys.run()
            ));
        }
        Ok(RewardFollower {
            learner,
            replica,
            session: session.clone(),
            keys: keys.clone(),
            alive,
            policy_out: Board::new(session, keys.weights(POLICY_NET))?,
            forward: saferl_bus::Outbox::new(session, keys.consumed())?,
            forward_failed: None,
            states,
            rejects: rejects.clone(),
            lockstep: cfg.run.lockstep,
            stop,
            patience,
            sent: 0,
            next_due,
            warned_gone: false,
        })
    }

    /// Take the newest state if it is newer than the replica's.
    fn take_newer(&mut self) {
        let version = self.replica.schedule().0;
        let Some(state) = self
            .states
            .with(|s| s.filter(|s| s.version > version).cloned())
        else {
            return;
        };
        if let Err(e) = self.replica.follow(&state) {
            self.rejects.reject(
                &self.keys.model_state("reward"),
                &WireError::Dimensions(format!("reward state {}: {e}", state.version)),
            );
        }
    }

    /// Wait until the reward learner's state `version` is here, then take it.
    fn wait_for(&mut self, version: u64) -> Result<()> {
        let mut since = Instant::now();
        self.take_newer();
        while self.replica.schedule().0 < version {
            let here = self.states.wait_until(Duration::from_millis(200), |s| {
                s.is_some_and(|s| s.version >= version)
            });
            if here {
                self.take_newer();
                continue;
            }
            if self.stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            if since.elapsed() > self.patience {
                if !wait_for_liveliness(&self.session, &self.alive, Duration::from_millis(500))? {
                    return Err(anyhow!(
                        "run.reward_learner = \"separate\": no reward learner sent reward update \
                         {version} and none is running (start `saferl learner --only reward` \
                         with the same config)"
                    ));
                }
                since = Instant::now();
            }
        }
        Ok(())
    }
}

impl BesideModel for RewardFollower {
    fn observe(&mut self, batch: &TransitionBatch) {
        self.replica.observe(batch);
        if let Err(e) = self.forward.send(batch) {
            self.forward_failed.get_or_insert(e);
        }
    }

    fn due(&self, consumed: u64) -> bool {
        consumed >= self.next_due && self.replica.has_trajectory()
    }

    fn train(
        &mut self,
        _replay: &ReplayBuffer,
        (net, head): (&Mlp, PolicyHead),
        consumed: u64,
    ) -> Result<()> {
        if let Some(e) = self.forward_failed.take() {
            return Err(e.context("forwarding transitions to the reward learner"));
        }
        self.sent += 1;
        let mut policy = weights(POLICY_NET, self.sent, net, Some(head), consumed, self.sent);
        policy.learner = self.learner;
        self.policy_out.publish(&policy)?;
        while self.next_due <= consumed {
            self.next_due += self.replica.every();
        }
        if self.lockstep {
            return self.wait_for(self.sent);
        }
        self.take_newer();
        // Asynchronous: say so once if the reward learner has gone (the agent
        // goes on with the newest reward it has).
        let version = self.replica.schedule().0;
        let behind = !self.warned_gone && self.sent > version + 2;
        if behind && !wait_for_liveliness(&self.session, &self.alive, Duration::from_millis(500))? {
            tracing::warn!(
                "the reward learner has left: the agent goes on with reward update {version} \
                 of the {} due",
                self.sent
            );
            self.warned_gone = true;
        }
        Ok(())
    }

    fn relabel(&mut self, batch: &mut Batch) {
        if !self.lockstep {
            self.take_newer();
        }
        self.replica.relabel(batch);
    }

    fn progress(&self) -> (u64, Duration) {
        self.replica.progress()
    }

    fn push_metrics(&self, m: &mut Metrics) {
        self.replica.push_metrics(m);
        m.push("reward_updates_sent", self.sent as f64);
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.replica.visit_state(v)?;
        // Restored from a checkpoint: the replica was where its updates stood.
        (self.sent, self.next_due) = self.replica.schedule();
        Ok(())
    }

    fn republish(&self) -> Result<()> {
        Ok(()) // the reward learner publishes the reward
    }

    /// The final checkpoint holds the reward of every update the run made,
    /// or, if the reward learner has gone, the newest it sent.
    fn settle(&mut self) -> Result<()> {
        if let Err(e) = self.wait_for(self.sent) {
            tracing::warn!(
                "{e:#}; the final checkpoint holds reward update {}",
                self.replica.schedule().0
            );
        }
        Ok(())
    }
}

pub struct RewardLearnerOptions {
    pub config: Config,
    pub keys: Keys,
    pub stop: Arc<AtomicBool>,
    pub ready: Option<Sender<()>>,
    pub expert: Option<Arc<Expert>>,
    /// Go on from the learner's checkpoint (`--resume`); the learner
    /// forwards the data it refills from.
    pub resume: Option<Checkpoint>,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RewardLearnerReport {
    pub updates: u64,
    pub env_steps: u64,
    pub fit_s: f64,
    pub rejected: u64,
}

/// The reward learner's side: every transition the learner forwards into
/// its own replay buffer and trajectories, a reward update whenever one is
/// due, its state out.
pub fn run_reward_learner(
    session: &Session,
    mut opts: RewardLearnerOptions,
) -> Result<RewardLearnerReport> {
    let cfg = &opts.config;
    let keys = &opts.keys;
    if cfg.run.reward_learner != RewardLearnerPlace::Separate {
        return Err(anyhow!(
            "config key `run.reward_learner` is \"shared\": the learner trains the reward itself; \
             set it to \"separate\" for a reward learner of its own"
        ));
    }
    let env =
        saferl_envs::make_repeated(&cfg.env.name, cfg.env.action_repeat).map_err(|e| anyhow!(e))?;
    let spec = env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    // The learner's stream, drawn the same way: the same initial reward model.
    let mut rng = Rng::derive(cfg.run.seed, LEARNER_STREAM);
    let learning = make_agent(cfg, od, ad, &mut rng).map_err(|e| anyhow!(e))?;
    if learning.schedule() != Schedule::RewardLearning {
        return Err(anyhow!(
            "config key `run.reward_learner`: algorithm {:?} learns no reward; only the reward \
             learners ({}) have a reward learner",
            cfg.agent.algo,
            crate::agent::names_on(Schedule::RewardLearning)
        ));
    }
    let model = learning
        .split()
        .1
        .expect("a reward-learning agent has a reward");
    let mut learner = RewardLearner::new(
        model,
        opts.expert.clone(),
        od,
        cfg.run.seed,
        Some(Board::new(session, keys.weights("reward"))?),
    )?;
    let mut replay = ReplayBuffer::new(od, ad, cfg.agent.buffer_capacity);
    if let Some(ck) = opts.resume.take() {
        learner
            .visit_state(&mut StateRestorer {
                nets: &ck.nets,
                tensors: &ck.extra,
            })
            .map_err(|e| anyhow!("resume: {e}"))?;
        learner.republish()?;
    }
    let mut point = ResumePoint::default();

    let rejects = Rejects::new();
    // The policy learner forwards what it consumes while this one updates
    // its reward: room for a long update's worth.
    let exp: Inbox<TransitionBatch> = Inbox::new(
        session,
        keys.consumed(),
        4096,
        rejects.clone(),
        move |_, b: &TransitionBatch| b.check_dims(od, ad),
    )?;
    let learners = Learners::watch(session, &keys.alive_any(Role::Learner))?;
    let stops: Inbox<Control> = Inbox::new(
        session,
        keys.stop(),
        16,
        rejects.clone(),
        learners.stop_check(),
    )?;
    // The policy learner's policies, only from a learner of the run.
    let policies: Latest<Weights> = Latest::new(
        session,
        keys.weights(POLICY_NET),
        rejects.clone(),
        {
            let learners = learners.clone();
            move |_, w: &Weights| {
                w.check_policy(od, ad)?;
                learners.check_sender(w.learner)
            }
        },
        |old: &Weights, new: &Weights| {
            saferl_bus::replaces((old.learner, old.version), (new.learner, new.version))
        },
    )?;
    learners.ask_on_join(&policies);
    let states_out: Board<ModelState> = Board::new(session, keys.model_state("reward"))?;
    let metrics_out = saferl_bus::Outbox::new(session, keys.metrics(Role::RewardLearner, 0))?;
    let _alive = declare_alive(session, keys.alive(Role::RewardLearner, 0))?;
    if let Some(r) = opts.ready.take() {
        let _ = r.send(());
    }
    let start = Instant::now();
    let stopped = || opts.stop.load(Ordering::Relaxed);
    let budget = cfg.run.env_steps;
    let mut updates = 0u64;
    'run: while point.env_steps() < budget && !stopped() {
        if stops.try_recv().is_some() {
            break;
        }
        let Some(b) = exp.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        // (Refills after a resume count too: their updates are behind it.)
        point.consumed(&b.msg);
        let consumed = point.env_steps();
        let b = b.msg;
        replay.extend(&b);
        learner.observe(&b);
        if !learner.due(consumed) {
            continue;
        }
        // The policy the agent had when this update fell due.
        let k = learner.schedule().0 + 1;
        while !policies.wait_until(Duration::from_millis(200), |w| {
            w.is_some_and(|w| w.version >= k)
        }) {
            if stopped() || stops.try_recv().is_some() {
                break 'run;
            }
        }
        let w = policies.get().expect("waited for");
        let policy = Mlp::from_params(w.spec.clone(), w.params.clone()).map_err(|e| anyhow!(e))?;
        let head = w.head.expect("checked: a policy has a head");
        learner.train(&replay, (&policy, head), consumed)?;
        states_out.publish(&learner.state()?)?;
        updates += 1;
        let mut m = Metrics {
            role: Role::RewardLearner.to_string(),
            id: 0,
            env_steps: consumed,
            updates: learner.schedule().0,
            wall_s: start.elapsed().as_secs_f64(),
            values: Vec::new(),
        };
        learner.push_metrics(&mut m);
        m.push("rejected", rejects.total() as f64);
        metrics_out.send(&m)?;
    }
    Ok(RewardLearnerReport {
        updates,
        env_steps: point.env_steps(),
        fit_s: learner.progress().1.as_secs_f64(),
        rejected: rejects.total(),
    })
}
