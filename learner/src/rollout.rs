//! On-policy data: one rollout of one policy version, laid out trajectory
//! by trajectory, and generalised advantage estimation over it.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::DMatrix;
use saferl_core::nn::reshape;
use saferl_wire::TransitionBatch;

/// Transitions of one policy version, column b = transition b, ordered by
/// (actor, episode, step): every trajectory segment is contiguous and ends
/// where `segment_end` is set (the episode ended, or the rollout cut it).
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    pub obs: DMatrix<f32>,
    pub action: DMatrix<f32>,
    pub next_obs: DMatrix<f32>,
    pub reward: Vec<f32>,
    pub cost: Vec<f32>,
    /// 1.0 where the MDP ended (no bootstrap), else 0.0.
    pub terminated: Vec<f32>,
    pub segment_end: Vec<bool>,
    /// Where a segment's first transition is its episode's first (no
    /// transition of that episode came before this rollout).
    pub episode_start: Vec<bool>,
    /// Where the episode ended (terminated or truncated).
    pub episode_end: Vec<bool>,
    /// log pi_b(a|s) as the actor drew the action (NaN where the actor's
    /// policy has no density: LBPO's noisy deterministic one).
    pub behaviour_logp: Vec<f32>,
}

/// One whole episode of a rollout: the columns `start..end`.
pub type EpisodeRange = std::ops::Range<usize>;

impl Rollout {
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Lay out `batches` (each an actor's): sorted by actor and sequence
    /// number, then grouped by episode, so the order never depends on how
    /// the actors' batches interleaved on the way in. `earlier` holds the
    /// (actor, episode) pairs that had transitions before these batches.
    pub fn assemble(&mut self, batches: &mut [TransitionBatch], earlier: &BTreeSet<(u32, u64)>) {
        batches.sort_by_key(|b| (b.actor, b.seq));
        let mut rows: BTreeMap<(u32, u64), Vec<(usize, usize)>> = BTreeMap::new();
        for (bi, b) in batches.iter().enumerate() {
            for (i, &episode) in b.episode.iter().enumerate() {
                rows.entry((b.actor, episode)).or_default().push((bi, i));
            }
        }
        let n: usize = rows.values().map(Vec::len).sum();
        let (od, ad) = batches.first().map_or((0, 0), |b| (b.obs_dim, b.act_dim));
        reshape(&mut self.obs, od, n);
        reshape(&mut self.action, ad, n);
        reshape(&mut self.next_obs, od, n);
        self.reward.clear();
        self.cost.clear();
        self.terminated.clear();
        self.segment_end.clear();
        self.episode_start.clear();
        self.episode_end.clear();
        self.behaviour_logp.clear();
        let mut col = 0;
        for (key, segment) in &rows {
            for (k, &(bi, i)) in segment.iter().enumerate() {
                let b = &batches[bi];
                let copy = |dst: &mut DMatrix<f32>, src: &[f32], d: usize| {
                    dst.as_mut_slice()[col * d..(col + 1) * d]
                        .copy_from_slice(&src[i * d..(i + 1) * d]);
                };
                copy(&mut self.obs, &b.obs, od);
                copy(&mut self.action, &b.action, ad);
                copy(&mut self.next_obs, &b.next_obs, od);
                self.reward.push(b.reward[i]);
                self.cost.push(b.cost[i]);
                self.terminated.push(b.terminated[i] as u8 as f32);
                self.segment_end.push(k + 1 == segment.len());
                self.episode_start.push(k == 0 && !earlier.contains(key));
                self.episode_end.push(b.terminated[i] || b.truncated[i]);
                let logp = b.behaviour_logp.get(i).copied().unwrap_or(f32::NAN);
                self.behaviour_logp.push(logp);
                col += 1;
            }
        }
    }

    /// The mean cost of the rollout's whole episodes, each discounted by
    /// `gamma` from its start (1: summed, as Safety Gym's limit counts it),
    /// and their mean length; `None` without a whole episode.
    pub fn episode_cost(&self, gamma: f64) -> Option<(f64, f64)> {
        let episodes = self.whole_episodes();
        if episodes.is_empty() {
            return None;
        }
        let mut total = 0.0f64;
        for e in &episodes {
            let mut discount = 1.0f64;
            for t in e.clone() {
                total += discount * self.cost[t] as f64;
                discount *= gamma;
            }
        }
        let n = episodes.len() as f64;
        let steps: usize = episodes.iter().map(|e| e.len()).sum();
        Some((total / n, steps as f64 / n))
    }

    /// The episodes that lie wholly inside this rollout, in column order.
    pub fn whole_episodes(&self) -> Vec<EpisodeRange> {
        let mut out = Vec::new();
        let mut start = None;
        for t in 0..self.len() {
            if t == 0 || self.segment_end[t - 1] {
                start = self.episode_start[t].then_some(t);
            }
            if self.segment_end[t] {
                if let (Some(s), true) = (start, self.episode_end[t]) {
                    out.push(s..t + 1);
                }
                start = None;
            }
        }
        out
    }
}

/// Advantages over a whole rollout, centred, and scaled to unit standard
/// deviation when `scale` (safety-starter-agents: reward advantages
/// standardised, cost advantages only centred).
pub fn standardised(x: &[f32], scale: bool) -> Vec<f32> {
    let n = x.len().max(1) as f64;
    let m = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let sd = match scale {
        true => (x.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n).sqrt() + 1e-8,
        false => 1.0,
    };
    x.iter().map(|&v| ((v as f64 - m) / sd) as f32).collect()
}

/// Generalised advantage estimation (Schulman et al. 2016) of a signal
/// (reward or cost) over a rollout: with `value` V(s_t) and `next_value`
/// V(s_{t+1}) per transition,
/// delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t),
/// A_t = delta_t + gamma lambda A_{t+1} within a segment (0 after its end).
/// Writes the advantages and the value targets A_t + V(s_t).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    signal: &[f32],
    value: &[f32],
    next_value: &[f32],
    terminated: &[f32],
    segment_end: &[bool],
    gamma: f32,
    lambda: f32,
    advantage: &mut Vec<f32>,
    target: &mut Vec<f32>,
) {
    let n = signal.len();
    advantage.resize(n, 0.0);
    target.resize(n, 0.0);
    let mut next_adv = 0.0f32;
    for t in (0..n).rev() {
        if segment_end[t] {
            next_adv = 0.0;
        }
        let delta = signal[t] + gamma * (1.0 - terminated[t]) * next_value[t] - value[t];
        next_adv = delta + gamma * lambda * next_adv;
        advantage[t] = next_adv;
        target[t] = next_adv + value[t];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_with_lambda_one_is_the_discounted_return_minus_the_value() {
        // One segment of 3 that terminates: A_t = sum_k gamma^k r_{t+k} - V(s_t).
        let (r, v) = ([1.0f32, 2.0, 3.0], [0.5f32, -1.0, 2.0]);
        let next_v = [v[1], v[2], 9.0]; // the last is ignored: terminated
        let (mut a, mut y) = (Vec::new(), Vec::new());
        let g = 0.9f32;
        gae(
            &r,
            &v,
            &next_v,
            &[0.0, 0.0, 1.0],
            &[false, false, true],
            g,
            1.0,
            &mut a,
            &mut y,
        );
        let returns = [1.0 + g * 2.0 + g * g * 3.0, 2.0 + g * 3.0, 3.0];
        for t in 0..3 {
            assert!((a[t] - (returns[t] - v[t])).abs() < 1e-5, "{a:?}");
            assert!((y[t] - returns[t]).abs() < 1e-5);
        }
    }

    #[test]
    fn gae_with_lambda_zero_is_the_td_error_and_segments_do_not_leak() {
        // Two segments: [0, 1] cut by the rollout (bootstraps), [2] terminated.
        let (r, v, next_v) = ([1.0f32, 1.0, 5.0], [0.0f32, 0.3, 0.7], [0.3f32, 0.9, 4.0]);
        let (mut a, mut y) = (Vec::new(), Vec::new());
        let (g, l) = (0.99f32, 0.0f32);
        gae(
            &r,
            &v,
            &next_v,
            &[0.0, 0.0, 1.0],
            &[false, true, true],
            g,
            l,
            &mut a,
            &mut y,
        );
        assert!((a[0] - (1.0 + g * 0.3 - 0.0)).abs() < 1e-6);
        assert!((a[1] - (1.0 + g * 0.9 - 0.3)).abs() < 1e-6);
        assert!((a[2] - (5.0 - 0.7)).abs() < 1e-6);
        // lambda = 0.5: the cut segment mixes, the terminated one does not see it.
        gae(
            &r,
            &v,
            &next_v,
            &[0.0, 0.0, 1.0],
            &[false, true, true],
            g,
            0.5,
            &mut a,
            &mut y,
        );
        let d1 = 1.0 + g * 0.9 - 0.3;
        let d0 = 1.0 + g * 0.3;
        assert!((a[1] - d1).abs() < 1e-6);
        assert!((a[0] - (d0 + g * 0.5 * d1)).abs() < 1e-6);
        assert!((a[2] - 4.3).abs() < 1e-6);
    }

    fn batch(actor: u32, seq: u64, episodes: &[u64], tag: f32) -> TransitionBatch {
        ended(actor, seq, episodes, tag, &[])
    }

    /// A batch whose episodes in `ends` end (truncated) at their transition here.
    fn ended(actor: u32, seq: u64, episodes: &[u64], tag: f32, ends: &[u64]) -> TransitionBatch {
        let mut b = TransitionBatch::new(actor, 1, 1);
        b.seq = seq;
        for (k, &e) in episodes.iter().enumerate() {
            let x = tag + k as f32;
            let end = ends.contains(&e);
            b.push(&[x], &[0.0], x, 0.0, &[x + 0.5], false, end, e, 1);
            b.behaviour_logp.push(-x);
        }
        b
    }

    #[test]
    fn whole_episodes_start_and_end_inside_the_rollout() {
        // Actor 0: episode 0 began before (earlier), ends in seq 1; episode
        // 1 runs whole; episode 2 is cut by the rollout. Actor 1: episode 0
        // whole, truncated at its third step.
        let mut batches = vec![
            ended(0, 0, &[0, 1], 0.0, &[]),
            ended(0, 1, &[0, 1, 2], 10.0, &[0, 1]),
            ended(1, 0, &[0, 0], 20.0, &[]),
            ended(1, 1, &[0], 30.0, &[0]),
        ];
        let earlier = BTreeSet::from([(0u32, 0u64)]);
        let mut r = Rollout::default();
        r.assemble(&mut batches, &earlier);
        // Columns: a0e0 [0, 10], a0e1 [1, 11], a0e2 [12], a1e0 [20, 21, 30].
        assert_eq!(r.reward, [0.0, 10.0, 1.0, 11.0, 12.0, 20.0, 21.0, 30.0]);
        assert_eq!(
            r.episode_start,
            [false, false, true, false, true, true, false, false]
        );
        assert_eq!(r.whole_episodes(), vec![2..4, 5..8]);
    }

    #[test]
    fn assembly_orders_by_actor_and_episode_whatever_the_arrival() {
        // Two envs of actor 0 interleave episodes 0 and 1; actor 1 has one.
        let make = || {
            vec![
                batch(1, 0, &[0, 0], 100.0),
                batch(0, 1, &[0, 1], 20.0),
                batch(0, 0, &[0, 1], 10.0),
            ]
        };
        let mut r = Rollout::default();
        r.assemble(&mut make(), &BTreeSet::new());
        assert_eq!(r.reward, [10.0, 20.0, 11.0, 21.0, 100.0, 101.0]);
        assert_eq!(r.segment_end, [false, true, false, true, false, true]);
        assert_eq!(r.behaviour_logp[0], -10.0);
        assert_eq!(r.next_obs[(0, 3)], 21.5);
        let mut reversed = make();
        reversed.reverse();
        let mut r2 = Rollout::default();
        r2.assemble(&mut reversed, &BTreeSet::new());
        assert_eq!(r.reward, r2.reward);
        assert_eq!(r.obs, r2.obs);
    }
}
