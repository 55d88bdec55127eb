//! Twin Q critics with Polyak targets, shared by TD3 and SAC.
//!
//! Q_k(s, a) is an MLP on the concatenation [s; a]. The update regresses both
//! critics on one target y; the actor's gradient comes from the critics'
//! input gradient with respect to a.

use nalgebra::DMatrix;
use saferl_core::nn::{polyak, reshape, Activation, Adam, AdamConfig, Mlp, MlpSpec, Tape};
use saferl_core::rng::Rng;
use saferl_core::state::StateVisitor;

pub struct TwinCritic {
    pub q: [Mlp; 2],
    pub target: [Mlp; 2],
    tapes: [Tape; 2],
    target_tapes: [Tape; 2],
    grad: Vec<f32>,
    adam: [Adam; 2],
    obs_dim: usize,
    act_dim: usize,
    dq: DMatrix<f32>,
    dx: DMatrix<f32>,
    /// Scratch for per-sample Q values.
    q_values: [Vec<f32>; 2],
}

/// Place [obs; act] column by column into a Q network's input.
fn fill_input(input: &mut DMatrix<f32>, obs: &DMatrix<f32>, act: &DMatrix<f32>) {
    let (od, ad) = (obs.nrows(), act.nrows());
    let x = input.as_mut_slice();
    for ((col, o), a) in x
        .chunks_exact_mut(od + ad)
        .zip(obs.as_slice().chunks_exact(od))
        .zip(act.as_slice().chunks_exact(ad))
    {
        col[..od].copy_from_slice(o);
        col[od..].copy_from_slice(a);
    }
}

impl TwinCritic {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        act: Activation,
        lr: f32,
        rng: &mut Rng,
    ) -> Self {
        let spec = MlpSpec::layered(obs_dim + act_dim, hidden, 1, act, Activation::Identity);
        let q = [Mlp::new(spec.clone(), rng), Mlp::new(spec.clone(), rng)];
        let target = q.clone();
        let n = q[0].num_params();
        TwinCritic {
            tapes: [q[0].new_tape(), q[1].new_tape()],
            target_tapes: [q[0].new_tape(), q[1].new_tape()],
            grad: vec![0.0; n],
            adam: [
                Adam::new(n, AdamConfig::lr(lr)),
                Adam::new(n, AdamConfig::lr(lr)),
            ],
            q,
            target,
            obs_dim,
            act_dim,
            dq: DMatrix::zeros(0, 0),
            dx: DMatrix::zeros(0, 0),
            q_values: [Vec::new(), Vec::new()],
        }
    }

    pub fn spec(&self) -> &MlpSpec {
        self.q[0].spec()
    }

    /// min(Q1', Q2')(s', a') of the target critics, into `out`.
    pub fn target_min(&mut self, obs: &DMatrix<f32>, act: &DMatrix<f32>, out: &mut Vec<f32>) {
        let n = obs.ncols();
        out.clear();
        for k in 0..2 {
            let tape = &mut self.target_tapes[k];
            fill_input(tape.input_mut(self.target[k].spec(), n), obs, act);
            let q = self.target[k].forward_tape(tape).as_slice();
            if k == 0 {
                out.extend_from_slice(q);
            } else {
                for (o, &v) in out.iter_mut().zip(q) {
                    *o = o.min(v);
                }
            }
        }
    }

    /// One Adam step of both critics on loss `scale * sum_k mean_b (Q_k - y)^2`.
    /// Returns (loss, mean Q1).
    pub fn update(
        &mut self,
        obs: &DMatrix<f32>,
        act: &DMatrix<f32>,
        y: &[f32],
        scale: f32,
    ) -> (f32, f32) {
        let n = obs.ncols();
        let mut loss = 0.0f64;
        let mut q_mean = 0.0f64;
        for k in 0..2 {
            let tape = &mut self.tapes[k];
            fill_input(tape.input_mut(self.q[k].spec(), n), obs, act);
            let q = self.q[k].forward_tape(tape).as_slice();
            reshape(&mut self.dq, 1, n);
            for ((d, &qv), &yv) in self.dq.as_mut_slice().iter_mut().zip(q).zip(y) {
                let e = qv - yv;
                loss += (scale * e * e) as f64;
                *d = 2.0 * scale * e / n as f32;
            }
            if k == 0 {
                q_mean = q.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
            }
            self.q[k].backward(tape, &self.dq, Some(&mut self.grad), None);
            self.adam[k].step(self.q[k].params_mut(), &self.grad);
        }
        ((loss / n as f64) as f32, q_mean as f32)
    }

    /// d/da of Q1(s, a) (`both = false`) or of min(Q1, Q2)(s, a) (`both = true`),
    /// written into `out` (act_dim x n). Also returns the mean of that Q.
    pub fn action_gradient(
        &mut self,
        obs: &DMatrix<f32>,
        act: &DMatrix<f32>,
        both: bool,
        out: &mut DMatrix<f32>,
    ) -> f32 {
        let n = obs.ncols();
        let (od, ad) = (self.obs_dim, self.act_dim);
        let heads = if both { 2 } else { 1 };
        for k in 0..heads {
            let tape = &mut self.tapes[k];
            fill_input(tape.input_mut(self.q[k].spec(), n), obs, act);
            let q = self.q[k].forward_tape(tape).as_slice();
            self.q_values[k].clear();
            self.q_values[k].extend_from_slice(q);
        }
        reshape(out, ad, n);
        out.fill(0.0);
        let mut q_mean = 0.0f64;
        for k in 0..heads {
            reshape(&mut self.dq, 1, n);
            for b in 0..n {
                let chosen = if both {
                    let (q0, q1) = (self.q_values[0][b], self.q_values[1][b]);
                    // Ties go to Q1, as torch.min does.
                    (k == 0 && q0 <= q1) || (k == 1 && q1 < q0)
                } else {
                    true
                };
                self.dq[(0, b)] = if chosen { 1.0 } else { 0.0 };
                if chosen {
                    q_mean += self.q_values[k][b] as f64;
                }
            }
            self.q[k].backward(&mut self.tapes[k], &self.dq, None, Some(&mut self.dx));
            for (o, col) in out
                .as_mut_slice()
                .chunks_exact_mut(ad)
                .zip(self.dx.as_slice().chunks_exact(od + ad))
            {
                for (ov, &dv) in o.iter_mut().zip(&col[od..]) {
                    *ov += dv;
                }
            }
        }
        (q_mean / n as f64) as f32
    }

    pub fn update_targets(&mut self, tau: f32) {
        for k in 0..2 {
            polyak(self.target[k].params_mut(), self.q[k].params(), tau);
        }
    }

    /// The critics, their targets and optimisers (`q1`, `q1_target`, `q1.adam.*`, ...).
    pub fn visit_state(&mut self, v: &mut dyn StateVisitor) -> Result<(), String> {
        for k in 0..2 {
            let q = format!("q{}", k + 1);
            v.net(&q, &mut self.q[k])?;
            v.net(&format!("{q}_target"), &mut self.target[k])?;
            self.adam[k].visit(&format!("{q}.adam"), v)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The critic update is regression: on a fixed target it must fit it.
    #[test]
    fn critics_fit_a_fixed_target() {
        let mut rng = Rng::new(3);
        let mut c = TwinCritic::new(2, 1, &[32, 32], Activation::Relu, 3e-3, &mut rng);
        let n = 64;
        let obs = DMatrix::from_fn(2, n, |_, _| rng.normal_f32());
        let act = DMatrix::from_fn(1, n, |_, _| rng.uniform_f32(-1.0, 1.0));
        let y: Vec<f32> = (0..n)
            .map(|b| obs[(0, b)] - 0.5 * obs[(1, b)] + act[(0, b)] * act[(0, b)])
            .collect();
        let (first, _) = c.update(&obs, &act, &y, 0.5);
        let mut last = first;
        for _ in 0..1500 {
            last = c.update(&obs, &act, &y, 0.5).0;
        }
        assert!(last < 0.02 * first, "loss {first} -> {last}");
    }

    /// d min(Q1,Q2)/da against central differences.
    #[test]
    fn action_gradient_matches_finite_differences() {
        let mut rng = Rng::new(8);
        let mut c = TwinCritic::new(3, 2, &[16], Activation::Tanh, 1e-3, &mut rng);
        let n = 5;
        let obs = DMatrix::from_fn(3, n, |_, _| rng.normal_f32());
        let act = DMatrix::from_fn(2, n, |_, _| rng.uniform_f32(-1.0, 1.0));
        let mut g = DMatrix::zeros(0, 0);
        c.action_gradient(&obs, &act, true, &mut g);
        let minq = |c: &mut TwinCritic, a: &DMatrix<f32>| -> Vec<f32> {
            let mut q = [Vec::new(), Vec::new()];
            for (qk, net) in q.iter_mut().zip(c.q.iter_mut()) {
                let mut t = net.new_tape();
                let mut x = DMatrix::zeros(5, n);
                fill_input(&mut x, &obs, a);
                *qk = net.forward(&mut t, &x).as_slice().to_vec();
            }
            q[0].iter().zip(&q[1]).map(|(a, b)| a.min(*b)).collect()
        };
        let h = 1e-2f32;
        for i in 0..2 {
            let mut up = act.clone();
            let mut down = act.clone();
            for b in 0..n {
                up[(i, b)] += h;
                down[(i, b)] -= h;
            }
            let (qu, qd) = (minq(&mut c, &up), minq(&mut c, &down));
            for b in 0..n {
                let fd = (qu[b] - qd[b]) / (2.0 * h);
                assert!(
                    (fd - g[(i, b)]).abs() < 2e-3,
                    "dim {i} sample {b}: {fd} vs {}",
                    g[(i, b)]
                );
            }
        }
    }

    /// Both critics' Adam step counts past 2^24 come back exactly.
    #[test]
    fn optimiser_state_keeps_step_counts_past_2_pow_24_exact() {
        let mut c = TwinCritic::new(2, 1, &[4], Activation::Relu, 1e-3, &mut Rng::new(2));
        let count = (1u64 << 40) + 3;
        let zeros = vec![0.0; c.q[0].num_params()];
        c.adam[0].restore(count, &zeros, &zeros);
        c.adam[1].restore(count + 1, &zeros, &zeros);
        let mut state = saferl_core::state::StateSaver::default();
        c.visit_state(&mut state).unwrap();
        let steps = |name: &str| saferl_core::nn::counter_from_f32s(&state.tensors[name]);
        assert_eq!(steps("q1.adam.t"), Some(count));
        assert_eq!(steps("q2.adam.t"), Some(count + 1));
        assert!(state.nets.contains_key("q1_target") && state.nets.contains_key("q2"));
    }
}
