//! What training itself did, episode by episode: the safe methods are
//! judged on the policies that acted while they learnt (thesis Table 4.1),
//! not only on evaluations.

use std::collections::BTreeMap;

use serde::Serialize;

/// The episodes of a run, by the policy version that finished them.
#[derive(Clone, Debug, Default)]
pub struct TrainingEpisodes {
    /// version -> (episodes, summed return, summed cost)
    by_version: BTreeMap<u64, (u64, f64, f64)>,
}

/// Over training: every episode's mean return and cost, and the fraction of
/// policy versions (iterations) whose mean episode cost exceeded the limit.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct TrainingSummary {
    pub episodes: u64,
    pub return_mean: f64,
    pub cost_mean: f64,
    /// Policy versions that finished at least one episode.
    pub iterations: u64,
    pub cost_limit: Option<f64>,
    /// Unsafe iterations over iterations; `None` without a limit.
    pub unsafe_fraction: Option<f64>,
}

impl TrainingEpisodes {
    pub fn add(&mut self, version: u64, ret: f64, cost: f64) {
        let e = self.by_version.entry(version).or_default();
        e.0 += 1;
        e.1 += ret;
        e.2 += cost;
    }

    /// Each policy version's mean episode cost, in version order.
    pub fn mean_costs(&self) -> impl Iterator<Item = (u64, f64)> + '_ {
        self.by_version
            .iter()
            .map(|(&v, &(k, _, c))| (v, c / k as f64))
    }

    pub fn summary(&self, cost_limit: Option<f64>) -> TrainingSummary {
        let (mut n, mut ret, mut cost, mut unsafe_versions) = (0u64, 0.0, 0.0, 0u64);
        for &(k, r, c) in self.by_version.values() {
            n += k;
            ret += r;
            cost += c;
            if cost_limit.is_some_and(|d| c / k as f64 > d) {
                unsafe_versions += 1;
            }
        }
        let iterations = self.by_version.len() as u64;
        TrainingSummary {
            episodes: n,
            return_mean: if n > 0 { ret / n as f64 } else { 0.0 },
            cost_mean: if n > 0 { cost / n as f64 } else { 0.0 },
            iterations,
            cost_limit,
            unsafe_fraction: cost_limit
                .filter(|_| iterations > 0)
                .map(|_| unsafe_versions as f64 / iterations as f64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_iteration_is_unsafe_when_its_mean_episode_cost_exceeds_the_limit() {
        let mut t = TrainingEpisodes::default();
        // v1: costs 10, 30 (mean 20, safe at 25); v2: 30 (unsafe); v3: 25 (at the limit: safe).
        t.add(1, 1.0, 10.0);
        t.add(1, 3.0, 30.0);
        t.add(2, 5.0, 30.0);
        t.add(3, 7.0, 25.0);
        let s = t.summary(Some(25.0));
        assert_eq!(s.episodes, 4);
        assert_eq!(s.iterations, 3);
        assert_eq!(s.return_mean, 4.0);
        assert_eq!(s.cost_mean, 23.75);
        assert_eq!(s.unsafe_fraction, Some(1.0 / 3.0));
        let means: Vec<(u64, f64)> = t.mean_costs().collect();
        assert_eq!(means, [(1, 20.0), (2, 30.0), (3, 25.0)]);
        assert_eq!(t.summary(None).unsafe_fraction, None);
        assert_eq!(
            TrainingEpisodes::default()
                .summary(Some(1.0))
                .unsafe_fraction,
            None
        );
    }
}
