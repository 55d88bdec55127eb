//! Probabilistic dynamics ensemble: PETS (Chua et al. 2018) as LOOP uses it
//! (thesis 2.3.2, the authors' `models/model_PETS.py`).
//!
//! - N members (default 5 as in thesis Table 2.1, all used; the authors'
//!   code trains 7 and uses the best 5), each an MLP
//!   `[obs + act] -> 4 x 200 SiLU -> 2 * D`, predicting a diagonal Gaussian over the D targets
//!   `[next_obs - obs, reward, cost?]`: rows `0..D` are the mean, rows
//!   `D..2D` a raw log-variance soft-bounded into `[min_logvar, max_logvar]`
//!   (`lv = max - softplus(max - raw)`, then `lv = min + softplus(lv - min)`),
//!   so the variance can neither collapse nor explode off the data.
//! - Inputs are standardised with the mean and standard deviation of the
//!   training split, refitted at every [`Ensemble::fit`]; targets are not.
//! - Training minimises each member's Gaussian NLL
//!   `mean_{b,d} (mu - y)^2 exp(-lv) + lv` with Adam (1e-3, batch 256),
//!   per-layer L2 weight decay on the weights (2.5e-5 ... 1e-4), each member
//!   on its own shuffle of the data; a 20 % holdout picks the elites (best
//!   holdout MSE of the mean) and stops training when no member improved by
//!   more than 1 % for `patience` epochs. Members, optimiser moments and
//!   the bounds carry over from one `fit` to the next (warm start).
//! - [`PackedEnsemble`] is the planner's form: the elites only, the input
//!   standardisation folded into the first layer, the feature-major packed
//!   kernel of [`PackedMlp`], and a fused sampling head.

use serde::{Deserialize, Serialize};

use super::{Activation, Adam, AdamConfig, Float, Mlp, MlpSpec};
use crate::rng::Rng;
use nalgebra::DMatrix;

/// One ensemble member's parameters (the `Mlp` flat layout).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MemberWeights {
    pub spec: MlpSpec,
    pub params: Vec<f32>,
}

/// A dynamics ensemble in its wire form (`weights/dynamics`; saferl-core's `wire` checks it), see [`Ensemble`]: every
/// member, the input standardisation, the log-variance bounds and which
/// members are the elites, with a version that only increases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelWeights {
    pub net: String,
    pub version: u64,
    /// The incarnation of the learner that made them (its liveliness
    /// token's id; 0 until the publisher stamps it).
    pub learner: u32,
    pub spec: EnsembleSpec,
    pub members: Vec<MemberWeights>,
    /// Per model input ([obs; act]): x' = (x - mean) / std.
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    /// Per target ([delta-obs, reward, cost?]).
    pub max_logvar: Vec<f32>,
    pub min_logvar: Vec<f32>,
    /// Member indices the planner uses, best first.
    pub elites: Vec<u32>,
    /// Holdout MSE per member at the last fit (NaN before the first).
    pub holdout_mse: Vec<f32>,
    /// Env steps the learner had consumed when it produced these weights.
    pub trained_steps: u64,
    /// Completed fits.
    pub fits: u64,
}

use super::fastmath;
use super::packed::{computed_cols, Kernel, PackedMlp, PackedScratch, LANES};

/// What the ensemble models: dimensions and member architecture.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnsembleSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Model the constraint cost as a last target (Safe LOOP).
    pub predict_cost: bool,
    pub hidden: Vec<usize>,
    pub activation: Activation,
}

impl EnsembleSpec {
    pub fn input_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }
    /// D: delta-state, reward, and the cost when modelled.
    pub fn target_dim(&self) -> usize {
        self.obs_dim + 1 + self.predict_cost as usize
    }
    /// The architecture every member has.
    pub fn member_spec(&self) -> MlpSpec {
        let mut sizes = vec![self.input_dim()];
        sizes.extend_from_slice(&self.hidden);
        sizes.push(2 * self.target_dim());
        MlpSpec::new(sizes, self.activation, Activation::Identity)
    }
}

/// Training settings (the `[dynamics]` settings of a LOOP run). Defaults are
/// the authors' (`model_PETS.py`, `train_loop_sac.py`) and thesis Table 2.1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    pub members: usize,
    /// Members the planner uses: the best on the holdout.
    pub elites: usize,
    pub hidden: Vec<usize>,
    pub activation: Activation,
    /// L2 weight decay of each layer's weights (not biases), input to output.
    pub weight_decay: Vec<f32>,
    pub lr: f32,
    pub batch_size: usize,
    pub holdout_fraction: f64,
    /// Cap on holdout samples (0: none, the authors' choice).
    pub max_holdout: usize,
    /// Epochs per fit at most (thesis Table 2.1: M = 5; 0: until early stopping, the authors' code).
    pub max_epochs: usize,
    /// Stop after this many epochs in a row without a member improving (the
    /// authors stop when the count exceeds it).
    pub patience: usize,
    /// Relative holdout improvement that counts as one.
    pub min_improvement: f64,
    pub max_logvar: f32,
    pub min_logvar: f32,
    /// Learn the bounds (PETS) instead of fixing them (the authors' LOOP code).
    pub learn_logvar_bounds: bool,
    /// Weight of `sum(max_logvar) - sum(min_logvar)` in the loss when learnt.
    pub logvar_bound_penalty: f32,
    /// Threads that fit members side by side (0: one per core, at most one
    /// per member). The fitted ensemble does not depend on it.
    pub fit_threads: usize,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        EnsembleConfig {
            members: 5,
            elites: 5,
            hidden: vec![200; 4],
            activation: Activation::Silu,
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            lr: 1e-3,
            batch_size: 256,
            holdout_fraction: 0.2,
            max_holdout: 0,
            max_epochs: 5,
            patience: 5,
            min_improvement: 0.01,
            max_logvar: 0.5,
            min_logvar: -10.0,
            learn_logvar_bounds: false,
            logvar_bound_penalty: 0.01,
            fit_threads: 0,
        }
    }
}

impl EnsembleConfig {
    /// Every value in range; messages name the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), String> {
        let bad = |k: &str, why: &str| Err(format!("{prefix}.{k}: {why}"));
        if self.members == 0 || self.members > 64 {
            return bad("members", "must be in 1..=64");
        }
        if self.elites == 0 || self.elites > self.members {
            return bad("elites", "must be in 1..=members");
        }
        if self.hidden.is_empty() || self.hidden.iter().any(|&h| h == 0 || h > 4096) {
            return bad("hidden", "needs at least one width, each in 1..=4096");
        }
        if self.weight_decay.len() != self.hidden.len() + 1 {
            return bad(
                "weight_decay",
                "needs one value per layer (hidden.len() + 1)",
            );
        }
        if self.weight_decay.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return bad("weight_decay", "values must be finite and >= 0");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be positive");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if !(0.0..1.0).contains(&self.holdout_fraction) {
            return bad("holdout_fraction", "must be in [0, 1)");
        }
        if !(self.min_improvement.is_finite() && self.min_improvement >= 0.0) {
            return bad("min_improvement", "must be >= 0");
        }
        if !(self.max_logvar.is_finite()
            && self.min_logvar.is_finite()
            && self.min_logvar < self.max_logvar)
        {
            return bad(
                "min_logvar",
                "bounds must be finite with min_logvar < max_logvar",
            );
        }
        if !(self.logvar_bound_penalty.is_finite() && self.logvar_bound_penalty >= 0.0) {
            return bad("logvar_bound_penalty", "must be >= 0");
        }
        if self.fit_threads > 256 {
            return bad("fit_threads", "must be in 0..=256 (0: one per core)");
        }
        Ok(())
    }
}

/// A data set as row-major struct-of-arrays slices (the replay buffer's layout):
/// row i of each is transition i. `cost` may be empty when costs are not modelled.
#[derive(Clone, Copy, Debug)]
pub struct ModelData<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub next_obs: &'a [f32],
    pub reward: &'a [f32],
    pub cost: &'a [f32],
}

/// What one [`Ensemble::fit`] did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FitReport {
    pub epochs: usize,
    pub train_samples: usize,
    pub holdout_samples: usize,
    /// Mean training NLL per member over the last epoch.
    pub train_nll: Vec<f32>,
    /// Holdout MSE of the mean per member after the last epoch.
    pub holdout_mse: Vec<f32>,
    /// Member indices, best holdout first.
    pub elites: Vec<usize>,
    pub stopped_early: bool,
}

/// The scalar of the training path: f32 with the vectorisable
/// [`fastmath`] functions (libm's `expf`, called per element, costs more
/// than the GEMMs of a 200-wide layer), f64 with libm as the reference the
/// finite-difference tests use.
pub trait TrainFloat: Float {
    fn exp_fast(self) -> Self;
    fn ln_fast(self) -> Self;
}

impl TrainFloat for f32 {
    #[inline(always)]
    fn exp_fast(self) -> Self {
        fastmath::exp(self)
    }
    #[inline(always)]
    fn ln_fast(self) -> Self {
        fastmath::ln(self)
    }
}

impl TrainFloat for f64 {
    #[inline(always)]
    fn exp_fast(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn ln_fast(self) -> Self {
        self.ln()
    }
}

#[inline(always)]
fn softplus<T: TrainFloat>(x: T) -> T {
    // max(x, 0) + ln(1 + e^-|x|), stable for every x.
    let ax = x.max(-x);
    x.max(T::ZERO) + (T::ONE + (-ax).exp_fast()).ln_fast()
}

#[inline(always)]
fn sigmoid<T: TrainFloat>(x: T) -> T {
    T::ONE / (T::ONE + (-x).exp_fast())
}

/// The soft-bounded log-variance of a raw output.
#[inline]
pub fn bounded_logvar<T: TrainFloat>(raw: T, max: T, min: T) -> T {
    let lv = max - softplus(max - raw);
    min + softplus(lv - min)
}

/// Buffers of one member's training pass, column-major (features x batch)
/// like `Mlp`'s tape.
#[derive(Clone, Debug, Default)]
pub struct TrainTape<T> {
    /// xs[0] is the input, xs[l + 1] layer l's output.
    xs: Vec<Vec<T>>,
    /// Pre-activations of the hidden layers.
    zs: Vec<Vec<T>>,
    d: [Vec<T>; 2],
}

fn fit_len<T: Float>(v: &mut Vec<T>, n: usize) {
    if v.len() != n {
        v.resize(n, T::ZERO);
    }
}

/// act(z) and act'(z) given z and act(z), for the hidden layers.
#[inline(always)]
fn act_fwd<T: TrainFloat>(act: Activation, z: T) -> T {
    match act {
        Activation::Identity => z,
        Activation::Relu => z.max(T::ZERO),
        Activation::Tanh => T::from_f64(2.0) * sigmoid(T::from_f64(2.0) * z) - T::ONE,
        Activation::Silu => z * sigmoid(z),
    }
}

#[inline(always)]
fn act_grad<T: TrainFloat>(act: Activation, z: T, y: T) -> T {
    match act {
        Activation::Identity => T::ONE,
        Activation::Relu => {
            if z > T::ZERO {
                T::ONE
            } else {
                T::ZERO
            }
        }
        Activation::Tanh => T::ONE - y * y,
        Activation::Silu => {
            let s = sigmoid(z);
            s * (T::ONE + z * (T::ONE - s))
        }
    }
}

/// z = y + bias (per column), y = act(z): one monomorphic loop per activation.
#[inline(always)]
fn bias_act<T: Float>(y: &mut [T], z: &mut [T], bias: &[T], m: usize, f: impl Fn(T) -> T) {
    for (yc, zc) in y.chunks_exact_mut(m).zip(z.chunks_exact_mut(m)) {
        for ((yv, zv), &bv) in yc.iter_mut().zip(zc.iter_mut()).zip(bias) {
            *zv = *yv + bv;
            *yv = f(*zv);
        }
    }
}

/// d *= f(z, y) elementwise.
#[inline(always)]
fn scale_by<T: Float>(d: &mut [T], z: &[T], y: &[T], f: impl Fn(T, T) -> T) {
    for ((dv, &zv), &yv) in d.iter_mut().zip(z).zip(y) {
        *dv *= f(zv, yv);
    }
}

/// Forward pass of `net` on `b` samples of `x` (input x b, column-major),
/// keeping what the backward pass needs. Returns the output (out x b).
pub fn member_forward<'t, T: TrainFloat>(
    net: &Mlp<T>,
    x: &[T],
    b: usize,
    tape: &'t mut TrainTape<T>,
) -> &'t [T] {
    let spec = net.spec();
    let nl = spec.layers();
    tape.xs.resize_with(nl + 1, Vec::new);
    tape.zs.resize_with(nl, Vec::new);
    fit_len(&mut tape.xs[0], spec.input() * b);
    tape.xs[0].copy_from_slice(&x[..spec.input() * b]);
    for l in 0..nl {
        let (k, m) = (spec.sizes[l], spec.sizes[l + 1]);
        let (w, bias) = net.layer(l);
        let (before, after) = tape.xs.split_at_mut(l + 1);
        let y = &mut after[0];
        fit_len(y, m * b);
        super::gemm(
            T::ONE,
            w,
            super::Strided::row_major(m, k),
            &before[l],
            super::Strided::col_major(k, b),
            T::ZERO,
            y,
            super::Strided::col_major(m, b),
        );
        let act = spec.activation(l);
        let z = &mut tape.zs[l];
        // The backward pass needs the pre-activations of non-identity layers only.
        if act != Activation::Identity {
            fit_len(z, m * b);
        }
        match act {
            Activation::Identity => {
                for col in y.chunks_exact_mut(m) {
                    for (v, &bv) in col.iter_mut().zip(bias) {
                        *v += bv;
                    }
                }
            }
            Activation::Relu => bias_act(y, z, bias, m, |z| act_fwd(Activation::Relu, z)),
            Activation::Tanh => bias_act(y, z, bias, m, |z| act_fwd(Activation::Tanh, z)),
            Activation::Silu => bias_act(y, z, bias, m, |z| act_fwd(Activation::Silu, z)),
        }
    }
    &tape.xs[nl]
}

/// Backward pass after [`member_forward`]: `dy` (out x b) is dL/doutput;
/// writes dL/dparams (the flat layout) into `grad`.
pub fn member_backward<T: TrainFloat>(
    net: &Mlp<T>,
    tape: &mut TrainTape<T>,
    dy: &[T],
    b: usize,
    grad: &mut [T],
) {
    let spec = net.spec();
    let nl = spec.layers();
    let [cur, next] = &mut tape.d;
    fit_len(cur, spec.output_dim() * b);
    cur.copy_from_slice(&dy[..spec.output_dim() * b]);
    for l in (0..nl).rev() {
        let (k, m) = (spec.sizes[l], spec.sizes[l + 1]);
        let act = spec.activation(l);
        // One loop per activation: a match inside the loop would not vectorise.
        let (z, y) = (&tape.zs[l], &tape.xs[l + 1]);
        match act {
            Activation::Identity => {}
            Activation::Relu => scale_by(cur, z, y, |z, y| act_grad(Activation::Relu, z, y)),
            Activation::Tanh => scale_by(cur, z, y, |z, y| act_grad(Activation::Tanh, z, y)),
            Activation::Silu => scale_by(cur, z, y, |z, y| act_grad(Activation::Silu, z, y)),
        }
        let (wo, bo) = spec.offsets(l);
        super::gemm(
            T::ONE,
            cur,
            super::Strided::col_major(m, b),
            &tape.xs[l],
            super::Strided::col_major(k, b).t(),
            T::ZERO,
            &mut grad[wo..bo],
            super::Strided::row_major(m, k),
        );
        let gb = &mut grad[bo..bo + m];
        gb.fill(T::ZERO);
        for col in cur.chunks_exact(m) {
            for (g, &dv) in gb.iter_mut().zip(col) {
                *g += dv;
            }
        }
        if l > 0 {
            fit_len(next, k * b);
            super::gemm(
                T::ONE,
                net.layer(l).0,
                super::Strided::row_major(m, k).t(),
                cur,
                super::Strided::col_major(m, b),
                T::ZERO,
                next,
                super::Strided::col_major(k, b),
            );
            std::mem::swap(cur, next);
        }
    }
}

/// Gaussian NLL of one member's raw output on a batch, in the PETS form
/// `L = mean_{b,d} [(mu - y)^2 exp(-lv) + lv]` (constants dropped).
///
/// `raw` is the member's output (2D x B, column-major: rows `0..D` mean,
/// `D..2D` raw log-variance), `y` the targets (D x B). Writes dL/draw into
/// `d_raw` and *adds* dL/dmax and dL/dmin (D each) into `d_max`, `d_min`.
pub fn gaussian_nll<T: TrainFloat>(
    raw: &[T],
    y: &[T],
    max_lv: &[T],
    min_lv: &[T],
    d_raw: &mut [T],
    d_max: &mut [T],
    d_min: &mut [T],
) -> T {
    let d = max_lv.len();
    let b = y.len() / d;
    assert_eq!(y.len(), b * d);
    assert_eq!(raw.len(), 2 * d * b);
    assert_eq!(d_raw.len(), raw.len());
    let scale = T::ONE / T::from_f64((b * d) as f64);
    let mut loss = T::ZERO;
    for j in 0..b {
        let col = &raw[j * 2 * d..(j + 1) * 2 * d];
        let dcol = &mut d_raw[j * 2 * d..(j + 1) * 2 * d];
        for i in 0..d {
            let (mx, mn) = (max_lv[i], min_lv[i]);
            // lv1 = max - softplus(u), u = max - raw; lv = min + softplus(v), v = lv1 - min.
            let u = mx - col[d + i];
            let lv1 = mx - softplus(u);
            let v = lv1 - mn;
            let lv = mn + softplus(v);
            let inv = (-lv).exp_fast();
            let e = col[i] - y[j * d + i];
            loss += e * e * inv + lv;
            let dlv = (T::ONE - e * e * inv) * scale;
            let (su, sv) = (sigmoid(u), sigmoid(v));
            dcol[i] = T::from_f64(2.0) * e * inv * scale;
            // dlv/draw = sigmoid(v) sigmoid(u); dlv/dmax = sigmoid(v) (1 - sigmoid(u));
            // dlv/dmin = 1 - sigmoid(v).
            dcol[d + i] = dlv * sv * su;
            d_max[i] += dlv * sv * (T::ONE - su);
            d_min[i] += dlv * (T::ONE - sv);
        }
    }
    loss * scale
}

/// Model inputs (standardised) and targets of a data set's transitions.
#[derive(Clone, Copy)]
struct Columns<'a> {
    spec: &'a EnsembleSpec,
    mean: &'a [f32],
    std: &'a [f32],
}

impl Columns<'_> {
    /// Write the standardised model input of transition `i` into `col`.
    fn input(&self, data: &ModelData, i: usize, col: &mut [f32]) {
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        let (o, a) = (
            &data.obs[i * od..(i + 1) * od],
            &data.action[i * ad..(i + 1) * ad],
        );
        for (f, v) in o.iter().chain(a).enumerate() {
            col[f] = (v - self.mean[f]) / self.std[f];
        }
    }

    /// The targets of transition `i`: [next_obs - obs, reward, cost?].
    fn target(&self, data: &ModelData, i: usize, col: &mut [f32]) {
        let od = self.spec.obs_dim;
        let (next, obs) = (
            &data.next_obs[i * od..(i + 1) * od],
            &data.obs[i * od..(i + 1) * od],
        );
        for ((c, n), o) in col[..od].iter_mut().zip(next).zip(obs) {
            *c = n - o;
        }
        col[od] = data.reward[i];
        if self.spec.predict_cost {
            col[od + 1] = data.cost[i];
        }
    }
}

/// One fitting thread's buffers.
struct FitScratch {
    x: Vec<f32>,
    y: Vec<f32>,
    d_raw: Vec<f32>,
    grad: Vec<f32>,
    tape: TrainTape<f32>,
}

impl FitScratch {
    fn new(din: usize, d: usize, batch: usize, params: usize) -> Self {
        FitScratch {
            x: vec![0.0; din * batch],
            y: vec![0.0; d * batch],
            d_raw: vec![0.0; 2 * d * batch],
            grad: vec![0.0; params],
            tape: TrainTape::default(),
        }
    }

    /// One Adam step of one member on the transitions `rows`; adds the
    /// member's gradient of the log-variance bounds into `bounds`
    /// ([max; min]) and returns its loss.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        net: &mut Mlp,
        opt: &mut Adam,
        cols: Columns,
        data: &ModelData,
        rows: &[u32],
        (max_lv, min_lv): (&[f32], &[f32]),
        bounds: &mut [f32],
    ) -> f32 {
        let (din, d) = (cols.spec.input_dim(), cols.spec.target_dim());
        let b = rows.len();
        for (j, &i) in rows.iter().enumerate() {
            cols.input(data, i as usize, &mut self.x[j * din..(j + 1) * din]);
            cols.target(data, i as usize, &mut self.y[j * d..(j + 1) * d]);
        }
        let out = member_forward(net, &self.x, b, &mut self.tape);
        let (dmax, dmin) = bounds.split_at_mut(d);
        let loss = gaussian_nll(
            out,
            &self.y[..d * b],
            max_lv,
            min_lv,
            &mut self.d_raw[..2 * d * b],
            dmax,
            dmin,
        );
        member_backward(net, &mut self.tape, &self.d_raw, b, &mut self.grad);
        opt.step(net.params_mut(), &self.grad);
        loss
    }
}

/// The dynamics ensemble with its training state.
#[derive(Clone, Debug)]
pub struct Ensemble {
    spec: EnsembleSpec,
    cfg: EnsembleConfig,
    members: Vec<Mlp>,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    max_logvar: Vec<f32>,
    min_logvar: Vec<f32>,
    elites: Vec<usize>,
    holdout_mse: Vec<f32>,
    fits: u64,
    opt: Vec<Adam>,
    /// Adam over [max_logvar; min_logvar] when they are learnt.
    bound_opt: Adam,
}

/// The authors' initialisation: weights from a normal truncated at 2 sigma,
/// sigma = 1 / (2 sqrt(fan_in)); biases 0.
fn init_member(spec: &MlpSpec, rng: &mut Rng) -> Mlp {
    let mut net: Mlp = Mlp::new(spec.clone(), rng);
    for l in 0..spec.layers() {
        let (w, b) = spec.offsets(l);
        let (k, m) = (spec.sizes[l], spec.sizes[l + 1]);
        let std = 0.5 / (k as f64).sqrt();
        let p = net.params_mut();
        for v in &mut p[w..b] {
            let z = loop {
                let z = rng.normal();
                if z.abs() <= 2.0 {
                    break z;
                }
            };
            *v = (z * std) as f32;
        }
        p[b..b + m].fill(0.0);
    }
    net
}

impl Ensemble {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        predict_cost: bool,
        cfg: EnsembleConfig,
        rng: &mut Rng,
    ) -> Self {
        cfg.validate("dynamics").expect("a valid ensemble config");
        let spec = EnsembleSpec {
            obs_dim,
            act_dim,
            predict_cost,
            hidden: cfg.hidden.clone(),
            activation: cfg.activation,
        };
        let ms = spec.member_spec();
        let members: Vec<Mlp> = (0..cfg.members).map(|_| init_member(&ms, rng)).collect();
        let d = spec.target_dim();
        let mut e = Ensemble {
            input_mean: vec![0.0; spec.input_dim()],
            input_std: vec![1.0; spec.input_dim()],
            max_logvar: vec![cfg.max_logvar; d],
            min_logvar: vec![cfg.min_logvar; d],
            elites: (0..cfg.elites).collect(),
            holdout_mse: vec![f32::NAN; cfg.members],
            fits: 0,
            opt: Vec::new(),
            bound_opt: Adam::new(2 * d, AdamConfig::lr(cfg.lr)),
            members,
            spec,
            cfg,
        };
        e.opt = e.make_optimisers();
        e
    }

    /// One Adam per member, with the per-layer decay on each weight block.
    fn make_optimisers(&self) -> Vec<Adam> {
        let ms = self.spec.member_spec();
        self.members
            .iter()
            .map(|m| {
                let mut adam = Adam::new(m.num_params(), AdamConfig::lr(self.cfg.lr));
                for l in 0..ms.layers() {
                    let (w, b) = ms.offsets(l);
                    if self.cfg.weight_decay[l] > 0.0 {
                        adam.set_decay(w..b, self.cfg.weight_decay[l]);
                    }
                }
                adam
            })
            .collect()
    }

    pub fn spec(&self) -> &EnsembleSpec {
        &self.spec
    }
    pub fn config(&self) -> &EnsembleConfig {
        &self.cfg
    }
    pub fn members(&self) -> &[Mlp] {
        &self.members
    }
    pub fn elites(&self) -> &[usize] {
        &self.elites
    }
    pub fn holdout_mse(&self) -> &[f32] {
        &self.holdout_mse
    }
    pub fn logvar_bounds(&self) -> (&[f32], &[f32]) {
        (&self.max_logvar, &self.min_logvar)
    }
    /// Completed `fit` calls.
    pub fn fits(&self) -> u64 {
        self.fits
    }

    fn columns(&self) -> Columns<'_> {
        Columns {
            spec: &self.spec,
            mean: &self.input_mean,
            std: &self.input_std,
        }
    }

    fn check_data(&self, data: &ModelData) -> usize {
        let n = data.reward.len();
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        assert_eq!(data.obs.len(), n * od, "obs rows");
        assert_eq!(data.next_obs.len(), n * od, "next_obs rows");
        assert_eq!(data.action.len(), n * ad, "action rows");
        if self.spec.predict_cost {
            assert_eq!(data.cost.len(), n, "cost rows");
        }
        n
    }

    /// Train on a whole data set (the authors retrain on the whole replay
    /// buffer every K env steps), warm-started from the current members.
    pub fn fit(&mut self, data: &ModelData, rng: &mut Rng) -> FitReport {
        let n = self.check_data(data);
        let (din, d) = (self.spec.input_dim(), self.spec.target_dim());
        let members = self.members.len();
        if n == 0 {
            return FitReport {
                elites: self.elites.clone(),
                holdout_mse: self.holdout_mse.clone(),
                ..Default::default()
            };
        }
        // Holdout split from one shuffle; with too little data, judge on the training set.
        let mut perm: Vec<u32> = (0..n as u32).collect();
        shuffle(&mut perm, rng);
        let mut nh = (n as f64 * self.cfg.holdout_fraction) as usize;
        if self.cfg.max_holdout > 0 {
            nh = nh.min(self.cfg.max_holdout);
        }
        nh = nh.min(n - 1);
        let (holdout, train) = perm.split_at(nh);
        let holdout: Vec<u32> = if holdout.is_empty() {
            train.to_vec()
        } else {
            holdout.to_vec()
        };
        let train = train.to_vec();

        // Standardise with the training split's statistics.
        let mut sum = vec![0.0f64; din];
        let mut sq = vec![0.0f64; din];
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        for &i in &train {
            let i = i as usize;
            let row = data.obs[i * od..(i + 1) * od]
                .iter()
                .chain(&data.action[i * ad..(i + 1) * ad]);
            for (f, &v) in row.enumerate() {
                sum[f] += v as f64;
                sq[f] += v as f64 * v as f64;
            }
        }
        let nt = train.len() as f64;
        for f in 0..din {
            let mean = sum[f] / nt;
            let std = (sq[f] / nt - mean * mean).max(0.0).sqrt();
            self.input_mean[f] = mean as f32;
            self.input_std[f] = if std < 1e-12 { 1.0 } else { std as f32 };
        }

        let bs = self.cfg.batch_size;
        let threads = match self.cfg.fit_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            t => t,
        }
        .clamp(1, members);
        // Members in contiguous groups, one thread each (the first on this one).
        let per_group = members.div_ceil(threads);
        let params = self.members[0].num_params();
        let mut scratch: Vec<FitScratch> = (0..members.div_ceil(per_group))
            .map(|_| FitScratch::new(din, d, bs, params))
            .collect();
        // Each member's share of the bounds' gradient, summed in member order
        // afterwards: the result does not depend on the thread count.
        let mut member_bounds = vec![0.0f32; members * 2 * d];
        let mut member_loss = vec![0.0f32; members];
        let mut d_bounds = vec![0.0f32; 2 * d];
        let mut order: Vec<Vec<u32>> = vec![train.clone(); members];
        let mut best = vec![f64::INFINITY; members];
        let mut since_update = 0usize;
        let mut report = FitReport {
            train_samples: train.len(),
            holdout_samples: holdout.len(),
            ..Default::default()
        };
        let mut nll_sum = vec![0.0f64; members];
        loop {
            for o in order.iter_mut() {
                shuffle(o, rng);
            }
            nll_sum.iter_mut().for_each(|s| *s = 0.0);
            let mut batches = 0usize;
            for start in (0..train.len()).step_by(bs) {
                let b = bs.min(train.len() - start);
                member_bounds.fill(0.0);
                let cols = Columns {
                    spec: &self.spec,
                    mean: &self.input_mean,
                    std: &self.input_std,
                };
                let bounds = (&self.max_logvar[..], &self.min_logvar[..]);
                let groups = self
                    .members
                    .chunks_mut(per_group)
                    .zip(self.opt.chunks_mut(per_group))
                    .zip(order.chunks(per_group))
                    .zip(member_bounds.chunks_mut(per_group * 2 * d))
                    .zip(member_loss.chunks_mut(per_group))
                    .zip(scratch.iter_mut());
                std::thread::scope(|scope| {
                    let mut here = None;
                    for (g, (((((nets, opts), orders), grads), losses), sc)) in groups.enumerate() {
                        let work = move || {
                            let members = nets.iter_mut().zip(opts.iter_mut()).zip(orders);
                            let outputs = grads.chunks_mut(2 * d).zip(losses.iter_mut());
                            for (((net, opt), ord), (grad, loss)) in members.zip(outputs) {
                                let rows = &ord[start..start + b];
                                *loss = sc.step(net, opt, cols, data, rows, bounds, grad);
                            }
                        };
                        if g == 0 {
                            here = Some(work);
                        } else {
                            scope.spawn(work);
                        }
                    }
                    if let Some(mut work) = here {
                        work();
                    }
                });
                for (sum, &l) in nll_sum.iter_mut().zip(&member_loss) {
                    *sum += l as f64;
                }
                d_bounds.fill(0.0);
                for grad in member_bounds.chunks(2 * d) {
                    for (total, g) in d_bounds.iter_mut().zip(grad) {
                        *total += g;
                    }
                }
                if self.cfg.learn_logvar_bounds {
                    let pen = self.cfg.logvar_bound_penalty;
                    let mut bounds: Vec<f32> = self
                        .max_logvar
                        .iter()
                        .chain(&self.min_logvar)
                        .copied()
                        .collect();
                    for (i, g) in d_bounds.iter_mut().enumerate() {
                        *g += if i < d { pen } else { -pen };
                    }
                    self.bound_opt.step(&mut bounds, &d_bounds);
                    let (mx, mn) = bounds.split_at(d);
                    self.max_logvar.copy_from_slice(mx);
                    self.min_logvar.copy_from_slice(mn);
                }
                batches += 1;
            }
            report.epochs += 1;
            self.holdout_mse = self.mse(data, &holdout);
            self.elites = ranked(&self.holdout_mse, self.cfg.elites);
            report.train_nll = nll_sum
                .iter()
                .map(|s| (s / batches as f64) as f32)
                .collect();
            // Early stopping as the authors do it: a member "improves" when its
            // holdout loss drops by more than min_improvement relative to its
            // best in this call.
            // A NaN loss (a diverged member) counts as +infinity: never an improvement.
            let mut updated = false;
            for (m, &l) in self.holdout_mse.iter().enumerate() {
                let l = loss_or_infinity(l) as f64;
                let improved = l < best[m]
                    && (best[m].is_infinite()
                        || (best[m] - l) / best[m] > self.cfg.min_improvement);
                if improved {
                    best[m] = l;
                    updated = true;
                }
            }
            since_update = if updated { 0 } else { since_update + 1 };
            if since_update > self.cfg.patience {
                report.stopped_early = true;
                break;
            }
            if self.cfg.max_epochs > 0 && report.epochs >= self.cfg.max_epochs {
                break;
            }
        }
        self.fits += 1;
        report.holdout_mse = self.holdout_mse.clone();
        report.elites = self.elites.clone();
        report
    }

    /// MSE of each member's mean on the given rows (mean over rows and targets).
    fn mse(&self, data: &ModelData, rows: &[u32]) -> Vec<f32> {
        let (din, d) = (self.spec.input_dim(), self.spec.target_dim());
        let chunk = 1024;
        let mut x = vec![0.0f32; din * chunk];
        let mut y = vec![0.0f32; d * chunk];
        let mut tape = TrainTape::default();
        let mut out = vec![0.0f64; self.members.len()];
        let cols = self.columns();
        for part in rows.chunks(chunk) {
            for (j, &i) in part.iter().enumerate() {
                cols.input(data, i as usize, &mut x[j * din..(j + 1) * din]);
                cols.target(data, i as usize, &mut y[j * d..(j + 1) * d]);
            }
            for (m, net) in self.members.iter().enumerate() {
                let pred = member_forward(net, &x, part.len(), &mut tape);
                for j in 0..part.len() {
                    for i in 0..d {
                        let e = (pred[j * 2 * d + i] - y[j * d + i]) as f64;
                        out[m] += e * e;
                    }
                }
            }
        }
        let denom = (rows.len() * d).max(1) as f64;
        out.iter().map(|s| (s / denom) as f32).collect()
    }

    /// Mean and bounded log-variance of member `m` for `n` transitions
    /// (row-major `obs`, `action`); outputs are row-major n x D.
    pub fn predict(
        &self,
        m: usize,
        obs: &[f32],
        action: &[f32],
        mean: &mut [f32],
        logvar: &mut [f32],
    ) {
        let (od, ad, d) = (self.spec.obs_dim, self.spec.act_dim, self.spec.target_dim());
        let n = obs.len() / od;
        assert_eq!(action.len(), n * ad);
        assert_eq!(mean.len(), n * d);
        assert_eq!(logvar.len(), n * d);
        let din = od + ad;
        let mut x = DMatrix::<f32>::zeros(din, n);
        for j in 0..n {
            let col = &mut x.as_mut_slice()[j * din..(j + 1) * din];
            for f in 0..od {
                col[f] = (obs[j * od + f] - self.input_mean[f]) / self.input_std[f];
            }
            for f in 0..ad {
                col[od + f] =
                    (action[j * ad + f] - self.input_mean[od + f]) / self.input_std[od + f];
            }
        }
        let mut tape = self.members[m].new_tape();
        let out = self.members[m].forward(&mut tape, &x).as_slice();
        for j in 0..n {
            for i in 0..d {
                mean[j * d + i] = out[j * 2 * d + i];
                logvar[j * d + i] = bounded_logvar(
                    out[j * 2 * d + d + i],
                    self.max_logvar[i],
                    self.min_logvar[i],
                );
            }
        }
    }

    /// Its whole training state (members, standardisation, log-variance
    /// bounds, elites, optimisers), for saving or restoring a checkpoint.
    pub fn visit(
        &mut self,
        name: &str,
        v: &mut dyn crate::state::StateVisitor,
    ) -> Result<(), String> {
        for (i, m) in self.members.iter_mut().enumerate() {
            v.net(&format!("{name}.member{i}"), m)?;
        }
        v.floats(&format!("{name}.input_mean"), &mut self.input_mean)?;
        v.floats(&format!("{name}.input_std"), &mut self.input_std)?;
        v.floats(&format!("{name}.max_logvar"), &mut self.max_logvar)?;
        v.floats(&format!("{name}.min_logvar"), &mut self.min_logvar)?;
        v.vector(&format!("{name}.holdout_mse"), &mut self.holdout_mse)?;
        v.index_list(&format!("{name}.elites"), &mut self.elites)?;
        v.counter(&format!("{name}.fits"), &mut self.fits)?;
        for (i, o) in self.opt.iter_mut().enumerate() {
            o.visit(&format!("{name}.member{i}.adam"), v)?;
        }
        self.bound_opt.visit(&format!("{name}.bounds.adam"), v)
    }

    /// The wire form (what the learner publishes on `weights/dynamics`).
    pub fn to_weights(&self, version: u64, trained_steps: u64) -> ModelWeights {
        ModelWeights {
            net: "dynamics".into(),
            version,
            learner: 0,
            spec: self.spec.clone(),
            members: self
                .members
                .iter()
                .map(|m| MemberWeights {
                    spec: m.spec().clone(),
                    params: m.params().to_vec(),
                })
                .collect(),
            input_mean: self.input_mean.clone(),
            input_std: self.input_std.clone(),
            max_logvar: self.max_logvar.clone(),
            min_logvar: self.min_logvar.clone(),
            elites: self.elites.iter().map(|&e| e as u32).collect(),
            holdout_mse: self.holdout_mse.clone(),
            trained_steps,
            fits: self.fits,
        }
    }

    /// Rebuild from the wire form (e.g. a checkpoint); the optimiser starts afresh.
    /// `cfg` must describe the same architecture.
    pub fn from_weights(w: &ModelWeights, cfg: EnsembleConfig) -> Result<Self, String> {
        cfg.validate("dynamics")?;
        if cfg.members != w.members.len() || cfg.hidden != w.spec.hidden {
            return Err(format!(
                "the config asks for {} members of {:?}, the weights hold {} of {:?}",
                cfg.members,
                cfg.hidden,
                w.members.len(),
                w.spec.hidden
            ));
        }
        let members = w
            .members
            .iter()
            .map(|m| Mlp::from_params(m.spec.clone(), m.params.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let mut e = Ensemble {
            spec: w.spec.clone(),
            members,
            input_mean: w.input_mean.clone(),
            input_std: w.input_std.clone(),
            max_logvar: w.max_logvar.clone(),
            min_logvar: w.min_logvar.clone(),
            elites: w.elites.iter().map(|&e| e as usize).collect(),
            holdout_mse: w.holdout_mse.clone(),
            fits: w.fits,
            opt: Vec::new(),
            bound_opt: Adam::new(2 * w.spec.target_dim(), AdamConfig::lr(cfg.lr)),
            cfg,
        };
        e.opt = e.make_optimisers();
        Ok(e)
    }
}

/// Fisher-Yates.
fn shuffle(v: &mut [u32], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

/// A loss with NaN (of either sign: a diverged member) read as +infinity.
fn loss_or_infinity(l: f32) -> f32 {
    if l.is_nan() {
        f32::INFINITY
    } else {
        l
    }
}

/// Indices of the `k` smallest losses, smallest first (NaN as +infinity).
fn ranked(losses: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..losses.len()).collect();
    idx.sort_by(|&a, &b| {
        loss_or_infinity(losses[a])
            .total_cmp(&loss_or_infinity(losses[b]))
            .then(a.cmp(&b))
    });
    idx.truncate(k);
    idx
}

/// The planner's ensemble: elites only, packed, with a fused sampling head.
#[derive(Clone, Debug)]
pub struct PackedEnsemble {
    spec: EnsembleSpec,
    members: Vec<PackedMlp>,
    member_ids: Vec<usize>,
    max_logvar: Vec<f32>,
    min_logvar: Vec<f32>,
    pub version: u64,
}

impl PackedEnsemble {
    fn build(
        spec: &EnsembleSpec,
        nets: &[&Mlp],
        ids: &[usize],
        mean: &[f32],
        std: &[f32],
        bounds: (&[f32], &[f32]),
        version: u64,
    ) -> Self {
        // x' = (x - mean) / std = x * (1/std) - mean/std, folded into layer 0.
        let scale: Vec<f32> = std.iter().map(|s| 1.0 / s).collect();
        let shift: Vec<f32> = mean.iter().zip(std).map(|(m, s)| -m / s).collect();
        PackedEnsemble {
            spec: spec.clone(),
            members: nets
                .iter()
                .map(|n| PackedMlp::new(n, Some((&scale, &shift)), None))
                .collect(),
            member_ids: ids.to_vec(),
            max_logvar: bounds.0.to_vec(),
            min_logvar: bounds.1.to_vec(),
            version,
        }
    }

    pub fn from_ensemble(e: &Ensemble, version: u64) -> Self {
        let nets: Vec<&Mlp> = e.elites.iter().map(|&i| &e.members[i]).collect();
        Self::build(
            &e.spec,
            &nets,
            &e.elites,
            &e.input_mean,
            &e.input_std,
            (&e.max_logvar, &e.min_logvar),
            version,
        )
    }

    /// From a validated wire message.
    pub fn from_weights(w: &ModelWeights) -> Result<Self, String> {
        let nets = w
            .elites
            .iter()
            .map(|&i| {
                let m = &w.members[i as usize];
                Mlp::from_params(m.spec.clone(), m.params.clone())
            })
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<&Mlp> = nets.iter().collect();
        let ids: Vec<usize> = w.elites.iter().map(|&i| i as usize).collect();
        Ok(Self::build(
            &w.spec,
            &refs,
            &ids,
            &w.input_mean,
            &w.input_std,
            (&w.max_logvar, &w.min_logvar),
            w.version,
        ))
    }

    pub fn spec(&self) -> &EnsembleSpec {
        &self.spec
    }
    /// Members in use (the elites), in elite order.
    pub fn len(&self) -> usize {
        self.members.len()
    }
    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }
    /// The ensemble index of member slot `g`.
    pub fn member_id(&self, g: usize) -> usize {
        self.member_ids[g]
    }
    /// GEMM FLOPs of one member on one sample.
    pub fn flops_per_sample(&self) -> usize {
        self.members[0].flops_per_sample()
    }

    /// One model step of member slot `g` on columns `c0 .. c0 + n` of `xa`
    /// (`input_dim` rows, leading dimension `ld`, feature-major: rows
    /// `0..obs_dim` the states, the rest the actions; readable up to the next
    /// multiple of 16 columns after `c0 + n`, `c0` a multiple of 16).
    ///
    /// The state rows become the sampled next states `s + mean + std * eps`
    /// (PETS' probabilistic propagation); the reward and (when modelled) the
    /// cost samples go to `reward[c0..c0 + n]` and `cost[c0..c0 + n]`.
    /// `eps` holds `target_dim` rows of `n` standard normals; `None` takes the
    /// mean (deterministic propagation).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &self,
        g: usize,
        xa: &mut [f32],
        ld: usize,
        c0: usize,
        n: usize,
        eps: Option<&[f32]>,
        reward: &mut [f32],
        cost: &mut [f32],
        scratch: &mut PackedScratch,
    ) {
        assert!(
            c0.is_multiple_of(LANES),
            "blocks start on a vector boundary"
        );
        assert!(
            c0 + computed_cols(n) <= ld,
            "block overruns the leading dimension"
        );
        let d = self.spec.target_dim();
        if let Some(e) = eps {
            assert!(e.len() >= d * n, "eps holds target_dim rows of n");
        }
        assert!(reward.len() >= c0 + n);
        if self.spec.predict_cost {
            assert!(cost.len() >= c0 + n);
        }
        let (out, ldo) = self.members[g].forward(&xa[c0..], ld, n, scratch);
        let head = Head {
            d,
            od: self.spec.obs_dim,
            max: &self.max_logvar,
            min: &self.min_logvar,
        };
        head.run(
            out,
            ldo,
            n,
            eps,
            &mut xa[c0..],
            ld,
            &mut reward[c0..],
            &mut cost[c0..],
        );
    }
}

/// The sampling head: bounded log-variance, std = exp(lv / 2), sample, and
/// the next state as state + delta.
struct Head<'a> {
    d: usize,
    od: usize,
    max: &'a [f32],
    min: &'a [f32],
}

impl Head<'_> {
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        out: &[f32],
        ldo: usize,
        n: usize,
        eps: Option<&[f32]>,
        xa: &mut [f32],
        ld: usize,
        reward: &mut [f32],
        cost: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if Kernel::detected() == Kernel::Avx512 {
            // SAFETY: the Avx512 kernel is chosen only on a CPU with every
            // feature run_avx512 enables (Kernel::required_features).
            unsafe { self.run_avx512(out, ldo, n, eps, xa, ld, reward, cost) };
            return;
        }
        self.run_any(out, ldo, n, eps, xa, ld, reward, cost);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512vl")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn run_avx512(
        &self,
        out: &[f32],
        ldo: usize,
        n: usize,
        eps: Option<&[f32]>,
        xa: &mut [f32],
        ld: usize,
        reward: &mut [f32],
        cost: &mut [f32],
    ) {
        self.run_any(out, ldo, n, eps, xa, ld, reward, cost);
    }

    /// Plain loops over contiguous rows: LLVM vectorises them (fastmath is branch-free).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn run_any(
        &self,
        out: &[f32],
        ldo: usize,
        n: usize,
        eps: Option<&[f32]>,
        xa: &mut [f32],
        ld: usize,
        reward: &mut [f32],
        cost: &mut [f32],
    ) {
        let (d, od) = (self.d, self.od);
        for i in 0..d {
            let mean = &out[i * ldo..i * ldo + n];
            let dst: &mut [f32] = if i < od {
                &mut xa[i * ld..i * ld + n]
            } else if i == od {
                &mut reward[..n]
            } else {
                &mut cost[..n]
            };
            let add = if i < od { 1.0f32 } else { 0.0 };
            match eps {
                Some(e) => {
                    let raw = &out[(d + i) * ldo..(d + i) * ldo + n];
                    let e = &e[i * n..(i + 1) * n];
                    let (mx, mn) = (self.max[i], self.min[i]);
                    for j in 0..n {
                        let lv = mx - fastmath::softplus(mx - raw[j]);
                        let lv = mn + fastmath::softplus(lv - mn);
                        let s = mean[j] + fastmath::exp(0.5 * lv) * e[j];
                        dst[j] = add * dst[j] + s;
                    }
                }
                None => {
                    for j in 0..n {
                        dst[j] = add * dst[j] + mean[j];
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::packed::padded_ld;

    fn spec(od: usize, ad: usize, cost: bool, hidden: Vec<usize>) -> EnsembleSpec {
        EnsembleSpec {
            obs_dim: od,
            act_dim: ad,
            predict_cost: cost,
            hidden,
            activation: Activation::Silu,
        }
    }

    /// The NLL's gradient through a whole member (head + Mlp backward), and
    /// with respect to the bounds, against central differences in f64.
    #[test]
    fn nll_gradient_matches_finite_differences() {
        for act in [Activation::Silu, Activation::Tanh, Activation::Relu] {
            let mut rng = Rng::new(7);
            let mut s = spec(3, 2, true, vec![6, 5]);
            s.activation = act;
            let ms = s.member_spec();
            let net: Mlp<f64> = Mlp::new(ms.clone(), &mut rng);
            let (b, d) = (5, s.target_dim());
            let x = DMatrix::<f64>::from_fn(s.input_dim(), b, |_, _| rng.normal());
            let y: Vec<f64> = (0..d * b).map(|_| rng.normal()).collect();
            // Bounds close enough to the raw outputs that both softplus branches matter.
            let max: Vec<f64> = (0..d).map(|_| 0.3 + 0.2 * rng.normal()).collect();
            let min: Vec<f64> = (0..d).map(|_| -1.0 + 0.2 * rng.normal()).collect();
            let loss = |net: &Mlp<f64>, max: &[f64], min: &[f64]| {
                // Independent of the training path: Mlp's own forward.
                let mut tape = net.new_tape();
                let out = net.forward(&mut tape, &x).as_slice().to_vec();
                let mut dr = vec![0.0; out.len()];
                let (mut a, mut c) = (vec![0.0; d], vec![0.0; d]);
                gaussian_nll(&out, &y, max, min, &mut dr, &mut a, &mut c)
            };
            // The training path: member_forward / member_backward.
            let mut tape = TrainTape::default();
            let out = member_forward(&net, x.as_slice(), b, &mut tape).to_vec();
            let mut d_raw = vec![0.0; 2 * d * b];
            let (mut dmax, mut dmin) = (vec![0.0; d], vec![0.0; d]);
            gaussian_nll(&out, &y, &max, &min, &mut d_raw, &mut dmax, &mut dmin);
            let mut grad = vec![0.0; net.num_params()];
            member_backward(&net, &mut tape, &d_raw, b, &mut grad);
            let h = 1e-6;
            for (i, &g) in grad.iter().enumerate() {
                let mut p = net.clone();
                p.params_mut()[i] += h;
                let up = loss(&p, &max, &min);
                p.params_mut()[i] -= 2.0 * h;
                let fd = (up - loss(&p, &max, &min)) / (2.0 * h);
                assert!(
                    (fd - g).abs() < 1e-6 * (1.0 + fd.abs()),
                    "param {i}: fd {fd} vs {g}"
                );
            }
            for i in 0..d {
                for (which, analytic) in [(0, dmax[i]), (1, dmin[i])] {
                    let (mut mx, mut mn) = (max.clone(), min.clone());
                    let v = if which == 0 { &mut mx } else { &mut mn };
                    v[i] += h;
                    let up = loss(&net, &mx, &mn);
                    let v = if which == 0 { &mut mx } else { &mut mn };
                    v[i] -= 2.0 * h;
                    let fd = (up - loss(&net, &mx, &mn)) / (2.0 * h);
                    assert!(
                        (fd - analytic).abs() < 1e-7 * (1.0 + fd.abs()),
                        "bound {which}/{i}: fd {fd} vs {analytic}"
                    );
                }
            }
        }
    }

    /// Members fitted side by side give the same ensemble, bit for bit, as
    /// members fitted one after the other (learnt bounds couple them).
    #[test]
    fn fit_threads_do_not_change_the_result() {
        let (od, ad, n) = (3usize, 2usize, 700usize);
        let mut rng = Rng::new(11);
        let mut v = |k: usize| (0..k).map(|_| rng.normal_f32()).collect::<Vec<f32>>();
        let (obs, act, next, rew, cost) = (v(n * od), v(n * ad), v(n * od), v(n), v(n));
        let data = ModelData {
            obs: &obs,
            action: &act,
            next_obs: &next,
            reward: &rew,
            cost: &cost,
        };
        let fit = |threads: usize| {
            let cfg = EnsembleConfig {
                members: 5,
                elites: 3,
                hidden: vec![16, 16],
                weight_decay: vec![1e-4; 3],
                batch_size: 64,
                max_epochs: 3,
                learn_logvar_bounds: true,
                fit_threads: threads,
                ..Default::default()
            };
            let mut rng = Rng::new(5);
            let mut ens = Ensemble::new(od, ad, true, cfg, &mut rng);
            let report = ens.fit(&data, &mut rng);
            (ens, report)
        };
        let (one, r1) = fit(1);
        assert_eq!(r1.epochs, 3);
        for threads in [2, 3, 5, 8] {
            let (many, r) = fit(threads);
            assert_eq!(r.train_nll, r1.train_nll, "{threads} threads");
            assert_eq!(r.holdout_mse, r1.holdout_mse, "{threads} threads");
            assert_eq!(
                many.logvar_bounds(),
                one.logvar_bounds(),
                "{threads} threads"
            );
            for (a, b) in many.members().iter().zip(one.members()) {
                assert_eq!(a.params(), b.params(), "{threads} threads");
            }
        }
    }

    /// s' = A s + B a + noise, r = c.s + noise: the fitted members recover
    /// the mean map and the per-target noise variance.
    #[test]
    fn fit_recovers_a_linear_gaussian_system() {
        let mut rng = Rng::new(3);
        let (od, ad, n) = (2usize, 1usize, 16000usize);
        let a = [[0.9f32, 0.2], [-0.1, 0.8]];
        let bvec = [0.5f32, -0.3];
        let c = [1.0f32, -2.0];
        let noise = [0.05f32, 0.1, 0.2];
        let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
        for _ in 0..n {
            let s = [rng.normal_f32(), rng.normal_f32()];
            let u = rng.uniform_f32(-1.0, 1.0);
            for i in 0..od {
                let mean = a[i][0] * s[0] + a[i][1] * s[1] + bvec[i] * u;
                next.push(mean + noise[i] * rng.normal_f32());
            }
            rew.push(c[0] * s[0] + c[1] * s[1] + noise[2] * rng.normal_f32());
            obs.extend_from_slice(&s);
            act.push(u);
        }
        let cfg = EnsembleConfig {
            members: 3,
            elites: 2,
            hidden: vec![32, 32],
            weight_decay: vec![0.0; 3],
            max_epochs: 50,
            ..Default::default()
        };
        let mut ens = Ensemble::new(od, ad, false, cfg, &mut rng);
        let data = ModelData {
            obs: &obs,
            action: &act,
            next_obs: &next,
            reward: &rew,
            cost: &[],
        };
        let report = ens.fit(&data, &mut rng);
        eprintln!("{report:?}");
        assert!(report.epochs >= 5, "{report:?}");
        assert_eq!(report.elites.len(), 2);
        // Held-out MSE near the noise floor (mean of the three variances).
        let floor = noise.iter().map(|s| s * s).sum::<f32>() / 3.0;
        for &m in &report.elites {
            assert!(report.holdout_mse[m] < 1.5 * floor, "{report:?}");
        }
        // Probe points: mean within 0.05 of truth, std within 30 % of the noise.
        let probes = [[0.3f32, -0.5, 0.2], [-1.0, 0.7, -0.6], [0.0, 0.0, 0.9]];
        for p in probes {
            let (mut mean, mut lv) = (vec![0.0; 3], vec![0.0; 3]);
            ens.predict(ens.elites()[0], &p[..2], &p[2..], &mut mean, &mut lv);
            let s = [p[0], p[1]];
            for i in 0..od {
                let want = a[i][0] * s[0] + a[i][1] * s[1] + bvec[i] * p[2] - s[i];
                assert!(
                    (mean[i] - want).abs() < 0.05,
                    "delta {i}: {} vs {want}",
                    mean[i]
                );
            }
            let want_r = c[0] * s[0] + c[1] * s[1];
            assert!(
                (mean[2] - want_r).abs() < 0.08,
                "reward {} vs {want_r}",
                mean[2]
            );
            for i in 0..3 {
                let std = (0.5 * lv[i]).exp();
                assert!(
                    (std / noise[i] - 1.0).abs() < 0.3,
                    "target {i}: std {std} vs {}",
                    noise[i]
                );
            }
        }
        // A second fit warm-starts: it begins from the trained members, so
        // its first epoch is already near the floor.
        let before = ens.holdout_mse().to_vec();
        let again = {
            let mut e2 = ens.clone();
            e2.cfg.max_epochs = 1;
            e2.fit(&data, &mut rng)
        };
        for &m in &again.elites {
            assert!(
                again.holdout_mse[m] < 2.0 * before[m].max(floor),
                "{again:?}"
            );
        }
    }

    /// A diverged member (NaN parameters, so a NaN holdout MSE) neither keeps
    /// early stopping from firing nor ranks among the elites. Its parameters
    /// are a negative NaN, which `total_cmp` alone would sort first.
    #[test]
    fn a_diverged_member_is_ranked_last_and_does_not_block_early_stopping() {
        let (od, ad, n) = (2usize, 1usize, 200usize);
        let mut rng = Rng::new(21);
        let mut v = |k: usize| (0..k).map(|_| rng.normal_f32()).collect::<Vec<f32>>();
        let (obs, act, next, rew) = (v(n * od), v(n * ad), v(n * od), v(n));
        let data = ModelData {
            obs: &obs,
            action: &act,
            next_obs: &next,
            reward: &rew,
            cost: &[],
        };
        // A cap far beyond what early stopping needs on pure noise: with the
        // NaN counted as an improvement every epoch, the fit runs to the cap
        // (with max_epochs = 0 it would never end).
        let cap = 300;
        let cfg = EnsembleConfig {
            members: 4,
            elites: 3,
            hidden: vec![8, 8],
            weight_decay: vec![0.0; 3],
            batch_size: 64,
            max_epochs: cap,
            patience: 2,
            fit_threads: 1,
            ..Default::default()
        };
        let mut ens = Ensemble::new(od, ad, false, cfg, &mut rng);
        ens.members[1].params_mut().fill(-f32::NAN);
        let report = ens.fit(&data, &mut rng);
        assert!(report.holdout_mse[1].is_nan(), "{report:?}");
        assert!(report.stopped_early, "{report:?}");
        assert!(report.epochs < cap, "{report:?}");
        assert!(!report.elites.contains(&1), "{report:?}");
        assert_eq!(ens.elites(), &report.elites[..]);
    }

    /// NaN of either sign ranks as +infinity: after every number, ties by index.
    #[test]
    fn ranked_puts_nan_of_either_sign_last() {
        let losses = [1.0, -f32::NAN, f32::NAN, 0.5, f32::INFINITY, -2.0];
        assert_eq!(ranked(&losses, 6), vec![5, 3, 0, 1, 2, 4]);
        assert_eq!(ranked(&losses, 3), vec![5, 3, 0]);
    }

    #[test]
    fn wire_round_trip_and_packed_forward_agree() {
        let mut rng = Rng::new(9);
        let cfg = EnsembleConfig {
            members: 4,
            elites: 3,
            hidden: vec![24, 24],
            weight_decay: vec![0.0; 3],
            ..Default::default()
        };
        let mut ens = Ensemble::new(4, 2, true, cfg.clone(), &mut rng);
        // A non-trivial normaliser, bounds and elites.
        ens.input_mean = vec![0.5, -1.0, 2.0, 0.0, 0.1, -0.2];
        ens.input_std = vec![2.0, 0.5, 1.5, 1.0, 0.7, 1.3];
        ens.elites = vec![2, 0, 3];
        ens.max_logvar = vec![0.3; 6];
        // The wire round trip is tested beside the codec (saferl-core's wire).
        let back = ens.to_weights(12, 3400);
        let e2 = Ensemble::from_weights(&back, cfg).unwrap();
        assert_eq!(e2.elites(), ens.elites());
        // Packed, deterministic step == Mlp prediction of the mean.
        let packed = PackedEnsemble::from_weights(&back).unwrap();
        assert_eq!(packed.len(), 3);
        assert_eq!(packed.member_id(0), 2);
        let n = 21;
        let ld = padded_ld(n);
        let mut xa = vec![0.0f32; 6 * ld];
        let (mut obs, mut act) = (vec![], vec![]);
        for j in 0..n {
            for f in 0..6 {
                let v = rng.uniform_f32(-2.0, 2.0);
                xa[f * ld + j] = v;
                if f < 4 {
                    obs.push(v)
                } else {
                    act.push(v)
                }
            }
        }
        let (mut mean, mut lv) = (vec![0.0; n * 6], vec![0.0; n * 6]);
        e2.predict(2, &obs, &act, &mut mean, &mut lv);
        let (mut rew, mut cost) = (vec![0.0; ld], vec![0.0; ld]);
        let mut scratch = PackedScratch::new();
        let mut xa_det = xa.clone();
        packed.step(
            0,
            &mut xa_det,
            ld,
            0,
            n,
            None,
            &mut rew,
            &mut cost,
            &mut scratch,
        );
        for j in 0..n {
            for f in 0..4 {
                let want = obs[j * 4 + f] + mean[j * 6 + f];
                assert!(
                    (xa_det[f * ld + j] - want).abs() < 1e-4,
                    "state {f} col {j}"
                );
            }
            assert!((rew[j] - mean[j * 6 + 4]).abs() < 1e-4);
            assert!((cost[j] - mean[j * 6 + 5]).abs() < 1e-4);
        }
        // With unit noise, the sample moves by exactly std = exp(lv / 2).
        let eps = vec![1.0f32; 6 * n];
        packed.step(
            0,
            &mut xa,
            ld,
            0,
            n,
            Some(&eps),
            &mut rew,
            &mut cost,
            &mut scratch,
        );
        for j in 0..n {
            for f in 0..4 {
                let want = obs[j * 4 + f] + mean[j * 6 + f] + (0.5 * lv[j * 6 + f]).exp();
                assert!(
                    (xa[f * ld + j] - want).abs() < 1e-4,
                    "sampled state {f} col {j}"
                );
            }
            let want = mean[j * 6 + 4] + (0.5 * lv[j * 6 + 4]).exp();
            assert!((rew[j] - want).abs() < 1e-4);
        }
    }
}
