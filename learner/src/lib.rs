//! saferl-learner: replay buffer, the algorithms, and the learner role that
//! trains them on transitions arriving over zenoh.
//!
//! Each algorithm reads top to bottom in its own file (`td3.rs`, `sac.rs`,
//! `ppo.rs`, `firl.rs` with its baselines `bc.rs`, `maxent_irl.rs`,
//! `fmax.rs`, `airl.rs`; the safe methods of thesis chapter 4: `lbpo.rs`,
//! `ppo_lagrangian.rs`, `cpo.rs`, `backtrack.rs`, `sddpg.rs`) and has one row
//! in the registry (`agent.rs`, [`ALGORITHMS`]); `training.rs` tallies the
//! episodes that acted while it learnt (unsafe iterations);
//! `critic.rs` holds the twin critics both share; `schedule.rs` how an
//! algorithm consumes data (off-policy replay); `dynamics.rs` the models
//! trained beside an agent (LOOP's ensemble); `role.rs` the learner role;
//! `reward_process.rs` a reward learner in a process of its own.

pub mod agent;
pub mod airl;
pub mod backtrack;
pub mod bc;
pub mod cpo;
pub mod critic;
pub mod dynamics;
pub mod eval;
pub mod evaluator;
pub mod expert;
pub mod firl;
pub mod fmax;
pub mod lbpo;
pub mod maxent_irl;
pub mod ppo;
pub mod ppo_lagrangian;
pub mod replay;
pub mod reward;
pub mod reward_process;
pub mod role;
pub mod rollout;
pub mod sac;
pub mod schedule;
pub mod sddpg;
pub mod td3;
pub mod training;

pub use agent::{
    algorithm, make_agent, Agent, AlgoEntry, Learning, OffPolicyAgent, OnPolicyAgent, Schedule,
    UpdateStats, ALGORITHMS,
};
pub use eval::{evaluate, EvalResult};
pub use evaluator::{run_evaluator, EvaluatorOptions, EvaluatorReport};
pub use expert::Expert;
pub use replay::{Batch, ReplayBuffer};
pub use reward_process::{run_reward_learner, RewardLearnerOptions, RewardLearnerReport};
pub use role::{run_learner, LearnerOptions, LearnerReport};
