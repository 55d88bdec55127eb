//! Densities over a few state coordinates: the expert targets of f-IRL's
//! density matching (thesis section 3.6.1 and Appendix 3.7.2: a Gaussian,
//! a mixture of Gaussians, a uniform box), and the kernel density estimate
//! of the agent's states that the density-ratio rho_E / rho_agent needs
//! (Epanechnikov kernel, as the thesis's).

use std::collections::HashMap;
use std::f64::consts::PI;

use crate::rng::Rng;

/// A known density on `dim` coordinates.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    /// Isotropic Gaussians with standard deviation `std`, mixed by
    /// `weights` (normalised here); one mean is a single Gaussian.
    Mixture {
        means: Vec<Vec<f64>>,
        std: f64,
        weights: Vec<f64>,
    },
    /// Uniform over the box [low, high].
    Uniform { low: Vec<f64>, high: Vec<f64> },
}

impl Target {
    /// A mixture of equally weighted isotropic Gaussians.
    pub fn gaussians(means: Vec<Vec<f64>>, std: f64) -> Self {
        let weights = vec![1.0; means.len()];
        Target::Mixture {
            means,
            std,
            weights,
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            Target::Mixture { means, .. } => means.first().map_or(0, Vec::len),
            Target::Uniform { low, .. } => low.len(),
        }
    }

    /// log rho(x); minus infinity outside a uniform's box.
    pub fn log_density(&self, x: &[f32]) -> f64 {
        match self {
            Target::Mixture {
                means,
                std,
                weights,
            } => {
                let d = x.len() as f64;
                let total: f64 = weights.iter().sum();
                let norm = -0.5 * d * (2.0 * PI * std * std).ln();
                // log-sum-exp over the components.
                let terms: Vec<f64> = means
                    .iter()
                    .zip(weights)
                    .map(|(m, w)| {
                        let r2: f64 = m.iter().zip(x).map(|(m, &x)| (x as f64 - m).powi(2)).sum();
                        (w / total).ln() + norm - 0.5 * r2 / (std * std)
                    })
                    .collect();
                let top = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                top + terms.iter().map(|t| (t - top).exp()).sum::<f64>().ln()
            }
            Target::Uniform { low, high } => {
                let inside = x
                    .iter()
                    .zip(low.iter().zip(high))
                    .all(|(&x, (l, h))| (*l..=*h).contains(&(x as f64)));
                if inside {
                    -low.iter().zip(high).map(|(l, h)| (h - l).ln()).sum::<f64>()
                } else {
                    f64::NEG_INFINITY
                }
            }
        }
    }

    /// One draw into `out` (`dim` entries).
    pub fn sample(&self, rng: &mut Rng, out: &mut [f32]) {
        match self {
            Target::Mixture {
                means,
                std,
                weights,
            } => {
                let total: f64 = weights.iter().sum();
                let mut u = rng.uniform() * total;
                let mut k = 0;
                while k + 1 < weights.len() && u >= weights[k] {
                    u -= weights[k];
                    k += 1;
                }
                for (o, m) in out.iter_mut().zip(&means[k]) {
                    *o = (m + std * rng.normal()) as f32;
                }
            }
            Target::Uniform { low, high } => {
                for (o, (l, h)) in out.iter_mut().zip(low.iter().zip(high)) {
                    *o = (l + (h - l) * rng.uniform()) as f32;
                }
            }
        }
    }
}

/// A kernel density estimate with the Epanechnikov kernel
/// K(u) = c_d (1 - |u|^2) on the unit ball, c_d = (d + 2) / (2 V_d):
/// rho(x) = sum_i K((x - x_i) / h) / (n h^d). The kernel's compact
/// support lets a query visit only the grid cells (side h) next to its own.
pub struct Kde {
    dim: usize,
    bandwidth: f64,
    points: Vec<f32>,
    /// Grid cell -> the points in it.
    cells: HashMap<Vec<i64>, Vec<u32>>,
    log_norm: f64,
}

/// Above this many dimensions a query scans every point (3^d cells would
/// cost more).
const GRID_DIMS: usize = 4;

impl Kde {
    /// Fit on `points` (row-major, `dim` each) with bandwidth `h`.
    pub fn fit(points: &[f32], dim: usize, bandwidth: f64) -> Self {
        assert!(dim > 0 && bandwidth > 0.0, "a KDE needs dim > 0 and h > 0");
        let n = points.len() / dim;
        let mut cells: HashMap<Vec<i64>, Vec<u32>> = HashMap::new();
        if dim <= GRID_DIMS {
            for (i, p) in points.chunks_exact(dim).enumerate() {
                cells.entry(cell(p, bandwidth)).or_default().push(i as u32);
            }
        }
        let d = dim as f64;
        let unit_ball = PI.powf(d / 2.0) / gamma_half_integer(dim + 2);
        let c = (d + 2.0) / (2.0 * unit_ball);
        Kde {
            dim,
            bandwidth,
            log_norm: c.ln() - (n.max(1) as f64).ln() - d * bandwidth.ln(),
            points: points.to_vec(),
            cells,
        }
    }

    pub fn len(&self) -> usize {
        self.points.len() / self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// log rho(x); minus infinity where no point is within h.
    pub fn log_density(&self, x: &[f32]) -> f64 {
        let (d, h2) = (self.dim, self.bandwidth * self.bandwidth);
        let mut sum = 0.0f64;
        let mut add = |i: usize| {
            let p = &self.points[i * d..(i + 1) * d];
            let r2: f64 = p
                .iter()
                .zip(x)
                .map(|(&p, &x)| (p - x) as f64)
                .map(|v| v * v)
                .sum();
            if r2 < h2 {
                sum += 1.0 - r2 / h2;
            }
        };
        if d <= GRID_DIMS {
            let home = cell(x, self.bandwidth);
            let mut key = home.clone();
            // Every neighbour offset in {-1, 0, 1}^d.
            for code in 0..3usize.pow(d as u32) {
                let mut c = code;
                for (k, h) in key.iter_mut().zip(&home) {
                    *k = h + (c % 3) as i64 - 1;
                    c /= 3;
                }
                if let Some(members) = self.cells.get(&key) {
                    members.iter().for_each(|&i| add(i as usize));
                }
            }
        } else {
            (0..self.len()).for_each(&mut add);
        }
        self.log_norm + sum.ln()
    }
}

fn cell(x: &[f32], side: f64) -> Vec<i64> {
    x.iter()
        .map(|&v| (v as f64 / side).floor() as i64)
        .collect()
}

/// Gamma(k / 2) for a positive integer k.
fn gamma_half_integer(k: usize) -> f64 {
    match k {
        1 => PI.sqrt(),
        2 => 1.0,
        _ => (k as f64 / 2.0 - 1.0) * gamma_half_integer(k - 2),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn normal_points(n: usize, dim: usize, rng: &mut Rng) -> Vec<f32> {
        (0..n * dim).map(|_| rng.normal_f32()).collect()
    }

    #[test]
    fn the_grid_finds_every_point_within_the_bandwidth() {
        // Against a plain sum over every point, in 1, 2 and 3 dimensions.
        let mut rng = Rng::new(3);
        for dim in 1..=3 {
            let points = normal_points(2000, dim, &mut rng);
            let h = 0.3;
            let kde = Kde::fit(&points, dim, h);
            for q in normal_points(50, dim, &mut rng).chunks_exact(dim) {
                let brute: f64 = points
                    .chunks_exact(dim)
                    .map(|p| {
                        let r2: f64 = p.iter().zip(q).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
                        (1.0 - r2 / (h * h)).max(0.0)
                    })
                    .sum();
                let expected = kde.log_norm + brute.ln();
                let got = kde.log_density(q);
                assert!(
                    (got - expected).abs() < 1e-9 || (brute == 0.0 && got == f64::NEG_INFINITY),
                    "dim {dim}: {got} against {expected}"
                );
            }
        }
    }

    #[test]
    fn the_estimate_integrates_to_one_and_converges_to_the_density() {
        let mut rng = Rng::new(8);
        // Three points in 2-D: the integral over a fine grid is 1.
        let kde = Kde::fit(&[0.0, 0.0, 0.5, 0.1, -0.2, 0.3], 2, 0.25);
        let step = 0.005;
        let mut integral = 0.0;
        for i in -200..=200 {
            for j in -200..=200 {
                let x = [i as f32 * step as f32, j as f32 * step as f32];
                integral += kde.log_density(&x).exp() * step * step;
            }
        }
        assert!((integral - 1.0).abs() < 5e-3, "integral {integral}");
        // 400k draws of N(0, I) in 2-D, h = 0.15: within 4 % of the density
        // (about 3,000 points per kernel, 2 % noise; the smoothing bias
        // h^2 |laplacian f| / (2 (d + 4) f) is under 0.5 % here).
        let kde = Kde::fit(&normal_points(400_000, 2, &mut rng), 2, 0.15);
        for x in [[0.0f32, 0.0], [0.5, -0.5], [1.0, 0.0], [-0.3, 1.2]] {
            let r2 = (x[0] * x[0] + x[1] * x[1]) as f64;
            let exact = -(2.0 * PI).ln() - 0.5 * r2;
            let got = kde.log_density(&x);
            assert!(
                (got - exact).abs() < 0.04,
                "at {x:?}: {got} against {exact}"
            );
        }
    }

    #[test]
    fn targets_sample_what_their_densities_say() {
        let mut rng = Rng::new(2);
        let mix = Target::Mixture {
            means: vec![vec![-1.0, 0.0], vec![2.0, 1.0]],
            std: 0.3,
            weights: vec![1.0, 3.0],
        };
        let uniform = Target::Uniform {
            low: vec![0.0, -1.0],
            high: vec![4.0, 1.0],
        };
        for target in [&mix, &uniform] {
            // The density integrates to 1 over a grid covering its mass.
            let step = 0.02;
            let mut integral = 0.0;
            for i in -150..300 {
                for j in -150..150 {
                    let x = [
                        (i as f32 + 0.5) * step as f32,
                        (j as f32 + 0.5) * step as f32,
                    ];
                    integral += target.log_density(&x).exp() * step * step;
                }
            }
            assert!(
                (integral - 1.0).abs() < 1e-2,
                "{target:?}: integral {integral}"
            );
            // Its draws' histogram in coarse cells matches the density's mass.
            let n = 40_000;
            let mut x = [0.0f32; 2];
            let mut right = 0usize;
            for _ in 0..n {
                target.sample(&mut rng, &mut x);
                assert!(target.log_density(&x).is_finite());
                right += (x[0] > 1.0) as usize;
            }
            let expected = match target {
                Target::Mixture { .. } => 0.75,
                Target::Uniform { .. } => 0.75,
            };
            let got = right as f64 / n as f64;
            assert!((got - expected).abs() < 0.01, "{target:?}: {got}");
        }
        assert_eq!(uniform.log_density(&[5.0, 0.0]), f64::NEG_INFINITY);
        assert!((uniform.log_density(&[1.0, 0.0]) + 8f64.ln()).abs() < 1e-12);
    }
}
