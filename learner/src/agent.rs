//! What the learner needs from an algorithm, and the registry of them.
//!
//! An algorithm is one file: its settings table ([`Params`]), its
//! constructor and its update ([`Algorithm`], [`Agent`]). It joins the
//! system with one row in [`ALGORITHMS`]; nothing else names it.

use saferl_core::config::{parse_table, tidy_floats, AgentConfig, AlgoTable, Config, ConfigError};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_wire::PolicyHead;
use serde::{de::DeserializeOwned, Serialize};

use crate::replay::Batch;
use crate::{sac::Sac, td3::Td3};

/// Every algorithm the learner runs, one row each.
pub static ALGORITHMS: &[AlgoEntry] = &[entry::<Sac>(), entry::<Td3>()];

/// Diagnostics of one gradient step.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    /// Present on steps that updated the actor.
    pub actor_loss: Option<f32>,
    pub q_mean: f32,
    pub alpha: Option<f32>,
    pub entropy: Option<f32>,
}

pub trait Agent: Send {
    /// One gradient step on a sampled minibatch.
    fn update(&mut self, batch: &Batch, rng: &mut Rng) -> UpdateStats;
    /// The acting network and its head.
    fn policy(&self) -> (&Mlp, PolicyHead);
    /// The twin critics Q1, Q2 on [obs; action], where the algorithm has
    /// them (LOOP's planner takes them as its terminal value).
    fn critics(&self) -> Option<[&Mlp; 2]> {
        None
    }
    /// Every network, named, for checkpoints.
    fn nets(&self) -> Vec<(String, &Mlp)>;
    /// Non-network state (temperature, optimiser moments) for checkpoints.
    fn extra_state(&self) -> Vec<(String, Vec<f32>)>;
    /// Floating-point operations of one update at this batch size (GEMM work).
    fn flops_per_update(&self, batch: usize) -> f64;
}

/// How an algorithm consumes data: the learner's schedule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schedule {
    /// A replay buffer and an updates-to-data ratio (TD3, SAC, LOOP's agents).
    OffPolicy,
}

impl Schedule {
    pub fn name(self) -> &'static str {
        match self {
            Schedule::OffPolicy => "off-policy",
        }
    }
}

/// An algorithm's settings table: typed, with every default, and checked.
pub trait Params: Serialize + DeserializeOwned + Default {
    /// Range checks that types alone cannot express; errors name the key.
    fn check(&self) -> Result<(), ConfigError>;
}

/// What one registry row needs to know of an algorithm.
pub trait Algorithm: Agent + Sized + 'static {
    /// The name in `agent.algo`, and the name of its config table.
    const NAME: &'static str;
    /// One line for `saferl algos`.
    const DOC: &'static str;
    const SCHEDULE: Schedule;
    type Params: Params;
    fn new(
        obs_dim: usize,
        act_dim: usize,
        agent: &AgentConfig,
        params: &Self::Params,
        rng: &mut Rng,
    ) -> Self;
}

/// How a row builds its agent from a config and the environment's sizes.
type Build = fn(&Config, usize, usize, &mut Rng) -> Result<Box<dyn Agent>, ConfigError>;

/// One row of [`ALGORITHMS`].
pub struct AlgoEntry {
    pub name: &'static str,
    pub doc: &'static str,
    pub schedule: Schedule,
    /// The settings table with every default filled in.
    pub defaults: fn() -> toml::Table,
    /// Parse and check a config's table for this algorithm.
    pub check: fn(&toml::Table) -> Result<(), ConfigError>,
    build: Build,
}

/// The row of algorithm `A`.
pub const fn entry<A: Algorithm>() -> AlgoEntry {
    AlgoEntry {
        name: A::NAME,
        doc: A::DOC,
        schedule: A::SCHEDULE,
        defaults: defaults::<A>,
        check: check::<A>,
        build: build::<A>,
    }
}

fn params<A: Algorithm>(table: &toml::Table) -> Result<A::Params, ConfigError> {
    let p: A::Params = parse_table(A::NAME, table)?;
    p.check()?;
    Ok(p)
}

fn check<A: Algorithm>(table: &toml::Table) -> Result<(), ConfigError> {
    params::<A>(table).map(|_| ())
}

fn defaults<A: Algorithm>() -> toml::Table {
    match toml::Value::try_from(A::Params::default()) {
        Ok(toml::Value::Table(mut t)) => {
            tidy_floats(&mut t);
            t
        }
        _ => unreachable!("settings serialise to a table"),
    }
}

fn build<A: Algorithm>(
    config: &Config,
    obs_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
) -> Result<Box<dyn Agent>, ConfigError> {
    let p = params::<A>(&config.algo_table)?;
    Ok(Box::new(A::new(obs_dim, act_dim, &config.agent, &p, rng)))
}

/// The registry row of a name, or an error that lists the names.
pub fn algorithm(name: &str) -> Result<&'static AlgoEntry, ConfigError> {
    ALGORITHMS.iter().find(|a| a.name == name).ok_or_else(|| {
        ConfigError(format!(
            "config key `agent.algo`: unknown algorithm {name:?}; allowed: {}",
            names().join(", ")
        ))
    })
}

pub fn names() -> Vec<&'static str> {
    ALGORITHMS.iter().map(|a| a.name).collect()
}

/// The registry as config loading sees it.
pub fn tables() -> Vec<AlgoTable> {
    ALGORITHMS
        .iter()
        .map(|a| AlgoTable {
            name: a.name,
            check: a.check,
        })
        .collect()
}

/// The agent a config asks for.
pub fn make_agent(
    config: &Config,
    obs_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
) -> Result<Box<dyn Agent>, ConfigError> {
    (algorithm(&config.agent.algo)?.build)(config, obs_dim, act_dim, rng)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_have_unique_names_and_defaults_that_pass_their_checks() {
        let mut seen = std::collections::BTreeSet::new();
        for a in ALGORITHMS {
            assert!(seen.insert(a.name), "{} registered twice", a.name);
            assert!(!a.doc.is_empty());
            (a.check)(&(a.defaults)()).unwrap_or_else(|e| panic!("{}: {e}", a.name));
            (a.check)(&toml::Table::new()).unwrap_or_else(|e| panic!("{}: {e}", a.name));
        }
    }

    #[test]
    fn checks_name_the_key() {
        let sac = algorithm("sac").unwrap();
        let bad: toml::Table = toml::from_str("alpha_lr = -1.0").unwrap();
        let e = (sac.check)(&bad).unwrap_err().0;
        assert!(e.contains("sac.alpha_lr"), "{e}");
        let bad: toml::Table = toml::from_str("alpha_lr = \"fast\"").unwrap();
        let e = (sac.check)(&bad).unwrap_err().0;
        assert!(e.contains("sac.alpha_lr"), "{e}");
        let bad: toml::Table = toml::from_str("bogus = 1").unwrap();
        let e = (sac.check)(&bad).unwrap_err().0;
        assert!(e.contains("bogus"), "{e}");
        let e = algorithm("ppo").err().unwrap().0;
        assert!(e.contains("sac") && e.contains("td3"), "{e}");
    }
}
