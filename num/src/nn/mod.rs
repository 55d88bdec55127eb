//! Neural networks on nalgebra f32: MLP with exact backward and JVP, Adam,
//! Polyak averaging. See `mlp.rs` for the memory layout.

mod adam;
pub mod ensemble;
pub mod fastmath;
mod float;
mod mlp;
pub mod packed;

pub use adam::{counter_from_f32s, counter_to_f32s, Adam, AdamConfig};
pub use float::{gemm, Float, Strided};
pub use mlp::{polyak, reshape, Activation, Mlp, MlpSpec, Tape};
