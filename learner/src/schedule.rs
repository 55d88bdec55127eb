//! How an algorithm consumes data: the learner's schedules. The learner
//! role hands each arriving batch of transitions to its algorithm's
//! schedule, which stores it and performs the updates it owes.

use std::time::Instant;

use anyhow::Result;
use saferl_bus::{Inbox, Rejects};
use saferl_core::config::Config;
use saferl_wire::keys::Keys;
use saferl_wire::{EnvSpec, Metrics, TransitionBatch};
use std::sync::Arc;
use zenoh::Session;

use crate::agent::Schedule;
use crate::dynamics::{BesideModel, DynamicsFit};
use crate::replay::{Batch, ReplayBuffer};
use crate::role::{LearnerReport, Trainee};

pub trait DataSchedule {
    /// One batch of an actor's transitions arrived; `consumed` counts the
    /// env steps of every actor so far, this batch included.
    fn consume(&mut self, batch: &TransitionBatch, consumed: u64, t: &mut Trainee) -> Result<()>;
    /// Whether every update owed at `consumed` env steps is done.
    fn caught_up(&self, consumed: u64, updates: u64) -> bool;
    fn push_metrics(&self, m: &mut Metrics);
    fn report(&self, r: &mut LearnerReport);
}

/// The schedule of a registry row's kind.
pub fn schedule_for(
    kind: Schedule,
    session: &Session,
    keys: &Keys,
    cfg: &Config,
    spec: &EnvSpec,
    rejects: &Arc<Rejects>,
) -> Result<Box<dyn DataSchedule>> {
    Ok(match kind {
        Schedule::OffPolicy => Box::new(OffPolicy::new(session, keys, cfg, spec, rejects)?),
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
    pub fn new(
        session: &Session,
        keys: &Keys,
        cfg: &Config,
        spec: &EnvSpec,
        rejects: &Arc<Rejects>,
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
            beside.push(Box::new(DynamicsFit::new(session, keys, cfg, spec)?));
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
        self.buffer.extend(b);
        for model in &mut self.beside {
            if model.due(consumed) {
                model.train(&self.buffer, consumed)?;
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
            t.update(&self.batch, consumed)?;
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
        if let Some(model) = self.beside.first() {
            let (version, time) = model.progress();
            r.model_version = version;
            r.model_fit_s = time.as_secs_f64();
        }
        r.imagined = self.augmentation.as_ref().map_or(0, |a| a.received);
    }
}
