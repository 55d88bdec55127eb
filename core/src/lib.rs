//! saferl-core: what the roles share above the wire.
//!
//! - [`nn`], [`rng`], [`spec`], [`divergence`]: the numerics layer, `saferl-num`, re-exported;
//! - [`config`]: experiment files; [`checkpoint`]: safetensors checkpoints;
//! - [`policy`]: a policy network that acts; [`planning`]: asking the planner, with fallback.
//!
//! The layers below: `saferl-num` (numerics, no I/O), `saferl-wire` (messages,
//! codec, key space), `saferl-bus` (zenoh); above: `saferl-record` (MCAP).

pub mod checkpoint;
pub mod config;
pub mod planning;
pub mod policy;

pub use saferl_num::{density, divergence, nn, rng, spec, state};
