//! saferl-core: the pieces every role shares.
//!
//! - [`nn`], [`rng`], [`spec`]: the numerics layer, `saferl-num`, re-exported;
//! - [`wire`], [`codec`]: messages in a versioned envelope, one codec;
//! - [`keys`]: the run's key space; [`bus`]: zenoh sessions, publishers, validated inboxes;
//! - [`config`]: experiment files; [`record`]: MCAP recording, reading and replay;
//! - [`checkpoint`]: safetensors checkpoints; [`plot`]: learning curves;
//! - [`policy`]: a policy network that acts; [`planning`]: asking the planner, with fallback.

pub mod bus;
pub mod checkpoint;
pub mod codec;
pub mod config;
pub mod keys;
pub mod planning;
pub mod plot;
pub mod policy;
pub mod record;
pub mod wire;

pub use saferl_num::{nn, rng, spec};
