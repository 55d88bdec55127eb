//! What the learner needs from an algorithm, and the registry of them.
//!
//! An algorithm is one file: its settings table ([`Params`]), its
//! constructor and its update ([`Algorithm`], [`Agent`]). It joins the
//! system with one row in [`ALGORITHMS`]; nothing else names it.

use saferl_core::config::{parse_table, tidy_floats, AgentConfig, AlgoTable, Config, ConfigError};
use saferl_core::nn::Mlp;
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;
use saferl_wire::PolicyHead;
use serde::{de::DeserializeOwned, Serialize};

use crate::replay::Batch;
use crate::reward::RewardModel;
use crate::rollout::Rollout;
use crate::{
    airl::Airl,
    backtrack::Backtrack,
    bc::Bc,
    cpo::Cpo,
    firl::Firl,
    fmax::{FMaxRkl, Gail},
    lbpo::Lbpo,
    maxent_irl::MaxEntIrl,
    ppo::Ppo,
    ppo_lagrangian::PpoLagrangian,
    sac::Sac,
    sddpg::Sddpg,
    td3::Td3,
};

/// Every algorithm the learner runs, one row each.
pub static ALGORITHMS: &[AlgoEntry] = &[
    entry::<Sac>(),
    entry::<Td3>(),
    entry::<Ppo>(),
    entry::<Firl>(),
    entry::<Bc>(),
    entry::<Airl>(),
    entry::<MaxEntIrl>(),
    entry::<Gail>(),
    entry::<FMaxRkl>(),
    entry::<Lbpo>(),
    entry::<PpoLagrangian>(),
    entry::<Backtrack>(),
    entry::<Cpo>(),
    entry::<Sddpg>(),
];

/// Diagnostics of one gradient step.
#[derive(Clone, Copy, Debug, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    /// Present on steps that updated the actor.
    pub actor_loss: Option<f32>,
    pub q_mean: f32,
    pub alpha: Option<f32>,
    pub entropy: Option<f32>,
    /// On-policy: the estimated KL(old || new) and the fraction of clipped ratios.
    pub approx_kl: Option<f32>,
    pub clip_fraction: Option<f32>,
    /// Safe methods: the constraint budget of the update (LBPO's epsilon),
    /// the rollout's mean episode cost, how many times the line search
    /// halved the step (the whole search when it found no step), and
    /// whether the update recovered (optimised the cost alone because the
    /// policy was unsafe: the thesis's "backtracks", Figure 4.7).
    pub cost_budget: Option<f32>,
    pub episode_cost: Option<f32>,
    pub halvings: Option<u32>,
    pub recovery: Option<bool>,
    /// Q-function methods: the accepted step's predicted cost change,
    /// mean[Q^C(s, pi_new) - Q^C(s, pi_B)] (the line search holds it under
    /// the budget; set it beside the next rollout's cost to see Q^C's error).
    pub cost_increase: Option<f32>,
    /// Lagrangian methods: the multiplier on the cost.
    pub multiplier: Option<f32>,
}

/// What the learner publishes and checkpoints of any algorithm.
pub trait Agent: Send {
    /// The acting network and its head.
    fn policy(&self) -> (&Mlp, PolicyHead);
    /// The twin critics Q1, Q2 on [obs; action], where the algorithm has
    /// them (LOOP's planner takes them as its terminal value).
    fn critics(&self) -> Option<[&Mlp; 2]> {
        None
    }
    /// Every network and piece of training state (optimiser moments, the
    /// temperature, counters), named: checkpoints save it, resumes restore it.
    fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String>;
    /// Floating-point operations of one update at this batch size (GEMM work).
    fn flops_per_update(&self, batch: usize) -> f64;
    /// The limit on the episode cost a constrained method keeps under (the
    /// training summary counts unsafe iterations against it).
    fn cost_limit(&self) -> Option<f32> {
        None
    }
}

/// Learns from minibatches sampled from a replay buffer.
pub trait OffPolicyAgent: Agent {
    /// One gradient step on a sampled minibatch.
    fn update(&mut self, batch: &Batch, rng: &mut Rng) -> UpdateStats;
}

/// Learns from rollouts of its own current policy.
pub trait OnPolicyAgent: Agent {
    /// Env steps of one rollout, over all actors.
    fn rollout_steps(&self) -> u64;
    /// One policy improvement on a whole rollout of the current policy.
    fn update(&mut self, rollout: &Rollout, rng: &mut Rng) -> UpdateStats;
    /// Whether its estimators need the behaviour log-densities of the
    /// actions (likelihood ratios); transitions without them are then dropped.
    fn needs_behaviour_density(&self) -> bool {
        true
    }
}

/// An agent, typed by how it learns.
pub enum Learning {
    OffPolicy(Box<dyn OffPolicyAgent>),
    OnPolicy(Box<dyn OnPolicyAgent>),
    /// An off-policy agent on the rewards of a reward model learnt beside it.
    RewardLearning {
        agent: Box<dyn OffPolicyAgent>,
        reward: Box<dyn RewardModel>,
    },
    /// An off-policy agent whose minibatches are the expert's state-action
    /// pairs (behaviour cloning).
    Imitation(Box<dyn OffPolicyAgent>),
}

impl Learning {
    pub fn agent(&self) -> &dyn Agent {
        match self {
            Learning::OffPolicy(a)
            | Learning::Imitation(a)
            | Learning::RewardLearning { agent: a, .. } => a.as_ref(),
            Learning::OnPolicy(a) => a.as_ref(),
        }
    }

    pub fn agent_mut(&mut self) -> &mut dyn Agent {
        match self {
            Learning::OffPolicy(a)
            | Learning::Imitation(a)
            | Learning::RewardLearning { agent: a, .. } => a.as_mut(),
            Learning::OnPolicy(a) => a.as_mut(),
        }
    }

    pub fn schedule(&self) -> Schedule {
        match self {
            Learning::OffPolicy(_) => Schedule::OffPolicy,
            Learning::OnPolicy(_) => Schedule::OnPolicy,
            Learning::RewardLearning { .. } => Schedule::RewardLearning,
            Learning::Imitation(_) => Schedule::Imitation,
        }
    }

    /// The agent, and the reward model beside it if there is one (the
    /// schedule trains that; the agent learns off-policy on its rewards,
    /// or, imitating, on the expert's minibatches).
    pub fn split(self) -> (Learning, Option<Box<dyn RewardModel>>) {
        match self {
            Learning::RewardLearning { agent, reward } => {
                (Learning::OffPolicy(agent), Some(reward))
            }
            Learning::Imitation(agent) => (Learning::OffPolicy(agent), None),
            other => (other, None),
        }
    }
}

/// Start an agent's policy network (its state named "actor") from `from`,
/// leaving every other piece of its state as built: the safe methods all
/// start from one safe initial policy (thesis 4.3).
///
/// What is copied is the policy's deterministic action: every hidden layer
/// and the output layer's mean rows. A deterministic tanh policy's outputs
/// are all means; a squashed Gaussian's [mean; log-std] network has its
/// first half (tanh(mean) is its deterministic action). So TD3's or SAC's
/// actor starts LBPO's deterministic policy or CPO's and PPO's Gaussians
/// alike, and a Gaussian's log-std rows stay as the agent built them: each
/// method explores from the initial policy in its own way (LBPO's fixed
/// delta, the Gaussians' `init_log_std`).
pub fn init_policy(agent: &mut dyn Agent, from: &Mlp) -> Result<(), String> {
    struct Init<'a> {
        from: &'a Mlp,
        found: bool,
    }
    impl StateVisitor for Init<'_> {
        fn net(&mut self, name: &str, net: &mut Mlp) -> Result<(), String> {
            if name != "actor" {
                return Ok(());
            }
            let (from, to) = (self.from.spec(), net.spec().clone());
            let Some(means) = shared_means(from, &to) else {
                return Err(format!(
                    "the initial policy's network {from:?} is not this agent's {to:?} \
                     (agent.hidden and agent.activation must match)"
                ));
            };
            let last = to.layers() - 1;
            let (w, b) = to.offsets(last);
            let (fw, fb) = from.offsets(last);
            let inputs = to.sizes[last];
            let src = self.from.params();
            let dst = net.params_mut();
            dst[..w].copy_from_slice(&src[..fw]);
            dst[w..w + means * inputs].copy_from_slice(&src[fw..fw + means * inputs]);
            dst[b..b + means].copy_from_slice(&src[fb..fb + means]);
            self.found = true;
            Ok(())
        }
        fn floats(&mut self, _: &str, _: &mut [f32]) -> Result<(), String> {
            Ok(())
        }
        fn vector(&mut self, _: &str, _: &mut Vec<f32>) -> Result<(), String> {
            Ok(())
        }
        fn counter(&mut self, _: &str, _: &mut u64) -> Result<(), String> {
            Ok(())
        }
    }
    let mut init = Init { from, found: false };
    agent.visit_state(&mut init)?;
    match init.found {
        true => Ok(()),
        false => Err("this agent has no policy network named \"actor\" to start".into()),
    }
}

/// The number of action means `from` can hand to `to`: both policies of the
/// same hidden layers, each either deterministic (tanh outputs, all means)
/// or a squashed Gaussian ([mean; log-std], identity outputs), with as many
/// means; `None` when they do not fit.
fn shared_means(from: &saferl_core::nn::MlpSpec, to: &saferl_core::nn::MlpSpec) -> Option<usize> {
    use saferl_core::nn::Activation;
    let means = |s: &saferl_core::nn::MlpSpec| match s.output {
        Activation::Tanh => Some(s.output_dim()),
        Activation::Identity if s.output_dim().is_multiple_of(2) => Some(s.output_dim() / 2),
        _ => None,
    };
    let n = from.sizes.len();
    let same_layers =
        n == to.sizes.len() && from.sizes[..n - 1] == to.sizes[..n - 1] && from.hidden == to.hidden;
    match (same_layers, means(from), means(to)) {
        (true, Some(a), Some(b)) if a == b => Some(a),
        _ => None,
    }
}

/// How an algorithm consumes data: the learner's schedule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Schedule {
    /// A replay buffer and an updates-to-data ratio (TD3, SAC, LOOP's agents).
    OffPolicy,
    /// Rollouts of one policy version, collected across the actors, then
    /// one improvement and the next version (PPO, LBPO, CPO, ...).
    OnPolicy,
    /// Off-policy on a reward learnt beside the agent from expert data
    /// (f-IRL, GAIL, AIRL, ...).
    RewardLearning,
    /// Off-policy updates on minibatches of the expert's recorded
    /// state-action pairs; the actors' data only shows how the policy does
    /// (behaviour cloning).
    Imitation,
}

impl Schedule {
    pub fn name(self) -> &'static str {
        match self {
            Schedule::OffPolicy => "off-policy",
            Schedule::OnPolicy => "on-policy",
            Schedule::RewardLearning => "reward-learning",
            Schedule::Imitation => "imitation",
        }
    }
}

/// An algorithm's settings table: typed, with every default, and checked.
pub trait Params: Serialize + DeserializeOwned + Default {
    /// Range checks that types alone cannot express; errors name the key.
    fn check(&self) -> Result<(), ConfigError>;
    /// Checks against the rest of the run's config (other tables' keys).
    fn check_run(&self, _config: &Config) -> Result<(), ConfigError> {
        Ok(())
    }
}

/// What one registry row needs to know of an algorithm.
pub trait Algorithm: Sized + 'static {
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
    /// The agent as its schedule drives it (`Learning::OffPolicy(Box::new(self))`
    /// or `OnPolicy`), matching `SCHEDULE`.
    fn learning(self) -> Learning;
    /// `new` for a run's config: where an algorithm needs more of the
    /// config than `[agent]` and its own table (a reward model's input: the
    /// expert's coordinates).
    fn for_run(
        config: &Config,
        obs_dim: usize,
        act_dim: usize,
        params: &Self::Params,
        rng: &mut Rng,
    ) -> Self {
        Self::new(obs_dim, act_dim, &config.agent, params, rng)
    }
}

/// How a row builds its agent from a config and the environment's sizes.
type Build = fn(&Config, usize, usize, &mut Rng) -> Result<Learning, ConfigError>;

/// One row of [`ALGORITHMS`].
pub struct AlgoEntry {
    pub name: &'static str,
    pub doc: &'static str,
    pub schedule: Schedule,
    /// The settings table with every default filled in.
    pub defaults: fn() -> toml::Table,
    /// Parse and check a config's table for this algorithm.
    pub check: fn(&toml::Table) -> Result<(), ConfigError>,
    /// Check the table against the rest of a loaded config.
    pub check_run: fn(&Config) -> Result<(), ConfigError>,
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
        check_run: check_against_run::<A>,
        build: build::<A>,
    }
}

fn check_against_run<A: Algorithm>(config: &Config) -> Result<(), ConfigError> {
    params::<A>(&config.algo_table)?.check_run(config)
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
) -> Result<Learning, ConfigError> {
    let p = params::<A>(&config.algo_table)?;
    Ok(A::for_run(config, obs_dim, act_dim, &p, rng).learning())
}

/// The registry row of a name, or an error that lists the names.
/// The names of the registry's algorithms on one schedule, comma-separated (for errors).
pub fn names_on(schedule: Schedule) -> String {
    let names: Vec<&str> = (ALGORITHMS.iter())
        .filter(|a| a.schedule == schedule)
        .map(|a| a.name)
        .collect();
    names.join(", ")
}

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

/// What the config's algorithm requires of the rest of the config.
pub fn check_run(config: &Config) -> Result<(), ConfigError> {
    (algorithm(&config.agent.algo)?.check_run)(config)
}

/// The agent a config asks for.
pub fn make_agent(
    config: &Config,
    obs_dim: usize,
    act_dim: usize,
    rng: &mut Rng,
) -> Result<Learning, ConfigError> {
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
            // What the row says of its schedule is what its agent is.
            let text = format!(
                "[run]\nname = \"t\"\nenv_steps = 1\n[env]\nname = \"pendulum\"\n\
                 [agent]\nalgo = \"{}\"\nhidden = [4]\nwarmup_steps = 0\n",
                a.name
            );
            let registered = saferl_core::config::Registered {
                envs: &["pendulum"],
                algos: &tables(),
            };
            let config = Config::from_toml(&text, &[], registered).unwrap();
            let agent = make_agent(&config, 3, 1, &mut Rng::new(0)).unwrap();
            assert_eq!(agent.schedule(), a.schedule, "{}", a.name);
        }
    }

    #[test]
    fn a_deterministic_policy_starts_a_gaussians_mean() {
        // TD3's tanh actor starts CPO's squashed Gaussian: the same
        // deterministic actions, the log-std as CPO built it.
        let text = |algo: &str| {
            format!(
                "[run]\nname = \"t\"\nenv_steps = 1\n[env]\nname = \"pendulum\"\n\
                 [agent]\nalgo = \"{algo}\"\nhidden = [5, 4]\nwarmup_steps = 0\n"
            )
        };
        let registered = saferl_core::config::Registered {
            envs: &["pendulum"],
            algos: &tables(),
        };
        let make = |algo: &str| {
            let config = Config::from_toml(&text(algo), &[], registered).unwrap();
            make_agent(&config, 3, 2, &mut Rng::new(4)).unwrap()
        };
        let td3 = make("td3");
        let mut cpo = make("cpo");
        let before = cpo.agent().policy().0.clone();
        init_policy(cpo.agent_mut(), td3.agent().policy().0).unwrap();
        let (det, head_det) = td3.agent().policy();
        let (gauss, head_gauss) = cpo.agent().policy();
        let mut p_det = saferl_core::policy::Policy::new(det.clone(), head_det, 1).unwrap();
        let mut p_gauss = saferl_core::policy::Policy::new(gauss.clone(), head_gauss, 1).unwrap();
        let obs = [0.3f32, -1.2, 0.7, 2.0, 0.1, -0.4];
        let (mut a, mut b) = ([0.0f32; 4], [0.0f32; 4]);
        p_det.act(&obs, false, &mut Rng::new(0), &mut a);
        p_gauss.act(&obs, false, &mut Rng::new(0), &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
        }
        // The log-std rows are CPO's own.
        let last = gauss.spec().layers() - 1;
        let (w, bias) = gauss.spec().offsets(last);
        let rows = gauss.spec().sizes[last];
        assert_eq!(
            gauss.params()[w + 2 * rows..bias],
            before.params()[w + 2 * rows..bias]
        );
        assert_eq!(gauss.params()[bias + 2..], before.params()[bias + 2..]);

        // SAC's Gaussian starts LBPO's deterministic policy (tanh of its mean),
        // and CPO's Gaussian without its log-std.
        let sac = make("sac");
        let mut lbpo = make("lbpo");
        init_policy(lbpo.agent_mut(), sac.agent().policy().0).unwrap();
        let mut cpo = make("cpo");
        init_policy(cpo.agent_mut(), sac.agent().policy().0).unwrap();
        let act = |agent: &dyn Agent| {
            let (net, head) = agent.policy();
            let mut p = saferl_core::policy::Policy::new(net.clone(), head, 1).unwrap();
            let mut a = [0.0f32; 4];
            p.act(&obs, false, &mut Rng::new(0), &mut a);
            a
        };
        let (s, l, c) = (act(sac.agent()), act(lbpo.agent()), act(cpo.agent()));
        for i in 0..4 {
            assert!((s[i] - l[i]).abs() < 1e-6, "SAC {s:?} vs LBPO {l:?}");
            assert!((s[i] - c[i]).abs() < 1e-6, "SAC {s:?} vs CPO {c:?}");
        }
        let (sac_net, cpo_net) = (sac.agent().policy().0, cpo.agent().policy().0);
        assert_ne!(
            sac_net.params()[bias + 2..],
            cpo_net.params()[bias + 2..],
            "CPO keeps its own log-std"
        );
        assert_eq!(cpo_net.params()[bias + 2..], before.params()[bias + 2..]);

        // And a network of other layers is refused.
        let mut ppo = make("ppo");
        let other = Mlp::new(
            saferl_core::nn::MlpSpec::layered(
                3,
                &[7],
                2,
                saferl_core::nn::Activation::Relu,
                saferl_core::nn::Activation::Tanh,
            ),
            &mut Rng::new(1),
        );
        assert!(init_policy(ppo.agent_mut(), &other).is_err());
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
        let e = algorithm("dqn").err().unwrap().0;
        assert!(e.contains("sac") && e.contains("td3"), "{e}");
    }
}
