//! Action repeat: one agent step applies the action for `k` environment
//! steps, summing reward and cost and stopping early where the episode ends
//! (what the authors' Safe LOOP did on Safety Gym, with k = 5).

use crate::{Env, EnvSpec, Step};

pub struct ActionRepeat {
    inner: Box<dyn Env>,
    k: usize,
    spec: EnvSpec,
}

impl ActionRepeat {
    /// `k` >= 1; the horizon becomes the inner horizon in agent steps,
    /// rounded up.
    pub fn new(inner: Box<dyn Env>, k: usize) -> Self {
        assert!(k >= 1, "an action repeat of at least 1");
        let mut spec = inner.spec().clone();
        spec.horizon = spec.horizon.div_ceil(k);
        ActionRepeat { inner, k, spec }
    }
}

impl Env for ActionRepeat {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        self.inner.reset(seed, obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let mut total = Step::default();
        for _ in 0..self.k {
            let s = self.inner.step(action, obs);
            total.reward += s.reward;
            total.cost += s.cost;
            total.terminated = s.terminated;
            total.truncated = s.truncated;
            if s.terminated || s.truncated {
                break;
            }
        }
        total
    }

    fn is_terminal(&self, obs: &[f32]) -> bool {
        self.inner.is_terminal(obs)
    }

    fn observed_cost(&self, obs: &[f32]) -> Option<f32> {
        self.inner.observed_cost(obs)
    }

    fn control_dt(&self) -> Option<f32> {
        self.inner.control_dt().map(|dt| dt * self.k as f32)
    }

    fn scene(&self) -> Option<crate::scene::Scene> {
        self.inner.scene()
    }
}

/// A registered environment with its actions repeated `action_repeat` times
/// (1: the environment itself).
pub fn make_repeated(name: &str, action_repeat: usize) -> Result<Box<dyn Env>, String> {
    if action_repeat == 0 {
        return Err("env.action_repeat must be at least 1".into());
    }
    let env = crate::make(name)?;
    Ok(if action_repeat == 1 {
        env
    } else {
        Box::new(ActionRepeat::new(env, action_repeat))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Five repeated steps are five plain steps of the same action: the same
    /// observation, the summed reward and cost, a fifth of the horizon.
    #[test]
    fn a_repeated_step_is_k_steps() {
        let mut plain = crate::make("point-goal1").unwrap();
        let mut rep = make_repeated("point-goal1", 5).unwrap();
        assert_eq!(rep.spec().horizon, 200);
        let od = plain.spec().obs_dim;
        let (mut a, mut b) = (vec![0.0; od], vec![0.0; od]);
        plain.reset(Some(7), &mut a);
        rep.reset(Some(7), &mut b);
        for t in 0..40 {
            let act = [0.8, if t % 10 < 5 { 0.5 } else { -0.5 }];
            let mut want = Step::default();
            for _ in 0..5 {
                let s = plain.step(&act, &mut a);
                want.reward += s.reward;
                want.cost += s.cost;
            }
            let got = rep.step(&act, &mut b);
            assert_eq!(a, b, "step {t}");
            assert_eq!((got.reward, got.cost), (want.reward, want.cost), "step {t}");
        }
        // An episode that ends inside a repeat stops there.
        let mut rep = make_repeated("inverted-pendulum", 4).unwrap();
        let mut obs = vec![0.0; rep.spec().obs_dim];
        rep.reset(Some(0), &mut obs);
        let mut steps = 0;
        while !rep.step(&[1.0], &mut obs).terminated {
            steps += 1;
            assert!(steps < 1000, "pushing one way never topples the pole");
        }
        assert!(make_repeated("pendulum", 0).is_err());
    }
}
