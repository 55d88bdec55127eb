//! saferl-envs: environments behind one Gymnasium-like trait, a registry by
//! name, and vectorised stepping.
//!
//! Conventions shared by every environment:
//! - `reset(Some(seed))` reseeds the environment's own generator; `reset(None)`
//!   continues it (Gymnasium's semantics). Same seed, same trajectory, bit for bit.
//! - Actions arrive in the environment's own bounds (`spec().act_low..act_high`)
//!   and are clipped there; policies act in [-1, 1] and [`scale_action`] maps them.
//! - `step` writes the next observation into a caller's buffer: stepping allocates nothing.
//! - Truncation at `spec().horizon` is part of the environment, as Gymnasium's
//!   `TimeLimit` wrapper would add it.

pub mod ant;
pub mod bench;
pub mod half_cheetah;
pub mod hopper;
pub mod inverted_pendulum;
pub mod lbpo_didactic;
pub mod mjcf;
pub mod pendulum;
pub mod planar;
pub mod point_mass;
pub mod reacher;
mod registry;
pub mod repeat;
pub mod safety;
pub mod scene;
pub mod sim2d;
pub mod soft;
mod vec_env;
pub mod walker2d;

pub use ant::Ant;
pub use half_cheetah::HalfCheetah;
pub use hopper::Hopper;
pub use inverted_pendulum::{CartPoleParams, InvertedPendulum};
pub use lbpo_didactic::LbpoDidactic;
pub use pendulum::Pendulum;
pub use point_mass::{PointMass, PointTask};
pub use reacher::{Reacher, ReacherTask};
pub use registry::{make, names, EnvInfo, REGISTRY};
pub use repeat::{make_repeated, ActionRepeat};
pub use saferl_num::spec::EnvSpec;
pub use vec_env::{VecEnv, VecStep};
pub use walker2d::Walker2d;

/// The outcome of one step, besides the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Step {
    pub reward: f32,
    /// Constraint cost (0 for tasks without one).
    pub cost: f32,
    /// The MDP reached a terminal state: do not bootstrap.
    pub terminated: bool,
    /// Cut by the time limit: bootstrap from the observation.
    pub truncated: bool,
}

/// A Gymnasium-like environment.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Start an episode; writes the first observation into `obs`.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]);

    /// Apply `action` (in the spec's bounds); writes the next observation.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step;

    /// Whether `obs` is a terminal state, as a function of the observation
    /// alone (planners call this on model-predicted states). Where a task
    /// ends for a reason its observation cannot show (a Safety Gym task with
    /// no place left for a goal; the hopper's clipped velocities), `step`
    /// says `terminated` and this says `false`.
    fn is_terminal(&self, _obs: &[f32]) -> bool {
        false
    }

    /// A constraint cost that is a known function of the observation alone,
    /// where the task has one (planners call it on model-predicted states,
    /// as Safe LOOP does); `None`: the cost must be learned.
    fn observed_cost(&self, _obs: &[f32]) -> Option<f32> {
        None
    }

    /// Simulated seconds one step takes (`None`: a task without a clock),
    /// the frame interval of a real-time rendering.
    fn control_dt(&self) -> Option<f32> {
        None
    }

    /// A picture of the current state for `saferl render`
    /// (`None`: the environment cannot be drawn).
    fn scene(&self) -> Option<scene::Scene> {
        None
    }
}

/// Map a policy action in [-1, 1] to the bounds `[low, high]` (clipping first).
#[inline]
pub fn scale_action(unit: &[f32], low: &[f32], high: &[f32], out: &mut [f32]) {
    for i in 0..unit.len() {
        let u = unit[i].clamp(-1.0, 1.0);
        out[i] = low[i] + 0.5 * (u + 1.0) * (high[i] - low[i]);
    }
}
