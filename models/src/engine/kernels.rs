//! The engine's row loops: precision of a product's input (f32 or bf16), layer norm, GELU,
//! softmax, reductions and embeddings. Safe code only; the matrix products are [`super::blas`]'s.

use super::blas;
use super::{Dense, Norm};

/// tch's layer-norm default, which every model here is built with.
const LN_EPS: f32 = 1e-5;

/// An element of a matrix product's input: f32, or bf16 as its 16 bits.
pub(super) trait Elem: Copy + Default {
    fn store(f: f32) -> Self;
    /// A layer's weights at this precision.
    fn weights(d: &Dense) -> &[Self];
    /// c [m, n] (+)= a [m, k] · wᵀ, w [n, k] row-major, or [k, n] where `w_in_out` (f32 only);
    /// panics unless the slices have these lengths.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        a: &[Self],
        w: &[Self],
        w_in_out: bool,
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
    fn gemm(
        a: &[f32],
        w: &[f32],
        w_in_out: bool,
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
    ) {
        blas::sgemm(a, w, w_in_out, c, m, n, k, accumulate)
    }
}

/// bf16 bits; MKL reads them through the slice's pointer.
#[derive(Clone, Copy, Default)]
#[repr(transparent)]
pub(super) struct Bf16(#[allow(dead_code)] pub(super) u16);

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
    fn gemm(
        a: &[Bf16],
        w: &[Bf16],
        w_in_out: bool,
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        accumulate: bool,
    ) {
        debug_assert!(!w_in_out, "bf16 weights are stored [out, in]");
        blas::gemm_bf16(a, w, c, m, n, k, accumulate)
    }
}

/// A product's input rows at the engine's precision.
pub(super) struct Input<S: Elem> {
    pub(super) data: Vec<S>,
    pub(super) rows: usize,
}

impl<S: Elem> Input<S> {
    pub(super) fn from_f32(x: &[f32], width: usize) -> Self {
        Self {
            data: x.iter().map(|&v| S::store(v)).collect(),
            rows: x.len() / width,
        }
    }
}

impl Norm {
    /// LayerNorm of every row of x [rows, E], written at the next product's precision.
    pub(super) fn apply<S: Elem>(&self, x: &[f32]) -> Input<S> {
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

pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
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

/// GELU(h + b) of rows h [rows, width] into `data`, b [width]: the largest elementwise work of
/// a block, so it runs 16 lanes wide where the CPU has them.
struct GeluRows<'a, S> {
    h: &'a [f32],
    b: &'a [f32],
    data: &'a mut [S],
}

impl<S: Elem> blas::Wide for GeluRows<'_, S> {
    #[inline(always)]
    fn run(self) {
        let (h, b, data) = (self.h, self.b, self.data);
        for (o, row) in data.chunks_exact_mut(b.len()).zip(h.chunks_exact(b.len())) {
            for ((o, &v), &b) in o.iter_mut().zip(row).zip(b) {
                *o = S::store(gelu(v + b));
            }
        }
    }
}

/// GELU(h + b) of every row, at the next product's precision.
pub(super) fn gelu_rows<S: Elem>(h: &[f32], b: &[f32]) -> Input<S> {
    let mut data = vec![S::default(); h.len()];
    blas::widest(GeluRows {
        h,
        b,
        data: &mut data,
    });
    Input {
        data,
        rows: h.len() / b.len(),
    }
}

/// Softmax of every row of `x` [rows, k], in place.
pub(super) fn softmax_rows(x: &mut [f32], k: usize) {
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

/// x[r] += b for every row r.
pub(super) fn add_rows(x: &mut [f32], b: &[f32]) {
    for row in x.chunks_exact_mut(b.len()) {
        for (v, b) in row.iter_mut().zip(b) {
            *v += b;
        }
    }
}

/// Rows of `table` [n, E] picked by `index`, plus `add` [E] (a position embedding).
pub(super) fn embed(table: &[f32], width: usize, index: &[u32], add: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(index.len() * width);
    for &i in index {
        let row = &table[i as usize * width..(i as usize + 1) * width];
        out.extend(row.iter().zip(add).map(|(a, b)| a + b));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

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
