//! Dense multi-layer perceptrons over one flat parameter slice, with batched
//! forward and backward passes that run in caller-owned workspaces.
//!
//! # Parameter layout
//!
//! An [`Mlp`] owns no weights; it describes where each layer lives in a flat
//! `&[T]` of length [`Mlp::n_params`]. Layer after layer: the weight matrix
//! `W` (`outputs × inputs`, row-major, i.e. PyTorch's `Linear.weight`), then
//! the bias `b` (`outputs`). One flat vector lets Adam and Reptile
//! (`θ ← θ + β(Φ − θ)`) treat a whole model as one slice, and lets several
//! networks (actor, log-std, critic) share one vector as sub-slices.
//! [`Mlp::layer`] / [`Mlp::layer_mut`] give per-layer views.
//!
//! Hidden layers apply the network's [`Activation`]; the output layer is
//! linear (Gaussian means, values and discriminator logits are all linear).
//!
//! # Batches
//!
//! [`Mlp::forward_batch`] takes samples row by row (`batch × inputs`) and
//! returns outputs the same way (`batch × outputs`). Internally the
//! workspace holds each layer's activations feature-major (one row per unit,
//! samples along the row, padded), which is what makes every product
//! vectorise over samples. [`Mlp::backward_batch`] then uses the stored
//! activations of the last forward pass. Once a workspace has seen the
//! largest batch, neither pass allocates.

use serde::{Deserialize, Serialize};

use super::buf::AlignedBuf;
use super::kernels::{gemm, row_sums_acc, transpose, Backend, Epi, Init, COL_MULTIPLE, LANE_PAD};
use super::real::Real;

/// Hidden-layer nonlinearity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// [`Real::tanh_act`] (the fast approximation in `f32`).
    Tanh,
    /// `max(x, 0)`.
    Relu,
}

impl Activation {
    /// The nonlinearity applied to one value (same function as the kernels).
    #[inline]
    pub fn apply<T: Real>(self, x: T) -> T {
        match self {
            Activation::Tanh => x.tanh_act(),
            Activation::Relu => x.relu(),
        }
    }
}

/// Shapes and offsets of one layer inside the flat parameter slice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerShape {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// Offset of `W` (`outputs × inputs`, row-major).
    pub w_offset: usize,
    /// Offset of `b` (`outputs`).
    pub b_offset: usize,
}

/// Read-only view of one layer's parameters.
#[derive(Clone, Copy, Debug)]
pub struct LayerView<'a, T> {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// `outputs × inputs`, row-major (`w[o * inputs + i]`).
    pub w: &'a [T],
    /// `outputs`.
    pub b: &'a [T],
}

/// Mutable view of one layer's parameters.
#[derive(Debug)]
pub struct LayerViewMut<'a, T> {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// `outputs × inputs`, row-major.
    pub w: &'a mut [T],
    /// `outputs`.
    pub b: &'a mut [T],
}

/// Why an architecture is rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MlpError {
    /// Fewer than two sizes (no layer).
    #[error("an MLP needs at least an input and an output size, got {0:?}")]
    TooFewSizes(Vec<usize>),
    /// A zero width.
    #[error("layer widths must be positive, got {0:?}")]
    ZeroWidth(Vec<usize>),
}

/// A dense MLP's architecture: widths, activation and the parameter layout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mlp {
    sizes: Vec<usize>,
    activation: Activation,
    layers: Vec<LayerShape>,
    n_params: usize,
}

/// Samples per chunk of a batched pass (a multiple of [`LANE_PAD`]).
const CHUNK: usize = 128;

fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// Row stride of feature-major buffers for `batch` samples: padded to the
/// lane multiple, and nudged off multiples of 1 KiB so that the rows of a
/// column panel do not all fall into the same L1 sets (4 KiB aliasing).
fn leading_dim(batch: usize) -> usize {
    let ld = round_up(batch.max(1), LANE_PAD);
    if ld.is_multiple_of(256) {
        ld + LANE_PAD
    } else {
        ld
    }
}

impl Mlp {
    /// An MLP with the given widths, e.g. `[8, 64, 64, 2]`.
    pub fn new(sizes: &[usize], activation: Activation) -> Result<Mlp, MlpError> {
        if sizes.len() < 2 {
            return Err(MlpError::TooFewSizes(sizes.to_vec()));
        }
        if sizes.contains(&0) {
            return Err(MlpError::ZeroWidth(sizes.to_vec()));
        }
        let mut off = 0;
        let layers = sizes
            .windows(2)
            .map(|w| {
                let l = LayerShape {
                    inputs: w[0],
                    outputs: w[1],
                    w_offset: off,
                    b_offset: off + w[0] * w[1],
                };
                off += w[0] * w[1] + w[1];
                l
            })
            .collect();
        Ok(Mlp {
            sizes: sizes.to_vec(),
            activation,
            layers,
            n_params: off,
        })
    }

    /// Layer widths, input first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Hidden-layer activation.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// Input width.
    pub fn inputs(&self) -> usize {
        self.sizes[0]
    }

    /// Output width.
    pub fn outputs(&self) -> usize {
        *self.sizes.last().expect("at least two sizes")
    }

    /// Length of the flat parameter slice.
    pub fn n_params(&self) -> usize {
        self.n_params
    }

    /// Layer shapes and offsets, input layer first.
    pub fn layers(&self) -> &[LayerShape] {
        &self.layers
    }

    /// View of layer `l` in `params`.
    pub fn layer<'a, T>(&self, params: &'a [T], l: usize) -> LayerView<'a, T> {
        assert_eq!(params.len(), self.n_params, "parameter slice length");
        let s = self.layers[l];
        LayerView {
            inputs: s.inputs,
            outputs: s.outputs,
            w: &params[s.w_offset..s.b_offset],
            b: &params[s.b_offset..s.b_offset + s.outputs],
        }
    }

    /// Mutable view of layer `l` in `params`.
    pub fn layer_mut<'a, T>(&self, params: &'a mut [T], l: usize) -> LayerViewMut<'a, T> {
        assert_eq!(params.len(), self.n_params, "parameter slice length");
        let s = self.layers[l];
        let (w, b) = params[s.w_offset..s.b_offset + s.outputs].split_at_mut(s.inputs * s.outputs);
        LayerViewMut {
            inputs: s.inputs,
            outputs: s.outputs,
            w,
            b,
        }
    }

    /// Multiply-adds of one sample's forward pass.
    pub fn macs_per_sample(&self) -> usize {
        self.layers.iter().map(|l| l.inputs * l.outputs).sum()
    }

    /// Floating-point operations of a forward pass over `batch` samples
    /// (2 per multiply-add, the usual GEMM convention).
    pub fn forward_flops(&self, batch: usize) -> f64 {
        2.0 * batch as f64 * self.macs_per_sample() as f64
    }

    /// Floating-point operations of a backward pass: weight gradients for
    /// every layer, input gradients for every layer but the first (and for
    /// the first too when `input_grads`).
    pub fn backward_flops(&self, batch: usize, input_grads: bool) -> f64 {
        let first = self.layers[0].inputs * self.layers[0].outputs;
        let dx = self.macs_per_sample() - if input_grads { 0 } else { first };
        2.0 * batch as f64 * (self.macs_per_sample() + dx) as f64
    }

    /// Forward pass over `inputs` (`batch × inputs`, row-major) with
    /// `params`; returns the outputs (`batch × outputs`, row-major), which
    /// live in `ws` until its next use. Panics on mismatched lengths.
    pub fn forward_batch<'w, T: Real>(
        &self,
        params: &[T],
        inputs: &[T],
        ws: &'w mut MlpWorkspace<T>,
    ) -> &'w [T] {
        assert_eq!(params.len(), self.n_params, "parameter slice length");
        let n_in = self.inputs();
        assert_eq!(
            inputs.len() % n_in,
            0,
            "inputs length is not a multiple of the input width"
        );
        let batch = inputs.len() / n_in;
        ws.prepare(self, batch);
        let (ld, be, in_pad) = (ws.ld, ws.backend, ws.in_pad);

        // Row-major copy padded to the product's column multiple: it is the
        // right-hand operand of the first layer's weight gradient.
        let rows = ws.x_rows.as_mut_slice();
        for (dst, src) in rows.chunks_exact_mut(in_pad).zip(inputs.chunks_exact(n_in)) {
            dst[..n_in].copy_from_slice(src);
            dst[n_in..].fill(T::ZERO);
        }
        let x = ws.x_in.as_mut_slice();
        transpose(be, (batch, n_in), (inputs, n_in), (x, ld));
        for row in x.chunks_exact_mut(ld) {
            row[batch..].fill(T::ZERO);
        }

        // Sample chunks outermost: a chunk's activations stay in L1/L2
        // through all layers.
        for c0 in (0..ld).step_by(CHUNK) {
            let w = CHUNK.min(ld - c0);
            for (l, s) in self.layers.iter().enumerate() {
                let (prev, cur) = ws.acts.split_at_mut(l);
                let src = if l == 0 {
                    ws.x_in.as_slice()
                } else {
                    prev[l - 1].as_slice()
                };
                let epi = if l + 1 == self.layers.len() {
                    Epi::Linear
                } else {
                    match self.activation {
                        Activation::Tanh => Epi::Tanh,
                        Activation::Relu => Epi::Relu,
                    }
                };
                gemm(
                    be,
                    (s.outputs, w, s.inputs),
                    (&params[s.w_offset..s.b_offset], s.inputs, 1),
                    (&src[c0..], ld),
                    (&mut cur[0].as_mut_slice()[c0..], ld),
                    Init::Bias(&params[s.b_offset..s.b_offset + s.outputs]),
                    epi,
                );
            }
        }
        let n_out = self.outputs();
        let last = ws.acts.last().expect("at least one layer").as_slice();
        transpose(
            be,
            (n_out, batch),
            (last, ld),
            (&mut ws.out[..batch * n_out], n_out),
        );
        ws.forward_sizes.clear();
        ws.forward_sizes.extend_from_slice(&self.sizes);
        ws.forward_valid = true;
        &ws.out[..batch * n_out]
    }

    /// Backward pass for the batch of the last [`Mlp::forward_batch`] on
    /// `ws` (which must have used the same `params`): given `d_outputs`
    /// (`batch × outputs`, ∂loss/∂output), adds ∂loss/∂params to `grads`
    /// (same layout as `params`) and, if asked, overwrites `d_inputs`
    /// (`batch × inputs`) with ∂loss/∂input. Panics on mismatched lengths or
    /// without a preceding forward pass of this architecture.
    pub fn backward_batch<T: Real>(
        &self,
        params: &[T],
        ws: &mut MlpWorkspace<T>,
        d_outputs: &[T],
        grads: &mut [T],
        d_inputs: Option<&mut [T]>,
    ) {
        assert_eq!(params.len(), self.n_params, "parameter slice length");
        assert_eq!(grads.len(), self.n_params, "gradient slice length");
        assert!(
            ws.forward_valid && ws.forward_sizes == self.sizes,
            "backward_batch without a forward pass of this architecture on the workspace"
        );
        let (batch, ld, be) = (ws.batch, ws.ld, ws.backend);
        let n_out = self.outputs();
        assert_eq!(d_outputs.len(), batch * n_out, "d_outputs length");
        if let Some(d) = &d_inputs {
            assert_eq!(d.len(), batch * self.inputs(), "d_inputs length");
        }

        {
            let d = ws.dz[0].as_mut_slice();
            transpose(be, (batch, n_out), (d_outputs, n_out), (d, ld));
            for row in d[..n_out * ld].chunks_exact_mut(ld) {
                row[batch..].fill(T::ZERO);
            }
        }
        let want_dx = d_inputs.is_some();
        for c0 in (0..batch).step_by(CHUNK) {
            // `real` samples in this chunk; products run over `w` columns
            // (the lane-padded width).
            let real = CHUNK.min(batch - c0);
            let w = round_up(real, LANE_PAD).min(ld - c0);
            let [dz0, dz1] = &mut ws.dz;
            let (mut cur, mut nxt) = (dz0, dz1);
            for l in (0..self.layers.len()).rev() {
                let s = self.layers[l];
                let dz = &cur.as_slice()[c0..];
                row_sums_acc(
                    be,
                    (s.outputs, real),
                    (dz, ld),
                    &mut grads[s.b_offset..s.b_offset + s.outputs],
                );

                let dw = &mut grads[s.w_offset..s.b_offset];
                if l == 0 {
                    // dW = dZ · Xᵀ with Xᵀ the padded row-major input copy.
                    let xr = &ws.x_rows.as_slice()[c0 * ws.in_pad..];
                    weight_grad(
                        be,
                        &s,
                        real,
                        (dz, ld),
                        (xr, ws.in_pad),
                        dw,
                        ws.dw.as_mut_slice(),
                    );
                } else {
                    let ip = round_up(s.inputs, COL_MULTIPLE);
                    let t = ws.t.as_mut_slice();
                    transpose(
                        be,
                        (s.inputs, real),
                        (&ws.acts[l - 1].as_slice()[c0..], ld),
                        (&mut *t, ip),
                    );
                    if ip != s.inputs {
                        for row in t[..real * ip].chunks_exact_mut(ip) {
                            row[s.inputs..].fill(T::ZERO);
                        }
                    }
                    weight_grad(
                        be,
                        &s,
                        real,
                        (dz, ld),
                        (ws.t.as_slice(), ip),
                        dw,
                        ws.dw.as_mut_slice(),
                    );
                }

                let wp = &params[s.w_offset..s.b_offset];
                if l > 0 {
                    let h = &ws.acts[l - 1].as_slice()[c0..];
                    let epi = match self.activation {
                        Activation::Tanh => Epi::TanhGrad(h, ld),
                        Activation::Relu => Epi::ReluGrad(h, ld),
                    };
                    gemm(
                        be,
                        (s.inputs, w, s.outputs),
                        (wp, 1, s.inputs),
                        (dz, ld),
                        (&mut nxt.as_mut_slice()[c0..], ld),
                        Init::Zero,
                        epi,
                    );
                    std::mem::swap(&mut cur, &mut nxt);
                } else if want_dx {
                    gemm(
                        be,
                        (s.inputs, w, s.outputs),
                        (wp, 1, s.inputs),
                        (dz, ld),
                        (&mut ws.dx.as_mut_slice()[c0..], ld),
                        Init::Zero,
                        Epi::Linear,
                    );
                }
            }
        }
        if let Some(dx) = d_inputs {
            transpose(
                be,
                (self.inputs(), batch),
                (ws.dx.as_slice(), ld),
                (dx, self.inputs()),
            );
        }
    }
}

/// `dW += dZ · Xᵀ` for one layer, with `Xᵀ` row-major (`batch × ldx`,
/// columns beyond `inputs` zero); through `scratch` when the input width is
/// not a multiple of the kernel's column multiple.
fn weight_grad<T: Real>(
    be: Backend,
    s: &LayerShape,
    batch: usize,
    (dz, ld): (&[T], usize),
    (xt, ldx): (&[T], usize),
    dw: &mut [T],
    scratch: &mut [T],
) {
    if s.inputs.is_multiple_of(COL_MULTIPLE) {
        gemm(
            be,
            (s.outputs, s.inputs, batch),
            (dz, ld, 1),
            (xt, ldx),
            (dw, s.inputs),
            Init::Accumulate,
            Epi::Linear,
        );
    } else {
        let wide = round_up(s.inputs, COL_MULTIPLE);
        gemm(
            be,
            (s.outputs, wide, batch),
            (dz, ld, 1),
            (xt, ldx),
            (&mut *scratch, wide),
            Init::Zero,
            Epi::Linear,
        );
        for (g, sc) in dw
            .chunks_exact_mut(s.inputs)
            .zip(scratch.chunks_exact(wide))
        {
            g.iter_mut().zip(sc).for_each(|(g, v)| *g += *v);
        }
    }
}

/// Scratch memory for one [`Mlp`]'s batched passes: the stored activations
/// the backward pass needs, transposes, and the returned outputs.
#[derive(Clone, Debug)]
pub struct MlpWorkspace<T: Real> {
    backend: Backend,
    batch: usize,
    ld: usize,
    in_pad: usize,
    forward_valid: bool,
    forward_sizes: Vec<usize>,
    x_in: AlignedBuf<T>,
    x_rows: AlignedBuf<T>,
    acts: Vec<AlignedBuf<T>>,
    out: Vec<T>,
    dz: [AlignedBuf<T>; 2],
    t: AlignedBuf<T>,
    dw: AlignedBuf<T>,
    dx: AlignedBuf<T>,
}

impl<T: Real> Default for MlpWorkspace<T> {
    fn default() -> Self {
        MlpWorkspace::with_backend(Backend::best())
    }
}

impl<T: Real> MlpWorkspace<T> {
    /// An empty workspace using the fastest kernels of this CPU.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty workspace using `backend` for `f32` products (falls back to
    /// portable code if this CPU lacks it; `f64` always runs portable code).
    pub fn with_backend(backend: Backend) -> Self {
        MlpWorkspace {
            backend: backend.checked(),
            batch: 0,
            ld: 0,
            in_pad: 0,
            forward_valid: false,
            forward_sizes: Vec::new(),
            x_in: AlignedBuf::default(),
            x_rows: AlignedBuf::default(),
            acts: Vec::new(),
            out: Vec::new(),
            dz: [AlignedBuf::default(), AlignedBuf::default()],
            t: AlignedBuf::default(),
            dw: AlignedBuf::default(),
            dx: AlignedBuf::default(),
        }
    }

    /// The kernel family in use.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Batch size of the last forward pass.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Sizes every buffer for `mlp` and `batch` (allocating only to grow).
    fn prepare(&mut self, mlp: &Mlp, batch: usize) {
        let ld = leading_dim(batch);
        let widest = *mlp.sizes.iter().max().expect("sizes");
        self.batch = batch;
        self.ld = ld;
        self.in_pad = round_up(mlp.inputs(), COL_MULTIPLE);
        let widest_pad = round_up(widest, COL_MULTIPLE);
        // t: transposed layer inputs; dw: weight-gradient scratch.
        self.forward_valid = false;
        self.x_in.ensure(mlp.inputs() * ld);
        self.x_rows.ensure(batch * self.in_pad);
        self.acts.resize_with(mlp.layers.len(), AlignedBuf::default);
        for (a, l) in self.acts.iter_mut().zip(&mlp.layers) {
            a.ensure(l.outputs * ld);
        }
        if self.out.len() < batch * mlp.outputs() {
            self.out.resize(batch * mlp.outputs(), T::ZERO);
        }
        for d in &mut self.dz {
            d.ensure(widest * ld);
        }
        self.t.ensure(batch * widest_pad);
        self.dw.ensure(widest * widest_pad);
        self.dx.ensure(mlp.inputs() * ld);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_params(mlp: &Mlp, rng: &mut ChaCha8Rng, scale: f64) -> Vec<f64> {
        (0..mlp.n_params())
            .map(|_| rng.random_range(-scale..scale))
            .collect()
    }

    /// Plain per-sample reference forward pass in f64.
    fn reference_forward(mlp: &Mlp, params: &[f64], x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        for l in 0..mlp.layers().len() {
            let v = mlp.layer(params, l);
            let mut y: Vec<f64> = (0..v.outputs)
                .map(|o| {
                    v.b[o]
                        + (0..v.inputs)
                            .map(|i| v.w[o * v.inputs + i] * h[i])
                            .sum::<f64>()
                })
                .collect();
            if l + 1 < mlp.layers().len() {
                y.iter_mut().for_each(|z| *z = mlp.activation().apply(*z));
            }
            h = y;
        }
        h
    }

    #[test]
    fn layout_and_views() {
        let mlp = Mlp::new(&[8, 64, 64, 2], Activation::Tanh).unwrap();
        assert_eq!(mlp.n_params(), 8 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2);
        let mut p: Vec<f32> = (0..mlp.n_params()).map(|i| i as f32).collect();
        let v = mlp.layer(&p, 1);
        assert_eq!(
            (v.inputs, v.outputs, v.w.len(), v.b.len()),
            (64, 64, 4096, 64)
        );
        assert_eq!(v.w[0], (8 * 64 + 64) as f32);
        assert_eq!(v.b[0], (8 * 64 + 64 + 4096) as f32);
        mlp.layer_mut(&mut p, 2).b[1] = -1.0;
        assert_eq!(p[mlp.n_params() - 1], -1.0);
        assert!(matches!(
            Mlp::new(&[8], Activation::Relu),
            Err(MlpError::TooFewSizes(_))
        ));
        assert!(matches!(
            Mlp::new(&[8, 0, 2], Activation::Relu),
            Err(MlpError::ZeroWidth(_))
        ));
        assert_eq!(mlp.forward_flops(1), 2.0 * 4736.0);
        assert_eq!(
            mlp.backward_flops(1, false),
            2.0 * (4736.0 + 4736.0 - 512.0)
        );
    }

    #[test]
    fn forward_matches_reference_in_f64() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for act in [Activation::Tanh, Activation::Relu] {
            for sizes in [
                &[8usize, 64, 64, 2][..],
                &[10, 64, 64, 1],
                &[3, 5, 1],
                &[8, 2],
            ] {
                let mlp = Mlp::new(sizes, act).unwrap();
                let params = random_params(&mlp, &mut rng, 0.5);
                let mut ws = MlpWorkspace::<f64>::new();
                for batch in [1, 7, 64, 300] {
                    let x: Vec<f64> = (0..batch * sizes[0])
                        .map(|_| rng.random_range(-2.0..2.0))
                        .collect();
                    let y = mlp.forward_batch(&params, &x, &mut ws).to_vec();
                    for b in 0..batch {
                        let want =
                            reference_forward(&mlp, &params, &x[b * sizes[0]..(b + 1) * sizes[0]]);
                        for (o, w) in want.iter().enumerate() {
                            let g = y[b * mlp.outputs() + o];
                            assert!(
                                (g - w).abs() < 1e-12,
                                "{sizes:?} {act:?} batch {batch}: {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Loss = Σ c ⊙ output with fixed random c, so ∂loss/∂output = c.
    fn loss(mlp: &Mlp, params: &[f64], x: &[f64], c: &[f64], ws: &mut MlpWorkspace<f64>) -> f64 {
        mlp.forward_batch(params, x, ws)
            .iter()
            .zip(c)
            .map(|(y, c)| y * c)
            .sum()
    }

    /// Every parameter and input gradient against central differences in f64.
    #[test]
    fn gradients_match_central_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for act in [Activation::Tanh, Activation::Relu] {
            // The last case spans several sample chunks of the passes (tanh
            // only: among 300 samples a relu kink within the step is likely).
            for (sizes, batch) in [
                (&[8usize, 16, 12, 2][..], 5),
                (&[10, 9, 1], 5),
                (&[8, 64, 64, 2], 5),
                (&[3, 7, 2], 300),
            ] {
                if batch > 5 && act == Activation::Relu {
                    continue;
                }
                let mlp = Mlp::new(sizes, act).unwrap();
                let params = random_params(&mlp, &mut rng, 0.6);
                let x: Vec<f64> = (0..batch * sizes[0])
                    .map(|_| rng.random_range(-1.5..1.5))
                    .collect();
                let c: Vec<f64> = (0..batch * mlp.outputs())
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let mut ws = MlpWorkspace::<f64>::new();
                mlp.forward_batch(&params, &x, &mut ws);
                let mut grads = vec![0.25; mlp.n_params()]; // accumulates onto this
                let mut dx = vec![f64::NAN; x.len()];
                mlp.backward_batch(&params, &mut ws, &c, &mut grads, Some(&mut dx));
                let h = 1e-6;
                let check = |analytic: f64, plus: f64, minus: f64, what: &str| {
                    let fd = (plus - minus) / (2.0 * h);
                    assert!(
                        (analytic - fd).abs() <= 1e-6 * (1.0 + fd.abs()),
                        "{sizes:?} {act:?} {what}: analytic {analytic} vs fd {fd}"
                    );
                };
                // All parameters of small nets, a strided sample of the big one.
                let step = if mlp.n_params() > 1000 { 37 } else { 1 };
                for i in (0..mlp.n_params()).step_by(step) {
                    let (mut pp, mut pm) = (params.clone(), params.clone());
                    pp[i] += h;
                    pm[i] -= h;
                    let (lp, lm) = (
                        loss(&mlp, &pp, &x, &c, &mut ws),
                        loss(&mlp, &pm, &x, &c, &mut ws),
                    );
                    check(grads[i] - 0.25, lp, lm, &format!("param {i}"));
                }
                for i in 0..x.len() {
                    let (mut xp, mut xm) = (x.clone(), x.clone());
                    xp[i] += h;
                    xm[i] -= h;
                    let (lp, lm) = (
                        loss(&mlp, &params, &xp, &c, &mut ws),
                        loss(&mlp, &params, &xm, &c, &mut ws),
                    );
                    check(dx[i], lp, lm, &format!("input {i}"));
                }
            }
        }
    }

    /// The f32 passes of every backend against the f64 passes.
    #[test]
    fn f32_backends_match_f64() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for act in [Activation::Tanh, Activation::Relu] {
            for sizes in [&[8usize, 64, 64, 2][..], &[10, 64, 64, 1], &[5, 20, 3]] {
                let mlp = Mlp::new(sizes, act).unwrap();
                let p64 = random_params(&mlp, &mut rng, 0.3);
                let p32: Vec<f32> = p64.iter().map(|&v| v as f32).collect();
                for batch in [1, 64, 100, 2048] {
                    let x64: Vec<f64> = (0..batch * sizes[0])
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let x32: Vec<f32> = x64.iter().map(|&v| v as f32).collect();
                    // Inputs rounded to f32 first so both see the same data.
                    let x64: Vec<f64> = x32.iter().map(|&v| v as f64).collect();
                    let p64: Vec<f64> = p32.iter().map(|&v| v as f64).collect();
                    let c64: Vec<f64> = (0..batch * mlp.outputs())
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let c32: Vec<f32> = c64.iter().map(|&v| v as f32).collect();
                    let mut ws64 = MlpWorkspace::<f64>::new();
                    let y64 = mlp.forward_batch(&p64, &x64, &mut ws64).to_vec();
                    let mut g64 = vec![0.0; mlp.n_params()];
                    let mut dx64 = vec![0.0; x64.len()];
                    mlp.backward_batch(&p64, &mut ws64, &c64, &mut g64, Some(&mut dx64));
                    let gscale = g64.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                    for be in Backend::all_available() {
                        let mut ws = MlpWorkspace::<f32>::with_backend(be);
                        // A bigger batch first: buffers must be reused correctly.
                        let big: Vec<f32> = vec![0.5; (batch + 37) * sizes[0]];
                        mlp.forward_batch(&p32, &big, &mut ws);
                        let y = mlp.forward_batch(&p32, &x32, &mut ws).to_vec();
                        for (a, b) in y.iter().zip(&y64) {
                            assert!(
                                (*a as f64 - b).abs() < 2e-5 * (1.0 + b.abs()),
                                "{be:?} {sizes:?} y {a} vs {b}"
                            );
                        }
                        let mut g = vec![0.0f32; mlp.n_params()];
                        let mut dx = vec![0.0f32; x32.len()];
                        mlp.backward_batch(&p32, &mut ws, &c32, &mut g, Some(&mut dx));
                        for (i, (a, b)) in g.iter().zip(&g64).enumerate() {
                            assert!(
                                (*a as f64 - b).abs() < 2e-5 * (1.0 + gscale),
                                "{be:?} {sizes:?} {act:?} batch {batch} grad {i}: {a} vs {b}"
                            );
                        }
                        for (a, b) in dx.iter().zip(&dx64) {
                            assert!(
                                (*a as f64 - b).abs() < 2e-5 * (1.0 + b.abs()),
                                "{be:?} dx {a} vs {b}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// A batch spanning several chunks gives the sum of per-sample gradients.
    #[test]
    fn batched_gradient_is_the_sum_over_samples() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for act in [Activation::Tanh, Activation::Relu] {
            let mlp = Mlp::new(&[3, 20, 7, 2], act).unwrap();
            let p = random_params(&mlp, &mut rng, 0.6);
            let batch = 300;
            let x: Vec<f64> = (0..batch * 3)
                .map(|_| rng.random_range(-1.5..1.5))
                .collect();
            let c: Vec<f64> = (0..batch * 2)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let mut ws = MlpWorkspace::<f64>::new();
            mlp.forward_batch(&p, &x, &mut ws);
            let mut g = vec![0.0; mlp.n_params()];
            let mut dx = vec![0.0; x.len()];
            mlp.backward_batch(&p, &mut ws, &c, &mut g, Some(&mut dx));
            let mut g1 = vec![0.0; mlp.n_params()];
            let mut one = MlpWorkspace::<f64>::new();
            for b in 0..batch {
                mlp.forward_batch(&p, &x[b * 3..b * 3 + 3], &mut one);
                let mut d1 = [0.0; 3];
                mlp.backward_batch(&p, &mut one, &c[b * 2..b * 2 + 2], &mut g1, Some(&mut d1));
                for i in 0..3 {
                    assert!(
                        (d1[i] - dx[b * 3 + i]).abs() < 1e-12,
                        "{act:?} dx sample {b}"
                    );
                }
            }
            for (a, b) in g.iter().zip(&g1) {
                assert!(
                    (a - b).abs() < 1e-10 * (1.0 + b.abs()),
                    "{act:?}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn no_reallocation_after_warm_up() {
        let mlp = Mlp::new(&[8, 64, 64, 2], Activation::Tanh).unwrap();
        let p = vec![0.01f32; mlp.n_params()];
        let mut ws = MlpWorkspace::<f32>::new();
        let x = vec![0.1f32; 64 * 8];
        let d = vec![1.0f32; 64 * 2];
        let mut g = vec![0.0f32; mlp.n_params()];
        mlp.forward_batch(&p, &x, &mut ws);
        mlp.backward_batch(&p, &mut ws, &d, &mut g, None);
        let ptrs = |ws: &MlpWorkspace<f32>| {
            let mut v = vec![
                ws.x_in.as_slice().as_ptr(),
                ws.t.as_slice().as_ptr(),
                ws.out.as_ptr(),
            ];
            v.extend(ws.acts.iter().map(|a| a.as_slice().as_ptr()));
            v
        };
        let before = ptrs(&ws);
        for batch in [64, 17, 1, 64] {
            mlp.forward_batch(&p, &x[..batch * 8], &mut ws);
            mlp.backward_batch(&p, &mut ws, &d[..batch * 2], &mut g, None);
        }
        assert_eq!(before, ptrs(&ws));
    }

    #[test]
    #[should_panic(expected = "without a forward pass")]
    fn backward_needs_forward() {
        let mlp = Mlp::new(&[2, 3, 1], Activation::Tanh).unwrap();
        let p = vec![0.0f32; mlp.n_params()];
        let mut ws = MlpWorkspace::<f32>::new();
        let mut g = vec![0.0f32; mlp.n_params()];
        mlp.backward_batch(&p, &mut ws, &[1.0], &mut g, None);
    }
}
