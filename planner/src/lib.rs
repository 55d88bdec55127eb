//! saferl-planner: LOOP's planner (thesis chapter 2) as a service.
//!
//! - [`plan`]: CEM exactly as eq. 2.4, the authors' MPPI weighting as an
//!   option, CEM-AG (actor-proposed sequences in every population), a
//!   terminal value gamma^H Q(s_H, pi(s_H)), predicted terminations,
//!   TS-infinity particles, warm starts, and cost-constrained planning (Safe LOOP);
//! - [`nets`]: the dynamics, actor and critic behind small traits, packed
//!   for the feature-major kernel of `saferl_core::nn::ensemble`;
//! - [`service`]: the zenoh queryable on `saferl/<run>/plan`, batching
//!   concurrent queries into one ensemble pass and swapping in new weights
//!   between batches;
//! - [`bench`]: `saferl bench planner` (ms per action at the thesis's settings).
//!
//! On the wire: requests and replies are `PlanRequest` / `PlanReply` on
//! `saferl/<run>/plan`; actions are in the unit box [-1, 1]^A like every
//! policy's (environments scale them). The planner follows
//! `weights/dynamics` (`ModelWeights`, from `saferl_core::nn::ensemble::Ensemble::to_weights`),
//! `weights/actor` (the policy, any head) and `weights/q1` (plus
//! `weights/q2` with `value_heads = 2`): critics are MLPs on [obs; act] -> 1.
//! Until a model arrives, queries get no reply (so actors fall back at
//! once); until an actor and Q1 arrive, plans have no terminal value and no
//! actor guidance.

pub mod bench;
pub use saferl_core::config::planner as config;
pub mod nets;
pub mod noise;
pub mod plan;
pub mod service;

pub use config::{CostSource, Optimizer, PlannerConfig, Propagation, TerminalValue};
pub use nets::{ActorNet, Dynamics, PackedPolicy, PackedValue, Scratch, ValueNet};
pub use plan::{imagined_row, CostFn, Known, Nets, Plan, Planner, PlannerStats, Query, TerminalFn};
pub use service::{run_planner, PlannerOptions, PlannerReport};
