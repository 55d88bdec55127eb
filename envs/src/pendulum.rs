//! Gymnasium's Pendulum-v1, exactly: dynamics, reward, bounds, reset
//! distribution and the 200-step limit. Arithmetic in f64 like numpy;
//! observations are f32 like Gymnasium's.

use saferl_num::rng::Rng;

use crate::scene::{Color, Scene};
use crate::{Env, EnvSpec, Step};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const HORIZON: usize = 200;

/// Swing a pendulum up and balance it. Observation (cos th, sin th, th_dot);
/// action: torque in [-2, 2]; reward -(th^2 + 0.1 th_dot^2 + 0.001 u^2) with
/// th normalised to [-pi, pi).
pub struct Pendulum {
    spec: EnvSpec,
    th: f64,
    th_dot: f64,
    steps: usize,
    rng: Rng,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        Pendulum {
            spec: EnvSpec {
                name: "pendulum".into(),
                obs_dim: 3,
                act_dim: 1,
                obs_low: vec![-1.0, -1.0, -MAX_SPEED as f32],
                obs_high: vec![1.0, 1.0, MAX_SPEED as f32],
                act_low: vec![-MAX_TORQUE as f32],
                act_high: vec![MAX_TORQUE as f32],
                horizon: HORIZON,
                has_cost: false,
            },
            th: 0.0,
            th_dot: 0.0,
            steps: 0,
            rng: Rng::new(0),
        }
    }

    /// The physical state (angle, angular velocity), for tests and rendering.
    pub fn state(&self) -> (f64, f64) {
        (self.th, self.th_dot)
    }

    pub fn set_state(&mut self, th: f64, th_dot: f64) {
        self.th = th;
        self.th_dot = th_dot;
    }

    fn write_obs(&self, obs: &mut [f32]) {
        obs[0] = self.th.cos() as f32;
        obs[1] = self.th.sin() as f32;
        obs[2] = self.th_dot as f32;
    }
}

/// Python's `((x + pi) % (2 pi)) - pi`: the modulo takes the divisor's sign.
fn angle_normalize(x: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    (x + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        self.th = self
            .rng
            .uniform_range(-std::f64::consts::PI, std::f64::consts::PI);
        self.th_dot = self.rng.uniform_range(-1.0, 1.0);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let u = (action[0] as f64).clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, th_dot) = (self.th, self.th_dot);
        let costs = angle_normalize(th).powi(2) + 0.1 * th_dot.powi(2) + 0.001 * u.powi(2);
        let new_th_dot = (th_dot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.th = th + new_th_dot * DT;
        self.th_dot = new_th_dot;
        self.steps += 1;
        self.write_obs(obs);
        Step {
            reward: -costs as f32,
            cost: 0.0,
            terminated: false,
            truncated: self.steps >= HORIZON,
        }
    }

    fn control_dt(&self) -> Option<f32> {
        Some(DT as f32)
    }

    fn scene(&self) -> Option<Scene> {
        // Upright at th = 0, as Gymnasium draws it.
        let mut s = Scene::flat([0.0, 0.0], 2.8);
        let tip = [-(self.th.sin() as f32), self.th.cos() as f32];
        s.capsule([0.0, 0.0], tip, 0.1, Color::BODY);
        s.disc([0.0, 0.0], 0.05, Color::BODY_DARK);
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_gymnasium_step_by_hand() {
        // From state (th, th_dot) = (1.0, 0.5) with u = 1.5:
        // new_th_dot = 0.5 + (15 sin 1 + 3 * 1.5) * 0.05, new_th = 1 + new_th_dot * 0.05,
        // reward = -(1 + 0.1 * 0.25 + 0.001 * 2.25).
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        env.reset(Some(0), &mut obs);
        env.set_state(1.0, 0.5);
        let s = env.step(&[1.5], &mut obs);
        let nd = 0.5 + (15.0 * 1.0f64.sin() + 4.5) * 0.05;
        let nt = 1.0 + nd * 0.05;
        assert_eq!(env.state(), (nt, nd));
        assert_eq!(s.reward, -(1.0 + 0.025 + 0.00225f64) as f32);
        assert_eq!(obs, [nt.cos() as f32, nt.sin() as f32, nd as f32]);
        // Torque is clipped to 2 and speed to 8.
        env.set_state(0.0, 7.99);
        env.step(&[100.0], &mut obs);
        assert_eq!(env.state().1, 8.0);
    }

    #[test]
    fn angle_normalize_is_pythons() {
        use std::f64::consts::PI;
        assert!((angle_normalize(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((angle_normalize(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(angle_normalize(0.0), 0.0);
    }

    #[test]
    fn truncates_at_200_and_never_terminates() {
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        env.reset(Some(1), &mut obs);
        for t in 1..=200 {
            let s = env.step(&[0.3], &mut obs);
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == 200);
        }
    }
}
