//! KL divergences between state marginals from samples alone: the
//! Kozachenko-Leonenko k-nearest-neighbour estimator (Wang, Kulkarni and
//! Verdu 2009), f-IRL's metric (thesis section 3.6: k = 3, Chebyshev
//! distance). For n points x_i of p and m points y_j of q in d dimensions,
//!
//!   KL(p || q) ~ (d / n) sum_i ln(nu_k(i) / rho_k(i)) + ln(m / (n - 1)),
//!
//! rho_k(i) the distance from x_i to its k-th nearest neighbour among the
//! other x, nu_k(i) to its k-th nearest among the y. Any norm serves (the
//! ball volumes cancel); the max norm makes the search prunable on one
//! coordinate: points sorted by it, a query walks outwards from its own
//! place and stops on a side once that coordinate alone is farther than the
//! k-th best so far.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum DivergenceError {
    #[error("dimension 0 or a sample set not a whole number of {dim}-d points ({len} numbers)")]
    Shape { dim: usize, len: usize },
    #[error("k = {k} needs more than {k} points of p and at least {k} of q (have {n} and {m})")]
    TooFew { k: usize, n: usize, m: usize },
    #[error("a sample is not finite")]
    NonFinite,
}

/// Distances below this count as this (a repeated point would otherwise
/// give ln 0).
const MIN_DISTANCE: f64 = 1e-12;

/// Points of one sample set, sorted along the coordinate that spreads them most.
struct Sorted<'a> {
    data: &'a [f32],
    dim: usize,
    axis: usize,
    /// Point indices in increasing `axis` coordinate, and those coordinates.
    order: Vec<usize>,
    keys: Vec<f32>,
}

impl<'a> Sorted<'a> {
    fn new(data: &'a [f32], dim: usize, axis: usize) -> Self {
        let n = data.len() / dim;
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| data[a * dim + axis].total_cmp(&data[b * dim + axis]));
        let keys = order.iter().map(|&i| data[i * dim + axis]).collect();
        Sorted {
            data,
            dim,
            axis,
            order,
            keys,
        }
    }

    fn point(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// The Chebyshev distance from `x` to its k-th nearest point here,
    /// leaving out the point of index `skip`.
    fn kth_distance(&self, x: &[f32], k: usize, skip: Option<usize>) -> f64 {
        // The k best so far, ascending.
        let mut best: Vec<f64> = Vec::with_capacity(k + 1);
        let key = x[self.axis];
        let start = self.keys.partition_point(|&v| v < key);
        let (mut lo, mut hi) = (start, start);
        let worst = |best: &Vec<f64>| {
            if best.len() < k {
                f64::INFINITY
            } else {
                best[k - 1]
            }
        };
        loop {
            let gap_lo = (lo > 0).then(|| (key - self.keys[lo - 1]) as f64);
            let gap_hi = (hi < self.keys.len()).then(|| (self.keys[hi] - key) as f64);
            // The nearer side first; stop when neither can beat the k-th best.
            let take_lo = match (gap_lo, gap_hi) {
                (None, None) => break,
                (Some(a), Some(b)) => a <= b,
                (Some(_), None) => true,
                (None, Some(_)) => false,
            };
            let gap = if take_lo { gap_lo } else { gap_hi }.unwrap_or(f64::INFINITY);
            if gap >= worst(&best) {
                break;
            }
            let j = if take_lo {
                lo -= 1;
                self.order[lo]
            } else {
                hi += 1;
                self.order[hi - 1]
            };
            if Some(j) == skip {
                continue;
            }
            let dist = chebyshev(x, self.point(j));
            if dist < worst(&best) {
                let at = best.partition_point(|&b| b <= dist);
                best.insert(at, dist);
                best.truncate(k);
            }
        }
        worst(&best).max(MIN_DISTANCE)
    }
}

fn chebyshev(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max) as f64
}

/// The coordinate along which `data` spreads most (its largest range).
fn widest_axis(data: &[f32], dim: usize) -> usize {
    let mut lo = vec![f32::INFINITY; dim];
    let mut hi = vec![f32::NEG_INFINITY; dim];
    for p in data.chunks_exact(dim) {
        for (c, &v) in p.iter().enumerate() {
            lo[c] = lo[c].min(v);
            hi[c] = hi[c].max(v);
        }
    }
    (0..dim)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0)
}

/// KL(p || q) from points of p and of q (row-major, `dim` numbers each), by
/// the k-nearest-neighbour estimator above.
pub fn knn_kl(p: &[f32], q: &[f32], dim: usize, k: usize) -> Result<f64, DivergenceError> {
    for s in [p, q] {
        if dim == 0 || s.len() % dim != 0 {
            return Err(DivergenceError::Shape { dim, len: s.len() });
        }
        if s.iter().any(|v| !v.is_finite()) {
            return Err(DivergenceError::NonFinite);
        }
    }
    let (n, m) = (p.len() / dim, q.len() / dim);
    if k == 0 || n <= k || m < k {
        return Err(DivergenceError::TooFew { k, n, m });
    }
    let axis = widest_axis(p, dim);
    let own = Sorted::new(p, dim, axis);
    let other = Sorted::new(q, dim, axis);
    let mut sum = 0.0f64;
    for i in 0..n {
        let x = own.point(i);
        let rho = own.kth_distance(x, k, Some(i));
        let nu = other.kth_distance(x, k, None);
        sum += (nu / rho).ln();
    }
    Ok(dim as f64 * sum / n as f64 + (m as f64 / (n as f64 - 1.0)).ln())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// n points of independent normals with these means and deviations.
    fn gaussian(rng: &mut Rng, n: usize, mean: &[f64], std: &[f64]) -> Vec<f32> {
        let mut out = Vec::with_capacity(n * mean.len());
        for _ in 0..n {
            for (m, s) in mean.iter().zip(std) {
                out.push((m + s * rng.normal()) as f32);
            }
        }
        out
    }

    /// KL between diagonal Gaussians, in closed form.
    fn kl_closed(mp: &[f64], sp: &[f64], mq: &[f64], sq: &[f64]) -> f64 {
        (0..mp.len())
            .map(|i| {
                (sq[i] / sp[i]).ln()
                    + (sp[i].powi(2) + (mp[i] - mq[i]).powi(2)) / (2.0 * sq[i].powi(2))
                    - 0.5
            })
            .sum()
    }

    /// The estimator's mean over 8 independent draws of 10,000 points each
    /// side is within 5 % of the closed form, and every draw within 12 %,
    /// for Gaussians in 1 and 2 dimensions whose p is no wider than q. (Its
    /// bias grows with the dimension and where p has the heavier tails:
    /// -15 % for a 0.5 shift in 6 dimensions, -23 % for KL(N(1, 2) || N(0, 1)),
    /// measured with this module and with numpy's brute force alike.)
    #[test]
    fn knn_kl_matches_the_gaussian_closed_form_within_5_percent_at_10k_samples() {
        // (mean of p, std of p, mean of q, std of q), one entry a dimension.
        type Gaussians<'a> = (&'a [f64], &'a [f64], &'a [f64], &'a [f64]);
        let cases: [Gaussians; 7] = [
            (&[0.0], &[1.0], &[1.0], &[1.0]),
            (&[1.0], &[1.0], &[0.0], &[1.0]),
            (&[0.0], &[1.0], &[2.0], &[1.0]),
            (&[0.0], &[1.0], &[1.0], &[2.0]),
            (&[0.0], &[1.0], &[1.0], &[1.3]),
            (&[0.0, 0.0], &[1.0, 0.5], &[0.5, -1.0], &[1.5, 1.0]),
            (&[0.0, 0.0], &[1.0, 1.0], &[1.0, 1.0], &[1.2, 1.2]),
        ];
        for (mp, sp, mq, sq) in cases {
            let exact = kl_closed(mp, sp, mq, sq);
            let draws: Vec<f64> = (0..8)
                .map(|seed| {
                    let mut rng = Rng::new(100 + seed);
                    let p = gaussian(&mut rng, 10_000, mp, sp);
                    let q = gaussian(&mut rng, 10_000, mq, sq);
                    knn_kl(&p, &q, mp.len(), 3).unwrap()
                })
                .collect();
            let mean = draws.iter().sum::<f64>() / draws.len() as f64;
            assert!(
                (mean - exact).abs() < 0.05 * exact,
                "p N({mp:?}, {sp:?}), q N({mq:?}, {sq:?}): mean estimate {mean}, closed form {exact}"
            );
            for d in draws {
                assert!(
                    (d - exact).abs() < 0.12 * exact,
                    "a draw {d} against {exact}"
                );
            }
        }
    }

    #[test]
    fn knn_kl_of_one_distribution_with_itself_is_near_zero() {
        let mut rng = Rng::new(3);
        let p = gaussian(&mut rng, 5_000, &[0.0, 2.0], &[1.0, 0.3]);
        let q = gaussian(&mut rng, 5_000, &[0.0, 2.0], &[1.0, 0.3]);
        let est = knn_kl(&p, &q, 2, 3).unwrap();
        assert!(est.abs() < 0.03, "{est}");
    }

    /// The pruned search finds what a full scan finds.
    #[test]
    fn the_pruned_search_is_exact() {
        let mut rng = Rng::new(8);
        let data = gaussian(&mut rng, 400, &[0.0, 0.0, 0.0], &[1.0, 3.0, 0.1]);
        let queries = gaussian(&mut rng, 50, &[0.0, 0.0, 0.0], &[1.0, 3.0, 0.1]);
        let sorted = Sorted::new(&data, 3, widest_axis(&data, 3));
        for x in queries.chunks_exact(3) {
            for k in [1, 3, 7] {
                let mut all: Vec<f64> = data.chunks_exact(3).map(|y| chebyshev(x, y)).collect();
                all.sort_by(f64::total_cmp);
                assert_eq!(sorted.kth_distance(x, k, None), all[k - 1]);
            }
        }
    }

    #[test]
    fn bad_samples_are_refused_by_name() {
        assert_eq!(
            knn_kl(&[0.0; 5], &[0.0; 4], 2, 3),
            Err(DivergenceError::Shape { dim: 2, len: 5 })
        );
        assert_eq!(
            knn_kl(&[0.0; 6], &[0.0; 8], 2, 3),
            Err(DivergenceError::TooFew { k: 3, n: 3, m: 4 })
        );
        assert_eq!(
            knn_kl(&[f32::NAN; 8], &[0.0; 8], 1, 3),
            Err(DivergenceError::NonFinite)
        );
    }
}
