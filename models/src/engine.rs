//! The inference passes of a loaded checkpoint, written for the planner's shapes.
//!
//! The planner asks for position 0 or 1 of a window, tens to hundreds of rows at a time. Run as
//! libtorch tensor operations, a block step is some twenty kernels on small tensors, and their
//! fixed costs (dispatch, allocation, a per-row, per-head product inside the attention kernel)
//! cost more than the matrix work itself (issue #7's profile). Here only the matrix products
//! (and GELU, in place on one of them) go to libtorch, in bf16 (AMX) or fp32; layer norms,
//! attention over the window's two positions, residuals and embeddings are loops over the rows
//! that read the products' outputs where they lie and write the next product's input at its
//! precision. The residual stream and everything the search reads are `f32`.
//!
//! A prefix cache is the first pass's qkv products: the second pass reads a row's position-0
//! keys and values through the row's prefix index, so extending a prefix copies nothing.
//!
//! The training graph ([`crate::prior::Prior::logits`], [`crate::vqvae::VqVae::decode_codes`]) is
//! the reference: the tests hold these passes to it.

use tch::{nn, Device, Kind, Tensor};

use crate::config::TokenShape;
use crate::prior::Prior;
use crate::transformer::{Block, Stack};
use crate::vqvae::VqVae;

/// tch's layer-norm default, which every model here is built with.
const LN_EPS: f32 = 1e-5;

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).contiguous().view([-1]))
        .expect("a float tensor converts to Vec<f32>")
}

/// An element of a matrix product's input or output: f32, or bf16 as its 16 bits.
trait Elem: Copy + Default {
    const KIND: Kind;
    fn load(self) -> f32;
    fn store(f: f32) -> Self;
}

impl Elem for f32 {
    const KIND: Kind = Kind::Float;
    #[inline(always)]
    fn load(self) -> f32 {
        self
    }
    #[inline(always)]
    fn store(f: f32) -> Self {
        f
    }
}

#[derive(Clone, Copy, Default)]
struct Bf16(u16);

impl Elem for Bf16 {
    const KIND: Kind = Kind::BFloat16;
    #[inline(always)]
    fn load(self) -> f32 {
        f32::from_bits((self.0 as u32) << 16)
    }
    /// Rounded to nearest even, as libtorch converts.
    #[inline(always)]
    fn store(f: f32) -> Self {
        let b = f.to_bits();
        Bf16(((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16)
    }
}

/// A product's input rows, owned here and lent to libtorch for the call.
struct Input<S: Elem> {
    data: Vec<S>,
    rows: usize,
    width: usize,
}

impl<S: Elem> Input<S> {
    fn new(rows: usize, width: usize) -> Self {
        Self {
            data: vec![S::default(); rows * width],
            rows,
            width,
        }
    }

    /// A tensor over `data`.
    ///
    /// SAFETY (of the callers): the tensor must not outlive `self`; every use below ends within
    /// the product call that takes it.
    unsafe fn tensor(&self) -> Tensor {
        Tensor::from_blob(
            self.data.as_ptr() as *const u8,
            &[self.rows as i64, self.width as i64],
            &[],
            S::KIND,
            Device::Cpu,
        )
    }
}

/// The elements of a contiguous CPU tensor of kind `S::KIND`.
fn elements<S: Elem>(t: &Tensor) -> &[S] {
    assert!(t.kind() == S::KIND && t.is_contiguous() && t.device() == Device::Cpu);
    // SAFETY: checked above: contiguous CPU storage of numel elements of S's layout, borrowed
    // for as long as `t`.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const S, t.numel()) }
}

/// A weight [in, out] at the engine's precision, with its bias (added by the consumer of the
/// output, except where libtorch applies GELU and needs it first).
struct Dense {
    w: Tensor,
    b: Vec<f32>,
    b_tensor: Option<Tensor>,
    output: usize,
}

impl Dense {
    fn new(l: &nn::Linear, kind: Kind) -> Self {
        Self::from_parts(&l.ws, l.bs.as_ref(), kind)
    }

    /// From a weight [out, in] and an optional bias.
    fn from_parts(w: &Tensor, b: Option<&Tensor>, kind: Kind) -> Self {
        let output = w.size()[0] as usize;
        Self {
            w: w.detach()
                .tr()
                .contiguous()
                .to_kind(kind)
                .to_device(Device::Cpu),
            b: b.map_or(vec![0.0; output], floats),
            b_tensor: b.map(|b| b.detach().to_kind(kind).to_device(Device::Cpu)),
            output,
        }
    }

    /// x·W, without the bias.
    fn mm(&self, x: &Tensor) -> Tensor {
        x.mm(&self.w)
    }

    /// GELU(x·W + b), left in libtorch for the next product.
    fn mm_bias_gelu(&self, x: &Tensor) -> Tensor {
        let mut y = match &self.b_tensor {
            Some(b) => b.addmm(x, &self.w),
            None => x.mm(&self.w),
        };
        let _ = y.gelu_("none");
        y
    }

    /// softmax(x·W + b) [rows, out] as f32.
    fn apply_softmax<S: Elem>(&self, x: &Input<S>) -> Vec<f32> {
        // SAFETY: the borrowed tensor lives only for this product.
        let xt = unsafe { x.tensor() };
        let y = match &self.b_tensor {
            Some(b) => b.addmm(&xt, &self.w),
            None => xt.mm(&self.w),
        };
        let n = x.rows * self.output;
        let mut out = vec![0f32; n];
        y.softmax(-1, Kind::Float).copy_data(&mut out, n);
        out
    }

    /// x·W + b [rows, out] as f32.
    fn apply<S: Elem>(&self, x: &Input<S>) -> Vec<f32> {
        // SAFETY: the borrowed tensor lives only for this product.
        let y = self.mm(&unsafe { x.tensor() });
        let mut out = Vec::with_capacity(x.rows * self.output);
        for row in elements::<S>(&y).chunks_exact(self.output) {
            out.extend(row.iter().zip(&self.b).map(|(v, b)| v.load() + b));
        }
        out
    }
}

struct Norm {
    g: Vec<f32>,
    b: Vec<f32>,
}

impl Norm {
    fn new(l: &nn::LayerNorm) -> Self {
        let width = l.normalized_shape[0] as usize;
        Self {
            g: l.ws.as_ref().map_or(vec![1.0; width], floats),
            b: l.bs.as_ref().map_or(vec![0.0; width], floats),
        }
    }

    /// LayerNorm of every row of x [rows, E], written at the next product's precision.
    fn apply<S: Elem>(&self, x: &[f32]) -> Input<S> {
        let e = self.g.len();
        let mut out = Input::<S>::new(x.len() / e, e);
        let mut centred = vec![0f32; e];
        for (row, o) in x.chunks_exact(e).zip(out.data.chunks_exact_mut(e)) {
            let mean = sum(row) / e as f32;
            for (c, v) in centred.iter_mut().zip(row) {
                *c = v - mean;
            }
            let inv = 1.0 / (dot(&centred, &centred) / e as f32 + LN_EPS).sqrt();
            for (((o, &c), &g), &b) in o.iter_mut().zip(&centred).zip(&self.g).zip(&self.b) {
                *o = S::store(c * inv * g + b);
            }
        }
        out
    }
}

/// Lanes of the reductions below: independent partial sums, which the compiler keeps in vector
/// registers (a single running float sum cannot be reordered, so it would not vectorize).
const LANES: usize = 16;

fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn sum(a: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let c = a.chunks_exact(LANES);
    let tail: f32 = c.remainder().iter().sum();
    for x in c {
        for i in 0..LANES {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// x += y + b, row by row (y [rows, E] a product's output).
fn residual<S: Elem>(x: &mut [f32], y: &[S], b: &[f32]) {
    for (xr, yr) in x.chunks_exact_mut(b.len()).zip(y.chunks_exact(b.len())) {
        for ((x, y), b) in xr.iter_mut().zip(yr).zip(b) {
            *x += y.load() + b;
        }
    }
}

/// Position 0's keys and values of every layer: the first pass's qkv products [rows, 3E]
/// (biases not yet added).
pub struct Cache {
    layers: Vec<Tensor>,
    rows: usize,
}

impl Cache {
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Rows of several caches, in order.
    pub fn concat(parts: Vec<Cache>) -> Option<Cache> {
        if parts.len() <= 1 {
            return parts.into_iter().next();
        }
        let layers = (0..parts[0].layers.len())
            .map(|l| Tensor::cat(&parts.iter().map(|p| &p.layers[l]).collect::<Vec<_>>(), 0))
            .collect();
        Some(Cache {
            layers,
            rows: parts.iter().map(|p| p.rows).sum(),
        })
    }
}

struct FusedBlock {
    ln1: Norm,
    qkv: Dense,
    proj: Dense,
    ln2: Norm,
    fc: Dense,
    out: Dense,
    heads: usize,
    width: usize,
}

impl FusedBlock {
    fn new(b: &Block, kind: Kind) -> Self {
        Self {
            ln1: Norm::new(&b.ln1),
            qkv: Dense::new(&b.qkv, kind),
            proj: Dense::new(&b.proj, kind),
            ln2: Norm::new(&b.ln2),
            fc: Dense::new(&b.fc, kind),
            out: Dense::new(&b.out, kind),
            heads: b.heads as usize,
            width: b.qkv.ws.size()[1] as usize,
        }
    }

    /// Position 0 (`past` none: it attends to itself only, so its attention output is its own
    /// value) or position 1 (row r's position 0 is row `past.1[r]` of `past.0`): x [rows, E] in
    /// place. Returns this layer's qkv products, position 0's cache.
    fn step<S: Elem>(&self, x: &mut [f32], past: Option<(&Tensor, &[usize])>) -> Tensor {
        let e = self.width;
        let rows = x.len() / e;
        let (hs, dh) = (self.heads, e / self.heads);
        let h = self.ln1.apply::<S>(x);
        // SAFETY: the borrowed tensor lives only for this product.
        let qkv = self.qkv.mm(&unsafe { h.tensor() });
        let cur = elements::<S>(&qkv);
        let b = &self.qkv.b;
        let mut att = Input::<S>::new(rows, e);
        match past {
            None => {
                for (o, r) in att.data.chunks_exact_mut(e).zip(cur.chunks_exact(3 * e)) {
                    for ((o, v), b) in o.iter_mut().zip(&r[2 * e..]).zip(&b[2 * e..]) {
                        *o = S::store(v.load() + b);
                    }
                }
            }
            Some((prefix, of_row)) => {
                let pre = elements::<S>(prefix);
                let scale = 1.0 / (dh as f32).sqrt();
                let (mut q, mut k0, mut k1) = (vec![0f32; dh], vec![0f32; dh], vec![0f32; dh]);
                for (r, o) in att.data.chunks_exact_mut(e).enumerate() {
                    let now = &cur[r * 3 * e..(r + 1) * 3 * e];
                    let first = &pre[of_row[r] * 3 * e..(of_row[r] + 1) * 3 * e];
                    for hd in 0..hs {
                        let at = |src: &[S], part: usize, i: usize| {
                            src[part * e + hd * dh + i].load() + b[part * e + hd * dh + i]
                        };
                        for i in 0..dh {
                            q[i] = at(now, 0, i);
                            k0[i] = at(first, 1, i);
                            k1[i] = at(now, 1, i);
                        }
                        // Two positions: softmax(s0, s1) = (1 − σ, σ) with σ = sigmoid(s1 − s0).
                        let d = (dot(&q, &k1) - dot(&q, &k0)) * scale;
                        let w1 = 1.0 / (1.0 + (-d).exp());
                        for i in 0..dh {
                            let (v0, v1) = (at(first, 2, i), at(now, 2, i));
                            o[hd * dh + i] = S::store(v0 + w1 * (v1 - v0));
                        }
                    }
                }
            }
        }
        // SAFETY: as above.
        let y = self.proj.mm(&unsafe { att.tensor() });
        residual(x, elements::<S>(&y), &self.proj.b);
        let h2 = self.ln2.apply::<S>(x);
        // SAFETY: as above.
        let hidden = self.fc.mm_bias_gelu(&unsafe { h2.tensor() });
        let y = self.out.mm(&hidden);
        residual(x, elements::<S>(&y), &self.out.b);
        qkv
    }
}

struct FusedStack {
    blocks: Vec<FusedBlock>,
    kind: Kind,
}

impl FusedStack {
    fn new(s: &Stack, kind: Kind) -> Self {
        Self {
            blocks: s.blocks.iter().map(|b| FusedBlock::new(b, kind)).collect(),
            kind,
        }
    }

    /// Position 0 of every row of x [rows, E] (in place); returns its cache.
    fn first(&self, x: &mut [f32]) -> Cache {
        let rows = x.len() / self.blocks.first().map_or(1, |b| b.width);
        let layers = self
            .blocks
            .iter()
            .map(|b| match self.kind {
                Kind::BFloat16 => b.step::<Bf16>(x, None),
                _ => b.step::<f32>(x, None),
            })
            .collect();
        Cache { layers, rows }
    }

    /// Position 1 of every row (in place); row r extends row `of_row[r]` of `cache`.
    fn second(&self, x: &mut [f32], cache: &Cache, of_row: &[usize]) {
        for (b, layer) in self.blocks.iter().zip(&cache.layers) {
            // The second position's keys and values are needed by no later pass.
            let _ = match self.kind {
                Kind::BFloat16 => b.step::<Bf16>(x, Some((layer, of_row))),
                _ => b.step::<f32>(x, Some((layer, of_row))),
            };
        }
    }

    /// head(ln(x)), softmax applied when `softmax`.
    fn head(&self, ln: &Norm, x: &[f32], head: &Dense, softmax: bool) -> Vec<f32> {
        match (self.kind, softmax) {
            (Kind::BFloat16, false) => head.apply(&ln.apply::<Bf16>(x)),
            (Kind::BFloat16, true) => head.apply_softmax(&ln.apply::<Bf16>(x)),
            (_, false) => head.apply(&ln.apply::<f32>(x)),
            (_, true) => head.apply_softmax(&ln.apply::<f32>(x)),
        }
    }

    fn plain(&self, d: &Dense, x: &[f32], width: usize) -> Vec<f32> {
        let rows = x.len() / width;
        match self.kind {
            Kind::BFloat16 => {
                let mut i = Input::<Bf16>::new(rows, width);
                for (o, v) in i.data.iter_mut().zip(x) {
                    *o = Bf16::store(*v);
                }
                d.apply(&i)
            }
            _ => d.apply(&Input {
                data: x.to_vec(),
                rows,
                width,
            }),
        }
    }
}

/// Rows of `table` [n, E] picked by `index`, plus `add` [E] (a position embedding).
fn embed(table: &[f32], width: usize, index: &[u32], add: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(index.len() * width);
    for &i in index {
        let row = &table[i as usize * width..(i as usize + 1) * width];
        out.extend(row.iter().zip(add).map(|(a, b)| a + b));
    }
    out
}

/// The prior: p(z | s) at position 0, p(z' | z, s) at position 1.
pub struct FusedPrior {
    width: usize,
    obs_dim: usize,
    /// [K, E] code embeddings.
    tok_emb: Vec<f32>,
    /// [T, E]
    pos: Vec<f32>,
    state_emb: Dense,
    blocks: FusedStack,
    ln: Norm,
    head: Dense,
}

impl FusedPrior {
    pub fn new(p: &Prior, kind: Kind) -> Self {
        Self {
            width: p.config.width,
            obs_dim: p.shape.obs_dim,
            tok_emb: floats(&p.tok_emb),
            pos: floats(&p.pos_emb),
            state_emb: Dense::new(&p.state_emb, kind),
            blocks: FusedStack::new(&p.blocks, kind),
            ln: Norm::new(&p.ln),
            head: Dense::new(&p.head, kind),
        }
    }

    /// The input of `position` for states [rows, O]: its position embedding, the state's
    /// embedding and (at position 1) the code's.
    fn input(&self, states: &[f32], codes: Option<&[u32]>) -> Vec<f32> {
        let e = self.width;
        let rows = states.len() / self.obs_dim;
        let mut x = self.blocks.plain(&self.state_emb, states, self.obs_dim);
        let base = match codes {
            Some(c) => embed(&self.tok_emb, e, c, &self.pos[e..2 * e]),
            // The start slot is zero.
            None => (0..rows)
                .flat_map(|_| self.pos[..e].iter().copied())
                .collect(),
        };
        for (a, b) in x.iter_mut().zip(base) {
            *a += b;
        }
        x
    }

    fn probs(&self, x: &[f32]) -> Vec<f32> {
        self.blocks.head(&self.ln, x, &self.head, true)
    }

    /// Position 0: p(z | s) [rows, K] of states [rows, O] (empty unless `probs`: a prefix for
    /// p(z' | z, s) needs only the cache), and the cache to extend it.
    pub fn first(&self, states: &[f32], probs: bool) -> (Vec<f32>, Cache) {
        let mut x = self.input(states, None);
        let cache = self.blocks.first(&mut x);
        (if probs { self.probs(&x) } else { Vec::new() }, cache)
    }

    /// Position 1: p(z' | z, s) [rows, K] of codes z [rows]; row r extends row `of_row[r]` of
    /// `cache`.
    pub fn second(
        &self,
        codes: &[u32],
        states: &[f32],
        cache: &Cache,
        of_row: &[usize],
    ) -> Vec<f32> {
        let mut x = self.input(states, Some(codes));
        self.blocks.second(&mut x, cache, of_row);
        self.probs(&x)
    }
}

/// The VQ-VAE's decoder: token 0 of (s, z), token 1 of (s, z, z').
pub struct FusedDecoder {
    width: usize,
    shape: TokenShape,
    /// [K, E]: the mixing layer's code half applied to every codebook vector, plus its bias;
    /// with the codebook fixed at inference, a code's contribution is a table row.
    code_rows: Vec<f32>,
    /// The mixing layer's state half.
    mix_state: Dense,
    /// [T, E]
    pos: Vec<f32>,
    blocks: FusedStack,
    ln: Norm,
    predict: Dense,
}

/// Decoded rows [rows, output_dim]: `[R̂, ŝ (O), â (L·A), p_terminal]`, as `VqVae::decode`.
pub type DecodedRows = Vec<f32>;

impl FusedDecoder {
    pub fn new(v: &VqVae, kind: Kind) -> Self {
        let o = v.shape.obs_dim as i64;
        let c = v.config.code_dim as i64;
        let ws = v.mix.ws.detach();
        let code_rows = tch::no_grad(|| {
            let mut rows = v.codebook.embedding.matmul(&ws.narrow(1, o, c).tr());
            if let Some(b) = &v.mix.bs {
                rows += b.detach();
            }
            floats(&rows)
        });
        Self {
            width: v.config.width,
            shape: v.shape,
            code_rows,
            mix_state: Dense::from_parts(&ws.narrow(1, 0, o), None, kind),
            pos: floats(&v.dec_pos),
            blocks: FusedStack::new(&v.decoder, kind),
            ln: Norm::new(&v.ln),
            predict: Dense::new(&v.predict, kind),
        }
    }

    pub fn output_dim(&self) -> usize {
        self.shape.output_dim()
    }

    fn input(&self, states: &[f32], codes: &[u32], position: usize) -> Vec<f32> {
        let e = self.width;
        let mut x = self
            .blocks
            .plain(&self.mix_state, states, self.shape.obs_dim);
        let base = embed(
            &self.code_rows,
            e,
            codes,
            &self.pos[position * e..(position + 1) * e],
        );
        for (a, b) in x.iter_mut().zip(base) {
            *a += b;
        }
        x
    }

    fn head(&self, x: &[f32], states: &[f32]) -> DecodedRows {
        let mut out = self.blocks.head(&self.ln, x, &self.predict, false);
        // The state is a residual on s; the terminal flag a probability.
        let (o, d) = (self.shape.obs_dim, self.shape.token_dim());
        for (r, row) in out.chunks_exact_mut(self.output_dim()).enumerate() {
            for (y, s) in row[1..1 + o].iter_mut().zip(&states[r * o..(r + 1) * o]) {
                *y += s;
            }
            row[d] = 1.0 / (1.0 + (-row[d]).exp());
        }
        out
    }

    /// Token 0 of codes z [rows] from states [rows, O], and the cache to extend it.
    pub fn first(&self, states: &[f32], codes: &[u32]) -> (DecodedRows, Cache) {
        let mut x = self.input(states, codes, 0);
        let cache = self.blocks.first(&mut x);
        (self.head(&x, states), cache)
    }

    /// Token 1 of outcomes z' [rows]; row r extends row `of_row[r]` of `cache`.
    pub fn second(
        &self,
        states: &[f32],
        outcomes: &[u32],
        cache: &Cache,
        of_row: &[usize],
    ) -> DecodedRows {
        let mut x = self.input(states, outcomes, 1);
        self.blocks.second(&mut x, cache, of_row);
        self.head(&x, states)
    }
}
