//! The `[planner]` settings. Defaults are the thesis's (eq. 2.4, Table 2.2)
//! where it states a value; REFERENCE_NOTES' account of the authors' code
//! gives the rest and each switch that reproduces that code.

use serde::{Deserialize, Serialize};

/// How each iteration refits the sampling distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Optimizer {
    /// Thesis eq. 2.4: the top `elites` sequences by return;
    /// mu <- alpha mean(elites) + (1 - alpha) mu, likewise the variance;
    /// the executed action is the final mean's first action.
    Cem,
    /// The authors' code: weights exp(kappa (R - max R)), normalised; mu is
    /// the weighted mean, the variance `mppi_keep * old + (1 - mppi_keep) *`
    /// the weighted variance; in training the executed sequence is sampled
    /// by weight.
    Mppi,
}

/// How particles use the ensemble members (every trajectory stays on one
/// member for the whole horizon either way: TS-infinity).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Propagation {
    /// Each of the `particles` of a sequence through every elite member, as
    /// the authors' code does: particles x elites trajectories per sequence.
    AllMembers,
    /// PETS' TS-infinity: each particle of each sequence on one member,
    /// drawn for that sequence (without replacement while members last) at
    /// the start of every iteration.
    TsInf,
}

/// Where Safe LOOP's cost comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostSource {
    /// A known function of the predicted observation, where the environment
    /// has one (`Env::observed_cost`), as the authors' Safe LOOP does.
    Observed,
    /// The dynamics model's cost output (trained on the environment's costs).
    Learned,
}

/// What closes the horizon.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TerminalValue {
    /// Thesis eq. 2.3: sum_{t<H} gamma^t r_t + gamma^H Q(s_H, pi(s_H)).
    Policy,
    /// The authors' code: sum_{t<H-1} gamma^t r_t + gamma^(H-1) Q(s_{H-1}, a_{H-1})
    /// (they use gamma = 1).
    LastAction,
    /// No terminal value: fixed-horizon planning, PETS-style (ablation).
    None,
}

/// The planner's discount when neither `planner.gamma` nor a run's
/// `agent.gamma` gives one (the agent's default).
pub const DEFAULT_GAMMA: f64 = 0.99;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    pub optimizer: Optimizer,
    /// H, model steps per sequence.
    pub horizon: usize,
    /// Sequences sampled from the distribution per iteration (n).
    pub population: usize,
    /// CEM-AG: actor-proposed sequences added to every iteration's
    /// population (thesis: 1 for every 20 sampled). 0 disables actor guidance.
    pub actor_trajectories: usize,
    /// Sample the actor-proposed sequences after the first from the
    /// policy's exploration head (the authors' Safe LOOP); otherwise all are
    /// deterministic (LOOP).
    pub actor_sampling: bool,
    /// e, sequences kept per iteration (CEM; also the set behind the
    /// actor-usage diagnostic for MPPI).
    pub elites: usize,
    /// N, refinement iterations per action.
    pub iterations: usize,
    /// Weight of the elite statistics in eq. 2.4 (PETS and the authors'
    /// code put their `alpha` on the old value instead).
    pub alpha: f64,
    /// Particles per sequence.
    pub particles: usize,
    pub propagation: Propagation,
    /// Sample next states from the predicted Gaussian (PETS' probabilistic
    /// propagation); false propagates the mean.
    pub model_noise: bool,
    pub terminal_value: TerminalValue,
    /// 1: Q1 (the authors); 2: min(Q1, Q2) of the twin critics.
    pub value_heads: usize,
    /// Discount of model rewards and the terminal value; unset: the agent's
    /// `agent.gamma` in a run, [`DEFAULT_GAMMA`] outside one.
    pub gamma: Option<f64>,
    /// MPPI temperature.
    pub kappa: f64,
    /// MPPI: share of the old variance in the update.
    pub mppi_keep: f64,
    /// Sample from a normal truncated at 2 sigma whose variance is capped by
    /// the distance to the action bounds (PETS, the authors); else sample
    /// the plain normal and clip.
    pub truncated_sampling: bool,
    /// Shift the previous plan of the same actor, env and episode by the
    /// steps elapsed (last action repeated) instead of starting from zero.
    pub warm_start: bool,
    /// Safe LOOP: a sequence is safe when its predicted cost (max over its
    /// trajectories of the summed cost, per `cost`) is below this; unset =
    /// unconstrained.
    pub cost_threshold: Option<f64>,
    /// Where the constrained cost comes from: `observed` (the environment's
    /// function of the predicted observation; an error where it has none) or
    /// `learned` (the model's cost output).
    pub cost: CostSource,
    /// Fewer safe sequences than this: minimise cost instead.
    pub min_safe: usize,
    /// Queries planned together in one ensemble pass at most.
    pub max_batch: usize,
    /// Threads that share the population (1 = the calling thread only).
    pub threads: usize,
    /// Replay-buffer augmentation (thesis 2.5.4): model transitions picked at
    /// random from each iteration's rollouts (per thread) and sent to the
    /// learner; 0: none. `loop.augment` sets it when it is 0.
    pub imagined_per_iteration: usize,
    pub seed: u64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            optimizer: Optimizer::Cem,
            horizon: 5,
            population: 100,
            actor_trajectories: 5,
            actor_sampling: false,
            elites: 20,
            iterations: 5,
            alpha: 0.25,
            particles: 4,
            propagation: Propagation::AllMembers,
            model_noise: true,
            terminal_value: TerminalValue::Policy,
            value_heads: 1,
            gamma: None,
            kappa: 1.0,
            mppi_keep: 0.1,
            truncated_sampling: true,
            warm_start: true,
            cost_threshold: None,
            cost: CostSource::Observed,
            min_safe: 10,
            max_batch: 16,
            threads: 1,
            imagined_per_iteration: 0,
            seed: 0,
        }
    }
}

impl PlannerConfig {
    /// The authors' LOOP settings (`controllers/arc.py`): MPPI, horizon 3,
    /// the last-action terminal value, undiscounted.
    pub fn authors() -> Self {
        PlannerConfig {
            optimizer: Optimizer::Mppi,
            horizon: 3,
            terminal_value: TerminalValue::LastAction,
            gamma: Some(1.0),
            ..Default::default()
        }
    }

    /// The discount in use.
    pub fn discount(&self) -> f64 {
        self.gamma.unwrap_or(DEFAULT_GAMMA)
    }

    /// Sequences per query per iteration.
    pub fn sequences(&self) -> usize {
        self.population + self.actor_trajectories
    }

    /// Every value in range; errors name the key as `planner.<key>`.
    pub fn validate(&self) -> Result<(), String> {
        let bad = |k: &str, why: &str| Err(format!("planner.{k}: {why}"));
        if self.horizon == 0 || self.horizon > 1000 {
            return bad("horizon", "must be in 1..=1000");
        }
        if self.population == 0 || self.population > 100_000 {
            return bad("population", "must be in 1..=100000");
        }
        if self.actor_trajectories > 100_000 {
            return bad("actor_trajectories", "must be at most 100000");
        }
        if self.elites == 0 || self.elites > self.sequences() {
            return bad("elites", "must be in 1..=population + actor_trajectories");
        }
        if self.iterations == 0 || self.iterations > 1000 {
            return bad("iterations", "must be in 1..=1000");
        }
        if !(self.alpha > 0.0 && self.alpha <= 1.0) {
            return bad("alpha", "must be in (0, 1]");
        }
        if self.particles == 0 || self.particles > 1024 {
            return bad("particles", "must be in 1..=1024");
        }
        if !matches!(self.value_heads, 1 | 2) {
            return bad(
                "value_heads",
                "allowed values are 1 (Q1) and 2 (min of Q1, Q2)",
            );
        }
        if self.terminal_value == TerminalValue::LastAction && self.horizon < 2 {
            return bad(
                "horizon",
                "the last_action terminal value needs a horizon of at least 2",
            );
        }
        if !(self.discount() > 0.0 && self.discount() <= 1.0) {
            return bad("gamma", "must be in (0, 1]");
        }
        if !(self.kappa.is_finite() && self.kappa > 0.0) {
            return bad("kappa", "must be positive");
        }
        if !(0.0..1.0).contains(&self.mppi_keep) {
            return bad("mppi_keep", "must be in [0, 1)");
        }
        if let Some(c) = self.cost_threshold {
            if !c.is_finite() {
                return bad("cost_threshold", "must be finite");
            }
        }
        if self.max_batch == 0 || self.max_batch > 4096 {
            return bad("max_batch", "must be in 1..=4096");
        }
        if self.threads == 0 || self.threads > 256 {
            return bad("threads", "must be in 1..=256");
        }
        if self.imagined_per_iteration > 100_000 {
            return bad("imagined_per_iteration", "must be at most 100000");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_unknown_keys_are_refused() {
        PlannerConfig::default().validate().unwrap();
        PlannerConfig::authors().validate().unwrap();
        let c: PlannerConfig =
            toml::from_str("horizon = 3\noptimizer = \"mppi\"\ncost_threshold = 0.2").unwrap();
        assert_eq!(c.horizon, 3);
        assert_eq!(c.optimizer, Optimizer::Mppi);
        assert_eq!(c.cost_threshold, Some(0.2));
        assert_eq!(c.population, 100);
        assert!(toml::from_str::<PlannerConfig>("horizn = 3").is_err());
        let bad = PlannerConfig {
            elites: 500,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("planner.elites"));
    }
}
