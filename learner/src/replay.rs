//! Replay buffer: a ring of transitions stored as a struct of arrays.

use nalgebra::DMatrix;
use saferl_core::nn::reshape;
use saferl_core::rng::Rng;
use saferl_wire::TransitionBatch;

/// A sampled minibatch, column b = transition b (the networks' layout).
#[derive(Clone, Debug)]
pub struct Batch {
    pub obs: DMatrix<f32>,
    pub action: DMatrix<f32>,
    pub reward: Vec<f32>,
    pub cost: Vec<f32>,
    pub next_obs: DMatrix<f32>,
    /// 1.0 where the transition ended the MDP (no bootstrap), else 0.0.
    pub terminated: Vec<f32>,
}

impl Batch {
    pub fn new() -> Self {
        Batch {
            obs: DMatrix::zeros(0, 0),
            action: DMatrix::zeros(0, 0),
            reward: Vec::new(),
            cost: Vec::new(),
            next_obs: DMatrix::zeros(0, 0),
            terminated: Vec::new(),
        }
    }
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
}

impl Default for Batch {
    fn default() -> Self {
        Self::new()
    }
}

/// Ring buffer of transitions. Truncation is not stored: a truncated
/// transition bootstraps like any non-terminal one, from its real `next_obs`.
pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    cost: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
}

impl ReplayBuffer {
    /// Storage grows with use up to `capacity`, so a 1e6 default costs nothing up front.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        assert!(capacity > 0);
        ReplayBuffer {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            next: 0,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            cost: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
        }
    }

    /// Every stored transition, for fitting the dynamics ensemble (order is
    /// irrelevant there, so the ring's storage serves as it is).
    pub fn model_data(&self) -> saferl_core::nn::ensemble::ModelData<'_> {
        let (n, od, ad) = (self.len, self.obs_dim, self.act_dim);
        saferl_core::nn::ensemble::ModelData {
            obs: &self.obs[..n * od],
            action: &self.action[..n * ad],
            next_obs: &self.next_obs[..n * od],
            reward: &self.reward[..n],
            cost: &self.cost[..n],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        cost: f32,
        next_obs: &[f32],
        terminated: bool,
    ) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        if self.reward.len() < self.capacity {
            self.obs.extend_from_slice(obs);
            self.action.extend_from_slice(action);
            self.reward.push(reward);
            self.cost.push(cost);
            self.next_obs.extend_from_slice(next_obs);
            self.terminated.push(terminated as u8 as f32);
        } else {
            let i = self.next;
            self.obs[i * od..(i + 1) * od].copy_from_slice(obs);
            self.action[i * ad..(i + 1) * ad].copy_from_slice(action);
            self.reward[i] = reward;
            self.cost[i] = cost;
            self.next_obs[i * od..(i + 1) * od].copy_from_slice(next_obs);
            self.terminated[i] = terminated as u8 as f32;
        }
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Append a validated wire batch (dimensions checked by the caller).
    pub fn extend(&mut self, b: &TransitionBatch) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        for i in 0..b.len() {
            self.push(
                &b.obs[i * od..(i + 1) * od],
                &b.action[i * ad..(i + 1) * ad],
                b.reward[i],
                b.cost[i],
                &b.next_obs[i * od..(i + 1) * od],
                b.terminated[i],
            );
        }
    }

    /// Sample `n` transitions uniformly with replacement into `out`.
    pub fn sample(&self, n: usize, rng: &mut Rng, out: &mut Batch) {
        self.sample_mixed(None, n, rng, out);
    }

    /// As [`Self::sample`], but each transition comes from `other.0` with
    /// probability `other.1` (while it holds any): LOOP's replay
    /// augmentation (thesis 2.5.4, 0.3 from the planner's buffer).
    pub fn sample_mixed(
        &self,
        other: Option<(&ReplayBuffer, f64)>,
        n: usize,
        rng: &mut Rng,
        out: &mut Batch,
    ) {
        assert!(self.len > 0, "sampling an empty buffer");
        let other = other.filter(|(o, p)| o.len > 0 && *p > 0.0);
        if let Some((o, _)) = other {
            assert_eq!((o.obs_dim, o.act_dim), (self.obs_dim, self.act_dim));
        }
        let (od, ad) = (self.obs_dim, self.act_dim);
        reshape(&mut out.obs, od, n);
        reshape(&mut out.action, ad, n);
        reshape(&mut out.next_obs, od, n);
        out.reward.resize(n, 0.0);
        out.cost.resize(n, 0.0);
        out.terminated.resize(n, 0.0);
        let (o, a, no) = (
            out.obs.as_mut_slice(),
            out.action.as_mut_slice(),
            out.next_obs.as_mut_slice(),
        );
        for b in 0..n {
            let src = match other {
                Some((o, p)) if rng.uniform() < p => o,
                _ => self,
            };
            let i = rng.below(src.len as u64) as usize;
            o[b * od..(b + 1) * od].copy_from_slice(&src.obs[i * od..(i + 1) * od]);
            a[b * ad..(b + 1) * ad].copy_from_slice(&src.action[i * ad..(i + 1) * ad]);
            no[b * od..(b + 1) * od].copy_from_slice(&src.next_obs[i * od..(i + 1) * od]);
            out.reward[b] = src.reward[i];
            out.cost[b] = src.cost[i];
            out.terminated[b] = src.terminated[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_overwrites_oldest_and_samples_what_is_stored() {
        let mut r = ReplayBuffer::new(2, 1, 3);
        for i in 0..5 {
            let x = i as f32;
            r.push(&[x, x], &[x], x, 0.0, &[x + 1.0, x + 1.0], i == 4);
        }
        assert_eq!(r.len(), 3);
        // Slots hold transitions 3, 4, 2 (ring order).
        assert_eq!(r.reward, vec![3.0, 4.0, 2.0]);
        let mut b = Batch::new();
        let mut rng = Rng::new(0);
        r.sample(100, &mut rng, &mut b);
        for j in 0..100 {
            let x = b.reward[j];
            assert!([2.0, 3.0, 4.0].contains(&x));
            assert_eq!(b.obs[(0, j)], x);
            assert_eq!(b.action[(0, j)], x);
            assert_eq!(b.next_obs[(1, j)], x + 1.0);
            assert_eq!(b.terminated[j], if x == 4.0 { 1.0 } else { 0.0 });
        }
    }

    #[test]
    fn mixed_sampling_draws_the_asked_share_from_the_other_buffer() {
        let mut real = ReplayBuffer::new(1, 1, 100);
        let mut imagined = ReplayBuffer::new(1, 1, 100);
        for i in 0..50 {
            real.push(&[0.0], &[0.0], 1.0, 0.0, &[0.0], false);
            imagined.push(&[i as f32], &[0.0], -1.0, 0.0, &[0.0], false);
        }
        let mut b = Batch::new();
        let mut rng = Rng::new(3);
        real.sample_mixed(Some((&imagined, 0.3)), 20_000, &mut rng, &mut b);
        let share = b.reward.iter().filter(|&&r| r < 0.0).count() as f64 / 20_000.0;
        // Binomial(20000, 0.3): std 0.0032.
        assert!((share - 0.3).abs() < 0.015, "{share}");
        // An empty other buffer, or p = 0: plain sampling, same random stream.
        let empty = ReplayBuffer::new(1, 1, 10);
        let (mut r1, mut r2) = (Rng::new(9), Rng::new(9));
        let (mut b1, mut b2) = (Batch::new(), Batch::new());
        imagined.sample(64, &mut r1, &mut b1);
        imagined.sample_mixed(Some((&empty, 0.3)), 64, &mut r2, &mut b2);
        assert_eq!(b1.obs, b2.obs);
    }
}
