//! How an algorithm consumes data: the learner's schedules. The learner
//! role hands each arriving batch of transitions to its algorithm's
//! schedule, which stores it and performs the updates it owes.

use std::collections::BTreeSet;
use std::time::Instant;

use anyhow::Result;
use saferl_bus::{Board, Inbox, Rejects};
use saferl_core::config::{Config, RewardLearnerPlace};
use saferl_core::state::StateVisitor;
use saferl_wire::keys::Keys;
use saferl_wire::{Control, EnvSpec, Metrics, TransitionBatch};
use std::sync::Arc;
use zenoh::Session;

use crate::agent::{Learning, Schedule};
use crate::dynamics::{BesideModel, DynamicsFit};
use crate::expert::{Expert, ExpertMinibatches};
use crate::replay::{Batch, ReplayBuffer};
use crate::reward::{FixedReward, RewardLearner, RewardModel};
use crate::reward_process::RewardFollower;
use crate::role::{LearnerReport, Trainee};
use crate::rollout::Rollout;

pub trait DataSchedule {
    /// One batch of an actor's transitions arrived; `consumed` counts the
    /// env steps of every actor so far, this batch included.
    fn consume(&mut self, batch: &TransitionBatch, consumed: u64, t: &mut Trainee) -> Result<()>;
    /// Whether every update owed at `consumed` env steps is done.
    fn caught_up(&self, consumed: u64, updates: u64) -> bool;
    fn push_metrics(&self, m: &mut Metrics);
    fn report(&self, r: &mut LearnerReport);
    /// Store a batch consumed before a resume, without training on it
    /// (what `consume` stores of it).
    fn refill(&mut self, batch: &TransitionBatch);
    /// Its state beyond the stored data (models beside the agent, counters),
    /// for checkpoints and resumes.
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String>;
    /// After a resume: publish what it had published (models beside the agent).
    fn republish(&self) -> Result<()>;
    /// Before the final checkpoint: wait for the models beside the agent
    /// that are updated elsewhere (a reward learner of its own).
    fn settle(&mut self) -> Result<()> {
        Ok(())
    }
}

/// What a schedule is built from besides the trainee.
pub struct ScheduleInputs<'a> {
    pub session: &'a Session,
    pub keys: &'a Keys,
    pub cfg: &'a Config,
    pub spec: &'a EnvSpec,
    pub rejects: &'a Arc<Rejects>,
    /// The reward model of a reward-learning algorithm, and the expert data it learns from.
    pub reward: Option<Box<dyn RewardModel>>,
    pub expert: Option<Arc<Expert>>,
    /// It learns from recordings (`--from`), not from actors.
    pub offline: bool,
}

/// The schedule of an algorithm's kind.
pub fn schedule_for(
    kind: Schedule,
    t: &Trainee,
    inputs: ScheduleInputs,
) -> Result<Box<dyn DataSchedule>> {
    let ScheduleInputs {
        session,
        keys,
        cfg,
        spec,
        rejects,
        reward,
        expert,
        offline,
    } = inputs;
    if cfg.agent.reward_from.is_some() && kind != Schedule::OffPolicy {
        anyhow::bail!(
            "config key `agent.reward_from`: an off-policy agent (sac, td3) learns on a learnt \
             reward; this algorithm's schedule is {}",
            kind.name()
        );
    }
    let separate = cfg.run.reward_learner == RewardLearnerPlace::Separate;
    if separate && kind != Schedule::RewardLearning {
        anyhow::bail!(
            "config key `run.reward_learner` is \"separate\": only a reward-learning algorithm \
             ({}) has a reward learner; this one's schedule is {}",
            crate::agent::names_on(Schedule::RewardLearning),
            kind.name()
        );
    }
    Ok(match kind {
        Schedule::OffPolicy => Box::new(OffPolicy::new(
            session, keys, cfg, spec, rejects, t.learner,
        )?),
        Schedule::RewardLearning => {
            let model = reward.ok_or_else(|| anyhow::anyhow!("no reward model to learn"))?;
            if offline && separate {
                anyhow::bail!(
                    "config key `run.reward_learner`: an offline learner (--from) trains its \
                     reward itself; use \"shared\""
                );
            }
            // A replica that follows a reward learner elsewhere publishes nothing.
            let out = match separate {
                true => None,
                false => Some(Board::new(session, keys.weights("reward"))?),
            };
            let learner = RewardLearner::new(model, expert, spec.obs_dim, cfg.run.seed, out)?;
            let mut s = OffPolicy::new(session, keys, cfg, spec, rejects, t.learner)?;
            match separate {
                true => s.beside.push(Box::new(RewardFollower::new(
                    learner,
                    session,
                    keys,
                    cfg,
                    rejects,
                    t.stop_flag(),
                    t.learner,
                )?)),
                false => s.beside.push(Box::new(learner)),
            }
            Box::new(s)
        }
        Schedule::Imitation => {
            let expert = expert.ok_or_else(|| {
                anyhow::anyhow!(
                    "imitation learns from expert data: set `expert.path` (or --expert)"
                )
            })?;
            let pairs = ExpertMinibatches::new(expert, spec.obs_dim, spec.act_dim, cfg.run.seed)?;
            let mut s = OffPolicy::new(session, keys, cfg, spec, rejects, t.learner)?;
            s.beside.push(Box::new(pairs));
            Box::new(s)
        }
        Schedule::OnPolicy => Box::new(OnPolicy::new(session, keys, t)?),
    })
}

/// Off-policy: every transition into a replay buffer; after
/// `agent.warmup_steps`, `agent.updates_per_step` updates per consumed env
/// step on uniform minibatches (TD3, SAC, LOOP's agents). Models beside
/// the agent (LOOP's dynamics ensemble) train on the same buffer when due,
/// before the updates of the batch that made them due.
pub struct OffPolicy {
    buffer: ReplayBuffer,
    batch: Batch,
    batch_size: usize,
    warmup_steps: u64,
    updates_per_step: f64,
    augmentation: Option<Augmentation>,
    beside: Vec<Box<dyn BesideModel>>,
}

/// LOOP's replay augmentation: the planners' imagined transitions, a
/// fixed fraction of every minibatch.
struct Augmentation {
    inbox: Inbox<TransitionBatch>,
    buffer: ReplayBuffer,
    fraction: f64,
    received: u64,
}

impl OffPolicy {
    /// The schedule of the learner of incarnation `learner`.
    pub fn new(
        session: &Session,
        keys: &Keys,
        cfg: &Config,
        spec: &EnvSpec,
        rejects: &Arc<Rejects>,
        learner: u32,
    ) -> Result<Self> {
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let augmentation = match cfg.mpc.as_ref().filter(|l| l.augment) {
            Some(l) => Some(Augmentation {
                inbox: Inbox::new(
                    session,
                    keys.all_imagined(),
                    64,
                    rejects.clone(),
                    move |_, b: &TransitionBatch| b.check_dims(od, ad),
                )?,
                buffer: ReplayBuffer::new(od, ad, l.augment_capacity.max(1)),
                fraction: l.augment_fraction,
                received: 0,
            }),
            None => None,
        };
        let mut beside: Vec<Box<dyn BesideModel>> = Vec::new();
        if cfg.plans() {
            beside.push(Box::new(DynamicsFit::new(
                session, keys, cfg, spec, learner,
            )?));
        }
        if let Some(fixed) = FixedReward::load(cfg, od)? {
            beside.push(Box::new(fixed));
        }
        Ok(OffPolicy {
            buffer: ReplayBuffer::new(od, ad, cfg.agent.buffer_capacity),
            batch: Batch::new(),
            batch_size: cfg.agent.batch_size,
            warmup_steps: cfg.agent.warmup_steps,
            updates_per_step: cfg.agent.updates_per_step,
            augmentation,
            beside,
        })
    }

    /// Updates owed after `consumed` env steps.
    fn owed(&self, consumed: u64) -> u64 {
        match consumed.checked_sub(self.warmup_steps) {
            Some(after) if after > 0 => (self.updates_per_step * after as f64) as u64,
            _ => 0,
        }
    }
}

impl DataSchedule for OffPolicy {
    fn consume(&mut self, b: &TransitionBatch, consumed: u64, t: &mut Trainee) -> Result<()> {
        self.refill(b);
        for model in &mut self.beside {
            if model.due(consumed) {
                model.train(&self.buffer, t.learning.agent().policy(), consumed)?;
            }
        }
        let start = Instant::now();
        if let Some(a) = self.augmentation.as_mut() {
            while let Some(imagined) = a.inbox.try_recv() {
                a.buffer.extend(&imagined.msg);
                a.received += imagined.msg.len() as u64;
            }
        }
        let mix = self.augmentation.as_ref().map(|a| (&a.buffer, a.fraction));
        let owed = self.owed(consumed);
        while t.updates < owed && !self.buffer.is_empty() && !t.stopping() {
            self.buffer
                .sample_mixed(mix, self.batch_size, &mut t.rng, &mut self.batch);
            for model in &mut self.beside {
                model.relabel(&mut self.batch);
            }
            t.update_minibatch(&self.batch, consumed)?;
        }
        t.update_time += start.elapsed();
        Ok(())
    }

    fn caught_up(&self, consumed: u64, updates: u64) -> bool {
        updates >= self.owed(consumed)
    }

    fn push_metrics(&self, m: &mut Metrics) {
        for model in &self.beside {
            model.push_metrics(m);
        }
        if let Some(a) = self.augmentation.as_ref().filter(|a| a.received > 0) {
            m.push("imagined_transitions", a.received as f64);
        }
    }

    fn report(&self, r: &mut LearnerReport) {
        // The first model beside the agent: LOOP's dynamics, or a reward.
        if let Some(model) = self.beside.first() {
            let (version, time) = model.progress();
            r.model_version = version;
            r.model_fit_s = time.as_secs_f64();
        }
        r.imagined = self.augmentation.as_ref().map_or(0, |a| a.received);
    }

    fn refill(&mut self, b: &TransitionBatch) {
        self.buffer.extend(b);
        for model in &mut self.beside {
            model.observe(b);
        }
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.beside.iter_mut().try_for_each(|m| m.visit_state(v))
    }

    fn republish(&self) -> Result<()> {
        self.beside.iter().try_for_each(|m| m.republish())
    }

    fn settle(&mut self) -> Result<()> {
        self.beside.iter_mut().try_for_each(|m| m.settle())
    }
}

/// On-policy: the learner asks the actors for `rollout_steps` env steps of
/// its current policy version (`control/collect`), keeps exactly the
/// transitions of that version (others are stale: dropped and counted),
/// improves the policy once on the whole rollout, publishes the next
/// version and asks for its rollout (PPO, LBPO, CPO, ...).
pub struct OnPolicy {
    steps: u64,
    version: u64,
    held: Vec<TransitionBatch>,
    kept: u64,
    stale: u64,
    without_density: u64,
    /// Whether the agent's estimators need the actors' behaviour densities.
    needs_density: bool,
    /// Episodes with transitions before the rollout being collected (the
    /// previous rollout's, and stale ones): a segment of these is no
    /// episode's start.
    earlier: BTreeSet<(u32, u64)>,
    /// Episodes of the rollout being collected.
    current: BTreeSet<(u32, u64)>,
    rollout: Rollout,
    requests: Board<Control>,
}

impl OnPolicy {
    pub fn new(session: &Session, keys: &Keys, t: &Trainee) -> Result<Self> {
        let Learning::OnPolicy(agent) = &t.learning else {
            anyhow::bail!("the on-policy schedule needs an on-policy agent");
        };
        let steps = agent.rollout_steps();
        let s = OnPolicy {
            steps,
            version: t.published.version,
            held: Vec::new(),
            kept: 0,
            stale: 0,
            without_density: 0,
            needs_density: agent.needs_behaviour_density(),
            earlier: BTreeSet::new(),
            current: BTreeSet::new(),
            rollout: Rollout::default(),
            requests: Board::new(session, keys.collect())?,
        };
        s.ask()?;
        Ok(s)
    }

    fn ask(&self) -> Result<()> {
        self.requests.publish(&Control::Collect {
            weights_version: self.version,
            steps: self.steps,
        })
    }
}

impl DataSchedule for OnPolicy {
    fn consume(&mut self, b: &TransitionBatch, consumed: u64, t: &mut Trainee) -> Result<()> {
        self.refill(b);
        if self.kept < self.steps {
            return Ok(());
        }
        let start = Instant::now();
        self.rollout.assemble(&mut self.held, &self.earlier);
        t.update_rollout(&self.rollout, consumed)?;
        t.update_time += start.elapsed();
        self.held.clear();
        self.earlier = std::mem::take(&mut self.current);
        self.kept = 0;
        self.version = t.published.version;
        self.ask()
    }

    fn caught_up(&self, _consumed: u64, _updates: u64) -> bool {
        true // it improves the policy as rollouts complete, owing nothing
    }

    fn push_metrics(&self, m: &mut Metrics) {
        m.push("rollout_version", self.version as f64);
        m.push("rollout_kept", self.kept as f64);
        m.push("stale_transitions", self.stale as f64);
        if self.without_density > 0 {
            m.push("transitions_without_density", self.without_density as f64);
        }
    }

    fn report(&self, r: &mut LearnerReport) {
        r.stale = self.stale;
    }

    /// Keep the transitions of the version being collected.
    fn refill(&mut self, b: &TransitionBatch) {
        if self.needs_density && b.behaviour_logp.is_empty() {
            self.without_density += b.len() as u64;
            tracing::warn!(
                actor = b.actor,
                "dropping {} transitions without behaviour log-densities",
                b.len()
            );
            return;
        }
        let mut mine = TransitionBatch::new(b.actor, b.obs_dim, b.act_dim);
        mine.seq = b.seq;
        mine.env_steps = b.env_steps;
        for i in 0..b.len() {
            let episode = (b.actor, b.episode[i]);
            if b.policy_version[i] == self.version {
                mine.push_from(b, i);
                self.current.insert(episode);
            } else {
                self.stale += 1;
                self.earlier.insert(episode);
            }
        }
        self.kept += mine.len() as u64;
        if !mine.is_empty() {
            self.held.push(mine);
        }
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        v.counter("rollout.stale", &mut self.stale)?;
        v.counter("rollout.without_density", &mut self.without_density)
    }

    fn republish(&self) -> Result<()> {
        self.ask()
    }
}
