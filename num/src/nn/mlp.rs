//! Multi-layer perceptron with an exact backward pass and a forward-mode JVP.
//!
//! Layout, chosen so that every product is one strided GEMM and checkpoints
//! match PyTorch without a transpose:
//! - a batch is an nalgebra `DMatrix` of shape (features, batch): column b is
//!   sample b, contiguous (the same memory as PyTorch's `[batch, features]`);
//! - all parameters live in one flat vector; layer l holds its weight
//!   `[out, in]` row-major (PyTorch's `nn.Linear.weight`) followed by its bias.
//!   Gradients, Adam moments and Polyak targets use the same flat layout.
//!
//! A [`Tape`] holds every buffer a pass needs; after the first call at a given
//! batch size, forward, backward and JVP allocate nothing.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::float::{gemm, Float, Strided};
use crate::rng::Rng;

/// Elementwise nonlinearity after a linear layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Identity,
    Relu,
    Tanh,
    /// x * sigmoid(x), a.k.a. swish.
    Silu,
}

/// y <- f(y + bias) per column (bias broadcast over the batch).
#[inline(always)]
fn bias_then<T: Float>(y: &mut [T], bias: &[T], f: impl Fn(T) -> T) {
    for col in y.chunks_exact_mut(bias.len()) {
        for (v, &b) in col.iter_mut().zip(bias) {
            *v = f(*v + b);
        }
    }
}

#[inline]
fn sigmoid<T: Float>(z: T) -> T {
    T::ONE / (T::ONE + (-z).exp())
}

/// Shape of an MLP: layer widths from input to output and the activations.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpSpec {
    /// `[input, hidden..., output]`; at least two entries.
    pub sizes: Vec<usize>,
    pub hidden: Activation,
    pub output: Activation,
}

impl MlpSpec {
    pub fn new(sizes: Vec<usize>, hidden: Activation, output: Activation) -> Self {
        assert!(sizes.len() >= 2, "an MLP needs an input and an output size");
        assert!(sizes.iter().all(|&s| s > 0), "layer sizes must be positive");
        MlpSpec {
            sizes,
            hidden,
            output,
        }
    }
    /// `input`, then the `hidden` widths, then `output`.
    pub fn layered(
        input: usize,
        hidden_sizes: &[usize],
        output: usize,
        hidden: Activation,
        output_activation: Activation,
    ) -> Self {
        let mut sizes = Vec::with_capacity(hidden_sizes.len() + 2);
        sizes.push(input);
        sizes.extend_from_slice(hidden_sizes);
        sizes.push(output);
        Self::new(sizes, hidden, output_activation)
    }
    pub fn input(&self) -> usize {
        self.sizes[0]
    }
    pub fn output_dim(&self) -> usize {
        *self.sizes.last().unwrap()
    }
    pub fn layers(&self) -> usize {
        self.sizes.len() - 1
    }
    pub fn activation(&self, layer: usize) -> Activation {
        if layer + 1 == self.layers() {
            self.output
        } else {
            self.hidden
        }
    }
    pub fn num_params(&self) -> usize {
        self.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }
    /// Multiply-adds x 2 of one forward pass per sample.
    pub fn forward_flops_per_sample(&self) -> usize {
        self.sizes.windows(2).map(|w| 2 * w[0] * w[1]).sum()
    }
    /// Where layer `l`'s weight and bias start in the flat parameter vector.
    pub fn offsets(&self, l: usize) -> (usize, usize) {
        let start: usize = self.sizes[..l + 1]
            .windows(2)
            .map(|w| w[0] * w[1] + w[1])
            .sum();
        let (i, o) = (self.sizes[l], self.sizes[l + 1]);
        (start, start + i * o)
    }
}

/// Per-layer views of a flat parameter (or gradient) vector.
#[derive(Clone, Copy, Debug)]
struct LayerSlot {
    input: usize,
    output: usize,
    w: usize,
    b: usize,
    act: Activation,
}

/// An MLP: its spec and its flat parameters.
#[derive(Clone, Debug)]
pub struct Mlp<T: Float = f32> {
    spec: MlpSpec,
    slots: Vec<LayerSlot>,
    params: Vec<T>,
}

/// Buffers for one network at one batch size: activations kept for the
/// backward pass and scratch for gradients and tangents.
#[derive(Clone, Debug)]
pub struct Tape<T: Float = f32> {
    /// xs[0] is the input; xs[l + 1] is layer l's output.
    xs: Vec<DMatrix<T>>,
    /// Pre-activations, kept only for layers whose derivative needs them.
    zs: Vec<DMatrix<T>>,
    scratch: [DMatrix<T>; 2],
}

/// Reshape `m` to `rows x cols`, reusing its allocation (no copy of content is kept).
pub fn reshape<T: Float>(m: &mut DMatrix<T>, rows: usize, cols: usize) {
    if m.nrows() == rows && m.ncols() == cols {
        return;
    }
    let mut v: Vec<T> = std::mem::replace(m, DMatrix::from_vec(0, 0, Vec::new()))
        .data
        .into();
    v.resize(rows * cols, T::ZERO);
    *m = DMatrix::from_vec(rows, cols, v);
}

fn empty<T: Float>() -> DMatrix<T> {
    DMatrix::from_vec(0, 0, Vec::new())
}

impl<T: Float> Tape<T> {
    pub fn new(spec: &MlpSpec) -> Self {
        Tape {
            xs: (0..=spec.layers()).map(|_| empty()).collect(),
            zs: (0..spec.layers()).map(|_| empty()).collect(),
            scratch: [empty(), empty()],
        }
    }

    /// The input buffer, shaped (input, batch), to fill before [`Mlp::forward_tape`].
    pub fn input_mut(&mut self, spec: &MlpSpec, batch: usize) -> &mut DMatrix<T> {
        reshape(&mut self.xs[0], spec.input(), batch);
        &mut self.xs[0]
    }

    pub fn input(&self) -> &DMatrix<T> {
        &self.xs[0]
    }

    /// The last forward pass's output, shaped (output, batch).
    pub fn output(&self) -> &DMatrix<T> {
        self.xs.last().unwrap()
    }

    pub fn batch(&self) -> usize {
        self.xs[0].ncols()
    }
}

impl<T: Float> Mlp<T> {
    /// PyTorch's default `nn.Linear` initialisation: weights and biases
    /// uniform in +-1/sqrt(fan_in).
    pub fn new(spec: MlpSpec, rng: &mut Rng) -> Self {
        let mut params = vec![T::ZERO; spec.num_params()];
        for l in 0..spec.layers() {
            let bound = 1.0 / (spec.sizes[l] as f64).sqrt();
            let (w, _) = spec.offsets(l);
            let end = w + spec.sizes[l] * spec.sizes[l + 1] + spec.sizes[l + 1];
            for p in &mut params[w..end] {
                *p = T::from_f64(rng.uniform_range(-bound, bound));
            }
        }
        Self::from_params(spec, params).expect("sizes agree by construction")
    }

    /// Build from flat parameters; fails if their count does not match the spec.
    pub fn from_params(spec: MlpSpec, params: Vec<T>) -> Result<Self, String> {
        if params.len() != spec.num_params() {
            return Err(format!(
                "expected {} parameters for sizes {:?}, got {}",
                spec.num_params(),
                spec.sizes,
                params.len()
            ));
        }
        let slots = (0..spec.layers())
            .map(|l| {
                let (w, b) = spec.offsets(l);
                LayerSlot {
                    input: spec.sizes[l],
                    output: spec.sizes[l + 1],
                    w,
                    b,
                    act: spec.activation(l),
                }
            })
            .collect();
        Ok(Mlp {
            spec,
            slots,
            params,
        })
    }

    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }
    pub fn num_params(&self) -> usize {
        self.params.len()
    }
    pub fn params(&self) -> &[T] {
        &self.params
    }
    pub fn params_mut(&mut self) -> &mut [T] {
        &mut self.params
    }
    pub fn new_tape(&self) -> Tape<T> {
        Tape::new(&self.spec)
    }

    /// Layer `l`'s weight `[out, in]` row-major and bias, as slices.
    pub fn layer(&self, l: usize) -> (&[T], &[T]) {
        let s = &self.slots[l];
        (&self.params[s.w..s.b], &self.params[s.b..s.b + s.output])
    }

    /// Forward pass of `x` (input, batch); returns the output (output, batch).
    pub fn forward<'t>(&self, tape: &'t mut Tape<T>, x: &DMatrix<T>) -> &'t DMatrix<T> {
        assert_eq!(x.nrows(), self.spec.input(), "input has the wrong width");
        tape.input_mut(&self.spec, x.ncols())
            .as_mut_slice()
            .copy_from_slice(x.as_slice());
        self.forward_tape(tape)
    }

    /// Forward pass of the input already placed by [`Tape::input_mut`].
    pub fn forward_tape<'t>(&self, tape: &'t mut Tape<T>) -> &'t DMatrix<T> {
        let batch = tape.xs[0].ncols();
        assert_eq!(tape.xs[0].nrows(), self.spec.input(), "tape input width");
        for (l, s) in self.slots.iter().enumerate() {
            let (before, after) = tape.xs.split_at_mut(l + 1);
            let x = &before[l];
            let y = &mut after[0];
            reshape(y, s.output, batch);
            gemm(
                T::ONE,
                &self.params[s.w..s.b],
                Strided::row_major(s.output, s.input),
                x.as_slice(),
                Strided::col_major(s.input, batch),
                T::ZERO,
                y.as_mut_slice(),
                Strided::col_major(s.output, batch),
            );
            let bias = &self.params[s.b..s.b + s.output];
            let y = y.as_mut_slice();
            match s.act {
                Activation::Identity => bias_then(y, bias, |z| z),
                Activation::Relu => bias_then(y, bias, |z| z.max(T::ZERO)),
                Activation::Tanh => bias_then(y, bias, |z| z.tanh()),
                Activation::Silu => {
                    let z = &mut tape.zs[l];
                    reshape(z, s.output, batch);
                    let z = z.as_mut_slice();
                    for (yc, zc) in y
                        .chunks_exact_mut(s.output)
                        .zip(z.chunks_exact_mut(s.output))
                    {
                        for ((yv, zv), &bv) in yc.iter_mut().zip(zc.iter_mut()).zip(bias) {
                            *zv = *yv + bv;
                            *yv = *zv * sigmoid(*zv);
                        }
                    }
                }
            }
        }
        tape.output()
    }

    /// Backward pass after [`forward`](Self::forward) on the same tape.
    ///
    /// `dy` is dLoss/dOutput (output, batch). Parameter gradients are written
    /// into `grad` (flat, same layout as the parameters) when given; the input
    /// gradient into `dx` when given. Skipping either skips its GEMMs.
    pub fn backward(
        &self,
        tape: &mut Tape<T>,
        dy: &DMatrix<T>,
        grad: Option<&mut [T]>,
        dx: Option<&mut DMatrix<T>>,
    ) {
        self.backward_impl(tape, dy, grad, dx, false);
    }

    /// Like [`backward`](Self::backward), but *adds* the parameter gradients
    /// into `grad` (for losses summed over several passes).
    pub fn backward_acc(
        &self,
        tape: &mut Tape<T>,
        dy: &DMatrix<T>,
        grad: Option<&mut [T]>,
        dx: Option<&mut DMatrix<T>>,
    ) {
        self.backward_impl(tape, dy, grad, dx, true);
    }

    fn backward_impl(
        &self,
        tape: &mut Tape<T>,
        dy: &DMatrix<T>,
        mut grad: Option<&mut [T]>,
        dx: Option<&mut DMatrix<T>>,
        accumulate: bool,
    ) {
        let batch = tape.batch();
        assert_eq!(dy.nrows(), self.spec.output_dim(), "dy rows");
        assert_eq!(dy.ncols(), batch, "dy batch");
        if let Some(g) = grad.as_deref() {
            assert_eq!(g.len(), self.params.len(), "gradient length");
        }
        let [mut cur, mut next] = std::mem::replace(&mut tape.scratch, [empty(), empty()]);
        reshape(&mut cur, dy.nrows(), batch);
        cur.as_mut_slice().copy_from_slice(dy.as_slice());
        let want_dx = dx.is_some();
        for (l, s) in self.slots.iter().enumerate().rev() {
            // dZ = dY * act'(Z)
            let y = tape.xs[l + 1].as_slice();
            let d = cur.as_mut_slice();
            match s.act {
                Activation::Identity => {}
                Activation::Relu => {
                    // A select, not a branch, so that it vectorises.
                    for (dv, &yv) in d.iter_mut().zip(y) {
                        *dv = if yv > T::ZERO { *dv } else { T::ZERO };
                    }
                }
                Activation::Tanh => {
                    for (dv, &yv) in d.iter_mut().zip(y) {
                        *dv *= T::ONE - yv * yv;
                    }
                }
                Activation::Silu => {
                    let z = tape.zs[l].as_slice();
                    for (dv, &zv) in d.iter_mut().zip(z) {
                        let sg = sigmoid(zv);
                        *dv *= sg * (T::ONE + zv * (T::ONE - sg));
                    }
                }
            }
            let x = tape.xs[l].as_slice();
            if let Some(g) = grad.as_deref_mut() {
                gemm(
                    T::ONE,
                    d,
                    Strided::col_major(s.output, batch),
                    x,
                    Strided::col_major(s.input, batch).t(),
                    if accumulate { T::ONE } else { T::ZERO },
                    &mut g[s.w..s.b],
                    Strided::row_major(s.output, s.input),
                );
                let gb = &mut g[s.b..s.b + s.output];
                if !accumulate {
                    gb.fill(T::ZERO);
                }
                for col in d.chunks_exact(s.output) {
                    for (gv, &dv) in gb.iter_mut().zip(col) {
                        *gv += dv;
                    }
                }
            }
            if l > 0 || want_dx {
                reshape(&mut next, s.input, batch);
                gemm(
                    T::ONE,
                    &self.params[s.w..s.b],
                    Strided::row_major(s.output, s.input).t(),
                    cur.as_slice(),
                    Strided::col_major(s.output, batch),
                    T::ZERO,
                    next.as_mut_slice(),
                    Strided::col_major(s.input, batch),
                );
                std::mem::swap(&mut cur, &mut next);
            }
        }
        if let Some(dx) = dx {
            reshape(dx, self.spec.input(), batch);
            dx.as_mut_slice().copy_from_slice(cur.as_slice());
        }
        tape.scratch = [cur, next];
    }

    /// Forward-mode product: the output tangent J [dparams; dx] at the point of
    /// the last forward pass on `tape`. `dparams` has the parameters' layout;
    /// `dx` (input, batch) is the input tangent, zero when `None`.
    pub fn jvp(
        &self,
        tape: &mut Tape<T>,
        dparams: &[T],
        dx: Option<&DMatrix<T>>,
        out: &mut DMatrix<T>,
    ) {
        let batch = tape.batch();
        assert_eq!(dparams.len(), self.params.len(), "tangent length");
        let [mut cur, mut next] = std::mem::replace(&mut tape.scratch, [empty(), empty()]);
        let mut have_tangent = false;
        if let Some(dx) = dx {
            assert_eq!(dx.nrows(), self.spec.input());
            assert_eq!(dx.ncols(), batch);
            reshape(&mut cur, dx.nrows(), batch);
            cur.as_mut_slice().copy_from_slice(dx.as_slice());
            have_tangent = true;
        }
        for (l, s) in self.slots.iter().enumerate() {
            reshape(&mut next, s.output, batch);
            // dZ = dW X + W T + db
            gemm(
                T::ONE,
                &dparams[s.w..s.b],
                Strided::row_major(s.output, s.input),
                tape.xs[l].as_slice(),
                Strided::col_major(s.input, batch),
                T::ZERO,
                next.as_mut_slice(),
                Strided::col_major(s.output, batch),
            );
            if have_tangent {
                gemm(
                    T::ONE,
                    &self.params[s.w..s.b],
                    Strided::row_major(s.output, s.input),
                    cur.as_slice(),
                    Strided::col_major(s.input, batch),
                    T::ONE,
                    next.as_mut_slice(),
                    Strided::col_major(s.output, batch),
                );
            }
            let db = &dparams[s.b..s.b + s.output];
            let y = tape.xs[l + 1].as_slice();
            let t = next.as_mut_slice();
            match s.act {
                Activation::Identity => bias_then(t, db, |v| v),
                Activation::Relu => {
                    for (col, ycol) in t.chunks_exact_mut(s.output).zip(y.chunks_exact(s.output)) {
                        for ((v, &bv), &yv) in col.iter_mut().zip(db).zip(ycol) {
                            *v = if yv > T::ZERO { *v + bv } else { T::ZERO };
                        }
                    }
                }
                Activation::Tanh => {
                    for (col, ycol) in t.chunks_exact_mut(s.output).zip(y.chunks_exact(s.output)) {
                        for ((v, &bv), &yv) in col.iter_mut().zip(db).zip(ycol) {
                            *v = (*v + bv) * (T::ONE - yv * yv);
                        }
                    }
                }
                Activation::Silu => {
                    let z = tape.zs[l].as_slice();
                    for (col, zcol) in t.chunks_exact_mut(s.output).zip(z.chunks_exact(s.output)) {
                        for ((v, &bv), &zv) in col.iter_mut().zip(db).zip(zcol) {
                            let sg = sigmoid(zv);
                            *v = (*v + bv) * sg * (T::ONE + zv * (T::ONE - sg));
                        }
                    }
                }
            }
            std::mem::swap(&mut cur, &mut next);
            have_tangent = true;
        }
        reshape(out, self.spec.output_dim(), batch);
        out.as_mut_slice().copy_from_slice(cur.as_slice());
        tape.scratch = [cur, next];
    }

    /// Convert the parameters to another float type (tests use f64 references).
    pub fn cast<U: Float>(&self) -> Mlp<U> {
        Mlp::from_params(
            self.spec.clone(),
            self.params
                .iter()
                .map(|&p| U::from_f64(p.to_f64()))
                .collect(),
        )
        .unwrap()
    }
}

/// target <- tau * source + (1 - tau) * target, elementwise (Polyak averaging).
pub fn polyak<T: Float>(target: &mut [T], source: &[T], tau: T) {
    assert_eq!(target.len(), source.len());
    let keep = T::ONE - tau;
    for (t, &s) in target.iter_mut().zip(source) {
        *t = keep * *t + tau * s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_matrix(rows: usize, cols: usize, rng: &mut Rng) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| rng.normal())
    }

    /// Loss = sum(W_out .* Y) for a fixed random W_out, so dLoss/dY = W_out.
    fn loss(net: &Mlp<f64>, x: &DMatrix<f64>, w_out: &DMatrix<f64>) -> f64 {
        let mut tape = net.new_tape();
        net.forward(&mut tape, x).component_mul(w_out).sum()
    }

    fn nets_under_test() -> Vec<MlpSpec> {
        use Activation::*;
        let mut v = vec![];
        for act in [Identity, Relu, Tanh, Silu] {
            v.push(MlpSpec::new(vec![3, 5, 4, 2], act, Identity));
            v.push(MlpSpec::new(vec![4, 6, 3], Relu, act));
        }
        v
    }

    #[test]
    fn backward_matches_central_differences() {
        let mut rng = Rng::new(11);
        for spec in nets_under_test() {
            let net: Mlp<f64> = Mlp::new(spec.clone(), &mut rng);
            let batch = 7;
            let x = random_matrix(spec.input(), batch, &mut rng);
            let w_out = random_matrix(spec.output_dim(), batch, &mut rng);
            let mut tape = net.new_tape();
            net.forward(&mut tape, &x);
            let mut grad = vec![f64::NAN; net.num_params()];
            let mut dx = DMatrix::zeros(0, 0);
            net.backward(&mut tape, &w_out, Some(&mut grad), Some(&mut dx));
            let h = 1e-6;
            // Relu's kink: a perturbation may cross it; FD then differs. With
            // Gaussian inputs and h = 1e-6 a crossing has probability ~1e-6.
            for (i, &gi) in grad.iter().enumerate() {
                let mut p = net.clone();
                p.params_mut()[i] += h;
                let up = loss(&p, &x, &w_out);
                p.params_mut()[i] -= 2.0 * h;
                let down = loss(&p, &x, &w_out);
                let fd = (up - down) / (2.0 * h);
                assert!(
                    (fd - gi).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{spec:?} param {i}: fd {fd} vs {gi}"
                );
            }
            for i in 0..x.len() {
                let mut xp = x.clone();
                xp.as_mut_slice()[i] += h;
                let up = loss(&net, &xp, &w_out);
                xp.as_mut_slice()[i] -= 2.0 * h;
                let down = loss(&net, &xp, &w_out);
                let fd = (up - down) / (2.0 * h);
                assert!((fd - dx.as_slice()[i]).abs() < 1e-6 * (1.0 + fd.abs()));
            }
            // backward_acc accumulates: on top of one gradient it doubles it.
            let mut twice = grad.clone();
            net.backward_acc(&mut tape, &w_out, Some(&mut twice), None);
            for (a, b) in twice.iter().zip(&grad) {
                assert!((a - 2.0 * b).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn jvp_matches_central_differences() {
        let mut rng = Rng::new(5);
        for spec in nets_under_test() {
            let net: Mlp<f64> = Mlp::new(spec.clone(), &mut rng);
            let batch = 4;
            let x = random_matrix(spec.input(), batch, &mut rng);
            let dp: Vec<f64> = (0..net.num_params()).map(|_| rng.normal()).collect();
            let dx = random_matrix(spec.input(), batch, &mut rng);
            let mut tape = net.new_tape();
            net.forward(&mut tape, &x);
            let mut jv = DMatrix::zeros(0, 0);
            net.jvp(&mut tape, &dp, Some(&dx), &mut jv);
            let h = 1e-6;
            let eval = |sign: f64| {
                let mut p = net.clone();
                for (q, d) in p.params_mut().iter_mut().zip(&dp) {
                    *q += sign * h * d;
                }
                let mut t = p.new_tape();
                p.forward(&mut t, &(&x + &dx * (sign * h))).clone()
            };
            let fd = (eval(1.0) - eval(-1.0)) / (2.0 * h);
            for (a, b) in fd.iter().zip(jv.iter()) {
                assert!(
                    (a - b).abs() < 1e-6 * (1.0 + a.abs()),
                    "{spec:?}: {a} vs {b}"
                );
            }
            // Parameter-only tangent.
            let mut jp = DMatrix::zeros(0, 0);
            net.jvp(&mut tape, &dp, None, &mut jp);
            let eval_p = |sign: f64| {
                let mut p = net.clone();
                for (q, d) in p.params_mut().iter_mut().zip(&dp) {
                    *q += sign * h * d;
                }
                let mut t = p.new_tape();
                p.forward(&mut t, &x).clone()
            };
            let fdp = (eval_p(1.0) - eval_p(-1.0)) / (2.0 * h);
            for (a, b) in fdp.iter().zip(jp.iter()) {
                assert!((a - b).abs() < 1e-6 * (1.0 + a.abs()));
            }
        }
    }

    #[test]
    fn f32_agrees_with_f64_reference() {
        let mut rng = Rng::new(2);
        let spec = MlpSpec::new(vec![8, 64, 64, 3], Activation::Silu, Activation::Tanh);
        let net32: Mlp<f32> = Mlp::new(spec.clone(), &mut rng);
        let net64: Mlp<f64> = net32.cast();
        let x64 = random_matrix(8, 33, &mut rng);
        let x32 = x64.map(|v| v as f32);
        let mut t32 = net32.new_tape();
        let mut t64 = net64.new_tape();
        let y32 = net32.forward(&mut t32, &x32).clone();
        let y64 = net64.forward(&mut t64, &x64).clone();
        for (a, b) in y32.iter().zip(y64.iter()) {
            assert!((*a as f64 - b).abs() < 1e-5, "{a} vs {b}");
        }
        let dy64 = random_matrix(3, 33, &mut rng);
        let dy32 = dy64.map(|v| v as f32);
        let mut g32 = vec![0.0f32; net32.num_params()];
        let mut g64 = vec![0.0f64; net64.num_params()];
        net32.backward(&mut t32, &dy32, Some(&mut g32), None);
        net64.backward(&mut t64, &dy64, Some(&mut g64), None);
        for (a, b) in g32.iter().zip(&g64) {
            assert!((*a as f64 - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    #[test]
    fn tape_reuses_buffers_across_calls() {
        let mut rng = Rng::new(3);
        let net: Mlp<f32> = Mlp::new(
            MlpSpec::new(vec![3, 16, 16, 1], Activation::Relu, Activation::Identity),
            &mut rng,
        );
        let mut tape = net.new_tape();
        let x = DMatrix::from_element(3, 10, 0.5f32);
        net.forward(&mut tape, &x);
        let ptrs: Vec<*const f32> = tape.xs.iter().map(|m| m.as_slice().as_ptr()).collect();
        for _ in 0..3 {
            net.forward(&mut tape, &x);
        }
        let again: Vec<*const f32> = tape.xs.iter().map(|m| m.as_slice().as_ptr()).collect();
        assert_eq!(
            ptrs, again,
            "a forward at the same batch size must not reallocate"
        );
    }

    #[test]
    fn polyak_moves_toward_source() {
        let mut t = vec![0.0f32, 1.0];
        polyak(&mut t, &[1.0, 1.0], 0.25);
        assert_eq!(t, vec![0.25, 1.0]);
    }

    /// Every match on Activation names each variant: a wildcard arm would
    /// silently run a new activation as another one. Scans the sources:
    /// a `_ =>` arm whose match has an `Activation::` arm before it fails.
    #[test]
    fn no_wildcard_arm_in_a_match_on_activation() {
        let sources = [
            ("mlp.rs", include_str!("mlp.rs")),
            ("ensemble.rs", include_str!("ensemble.rs")),
            ("packed.rs", include_str!("packed.rs")),
        ];
        for (file, src) in sources {
            let lines: Vec<&str> = src.lines().collect();
            for (i, line) in lines.iter().enumerate() {
                if !line.trim_start().starts_with("_ =>") {
                    continue;
                }
                let arms = lines[..i]
                    .iter()
                    .rev()
                    .take_while(|l| !l.contains("match "))
                    .map(|l| l.trim_start());
                assert!(
                    !arms.into_iter().any(|l| l.starts_with("Activation::")),
                    "{file}:{}: wildcard arm in a match on Activation",
                    i + 1
                );
            }
        }
    }
}
