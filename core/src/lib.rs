//! saferl-core: the pieces every role shares.

pub mod codec;
pub mod keys;
pub mod nn;
pub mod rng;
pub mod wire;
