//! The linear 2-D point of the thesis's f-IRL experiments (sections 3.6.3,
//! 3.7.3 and 3.7.5).
//!
//! State: the point's position in the room [0, size]^2, starting at the
//! corner (0, 0). Action: the displacement in [-1, 1]^2; the next state is
//! `clip(s + a, 0, size)` per coordinate. Horizon 30, no termination.
//! Observation: the position.
//!
//! Three tasks share these dynamics:
//! - `point-mass` (section 3.7.3, the hard-exploration task): 6 x 6 room;
//!   reward 1 in the goal region (5.95, 6] x (5.95, 6], 0.1 in either
//!   distractor region (5.95, 6] x [0, 0.05) or [0, 0.05) x (5.95, 6], else 0
//!   (strict inequalities at 0.05 from the walls, as the thesis's code);
//! - `point-mass-room6`: the same room without task reward, where f-IRL
//!   learns the prior from a uniform expert density (section 3.6.3);
//! - `point-mass-room4`: the 4 x 4 room without task reward of section 3.7.5
//!   (target density N((2, 2), 0.5^2) supplied by the learner).

use crate::scene::{Color, Scene};
use crate::{Env, EnvSpec, Step};

pub const HORIZON: usize = 30;
const REGION: f32 = 0.05;

/// Which reward the point earns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointTask {
    /// Goal (1) in the far corner, distractors (0.1) in the two others.
    HardExploration,
    /// No task reward: the reward comes from an IRL reward model.
    Free,
}

/// A point moving by its action in a square room.
pub struct PointMass {
    spec: EnvSpec,
    size: f32,
    task: PointTask,
    pos: [f32; 2],
    steps: usize,
}

impl PointMass {
    pub fn new(name: &str, size: f32, task: PointTask) -> Self {
        PointMass {
            spec: EnvSpec {
                name: name.into(),
                obs_dim: 2,
                act_dim: 2,
                obs_low: vec![0.0; 2],
                obs_high: vec![size; 2],
                act_low: vec![-1.0; 2],
                act_high: vec![1.0; 2],
                horizon: HORIZON,
                has_cost: false,
            },
            size,
            task,
            pos: [0.0; 2],
            steps: 0,
        }
    }

    /// The hard-exploration task of section 3.7.3.
    pub fn hard_exploration() -> Self {
        Self::new("point-mass", 6.0, PointTask::HardExploration)
    }

    /// The task reward at a position.
    pub fn task_reward(&self, p: [f32; 2]) -> f32 {
        match self.task {
            PointTask::Free => 0.0,
            PointTask::HardExploration => {
                let far = |v: f32| v > self.size - REGION;
                let near = |v: f32| v < REGION;
                if far(p[0]) && far(p[1]) {
                    1.0
                } else if (far(p[0]) && near(p[1])) || (near(p[0]) && far(p[1])) {
                    0.1
                } else {
                    0.0
                }
            }
        }
    }
}

impl Env for PointMass {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Deterministic: always the corner (the seed is accepted and unused).
    fn reset(&mut self, _seed: Option<u64>, obs: &mut [f32]) {
        self.pos = [0.0; 2];
        self.steps = 0;
        obs.copy_from_slice(&self.pos);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        for (p, a) in self.pos.iter_mut().zip(action) {
            *p = (*p + a.clamp(-1.0, 1.0)).clamp(0.0, self.size);
        }
        self.steps += 1;
        obs.copy_from_slice(&self.pos);
        Step {
            reward: self.task_reward(self.pos),
            cost: 0.0,
            terminated: false,
            truncated: self.steps >= HORIZON,
        }
    }

    fn scene(&self) -> Option<Scene> {
        let n = self.size;
        let mut s = Scene::flat([n / 2.0, n / 2.0], n * 1.15);
        s.rect(
            [n / 2.0, n / 2.0],
            [n / 2.0, n / 2.0],
            0.0,
            Color(255, 255, 255, 1.0),
        );
        if self.task == PointTask::HardExploration {
            let corner = |x: f32, y: f32| [x, y];
            let h = [REGION / 2.0; 2];
            s.rect(
                corner(n - REGION / 2.0, n - REGION / 2.0),
                h,
                0.0,
                Color(0, 200, 0, 1.0),
            );
            s.rect(
                corner(n - REGION / 2.0, REGION / 2.0),
                h,
                0.0,
                Color(230, 160, 0, 1.0),
            );
            s.rect(
                corner(REGION / 2.0, n - REGION / 2.0),
                h,
                0.0,
                Color(230, 160, 0, 1.0),
            );
        }
        s.disc(self.pos, n / 50.0, Color::ROBOT);
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goal_and_distractors_pay_as_section_3_7_3_says() {
        let mut env = PointMass::hard_exploration();
        let mut obs = [0.0f32; 2];
        env.reset(None, &mut obs);
        assert_eq!(obs, [0.0, 0.0]);
        // Along the bottom wall to the right-hand distractor: 0.1 once x > 5.95.
        let mut rewards = vec![];
        for _ in 0..7 {
            rewards.push(env.step(&[1.0, 0.0], &mut obs).reward);
        }
        assert_eq!(obs, [6.0, 0.0]);
        assert_eq!(rewards, vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.1]);
        // Up the right wall to the goal.
        for _ in 0..6 {
            env.step(&[0.0, 1.0], &mut obs);
        }
        assert_eq!(obs, [6.0, 6.0]);
        assert_eq!(env.step(&[0.0, 0.0], &mut obs).reward, 1.0);
        assert_eq!(env.task_reward([0.01, 5.99]), 0.1);
        assert_eq!(env.task_reward([5.95, 6.0]), 0.0, "strict inequality");
        assert_eq!(env.task_reward([3.0, 3.0]), 0.0);
    }

    #[test]
    fn actions_are_clipped_and_the_room_is_a_box() {
        let mut env = PointMass::new("point-mass-room4", 4.0, PointTask::Free);
        let mut obs = [0.0f32; 2];
        env.reset(Some(1), &mut obs);
        env.step(&[5.0, -3.0], &mut obs);
        assert_eq!(obs, [1.0, 0.0]);
        for t in 2..=HORIZON {
            let s = env.step(&[1.0, 1.0], &mut obs);
            assert_eq!(s.reward, 0.0);
            assert_eq!(s.truncated, t == HORIZON);
        }
        assert_eq!(obs, [4.0, 4.0]);
    }
}
