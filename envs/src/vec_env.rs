//! N copies of one environment stepped together, with automatic reset.

use saferl_num::rng::Rng;

use crate::{make_repeated, scale_action, Env, EnvSpec, Step};

/// Per-copy outcome of one vectorised step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VecStep {
    pub step: Step,
    /// The id of the episode this transition belongs to.
    pub episode: u64,
    /// Set when the episode ended on this step: (return, cost, length).
    pub finished: Option<(f64, f64, u64)>,
}

/// N copies of an environment. Every episode gets an id (copy i starts
/// episode i; each later one the next free id) and is reset with a seed
/// keyed by (seed, id): an episode's start depends on its id alone, so a
/// vector started at episode k ([`VecEnv::start_at`]) goes on exactly as
/// one that got there by stepping.
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    spec: EnvSpec,
    /// Current observations, copy-major: `obs[i*obs_dim..]`.
    obs: Vec<f32>,
    /// The observation each step produced, before any automatic reset.
    next_obs: Vec<f32>,
    results: Vec<VecStep>,
    scaled: Vec<f32>,
    episode: Vec<u64>,
    ep_return: Vec<f64>,
    ep_cost: Vec<f64>,
    ep_len: Vec<u64>,
    next_episode_id: u64,
    seed: u64,
}

impl VecEnv {
    pub fn new(name: &str, n: usize, seed: u64) -> Result<Self, String> {
        Self::repeated(name, 1, n, seed)
    }

    /// `n` copies with every action repeated `action_repeat` times.
    pub fn repeated(name: &str, action_repeat: usize, n: usize, seed: u64) -> Result<Self, String> {
        if n == 0 {
            return Err("a vector of environments needs at least one copy".into());
        }
        let envs = (0..n)
            .map(|_| make_repeated(name, action_repeat))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self::from_envs(envs, seed))
    }

    pub fn from_envs(envs: Vec<Box<dyn Env>>, seed: u64) -> Self {
        let spec = envs[0].spec().clone();
        let (n, od) = (envs.len(), spec.obs_dim);
        let obs = vec![0.0; n * od];
        let mut v = VecEnv {
            spec,
            next_obs: obs.clone(),
            obs,
            results: vec![VecStep::default(); n],
            scaled: vec![0.0; spec_act(&envs)],
            episode: (0..n as u64).collect(),
            ep_return: vec![0.0; n],
            ep_cost: vec![0.0; n],
            ep_len: vec![0; n],
            next_episode_id: n as u64,
            envs,
            seed,
        };
        v.start_at(0);
        v
    }

    /// Reset every copy into a new episode: ids `first`, `first + 1`, ...
    pub fn start_at(&mut self, first: u64) {
        let od = self.spec.obs_dim;
        for i in 0..self.envs.len() {
            let id = first + i as u64;
            self.envs[i].reset(
                Some(episode_seed(self.seed, id)),
                &mut self.obs[i * od..(i + 1) * od],
            );
            self.episode[i] = id;
            self.ep_return[i] = 0.0;
            self.ep_cost[i] = 0.0;
            self.ep_len[i] = 0;
        }
        self.next_obs.copy_from_slice(&self.obs);
        self.next_episode_id = first + self.envs.len() as u64;
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    /// Current observations (after automatic resets).
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }
    /// The observations the last step produced (before automatic resets):
    /// the `next_obs` of its transitions.
    pub fn next_obs(&self) -> &[f32] {
        &self.next_obs
    }
    /// The per-copy outcomes of the last step.
    pub fn results(&self) -> &[VecStep] {
        &self.results
    }
    /// The id of copy i's current episode and the steps it has taken so far.
    pub fn episode_of(&self, i: usize) -> (u64, u64) {
        (self.episode[i], self.ep_len[i])
    }
    pub fn env(&self, i: usize) -> &dyn Env {
        self.envs[i].as_ref()
    }

    /// Step every copy with actions in [-1, 1] (copy-major, `act_dim` each).
    /// Copies whose episode ended are reset; `obs()` then holds their first
    /// observation while `next_obs()` holds the final one.
    pub fn step_unit(&mut self, unit_actions: &[f32]) -> &[VecStep] {
        self.step_all(unit_actions, true)
    }

    /// [`VecEnv::step_unit`] with actions in the environment's own bounds
    /// (each environment clips them there), as Gymnasium's spaces give them.
    pub fn step(&mut self, actions: &[f32]) -> &[VecStep] {
        self.step_all(actions, false)
    }

    /// Reset every copy into the next fresh episodes (Gymnasium's reset
    /// without a seed: the episodes go on from where the vector is).
    pub fn restart(&mut self) {
        self.start_at(self.next_episode_id);
    }

    /// Start over with a new seed: every copy reset into episodes 0, 1, ...
    /// of `seed`, as a vector made with it starts.
    pub fn reseed(&mut self, seed: u64) {
        self.seed = seed;
        self.start_at(0);
    }

    fn step_all(&mut self, actions: &[f32], unit: bool) -> &[VecStep] {
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        assert_eq!(actions.len(), self.envs.len() * ad, "one action per copy");
        for (i, env) in self.envs.iter_mut().enumerate() {
            let action = &actions[i * ad..(i + 1) * ad];
            let next = &mut self.next_obs[i * od..(i + 1) * od];
            let step = if unit {
                scale_action(
                    action,
                    &self.spec.act_low,
                    &self.spec.act_high,
                    &mut self.scaled,
                );
                env.step(&self.scaled, next)
            } else {
                env.step(action, next)
            };
            self.ep_return[i] += step.reward as f64;
            self.ep_cost[i] += step.cost as f64;
            self.ep_len[i] += 1;
            let mut result = VecStep {
                step,
                episode: self.episode[i],
                finished: None,
            };
            let cur = &mut self.obs[i * od..(i + 1) * od];
            if step.terminated || step.truncated {
                result.finished = Some((self.ep_return[i], self.ep_cost[i], self.ep_len[i]));
                env.reset(Some(episode_seed(self.seed, self.next_episode_id)), cur);
                self.episode[i] = self.next_episode_id;
                self.next_episode_id += 1;
                self.ep_return[i] = 0.0;
                self.ep_cost[i] = 0.0;
                self.ep_len[i] = 0;
            } else {
                cur.copy_from_slice(next);
            }
            self.results[i] = result;
        }
        &self.results
    }
}

fn episode_seed(seed: u64, episode: u64) -> u64 {
    Rng::keyed(seed, &[episode]).next_u64()
}

fn spec_act(envs: &[Box<dyn Env>]) -> usize {
    envs[0].spec().act_dim
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resets_automatically_and_reports_episodes() {
        let mut v = VecEnv::new("pendulum", 3, 5).unwrap();
        let mut finished = 0;
        for t in 1..=400 {
            let res = v.step_unit(&[0.0, 0.5, -0.5]).to_vec();
            for r in &res {
                if let Some((_, _, len)) = r.finished {
                    assert_eq!(len, 200);
                    assert_eq!(t % 200, 0);
                    finished += 1;
                }
            }
        }
        assert_eq!(finished, 6);
        // Distinct copies start differently; same seed reproduces.
        let a = VecEnv::new("pendulum", 2, 1).unwrap();
        let b = VecEnv::new("pendulum", 2, 1).unwrap();
        assert_eq!(a.obs(), b.obs());
        assert_ne!(a.obs()[..3], a.obs()[3..]);
    }

    /// Actions in the bounds step as their unit-box images do; a reseeded
    /// vector starts as a new one.
    #[test]
    fn bounded_actions_and_reseeding() {
        let mut unit = VecEnv::new("inverted-pendulum", 2, 4).unwrap();
        let mut bounded = VecEnv::new("inverted-pendulum", 2, 9).unwrap();
        bounded.reseed(4);
        assert_eq!(unit.obs(), bounded.obs());
        let (low, high) = (unit.spec().act_low[0], unit.spec().act_high[0]);
        for t in 0..200 {
            let u = [(t as f32 * 0.1).sin(), -0.5];
            let a = [
                low + 0.5 * (u[0] + 1.0) * (high - low),
                low + 0.25 * (high - low),
            ];
            let x = unit.step_unit(&u).to_vec();
            assert_eq!(x, bounded.step(&a).to_vec());
            assert_eq!(unit.obs(), bounded.obs());
        }
    }

    /// A vector started at episode k steps exactly as one that got there.
    #[test]
    fn starting_at_an_episode_matches_stepping_there() {
        let mut stepped = VecEnv::new("pendulum", 2, 7).unwrap();
        for _ in 0..400 {
            stepped.step_unit(&[0.3, -0.3]);
        }
        let mut started = VecEnv::new("pendulum", 2, 7).unwrap();
        started.start_at(4);
        assert_eq!(stepped.obs(), started.obs());
        for _ in 0..250 {
            let a = stepped.step_unit(&[0.1, 0.2]).to_vec();
            let b = started.step_unit(&[0.1, 0.2]).to_vec();
            assert_eq!(a, b);
            assert_eq!(stepped.obs(), started.obs());
        }
    }
}
