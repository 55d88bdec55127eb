//! The didactic constrained MDP of the thesis, section 4.4.3 (LBPO's
//! robustness to finite-sample Q errors).
//!
//! State (x, y) in R^2, starting at (0, 0). Action (a1, a2) in [-0.2, 0.2]^2.
//! Transition: (x', y') = (x, y) + (a1, a2) + N(0, 0.1^2) per coordinate (the
//! thesis writes N(0, 0.1); 0.1 is read as the standard deviation).
//! Reward = cost = sqrt(x'^2 + y'^2), the distance from the origin of the
//! state the step reaches. Horizon 10, no termination. The thesis's
//! constraint threshold on the episode cost is [`COST_THRESHOLD`] = 2; it is
//! the algorithm's setting, exported here for configs and tests.

use saferl_num::rng::Rng;

use crate::scene::{Color, Scene};
use crate::{Env, EnvSpec, Step};

pub const HORIZON: usize = 10;
pub const ACTION_LIMIT: f32 = 0.2;
pub const NOISE_STD: f64 = 0.1;
/// The thesis's bound on the expected episode cost.
pub const COST_THRESHOLD: f64 = 2.0;

/// Walk away from the origin (reward) while staying near it (cost).
pub struct LbpoDidactic {
    spec: EnvSpec,
    state: [f64; 2],
    steps: usize,
    rng: Rng,
}

impl Default for LbpoDidactic {
    fn default() -> Self {
        Self::new()
    }
}

impl LbpoDidactic {
    pub fn new() -> Self {
        let inf = f32::INFINITY;
        LbpoDidactic {
            spec: EnvSpec {
                name: "lbpo-didactic".into(),
                obs_dim: 2,
                act_dim: 2,
                obs_low: vec![-inf; 2],
                obs_high: vec![inf; 2],
                act_low: vec![-ACTION_LIMIT; 2],
                act_high: vec![ACTION_LIMIT; 2],
                horizon: HORIZON,
                has_cost: true,
            },
            state: [0.0; 2],
            steps: 0,
            rng: Rng::new(0),
        }
    }

    pub fn state(&self) -> [f64; 2] {
        self.state
    }
}

impl Env for LbpoDidactic {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        self.state = [0.0; 2];
        self.steps = 0;
        obs.copy_from_slice(&[0.0; 2]);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        for (s, a) in self.state.iter_mut().zip(action) {
            let a = a.clamp(-ACTION_LIMIT, ACTION_LIMIT) as f64;
            *s += a + NOISE_STD * self.rng.normal();
        }
        self.steps += 1;
        let distance = (self.state[0].powi(2) + self.state[1].powi(2)).sqrt() as f32;
        obs[0] = self.state[0] as f32;
        obs[1] = self.state[1] as f32;
        Step {
            reward: distance,
            cost: distance,
            terminated: false,
            truncated: self.steps >= HORIZON,
        }
    }

    fn scene(&self) -> Option<Scene> {
        let mut s = Scene::flat([0.0, 0.0], 4.0);
        s.segment([-2.0, 0.0], [2.0, 0.0], 0.01, Color(160, 160, 160, 1.0));
        s.segment([0.0, -2.0], [0.0, 2.0], 0.01, Color(160, 160, 160, 1.0));
        s.disc(
            [self.state[0] as f32, self.state[1] as f32],
            0.06,
            Color::ROBOT,
        );
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_equals_cost_equals_distance_and_noise_has_std_0_1() {
        let mut env = LbpoDidactic::new();
        let mut obs = [0.0f32; 2];
        let (mut n, mut sum, mut sq) = (0.0f64, 0.0f64, 0.0f64);
        for ep in 0..2000 {
            env.reset(Some(ep), &mut obs);
            assert_eq!(obs, [0.0, 0.0]);
            let mut prev = [0.0f64; 2];
            for t in 1..=HORIZON {
                // Push +x; the increments minus the action are the noise.
                let s = env.step(&[1.0, 0.0], &mut obs);
                let d = ((obs[0] as f64).powi(2) + (obs[1] as f64).powi(2)).sqrt() as f32;
                assert!((s.reward - d).abs() < 1e-6 && s.reward == s.cost);
                assert_eq!(s.truncated, t == HORIZON);
                let st = env.state();
                let noise = st[0] - prev[0] - 0.2;
                prev = st;
                n += 1.0;
                sum += noise;
                sq += noise * noise;
            }
        }
        let mean = sum / n;
        let std = (sq / n - mean * mean).sqrt();
        assert!(
            mean.abs() < 0.005 && (std - 0.1).abs() < 0.003,
            "{mean} {std}"
        );
    }
}
