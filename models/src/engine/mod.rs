//! The inference passes of a loaded checkpoint, written for the planner's shapes.
//!
//! The planner asks for position 0 or 1 of a window, tens to hundreds of rows at a time. Run as
//! libtorch tensor operations, a block step is some twenty kernels on small tensors, and their
//! fixed costs (dispatch, allocation, a matrix-library plan per call, a per-row, per-head product
//! inside the attention kernel) cost more than the matrix work itself (as profiled). Here
//! the matrix products are MKL's BLAS calls (bf16 with f32 results on AMX, or fp32), writing
//! into and accumulating onto the row buffers directly; layer norms, GELU, softmax, attention
//! over the window's two positions and embeddings are loops over the rows that write the next
//! product's input at its precision. The residual stream and everything the search reads are
//! `f32`.
//!
//! A prefix cache is the first pass's qkv rows: the second pass reads a row's position-0 keys
//! and values through the row's prefix index, so extending a prefix copies nothing.
//!
//! The training graph ([`crate::prior::Prior::logits`], [`crate::vqvae::VqVae::decode_codes`]) is
//! the reference: the tests hold these passes to it.
//!
//! Layout: `blas` holds every foreign call and every `unsafe` block behind safe, length-checked
//! functions; `kernels` the safe row loops (precision, layer norm, GELU, softmax, embeddings);
//! this file the layers, the blocks and the two passes.

use tch::{nn, Kind, Tensor};

use crate::config::TokenShape;
use crate::prior::Prior;
use crate::sgemm;
use crate::transformer::{Block, Stack};
use crate::vqvae::VqVae;

mod blas;
mod kernels;

pub(crate) use blas::keep_freed_memory;

use kernels::{add_rows, dot, embed, gelu_rows, softmax_rows, Bf16, Elem, Input};

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).contiguous().view([-1]))
        .expect("a float tensor converts to Vec<f32>")
}

/// The weights of one layer at the precision in use. bf16: [out, in] row-major, as stored. f32: in
/// the layout the process's `sgemm_` multiplies fastest (`w32_in_out`): [in, out] under the gemm
/// kernel, whose kernels run that product (BLAS's `NN`) at 2–3× MKL's at every batch size but the
/// stored layout's (`TN`) below MKL's under 64 rows; [out, in] under MKL.
struct Dense {
    w32: Vec<f32>,
    w32_in_out: bool,
    w16: Vec<Bf16>,
    b: Vec<f32>,
    input: usize,
    output: usize,
}

impl Dense {
    fn new(l: &nn::Linear, kind: Kind) -> Self {
        Self::from_parts(&l.ws, l.bs.as_ref(), kind)
    }

    /// From a weight [out, in] and an optional bias; only the precision in use is kept.
    fn from_parts(w: &Tensor, b: Option<&Tensor>, kind: Kind) -> Self {
        let size = w.size();
        let (output, input) = (size[0] as usize, size[1] as usize);
        let in_out = kind != Kind::BFloat16 && sgemm::kernel() == sgemm::Kernel::Gemm;
        let (w32, w16) = match kind {
            Kind::BFloat16 => (
                Vec::new(),
                floats(w).iter().map(|&v| Bf16::store(v)).collect(),
            ),
            _ if in_out => (floats(&w.transpose(0, 1)), Vec::new()),
            _ => (floats(w), Vec::new()),
        };
        Self {
            w32,
            w32_in_out: in_out,
            w16,
            b: b.map_or(vec![0.0; output], floats),
            input,
            output,
        }
    }

    /// c [rows, out] (+)= x·Wᵀ, without the bias.
    fn gemm<S: Elem>(&self, x: &Input<S>, c: &mut [f32], accumulate: bool) {
        // The product checks the three lengths against these dimensions.
        S::gemm(
            &x.data,
            S::weights(self),
            self.w32_in_out,
            c,
            x.rows,
            self.output,
            self.input,
            accumulate,
        )
    }

    /// x·Wᵀ + b [rows, out].
    fn apply<S: Elem>(&self, x: &Input<S>) -> Vec<f32> {
        let mut c = Vec::with_capacity(x.rows * self.output);
        for _ in 0..x.rows {
            c.extend_from_slice(&self.b);
        }
        self.gemm(x, &mut c, true);
        c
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
}

/// Position 0's keys and values of every layer: the first pass's qkv products [rows, 3E] with
/// their biases.
pub struct Cache {
    layers: Vec<Vec<f32>>,
}

impl Cache {
    /// Rows of several caches, in order.
    pub fn concat(parts: Vec<Cache>) -> Option<Cache> {
        let mut it = parts.into_iter();
        let mut acc = it.next()?;
        for p in it {
            for (a, b) in acc.layers.iter_mut().zip(p.layers) {
                a.extend(b);
            }
        }
        Some(acc)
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
    /// place. Returns this layer's qkv rows, position 0's cache.
    fn step<S: Elem>(&self, x: &mut [f32], past: Option<(&[f32], &[usize])>) -> Vec<f32> {
        let e = self.width;
        let rows = x.len() / e;
        let (hs, dh) = (self.heads, e / self.heads);
        let qkv = self.qkv.apply(&self.ln1.apply::<S>(x));
        let mut att = Vec::with_capacity(rows * e);
        match past {
            None => {
                for r in qkv.chunks_exact(3 * e) {
                    att.extend(r[2 * e..].iter().map(|&v| S::store(v)));
                }
            }
            Some((pre, of_row)) => {
                let scale = 1.0 / (dh as f32).sqrt();
                for (r, now) in qkv.chunks_exact(3 * e).enumerate() {
                    let first = &pre[of_row[r] * 3 * e..(of_row[r] + 1) * 3 * e];
                    for hd in 0..hs {
                        let span = |part: usize| part * e + hd * dh..part * e + (hd + 1) * dh;
                        let q = &now[span(0)];
                        // Two positions: softmax(s0, s1) = (1 − σ, σ), σ = sigmoid(s1 − s0).
                        let d = (dot(q, &now[span(1)]) - dot(q, &first[span(1)])) * scale;
                        let w1 = 1.0 / (1.0 + (-d).exp());
                        att.extend(
                            first[span(2)]
                                .iter()
                                .zip(&now[span(2)])
                                .map(|(&v0, &v1)| S::store(v0 + w1 * (v1 - v0))),
                        );
                    }
                }
            }
        }
        let att = Input { data: att, rows };
        // Residuals: the products accumulate into x, their biases added first.
        add_rows(x, &self.proj.b);
        self.proj.gemm(&att, x, true);
        let mut hidden = vec![0f32; rows * self.fc.output];
        self.fc.gemm(&self.ln2.apply::<S>(x), &mut hidden, false);
        let hidden = gelu_rows::<S>(&hidden, &self.fc.b);
        add_rows(x, &self.out.b);
        self.out.gemm(&hidden, x, true);
        qkv
    }
}

struct FusedStack {
    blocks: Vec<FusedBlock>,
    bf16: bool,
}

impl FusedStack {
    fn new(s: &Stack, kind: Kind) -> Self {
        Self {
            blocks: s.blocks.iter().map(|b| FusedBlock::new(b, kind)).collect(),
            bf16: kind == Kind::BFloat16,
        }
    }

    /// Position 0 of every row of x [rows, E] (in place); returns its cache.
    fn first(&self, x: &mut [f32]) -> Cache {
        let layers = self
            .blocks
            .iter()
            .map(|b| match self.bf16 {
                true => b.step::<Bf16>(x, None),
                false => b.step::<f32>(x, None),
            })
            .collect();
        Cache { layers }
    }

    /// Position 1 of every row (in place); row r extends row `of_row[r]` of `cache`.
    fn second(&self, x: &mut [f32], cache: &Cache, of_row: &[usize]) {
        for (b, layer) in self.blocks.iter().zip(&cache.layers) {
            // The second position's keys and values are needed by no later pass.
            let _ = match self.bf16 {
                true => b.step::<Bf16>(x, Some((layer, of_row))),
                false => b.step::<f32>(x, Some((layer, of_row))),
            };
        }
    }

    /// d(ln(x)) + b.
    fn head(&self, ln: &Norm, x: &[f32], d: &Dense) -> Vec<f32> {
        match self.bf16 {
            true => d.apply(&ln.apply::<Bf16>(x)),
            false => d.apply(&ln.apply::<f32>(x)),
        }
    }

    /// d(x) + b of raw rows x [rows, width].
    fn plain(&self, d: &Dense, x: &[f32], width: usize) -> Vec<f32> {
        match self.bf16 {
            true => d.apply(&Input::<Bf16>::from_f32(x, width)),
            false => d.apply(&Input::<f32>::from_f32(x, width)),
        }
    }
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
        let mut logits = self.blocks.head(&self.ln, x, &self.head);
        softmax_rows(&mut logits, self.head.output);
        logits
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
        let mut out = self.blocks.head(&self.ln, x, &self.predict);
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
