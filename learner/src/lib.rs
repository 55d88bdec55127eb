//! saferl-learner: replay buffer, off-policy algorithms (TD3, SAC), and the
//! learner role that trains them on transitions arriving over zenoh.
//!
//! Each algorithm reads top to bottom in its own file (`td3.rs`, `sac.rs`);
//! `critic.rs` holds the twin critics both share; `role.rs` the schedule.

pub mod agent;
pub mod critic;
pub mod eval;
pub mod replay;
pub mod role;
pub mod sac;
pub mod td3;

pub use agent::{make_agent, Agent, UpdateStats};
pub use eval::{evaluate, EvalResult};
pub use replay::{Batch, ReplayBuffer};
pub use role::{run_learner, save_checkpoint, LearnerOptions, LearnerReport};
