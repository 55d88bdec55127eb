//! Experiment configuration: TOML files in `configs/`, overridable from the
//! command line with `--set key=value`.
//!
//! Unknown keys are errors, and so are values out of range; every message
//! names the key (`agent.gamma`) and what is allowed. The README documents
//! every key; the defaults here are the documented defaults.

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::nn::ensemble::EnsembleConfig;
use crate::nn::Activation;

pub mod planner;
pub use planner::PlannerConfig;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, ConfigError> {
    Err(ConfigError(msg.into()))
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    pub env: EnvConfig,
    pub agent: AgentConfig,
    /// The table of the algorithm `agent.algo` names (`[sac]`, `[td3]`, ...),
    /// as written: the algorithm owns its keys and their checks (the
    /// learner's registry). Written back under its name by [`Config::to_toml`].
    #[serde(skip)]
    pub algo_table: toml::Table,
    #[serde(default)]
    pub actor: ActorConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    #[serde(default)]
    pub record: RecordConfig,
    #[serde(default)]
    pub checkpoint: CheckpointConfig,
    /// The expert data of an imitation / inverse-RL run (f-IRL and its baselines).
    #[serde(default)]
    pub expert: ExpertConfig,
    /// LOOP (thesis chapter 2): a dynamics ensemble trained beside the agent
    /// and actors that act with the planner's answers. Absent: model-free.
    #[serde(default, rename = "loop", skip_serializing_if = "Option::is_none")]
    pub mpc: Option<LoopConfig>,
    /// The planner's settings (CEM-AG over the ensemble); only with `[loop]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planner: Option<PlannerConfig>,
    /// The dynamics ensemble and its training; only with `[loop]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dynamics: Option<EnsembleConfig>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Fit the ensemble on the whole buffer every this many consumed env
    /// steps (the first fit once warm-up data is in).
    pub model_train_every: u64,
    /// An actor waits this long for the planner, then acts with its own
    /// policy and counts a fallback.
    pub plan_timeout_ms: f64,
    /// Gaussian noise (std, unit action box) added to CEM's planned actions
    /// while training. 0 by default: Algorithm 1 executes the refitted mean
    /// and explores through the sampling itself. Never applied to MPPI,
    /// which samples the executed sequence.
    pub explore_noise: f32,
    /// `saferl run`: run the planner inside the process (the embedded default).
    pub embedded_planner: bool,
    /// Let the planner batch queries that arrive within this many ms.
    pub linger_ms: f64,
    /// Replay-buffer augmentation (thesis 2.5.4): the planner sends model
    /// transitions it met while planning; the learner keeps the newest
    /// `augment_capacity` in a second buffer and draws `augment_fraction`
    /// of every minibatch from it.
    pub augment: bool,
    pub augment_capacity: usize,
    pub augment_fraction: f64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            model_train_every: 250,
            plan_timeout_ms: 1000.0,
            explore_noise: 0.0,
            embedded_planner: true,
            linger_ms: 0.0,
            augment: false,
            augment_capacity: 12_000,
            augment_fraction: 0.3,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Run name: the key prefix `saferl/<name>/` and the output folder's name.
    pub name: String,
    #[serde(default)]
    pub seed: u64,
    /// Total environment steps over all actors.
    pub env_steps: u64,
    /// One actor waits for the learner after every batch: bit-identical runs.
    #[serde(default)]
    pub lockstep: bool,
    /// Number of actor processes (`saferl launch`) or threads (`saferl run`).
    #[serde(default = "one_u32")]
    pub actors: u32,
    /// An actor may run at most this many of its env steps ahead of what the
    /// learner has consumed (async mode); keeps the updates-to-data ratio honest.
    #[serde(default = "default_max_lag")]
    pub max_lag_steps: u64,
    /// Once every learner a role saw has left without a stop (killed, its
    /// host gone), the other roles wait this long for one to come back
    /// (a restarted learner) and then end, the recorder finishing its
    /// file. `--wait-for-learner` waits a year.
    #[serde(default = "default_learner_gone")]
    pub learner_gone_s: f64,
    /// Where run folders (recording, checkpoints, summary) are created.
    #[serde(default = "default_out_dir")]
    pub out_dir: String,
    /// Where a reward-learning algorithm trains its reward: in the
    /// learner's process, or in a reward learner of its own (`saferl
    /// learner --only reward`) so that reward and policy updates overlap.
    #[serde(default)]
    pub reward_learner: RewardLearnerPlace,
}

/// `run.reward_learner`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardLearnerPlace {
    /// The learner updates the reward between its policy updates.
    #[default]
    Shared,
    /// A reward learner of its own updates it and sends the learner its
    /// state after every update; in lockstep the learner waits for each
    /// (bit-identical to `shared`), otherwise it uses the newest it has.
    Separate,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// A registered environment (`saferl envs` lists them).
    pub name: String,
    /// Copies stepped together by each actor.
    #[serde(default = "one_usize")]
    pub num_envs: usize,
    /// Every agent action is applied for this many environment steps
    /// (rewards and costs summed); 1: none. The authors' Safe LOOP used 5.
    #[serde(default = "one_usize")]
    pub action_repeat: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// A registered algorithm (`saferl algos` lists them).
    pub algo: String,
    /// Hidden layer widths of actor and critics.
    #[serde(default = "default_hidden")]
    pub hidden: Vec<usize>,
    #[serde(default = "default_activation")]
    pub activation: Activation,
    #[serde(default = "default_gamma")]
    pub gamma: f64,
    /// Polyak rate of the target networks.
    #[serde(default = "default_tau")]
    pub tau: f64,
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    #[serde(default = "default_lr")]
    pub actor_lr: f32,
    #[serde(default = "default_lr")]
    pub critic_lr: f32,
    #[serde(default = "default_capacity")]
    pub buffer_capacity: usize,
    /// Env steps of uniform-random actions before the policy acts and updates start.
    #[serde(default = "default_warmup")]
    pub warmup_steps: u64,
    /// Gradient updates per env step after warm-up (updates-to-data ratio).
    #[serde(default = "default_utd")]
    pub updates_per_step: f64,
    /// Publish policy weights every this many updates.
    #[serde(default = "default_publish_every")]
    pub publish_every: u64,
    /// Train the actor. False keeps the initial random actor, so the critics
    /// learn the Q of a random policy (LOOP's ablation, thesis 2.4.4).
    #[serde(default = "yes")]
    pub train_actor: bool,
    /// What the agent maximises: the task's reward, or the negated cost
    /// (a safe initial policy for the safe methods, thesis 4.3). Episodes,
    /// evaluations and recordings keep the task's reward either way.
    #[serde(default)]
    pub objective: Objective,
    /// A checkpoint (folder) whose policy network the agent starts from
    /// (`--init`): the same safe initial policy for every safe method.
    #[serde(default)]
    pub init: Option<String>,
    /// A reward-learning run's checkpoint (folder): an off-policy agent
    /// learns on its learnt reward, r(s') clamped to +-`agent.reward_clamp`
    /// relabelling every minibatch (thesis Table 3.4: SAC retrained from
    /// scratch on each learnt reward). Episodes and evaluations keep the
    /// task's reward.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_from: Option<String>,
    /// The bound the learnt reward was trained under (f-IRL's, MaxEnt
    /// IRL's and AIRL's default: 10).
    #[serde(default = "default_reward_clamp")]
    pub reward_clamp: f32,
}

fn default_reward_clamp() -> f32 {
    10.0
}

/// `agent.objective`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    #[default]
    Reward,
    /// reward := -cost
    MinimiseCost,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Env steps per published transition batch (and lockstep round).
    pub batch_steps: u64,
    /// How long an actor waits for the learner before giving up, seconds.
    pub wait_timeout_s: f64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            batch_steps: default_batch_steps(),
            wait_timeout_s: default_wait_timeout(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Deterministic evaluation episodes at the end (and at each periodic evaluation).
    pub episodes: usize,
    /// Evaluate every this many consumed env steps during training (0: only at the end).
    pub every_steps: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: default_eval_episodes(),
            every_steps: 0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    Zstd,
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    pub enabled: bool,
    /// Recording file; default `<run folder>/recording.mcap`.
    #[serde(default)]
    pub path: Option<String>,
    pub compression: Compression,
    /// Target uncompressed chunk size, KiB.
    pub chunk_kib: u64,
    /// Close the current chunk at least this often, so a crash loses at most this much.
    pub flush_every_s: f64,
    /// Record a network's weights (`weights/<net>`) only when its version is
    /// at least this many past the last one recorded on that key; 1 records
    /// every publication. Runs that publish every step (LOOP with one env
    /// step per batch) would otherwise record gigabytes of weights.
    pub weights_every: u64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            enabled: true,
            path: None,
            compression: Compression::Zstd,
            chunk_kib: 1024,
            flush_every_s: 1.0,
            weights_every: 1,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertConfig {
    /// An expert recording (`saferl expert`): the states its episodes visit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    /// Use only its first N episodes (default: all).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectories: Option<usize>,
    /// In place of a recording, the expert's state density on a few
    /// observation coordinates (thesis section 3.6.1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub density: Option<DensityConfig>,
}

/// Which family an expert density is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DensityKind {
    /// One isotropic Gaussian: `means = [[...]]`, `std`.
    Gaussian,
    /// Isotropic Gaussians of one `std`, mixed by `weights` (default equal).
    Mixture,
    /// Uniform over the box `low`..`high`.
    Uniform,
}

/// `[expert.density]`: a target state marginal (the reacher's and the
/// point mass's of Appendix 3.7.2) and how the agent's density is estimated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DensityConfig {
    pub kind: DensityKind,
    /// The observation coordinates it is a density of (its domain).
    pub coords: Vec<usize>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub means: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub weights: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub low: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub high: Vec<f64>,
    /// The region the agent can reach, a disc about the domain's origin:
    /// draws outside it are dropped (the thesis keeps "the valid ones").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub support_radius: Option<f64>,
    /// Expert states drawn for the state-marginal KL metric.
    #[serde(default = "default_density_samples")]
    pub samples: usize,
    /// Bandwidth of the Epanechnikov KDE of the agent's states (the
    /// thesis's: 0.02 on the reacher, 0.2 on the point mass).
    pub bandwidth: f64,
}

fn default_density_samples() -> usize {
    10_000
}

impl DensityConfig {
    /// Every value checked against its kind, the key named.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let k = "expert.density";
        if self.coords.is_empty() {
            return err(format!(
                "config key `{k}.coords`: name the observation coordinates, e.g. [0, 1]"
            ));
        }
        let d = self.coords.len();
        positive(&format!("{k}.bandwidth"), self.bandwidth)?;
        positive(&format!("{k}.samples"), self.samples as f64)?;
        if let Some(r) = self.support_radius {
            positive(&format!("{k}.support_radius"), r)?;
        }
        let gaussian = matches!(self.kind, DensityKind::Gaussian | DensityKind::Mixture);
        let unused = |key: &str, set: bool| -> Result<(), ConfigError> {
            if set {
                return err(format!(
                    "config key `{k}.{key}`: not a setting of kind {:?}",
                    self.kind
                ));
            }
            Ok(())
        };
        if gaussian {
            unused("low", !self.low.is_empty())?;
            unused("high", !self.high.is_empty())?;
            let n = self.means.len();
            let wanted = match self.kind {
                DensityKind::Gaussian => n == 1,
                _ => n >= 1,
            };
            if !wanted || self.means.iter().any(|m| m.len() != d) {
                return err(format!(
                    "config key `{k}.means`: {} of {d} coordinates each (as many as `coords`), e.g. [[-0.21, 0.0]]",
                    if self.kind == DensityKind::Gaussian { "one mean" } else { "a list of means" }
                ));
            }
            positive(&format!("{k}.std"), self.std.unwrap_or(f64::NAN))?;
            if !self.weights.is_empty()
                && (self.weights.len() != n || self.weights.iter().any(|&w| w.is_nan() || w <= 0.0))
            {
                return err(format!(
                    "config key `{k}.weights`: one positive weight per mean ({n})"
                ));
            }
        } else {
            unused("means", !self.means.is_empty())?;
            unused("std", self.std.is_some())?;
            unused("weights", !self.weights.is_empty())?;
            if self.low.len() != d
                || self.high.len() != d
                || self
                    .low
                    .iter()
                    .zip(&self.high)
                    .any(|(l, h)| l.is_nan() || h.is_nan() || l >= h)
            {
                return err(format!(
                    "config key `{k}.low`/`{k}.high`: {d} bounds each (as many as `coords`), low below high"
                ));
            }
        }
        Ok(())
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Also write a checkpoint every this many updates (0: only at the end).
    pub every_updates: u64,
    /// Also write one every this many consumed env steps (0: none), after
    /// the updates of the batch that crossed the mark.
    pub every_steps: u64,
    /// Keep the newest this many periodic checkpoints (0: all); `final`
    /// and `stopped` are kept apart from these.
    pub keep: usize,
    /// Take a due periodic checkpoint at the first batch boundary where
    /// every actor's last step ended an episode: a resume from it is then
    /// exact (environment states are not saved; a resumed actor starts new
    /// episodes). Exact with one env copy per actor.
    pub at_episode_end: bool,
    /// Store the learner's data (what refills its buffers on resume) in
    /// each checkpoint, for runs that do not record: a resume then needs
    /// no recording.
    pub store_buffer: bool,
}

fn yes() -> bool {
    true
}
fn one_u32() -> u32 {
    1
}
fn one_usize() -> usize {
    1
}
fn default_learner_gone() -> f64 {
    10.0
}

fn default_max_lag() -> u64 {
    1000
}
fn default_out_dir() -> String {
    "runs".into()
}
fn default_hidden() -> Vec<usize> {
    vec![256, 256]
}
fn default_activation() -> Activation {
    Activation::Relu
}
fn default_gamma() -> f64 {
    0.99
}
fn default_tau() -> f64 {
    0.005
}
fn default_batch() -> usize {
    256
}
fn default_lr() -> f32 {
    1e-3
}
fn default_capacity() -> usize {
    1_000_000
}
fn default_warmup() -> u64 {
    1000
}
fn default_utd() -> f64 {
    1.0
}
fn default_publish_every() -> u64 {
    50
}
fn default_batch_steps() -> u64 {
    50
}
fn default_wait_timeout() -> f64 {
    60.0
}
fn default_eval_episodes() -> usize {
    10
}

/// What core cannot see from below: the registered environments and
/// algorithms (their registries live in `saferl-envs` and
/// `saferl-learner`). An empty list skips that check.
#[derive(Clone, Copy, Default)]
pub struct Registered<'a> {
    pub envs: &'a [&'a str],
    pub algos: &'a [AlgoTable],
}

/// An algorithm's config table as core sees it: the algorithm's name (and
/// table name) and the check of the table's keys and values.
#[derive(Clone, Copy)]
pub struct AlgoTable {
    pub name: &'static str,
    pub check: fn(&toml::Table) -> Result<(), ConfigError>,
}

/// Parse an algorithm's table into its typed settings: unknown keys and
/// bad values are errors naming `<table>.<key>`.
pub fn parse_table<T: serde::de::DeserializeOwned>(
    table_name: &str,
    table: &toml::Table,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(toml::Value::Table(table.clone())).map_err(|e| {
        let path = e.path().to_string();
        let key = if path == "." || path.is_empty() {
            table_name.to_string()
        } else {
            format!("{table_name}.{path}")
        };
        ConfigError(format!("config key `{key}`: {}", e.into_inner()))
    })
}

impl Config {
    /// The most transitions an actor's batch can hold: it is sent once it
    /// holds `actor.batch_steps`, and grows by one per env copy.
    pub fn max_batch_len(&self) -> usize {
        (self.actor.batch_steps as usize).saturating_add(self.env.num_envs)
    }

    /// Parse TOML text, apply `key=value` overrides, check every value.
    pub fn from_toml(
        text: &str,
        overrides: &[String],
        registered: Registered,
    ) -> Result<Self, ConfigError> {
        let mut table: toml::Table = toml::from_str(text)
            .map_err(|e| ConfigError(format!("config is not valid TOML: {e}")))?;
        for o in overrides {
            apply_override(&mut table, o)?;
        }
        let algo_table = take_algo_table(&mut table, registered.algos)?;
        let value = toml::Value::Table(table);
        let mut config: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            ConfigError(format!("config key `{path}`: {}", e.into_inner()))
        })?;
        config.algo_table = algo_table;
        config.validate(registered.envs)?;
        if let Some(a) = registered
            .algos
            .iter()
            .find(|a| a.name == config.agent.algo)
        {
            (a.check)(&config.algo_table)?;
        }
        Ok(config)
    }

    pub fn load(
        path: &Path,
        overrides: &[String],
        registered: Registered,
    ) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("cannot read config {}: {e}", path.display())))?;
        Self::from_toml(&text, overrides, registered)
            .map_err(|e| ConfigError(format!("{}: {}", path.display(), e.0)))
    }

    /// The config as TOML (for checkpoints and summaries).
    pub fn to_toml(&self) -> String {
        let toml::Value::Table(mut table) =
            toml::Value::try_from(self).expect("a config always serialises")
        else {
            unreachable!("a struct serialises to a table")
        };
        if !self.algo_table.is_empty() {
            table.insert(
                self.agent.algo.clone(),
                toml::Value::Table(self.algo_table.clone()),
            );
        }
        tidy_floats(&mut table);
        toml::to_string(&table).expect("a config always serialises")
    }

    /// The planner settings, seeded from the run's seed unless given.
    pub fn planner(&self) -> PlannerConfig {
        let mut p = self.planner.clone().unwrap_or_default();
        if self.planner.as_ref().is_none_or(|p| p.seed == 0) {
            p.seed = self.run.seed;
        }
        // The planner discounts like the agent whose critics close its horizon.
        p.gamma = p.gamma.or(Some(self.agent.gamma));
        // About 50 per planned step with 5 iterations: the thesis's 12,000
        // transitions span the 250 steps between model fits.
        if self.mpc.as_ref().is_some_and(|l| l.augment) && p.imagined_per_iteration == 0 {
            p.imagined_per_iteration = 10;
        }
        p
    }
    pub fn dynamics(&self) -> EnsembleConfig {
        self.dynamics.clone().unwrap_or_default()
    }
    /// Whether this run plans (LOOP, PETS).
    pub fn plans(&self) -> bool {
        self.mpc.is_some()
    }

    /// Range checks that types alone cannot express.
    pub fn validate(&self, env_names: &[&str]) -> Result<(), ConfigError> {
        saferl_wire::keys::check_run_name(&self.run.name)
            .or_else(|e| err(format!("config key `run.name`: {e}")))?;
        positive("run.env_steps", self.run.env_steps as f64)?;
        positive("run.actors", self.run.actors as f64)?;
        if self.run.lockstep && self.run.actors != 1 {
            return err(
                "config key `run.lockstep`: lockstep needs exactly one actor (`run.actors = 1`)",
            );
        }
        if !env_names.is_empty() && !env_names.contains(&self.env.name.as_str()) {
            return err(format!(
                "config key `env.name`: unknown environment {:?}; allowed: {}",
                self.env.name,
                env_names.join(", ")
            ));
        }
        positive("env.num_envs", self.env.num_envs as f64)?;
        positive("env.action_repeat", self.env.action_repeat as f64)?;
        let a = &self.agent;
        if a.hidden.is_empty() || a.hidden.contains(&0) {
            return err(
                "config key `agent.hidden`: a non-empty list of positive widths, e.g. [256, 256]",
            );
        }
        in_range("agent.gamma", a.gamma, "(0, 1]", |g| g > 0.0 && g <= 1.0)?;
        in_range("agent.tau", a.tau, "(0, 1]", |t| t > 0.0 && t <= 1.0)?;
        positive("agent.batch_size", a.batch_size as f64)?;
        positive("agent.actor_lr", a.actor_lr as f64)?;
        positive("agent.critic_lr", a.critic_lr as f64)?;
        if a.buffer_capacity < a.batch_size {
            return err(format!(
                "config key `agent.buffer_capacity`: {} is smaller than agent.batch_size {}",
                a.buffer_capacity, a.batch_size
            ));
        }
        positive("agent.updates_per_step", a.updates_per_step)?;
        positive("agent.publish_every", a.publish_every as f64)?;
        positive("agent.reward_clamp", a.reward_clamp as f64)?;
        positive("actor.batch_steps", self.actor.batch_steps as f64)?;
        duration("actor.wait_timeout_s", self.actor.wait_timeout_s, 1.0)?;
        duration("run.learner_gone_s", self.run.learner_gone_s, 1.0)?;
        positive("record.chunk_kib", self.record.chunk_kib as f64)?;
        duration("record.flush_every_s", self.record.flush_every_s, 1.0)?;
        positive("record.weights_every", self.record.weights_every as f64)?;
        if let Some(d) = &self.expert.density {
            if self.expert.path.is_some() {
                return err(
                    "config keys `expert.path` and `expert.density`: the expert is a recording or a density, not both",
                );
            }
            d.validate()?;
        }
        match &self.mpc {
            None if self.planner.is_some() || self.dynamics.is_some() => {
                return err("config tables `planner` and `dynamics` need a `[loop]` table");
            }
            None => {}
            Some(l) => {
                positive("loop.model_train_every", l.model_train_every as f64)?;
                duration("loop.plan_timeout_ms", l.plan_timeout_ms, 1e-3)?;
                non_negative("loop.explore_noise", l.explore_noise as f64)?;
                non_negative("loop.linger_ms", l.linger_ms)?;
                if l.linger_ms > 0.0 {
                    duration("loop.linger_ms", l.linger_ms, 1e-3)?;
                }
                positive("loop.augment_capacity", l.augment_capacity as f64)?;
                in_range("loop.augment_fraction", l.augment_fraction, "[0, 1)", |p| {
                    (0.0..1.0).contains(&p)
                })?;
                self.planner().validate().or_else(keyed)?;
                self.dynamics().validate("dynamics").or_else(keyed)?;
            }
        }
        Ok(())
    }
}

/// Write floats that are f32 settings as f32 prints them (`0.001`, not
/// `0.0010000000474974513`); they read back to the same f32.
pub fn tidy_floats(table: &mut toml::Table) {
    fn tidy(v: &mut toml::Value) {
        match v {
            toml::Value::Float(x) if *x == (*x as f32) as f64 => {
                *x = (*x as f32).to_string().parse().unwrap_or(*x);
            }
            toml::Value::Table(t) => t.iter_mut().for_each(|(_, v)| tidy(v)),
            toml::Value::Array(a) => a.iter_mut().for_each(tidy),
            _ => {}
        }
    }
    table.iter_mut().for_each(|(_, v)| tidy(v));
}

/// The tables every config may have; any other top-level table is an
/// algorithm's.
const CORE_TABLES: [&str; 10] = [
    "run",
    "env",
    "agent",
    "actor",
    "eval",
    "record",
    "checkpoint",
    "loop",
    "planner",
    "dynamics",
];

/// Take out the table of the algorithm `agent.algo` names; refuse an
/// unknown algorithm and another registered algorithm's table.
fn take_algo_table(
    table: &mut toml::Table,
    algos: &[AlgoTable],
) -> Result<toml::Table, ConfigError> {
    let Some(name) = table
        .get("agent")
        .and_then(|a| a.get("algo"))
        .and_then(|a| a.as_str())
        .map(str::to_string)
    else {
        return Ok(toml::Table::new()); // serde names the missing or mistyped key
    };
    if !algos.is_empty() {
        let allowed: Vec<&str> = algos.iter().map(|a| a.name).collect();
        if !allowed.contains(&name.as_str()) {
            return err(format!(
                "config key `agent.algo`: unknown algorithm {name:?}; allowed: {}",
                allowed.join(", ")
            ));
        }
        if let Some(other) = allowed
            .iter()
            .find(|&&a| a != name && table.contains_key(a))
        {
            return err(format!(
                "config table `{other}` is algorithm {other}'s, but `agent.algo` is {name:?}; remove one"
            ));
        }
    }
    if CORE_TABLES.contains(&name.as_str()) {
        return err(format!(
            "config key `agent.algo`: {name:?} names a config table, not an algorithm"
        ));
    }
    match table.remove(&name) {
        None => Ok(toml::Table::new()),
        Some(toml::Value::Table(t)) => Ok(t),
        Some(_) => err(format!(
            "config key `{name}`: the settings of algorithm {name} are a table (`[{name}]`)"
        )),
    }
}

/// "planner.horizon: must be ..." -> "config key `planner.horizon`: must be ...".
fn keyed(e: String) -> Result<(), ConfigError> {
    match e.split_once(':') {
        Some((key, why)) => err(format!("config key `{key}`:{why}")),
        None => err(e),
    }
}

pub fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        err(format!("config key `{key}`: {v} must be a positive number"))
    }
}

/// The longest time a config key may name: a year. Roles wait twice some
/// of them, and `Duration::from_secs_f64` panics past about 5.8e11 years.
pub const MAX_DURATION_S: f64 = 365.0 * 24.0 * 3600.0;

/// A positive time of at most [`MAX_DURATION_S`], `v` in units of `unit_s`
/// seconds (1e-3 for a key in milliseconds).
pub fn duration(key: &str, v: f64, unit_s: f64) -> Result<(), ConfigError> {
    positive(key, v)?;
    if v * unit_s <= MAX_DURATION_S {
        Ok(())
    } else {
        err(format!(
            "config key `{key}`: {v} is longer than a year ({} {})",
            MAX_DURATION_S / unit_s,
            if unit_s == 1.0 { "s" } else { "ms" }
        ))
    }
}

pub fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        err(format!("config key `{key}`: {v} must be zero or positive"))
    }
}

pub fn in_range(
    key: &str,
    v: f64,
    allowed: &str,
    ok: impl Fn(f64) -> bool,
) -> Result<(), ConfigError> {
    if ok(v) {
        Ok(())
    } else {
        err(format!("config key `{key}`: {v} is outside {allowed}"))
    }
}

/// Apply `a.b.c=value`: the value is read as TOML (`0.98`, `true`, `[64, 64]`,
/// `"text"`), or as a plain string if it is not valid TOML.
pub fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), ConfigError> {
    let Some((key, raw)) = assignment.split_once('=') else {
        return err(format!(
            "--set {assignment:?}: expected key=value, e.g. agent.gamma=0.98"
        ));
    };
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return err(format!("--set {assignment:?}: empty key segment"));
    }
    let value = match toml::from_str::<toml::Table>(&format!("v = {}", raw.trim())) {
        Ok(mut t) => t.remove("v").expect("parsed one key"),
        Err(_) => toml::Value::String(raw.trim().to_string()),
    };
    let mut node = table;
    for p in &parts[..parts.len() - 1] {
        let entry = node
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = match entry {
            toml::Value::Table(t) => t,
            _ => return err(format!("--set {key}: `{p}` is a value, not a table")),
        };
    }
    node.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
        [run]
        name = "t"
        env_steps = 1000
        [env]
        name = "pendulum"
        [agent]
        algo = "sac"
    "#;

    /// Two algorithms as the learner's registry would give them; td3's
    /// check refuses one key so that the test can see checks run.
    const ALGOS: [AlgoTable; 2] = [
        AlgoTable {
            name: "sac",
            check: |_| Ok(()),
        },
        AlgoTable {
            name: "td3",
            check: |t| match t.contains_key("refused") {
                true => err("config key `td3.refused`: refused"),
                false => Ok(()),
            },
        },
    ];

    fn load(text: &str, overrides: &[&str]) -> Result<Config, ConfigError> {
        let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        let registered = Registered {
            envs: &["pendulum", "inverted-pendulum"],
            algos: &ALGOS,
        };
        Config::from_toml(text, &o, registered)
    }

    #[test]
    fn defaults_fill_in() {
        let c = load(BASE, &[]).unwrap();
        assert_eq!(c.agent.hidden, vec![256, 256]);
        assert_eq!(c.agent.batch_size, 256);
        assert!(c.algo_table.is_empty());
        assert!(c.record.enabled);
        // Round trip through TOML.
        assert_eq!(load(&c.to_toml(), &[]).unwrap(), c);
    }

    #[test]
    fn partial_tables_keep_the_other_defaults() {
        let c = load(
            &format!("{BASE}\n[record]\nflush_every_s = 0.2\n[sac]\nalpha_lr = 3e-4\n"),
            &[],
        )
        .unwrap();
        assert_eq!(c.record.flush_every_s, 0.2);
        assert!(c.record.enabled);
        assert_eq!(c.record.chunk_kib, 1024);
        assert_eq!(c.algo_table["alpha_lr"].as_float(), Some(3e-4));
        // The algorithm's table survives the round trip under its name.
        assert_eq!(load(&c.to_toml(), &[]).unwrap(), c);
    }

    #[test]
    fn overrides_apply_and_are_checked() {
        let c = load(
            BASE,
            &[
                "agent.gamma=0.98",
                "agent.hidden=[64, 64]",
                "run.name=other",
            ],
        )
        .unwrap();
        assert_eq!(c.agent.gamma, 0.98);
        assert_eq!(c.agent.hidden, vec![64, 64]);
        assert_eq!(c.run.name, "other");
        let e = load(BASE, &["agent.gamma=1.5"]).unwrap_err().0;
        assert!(e.contains("agent.gamma") && e.contains("(0, 1]"), "{e}");
        let e = load(BASE, &["agent.gama=0.9"]).unwrap_err().0;
        assert!(e.contains("gama"), "{e}");
        assert!(load(BASE, &["nonsense"]).is_err());
    }

    #[test]
    fn bad_input_names_the_key_and_the_allowed_values() {
        let e = load(&BASE.replace("\"sac\"", "\"ppo\""), &[])
            .unwrap_err()
            .0;
        assert!(
            e.contains("agent.algo") && e.contains("sac") && e.contains("td3"),
            "{e}"
        );
        let e = load(&BASE.replace("\"pendulum\"", "\"cartpole\""), &[])
            .unwrap_err()
            .0;
        assert!(
            e.contains("env.name") && e.contains("inverted-pendulum"),
            "{e}"
        );
        let e = load(&format!("{BASE}\nbogus = 1\n"), &[]).unwrap_err().0;
        assert!(e.contains("bogus"), "{e}");
        let e = load(BASE, &["agent.batch_size=\"big\""]).unwrap_err().0;
        assert!(e.contains("agent.batch_size"), "{e}");
        let e = load(&format!("{BASE}\n[td3]\npolicy_delay = 2\n"), &[])
            .unwrap_err()
            .0;
        assert!(e.contains("td3") && e.contains("sac"), "{e}");
        let td3 = BASE.replace("\"sac\"", "\"td3\"");
        let e = load(&format!("{td3}\n[td3]\nrefused = 1\n"), &[])
            .unwrap_err()
            .0;
        assert!(e.contains("td3.refused"), "the algorithm's check runs: {e}");
        let e = load(&BASE.replace("\"sac\"", "\"run\""), &[])
            .unwrap_err()
            .0;
        assert!(e.contains("agent.algo"), "{e}");
        let e = load(BASE, &["run.name=a/b"]).unwrap_err().0;
        assert!(e.contains("run.name"), "{e}");
        let e = load(BASE, &["agent.activation=\"gelu\""]).unwrap_err().0;
        assert!(e.contains("agent.activation") && e.contains("silu"), "{e}");
    }

    #[test]
    fn loop_tables_parse_and_are_checked() {
        let c = load(BASE, &[]).unwrap();
        assert!(!c.plans());
        let text = format!(
            "{BASE}\n[loop]\nplan_timeout_ms = 50\n[planner]\nhorizon = 3\noptimizer = \"mppi\"\n[dynamics]\nmembers = 5\nelites = 3\n"
        );
        let c = load(&text, &["run.seed=9"]).unwrap();
        assert!(c.plans());
        assert_eq!(c.mpc.as_ref().unwrap().plan_timeout_ms, 50.0);
        assert_eq!(c.mpc.as_ref().unwrap().model_train_every, 250);
        assert_eq!(c.planner().horizon, 3);
        assert_eq!(c.planner().population, 100);
        assert_eq!(c.planner().seed, 9, "the planner follows the run's seed");
        assert_eq!(c.dynamics().members, 5);
        assert_eq!(c.dynamics().hidden, vec![200; 4]);
        assert_eq!(load(&c.to_toml(), &[]).unwrap(), c);

        let e = load(&format!("{BASE}\n[planner]\nhorizon = 3\n"), &[])
            .unwrap_err()
            .0;
        assert!(e.contains("[loop]"), "{e}");
        let e = load(&text, &["planner.elites=500"]).unwrap_err().0;
        assert!(e.contains("`planner.elites`"), "{e}");
        let e = load(&text, &["dynamics.elites=9"]).unwrap_err().0;
        assert!(e.contains("`dynamics.elites`"), "{e}");
        let e = load(&text, &["planner.optimizer=\"adam\""]).unwrap_err().0;
        assert!(e.contains("planner.optimizer") && e.contains("mppi"), "{e}");
        let e = load(&text, &["loop.plan_timeout_ms=0"]).unwrap_err().0;
        assert!(e.contains("loop.plan_timeout_ms"), "{e}");
        // Times past a year are errors that name the key, not panics in
        // the roles' `Duration::from_secs_f64` (1e20 s overflows it).
        for key in [
            "loop.plan_timeout_ms",
            "loop.linger_ms",
            "actor.wait_timeout_s",
            "record.flush_every_s",
        ] {
            let e = load(&text, &[&format!("{key}=1e20")]).unwrap_err().0;
            assert!(e.contains(key) && e.contains("longer than a year"), "{e}");
        }
        assert!(load(&text, &["loop.linger_ms=0", "actor.wait_timeout_s=3600"]).is_ok());
        let e = load(&text, &["loop.bogus=1"]).unwrap_err().0;
        assert!(e.contains("bogus"), "{e}");
    }
}
