//! Deterministic evaluation of a policy: seeded episodes, mean actions.

use saferl_core::planning::Act;
use saferl_core::rng::Rng;
use saferl_envs::{scale_action, Env};
use serde::Serialize;

/// Evaluation episodes use seeds from this stream, apart from training's.
pub const EVAL_STREAM: u64 = 0xE7A1;

#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalResult {
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
    pub lengths: Vec<u64>,
}

fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

impl EvalResult {
    pub fn return_mean(&self) -> f64 {
        mean(&self.returns)
    }
    /// Population standard deviation (numpy's default, as SB3 reports).
    pub fn return_std(&self) -> f64 {
        let m = self.return_mean();
        mean(
            &self
                .returns
                .iter()
                .map(|r| (r - m).powi(2))
                .collect::<Vec<_>>(),
        )
        .sqrt()
    }
    pub fn cost_mean(&self) -> f64 {
        mean(&self.costs)
    }
}

/// Run `episodes` episodes with deterministic actions (a policy network, or
/// the planner with the policy as fallback). Episode k is reset with a seed
/// derived from (`seed`, k), so an evaluation is reproducible.
pub fn evaluate(env: &mut dyn Env, policy: &mut dyn Act, episodes: usize, seed: u64) -> EvalResult {
    let spec = env.spec().clone();
    let mut obs = vec![0.0f32; spec.obs_dim];
    let mut unit = vec![0.0f32; spec.act_dim];
    let mut action = vec![0.0f32; spec.act_dim];
    let mut result = EvalResult::default();
    for k in 0..episodes {
        env.reset(
            Some(Rng::derive(seed ^ EVAL_STREAM, k as u64).next_u64()),
            &mut obs,
        );
        policy.begin_episode();
        let (mut ret, mut cost, mut len) = (0.0, 0.0, 0);
        loop {
            policy.act(&obs, &mut unit);
            scale_action(&unit, &spec.act_low, &spec.act_high, &mut action);
            let s = env.step(&action, &mut obs);
            ret += s.reward as f64;
            cost += s.cost as f64;
            len += 1;
            if s.terminated || s.truncated {
                break;
            }
        }
        result.returns.push(ret);
        result.costs.push(cost);
        result.lengths.push(len);
    }
    result
}
