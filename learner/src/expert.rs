//! The expert's data for inverse RL and imitation: the states its episodes
//! visit, read from an expert recording (`saferl expert`).

use std::collections::BTreeMap;

use saferl_core::rng::Rng;
use saferl_wire::TransitionBatch;

pub struct Expert {
    pub obs_dim: usize,
    /// Every visited state s_1..s_T of every episode, row-major, episode after episode.
    states: Vec<f32>,
    /// Episode k's states are rows `starts[k]..starts[k + 1]`.
    starts: Vec<usize>,
}

impl Expert {
    /// The episodes of `batches` (by actor and episode id, in order), the
    /// next states of their transitions; only the first `max` episodes if given.
    pub fn from_batches(batches: &[TransitionBatch], max: Option<usize>) -> Result<Self, String> {
        let obs_dim = batches
            .first()
            .map(|b| b.obs_dim)
            .ok_or("the expert recording holds no transitions")?;
        let mut episodes: BTreeMap<(u32, u64), Vec<f32>> = BTreeMap::new();
        for b in batches {
            if b.obs_dim != obs_dim {
                return Err(format!(
                    "expert transitions disagree on obs_dim ({} and {obs_dim})",
                    b.obs_dim
                ));
            }
            for (i, &e) in b.episode.iter().enumerate() {
                episodes
                    .entry((b.actor, e))
                    .or_default()
                    .extend_from_slice(&b.next_obs[i * obs_dim..(i + 1) * obs_dim]);
            }
        }
        let take = max.unwrap_or(usize::MAX);
        if take == 0 {
            return Err("config key `expert.trajectories`: must be at least 1".into());
        }
        let mut states = Vec::new();
        let mut starts = vec![0];
        for s in episodes.into_values().take(take) {
            states.extend_from_slice(&s);
            starts.push(states.len() / obs_dim);
        }
        Ok(Expert {
            obs_dim,
            states,
            starts,
        })
    }

    pub fn episodes(&self) -> usize {
        self.starts.len() - 1
    }

    pub fn num_states(&self) -> usize {
        self.states.len() / self.obs_dim
    }

    /// Every state of every episode, row-major.
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// Episode `k`'s states, row-major.
    pub fn episode(&self, k: usize) -> &[f32] {
        &self.states[self.starts[k] * self.obs_dim..self.starts[k + 1] * self.obs_dim]
    }

    /// One state drawn uniformly from all the expert's states.
    pub fn sample_state(&self, rng: &mut Rng) -> &[f32] {
        let i = rng.below(self.num_states() as u64) as usize;
        &self.states[i * self.obs_dim..(i + 1) * self.obs_dim]
    }
}
