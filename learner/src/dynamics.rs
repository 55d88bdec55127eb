//! Models trained beside the agent on their own schedule, from the agent's
//! data: LOOP's dynamics ensemble here; reward models (f-IRL's) in `reward.rs`.

use std::time::{Duration, Instant};

use anyhow::Result;
use saferl_bus::Board;
use saferl_core::config::Config;
use saferl_core::nn::ensemble::{Ensemble, FitReport};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::keys::Keys;
use saferl_wire::{EnvSpec, Metrics, ModelWeights, PolicyHead, TransitionBatch};
use zenoh::Session;

use crate::replay::{Batch, ReplayBuffer};

/// A model the learner trains beside the agent, on a schedule of its own.
pub trait BesideModel: Send {
    /// Every batch of real transitions as it arrives (for models that keep
    /// data of their own, such as recent trajectories).
    fn observe(&mut self, _batch: &TransitionBatch) {}
    /// Whether it is due for training at this many consumed env steps.
    fn due(&self, consumed: u64) -> bool;
    /// Train on the agent's data (its transitions, its current policy) and
    /// publish the result.
    fn train(
        &mut self,
        data: &ReplayBuffer,
        policy: (&Mlp, PolicyHead),
        consumed: u64,
    ) -> Result<()>;
    /// Its version (0: never trained) and training time so far.
    fn progress(&self) -> (u64, Duration);
    fn push_metrics(&self, m: &mut Metrics);
    /// A reward model relabels the rewards of every sampled minibatch.
    fn relabel(&mut self, _batch: &mut Batch) {}
    /// Its whole state, for checkpoints and resumes.
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String>;
    /// Publish the restored model again (a resumed learner).
    fn republish(&self) -> Result<()>;
    /// Before the final checkpoint: take in every update the run has made.
    fn settle(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The learner's model stream (member initialisation, holdout split, minibatches).
pub const MODEL_STREAM: u64 = 0xD1A6;

/// LOOP's dynamics ensemble: refit on the whole buffer every
/// `loop.model_train_every` consumed env steps from the end of warm-up,
/// published on `weights/dynamics` with a new version.
pub struct DynamicsFit {
    /// The incarnation of the learner it belongs to, on every model it publishes.
    learner: u32,
    ensemble: Ensemble,
    rng: Rng,
    out: Board<ModelWeights>,
    next_fit: u64,
    every: u64,
    version: u64,
    trained_steps: u64,
    last: Option<FitReport>,
    fit_time: Duration,
}

impl DynamicsFit {
    /// The model of the learner of incarnation `learner`.
    pub fn new(
        session: &Session,
        keys: &Keys,
        cfg: &Config,
        spec: &EnvSpec,
        learner: u32,
    ) -> Result<Self> {
        let mut rng = Rng::derive(cfg.run.seed, MODEL_STREAM);
        let ensemble = Ensemble::new(
            spec.obs_dim,
            spec.act_dim,
            spec.has_cost,
            cfg.dynamics(),
            &mut rng,
        );
        Ok(DynamicsFit {
            learner,
            ensemble,
            rng,
            out: Board::new(session, keys.weights("dynamics"))?,
            next_fit: cfg.agent.warmup_steps.max(1),
            every: cfg.mpc.as_ref().map_or(250, |l| l.model_train_every),
            version: 0,
            trained_steps: 0,
            last: None,
            fit_time: Duration::ZERO,
        })
    }

    /// Mean holdout MSE of the elites.
    fn holdout_mse(&self) -> f64 {
        let mse = self.ensemble.holdout_mse();
        let e = self.ensemble.elites();
        e.iter().map(|&i| mse[i] as f64).sum::<f64>() / e.len().max(1) as f64
    }
}

impl BesideModel for DynamicsFit {
    fn due(&self, consumed: u64) -> bool {
        consumed >= self.next_fit
    }

    fn train(
        &mut self,
        data: &ReplayBuffer,
        _policy: (&Mlp, PolicyHead),
        consumed: u64,
    ) -> Result<()> {
        let t = Instant::now();
        let report = self.ensemble.fit(&data.model_data(), &mut self.rng);
        self.fit_time += t.elapsed();
        self.version += 1;
        self.trained_steps = consumed;
        self.republish()?;
        tracing::info!(
            "dynamics v{} fitted on {} transitions: {} epochs, holdout mse {:.4}",
            self.version,
            data.len(),
            report.epochs,
            self.holdout_mse()
        );
        self.last = Some(report);
        while self.next_fit <= consumed {
            self.next_fit += self.every;
        }
        Ok(())
    }

    fn progress(&self) -> (u64, Duration) {
        (self.version, self.fit_time)
    }

    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        self.ensemble.visit("dynamics", v)?;
        v.rng("dynamics", &mut self.rng)?;
        v.counter("dynamics.next_fit", &mut self.next_fit)?;
        v.counter("dynamics.version", &mut self.version)?;
        v.counter("dynamics.trained_steps", &mut self.trained_steps)
    }

    fn republish(&self) -> Result<()> {
        if self.version > 0 {
            self.out.publish(&ModelWeights {
                learner: self.learner,
                ..self.ensemble.to_weights(self.version, self.trained_steps)
            })?;
        }
        Ok(())
    }

    fn push_metrics(&self, m: &mut Metrics) {
        m.push("model_version", self.version as f64);
        m.push("model_fit_s", self.fit_time.as_secs_f64());
        if self.last.is_some() {
            m.push("model_holdout_mse", self.holdout_mse());
        }
    }
}
