//! The inference passes of a loaded checkpoint, written for the planner's shapes.
//!
//! The planner asks for position 0 or 1 of a window, tens to hundreds of rows at a time. Run as
//! libtorch tensor operations, a block step is some twenty kernels on small tensors, and their
//! fixed costs (dispatch, allocation, a matrix-library plan per call, a per-row, per-head product
//! inside the attention kernel) cost more than the matrix work itself (issue #7's profile). Here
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

use tch::{nn, Kind, Tensor};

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

// MKL's BLAS, inside libtorch_cpu (the pinned x86-64 wheel is built with MKL): row-major
// products with f32 outputs accumulated in place, which libtorch's tensor API cannot give.
extern "C" {
    fn cblas_gemm_bf16bf16f32(
        layout: i32,
        transa: i32,
        transb: i32,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const u16,
        lda: i32,
        b: *const u16,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
    fn sgemm_(
        transa: *const u8,
        transb: *const u8,
        m: *const i32,
        n: *const i32,
        k: *const i32,
        alpha: *const f32,
        a: *const f32,
        lda: *const i32,
        b: *const f32,
        ldb: *const i32,
        beta: *const f32,
        c: *mut f32,
        ldc: *const i32,
    );
}

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;

/// An element of a matrix product's input: f32, or bf16 as its 16 bits.
trait Elem: Copy + Default {
    fn store(f: f32) -> Self;
    /// A layer's weights at this precision.
    fn weights(d: &Dense) -> &[Self];
    /// c [m, n] (+)= a [m, k] · wᵀ, w [n, k] row-major.
    ///
    /// # Safety
    /// The slices must have the stated lengths (checked by the caller).
    unsafe fn gemm(
        a: &[Self],
        w: &[Self],
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
    );
}

impl Elem for f32 {
    #[inline(always)]
    fn store(f: f32) -> Self {
        f
    }
    fn weights(d: &Dense) -> &[f32] {
        &d.w32
    }
    unsafe fn gemm(
        a: &[f32],
        w: &[f32],
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
    ) {
        // Column-major BLAS: cᵀ [n, m] = w [n, k] (stored as its transpose) · aᵀ.
        let (mi, ni, ki) = (n as i32, m as i32, k as i32);
        let beta = if accumulate { 1.0f32 } else { 0.0 };
        sgemm_(
            b"T".as_ptr(),
            b"N".as_ptr(),
            &mi,
            &ni,
            &ki,
            &1.0,
            w.as_ptr(),
            &ki,
            a.as_ptr(),
            &ki,
            &beta,
            c.as_mut_ptr(),
            &mi,
        );
    }
}

/// bf16 bits; MKL reads them through the slice's pointer.
#[derive(Clone, Copy, Default)]
#[repr(transparent)]
struct Bf16(#[allow(dead_code)] u16);

impl Elem for Bf16 {
    /// Rounded to nearest even, as libtorch converts.
    #[inline(always)]
    fn store(f: f32) -> Self {
        let b = f.to_bits();
        Bf16((b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16)
    }
    fn weights(d: &Dense) -> &[Bf16] {
        &d.w16
    }
    unsafe fn gemm(
        a: &[Bf16],
        w: &[Bf16],
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
    ) {
        cblas_gemm_bf16bf16f32(
            ROW_MAJOR,
            NO_TRANS,
            TRANS,
            m as i32,
            n as i32,
            k as i32,
            1.0,
            a.as_ptr() as *const u16,
            k as i32,
            w.as_ptr() as *const u16,
            k as i32,
            if accumulate { 1.0 } else { 0.0 },
            c.as_mut_ptr(),
            n as i32,
        );
    }
}

/// A product's input rows at the engine's precision.
struct Input<S: Elem> {
    data: Vec<S>,
    rows: usize,
}

impl<S: Elem> Input<S> {
    fn from_f32(x: &[f32], width: usize) -> Self {
        Self {
            data: x.iter().map(|&v| S::store(v)).collect(),
            rows: x.len() / width,
        }
    }
}

/// The weights of one layer at both precisions' layouts: [out, in] row-major, as stored.
struct Dense {
    w32: Vec<f32>,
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
        let w = floats(w);
        let (w32, w16) = match kind {
            Kind::BFloat16 => (Vec::new(), w.iter().map(|&v| Bf16::store(v)).collect()),
            _ => (w, Vec::new()),
        };
        Self {
            w32,
            w16,
            b: b.map_or(vec![0.0; output], floats),
            input,
            output,
        }
    }

    /// c [rows, out] (+)= x·Wᵀ, without the bias.
    fn gemm<S: Elem>(&self, x: &Input<S>, c: &mut [f32], accumulate: bool) {
        let w = S::weights(self);
        assert!(
            x.data.len() == x.rows * self.input
                && c.len() == x.rows * self.output
                && w.len() == self.input * self.output
        );
        // SAFETY: lengths checked above.
        unsafe { S::gemm(&x.data, w, c, x.rows, self.output, self.input, accumulate) }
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

    /// LayerNorm of every row of x [rows, E], written at the next product's precision.
    fn apply<S: Elem>(&self, x: &[f32]) -> Input<S> {
        let e = self.g.len();
        let mut data = Vec::with_capacity(x.len());
        let mut centred = vec![0f32; e];
        for row in x.chunks_exact(e) {
            let mean = sum(row) / e as f32;
            for (c, v) in centred.iter_mut().zip(row) {
                *c = v - mean;
            }
            let inv = 1.0 / (dot(&centred, &centred) / e as f32 + LN_EPS).sqrt();
            data.extend(
                centred
                    .iter()
                    .zip(&self.g)
                    .zip(&self.b)
                    .map(|((&c, &g), &b)| S::store(c * inv * g + b)),
            );
        }
        Input {
            data,
            rows: x.len() / e,
        }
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

/// e^x in f32 (relative error about 2e-7 where it does not underflow), in a form that compiles
/// to vector code: x = n·ln2 + r, e^r by its Taylor polynomial, 2^n by exponent bits.
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Adding 1.5·2^23 rounds x·log2(e) to the nearest integer n and leaves n in the low
    // mantissa bits (integer casts from float saturate in Rust, which does not vectorize).
    let t = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let ni = t.to_bits().wrapping_sub(0x4b40_0000) as i32;
    let r = (-n).mul_add(1.428_606_8e-6, (-n).mul_add(0.693_145_75, x));
    let p = horner(
        r,
        &[
            1.0,
            1.0,
            0.5,
            1.0 / 6.0,
            1.0 / 24.0,
            1.0 / 120.0,
            1.0 / 720.0,
            1.0 / 5040.0,
        ],
    );
    p * f32::from_bits((ni.wrapping_add(127) as u32) << 23)
}

/// c[0] + x·(c[1] + x·(…)), as fused multiply-adds.
#[inline(always)]
fn horner(x: f32, c: &[f32]) -> f32 {
    c.iter().rev().fold(0.0, |acc, &c| acc.mul_add(x, c))
}

/// Exact (erf) GELU, erf by Abramowitz & Stegun 7.1.26 (absolute error ≤ 1.5e-7).
#[inline(always)]
fn gelu(x: f32) -> f32 {
    let y = (x * std::f32::consts::FRAC_1_SQRT_2).abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * y);
    let poly = t * horner(
        t,
        &[
            0.254_829_6,
            -0.284_496_74,
            1.421_413_8,
            -1.453_152,
            1.061_405_4,
        ],
    );
    let erf = (1.0 - poly * exp(-y * y)).copysign(x);
    0.5 * x * (1.0 + erf)
}

/// GELU(h + b) of every row, at the next product's precision.
fn gelu_rows<S: Elem>(h: &[f32], b: &[f32]) -> Input<S> {
    #[inline(always)]
    fn body<S: Elem>(h: &[f32], b: &[f32], data: &mut [S]) {
        for (o, row) in data.chunks_exact_mut(b.len()).zip(h.chunks_exact(b.len())) {
            for ((o, &v), &b) in o.iter_mut().zip(row).zip(b) {
                *o = S::store(gelu(v + b));
            }
        }
    }
    // The largest elementwise work of a block: 16 lanes where the CPU has them.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn wide<S: Elem>(h: &[f32], b: &[f32], data: &mut [S]) {
        body(h, b, data)
    }
    let mut data = vec![S::default(); h.len()];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the feature was detected just above.
        unsafe { wide(h, b, &mut data) };
    } else {
        body(h, b, &mut data);
    }
    #[cfg(not(target_arch = "x86_64"))]
    body(h, b, &mut data);
    Input {
        data,
        rows: h.len() / b.len(),
    }
}

/// Softmax of every row of `x` [rows, k], in place.
fn softmax_rows(x: &mut [f32], k: usize) {
    for row in x.chunks_exact_mut(k) {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        for c in row.chunks(LANES) {
            for (l, &v) in lanes.iter_mut().zip(c) {
                *l = l.max(v);
            }
        }
        let m = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for v in row.iter_mut() {
            *v = exp(*v - m);
        }
        let z = 1.0 / sum(row);
        for v in row.iter_mut() {
            *v *= z;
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

/// x[r] += b for every row r.
fn add_rows(x: &mut [f32], b: &[f32]) {
    for row in x.chunks_exact_mut(b.len()) {
        for (v, b) in row.iter_mut().zip(b) {
            *v += b;
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_gelu_match_the_library_functions() {
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.02).collect();
        for &x in &xs {
            let (got, want) = (exp(x), x.exp());
            assert!(
                (got - want).abs() <= 1e-6 * want,
                "exp({x}) = {got}, expected {want}"
            );
        }
        // libtorch's exact GELU as the reference.
        let want = Vec::<f32>::try_from(Tensor::from_slice(&xs).gelu("none")).unwrap();
        for (&x, &w) in xs.iter().zip(&want) {
            let got = gelu(x);
            assert!(
                (got - w).abs() <= 1e-6 * (1.0 + w.abs()),
                "gelu({x}) = {got}, expected {w}"
            );
        }
        let mut row = vec![1.0f32, 2.0, 3.0, -1000.0];
        softmax_rows(&mut row, 4);
        let z: f32 = [1.0f32, 2.0, 3.0].iter().map(|v| v.exp()).sum();
        assert!(
            (row[2] - 3f32.exp() / z).abs() < 1e-6 && row[3] < 1e-30,
            "{row:?}"
        );
    }

    #[test]
    fn bf16_rounds_to_nearest_even_as_libtorch_does() {
        // Exact ties (1 + 2⁻⁸, 1 + 3·2⁻⁸) round to the even neighbour.
        let xs = [
            1.0f32,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -3.25,
            65504.0,
            1e-20,
            0.0,
        ];
        let t = Tensor::from_slice(&xs)
            .to_kind(Kind::BFloat16)
            .to_kind(Kind::Float);
        let want = Vec::<f32>::try_from(t).unwrap();
        for (&x, &w) in xs.iter().zip(&want) {
            let got = f32::from_bits((Bf16::store(x).0 as u32) << 16);
            assert_eq!(got, w, "bf16({x})");
        }
    }
}
