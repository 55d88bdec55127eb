//! saferl-num: the numerics layer, with nothing that speaks zenoh or MCAP.
//!
//! - [`rng`]: seeded randomness with a stable stream;
//! - [`nn`]: MLPs with exact backward and JVP, Adam, Polyak averaging, the
//!   dynamics ensemble, packed SIMD kernels and vectorisable math;
//! - [`spec`]: what an environment looks like from outside;
//! - [`divergence`]: KL divergences between sample sets (k-nearest neighbours);
//! - [`density`]: known target densities and kernel density estimates.
//!
//! The environments build on this crate alone; `saferl-core` re-exports it.

pub mod density;
pub mod divergence;
pub mod nn;
pub mod rng;
pub mod spec;
pub mod state;
