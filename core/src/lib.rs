//! saferl-core: the pieces every role shares.
//!
//! - [`nn`]: MLPs with exact backward and JVP, Adam, Polyak averaging;
//! - [`wire`], [`codec`]: messages in a versioned envelope, one codec;
//! - [`keys`]: the run's key space; [`bus`]: zenoh sessions, publishers, validated inboxes;
//! - [`config`]: experiment files; [`record`]: MCAP recording, reading and replay;
//! - [`checkpoint`]: safetensors checkpoints; [`plot`]: learning curves; [`rng`]: seeded randomness;
//! - [`policy`]: a policy network that acts; [`planning`]: asking the planner, with fallback.

pub mod bus;
pub mod checkpoint;
pub mod codec;
pub mod config;
pub mod keys;
pub mod nn;
pub mod planning;
pub mod plot;
pub mod policy;
pub mod record;
pub mod rng;
pub mod wire;
