//! Environment throughput, measured the way `scripts/bench_gym_envs.py`
//! measures gymnasium's MuJoCo environments: one core, uniform-random
//! actions generated before timing, resets included.

use std::time::Instant;

use saferl_num::rng::Rng;

use crate::{make, scale_action, VecEnv};

/// The outcome of one throughput measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvBench {
    pub name: String,
    /// Copies stepped together (1: a single environment stepped directly).
    pub n_vec: usize,
    /// Environment steps taken, all copies together.
    pub steps: u64,
    /// Episodes that ended during the measurement.
    pub episodes: u64,
    pub wall_s: f64,
    pub steps_per_s: f64,
}

/// Step `name` for `steps` environment steps (all copies together) with
/// pre-generated uniform-random actions, resetting finished episodes, and
/// time it. `n_vec == 1` steps one environment directly; `n_vec > 1` steps a
/// [`VecEnv`] of that many copies. The caller pins the thread if it wants
/// one core; nothing here spawns threads.
pub fn steps_per_s(name: &str, steps: u64, seed: u64, n_vec: usize) -> Result<EnvBench, String> {
    if steps == 0 || n_vec == 0 {
        return Err("steps and n_vec must be positive".into());
    }
    let probe = make(name)?;
    let spec = probe.spec().clone();
    drop(probe);
    let ad = spec.act_dim;
    let rounds = steps.div_ceil(n_vec as u64) as usize;
    let mut rng = Rng::derive(seed, 0xBE4C);
    let unit: Vec<f32> = (0..rounds * n_vec * ad)
        .map(|_| rng.uniform_f32(-1.0, 1.0))
        .collect();

    let (wall_s, episodes) = if n_vec == 1 {
        let mut env = make(name)?;
        let mut obs = vec![0.0; spec.obs_dim];
        let mut act = vec![0.0; ad];
        env.reset(Some(seed), &mut obs);
        let mut episodes = 0;
        let t0 = Instant::now();
        for a in unit.chunks_exact(ad) {
            scale_action(a, &spec.act_low, &spec.act_high, &mut act);
            let s = env.step(&act, &mut obs);
            if s.terminated || s.truncated {
                env.reset(None, &mut obs);
                episodes += 1;
            }
        }
        (t0.elapsed().as_secs_f64(), episodes)
    } else {
        let mut venv = VecEnv::new(name, n_vec, seed)?;
        let mut episodes = 0;
        let t0 = Instant::now();
        for a in unit.chunks_exact(n_vec * ad) {
            episodes += venv
                .step_unit(a)
                .iter()
                .filter(|r| r.finished.is_some())
                .count() as u64;
        }
        (t0.elapsed().as_secs_f64(), episodes)
    };
    let taken = (rounds * n_vec) as u64;
    Ok(EnvBench {
        name: name.to_string(),
        n_vec,
        steps: taken,
        episodes,
        wall_s,
        steps_per_s: taken as f64 / wall_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measures_every_step_and_counts_episodes() {
        let b = steps_per_s("pendulum", 1000, 1, 1).unwrap();
        assert_eq!((b.steps, b.episodes), (1000, 5));
        assert!(b.steps_per_s > 0.0);
        let v = steps_per_s("pendulum", 1000, 1, 4).unwrap();
        assert_eq!((v.steps, v.episodes), (1000, 4));
        assert!(steps_per_s("nope", 10, 0, 1).is_err());
    }
}
