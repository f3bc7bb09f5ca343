//! Synthetic models for tests and benchmarks: a [`FakeWorld`] describes p(z|s), p(z'|z,s) and the
//! decoder as plain functions, and [`WorldEvaluator`] answers batched requests row by row from it
//! (so any split or merge of a request gives the same rows).

use super::model::{
    DecodedBatch, EvalError, Evaluator, ModelRequest, ModelResponse, ModelSpec, RequestKind,
};

/// One decoded (s, z, z') row.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeDecode {
    /// R̂0(s, z).
    pub r0: f32,
    /// [obs_dim] token-0 state.
    pub s0: Vec<f32>,
    /// [macro_len * act_dim] macro of z.
    pub macro0: Vec<f32>,
    /// R̂1(s, z, z') (ignored for one-token decodes).
    pub r1: f32,
    /// [obs_dim] predicted next state (ignored for one-token decodes).
    pub s1: Vec<f32>,
    /// Terminal probability (ignored for one-token decodes).
    pub p_term: f32,
}

/// [k] equal probabilities: a prior or an outcome model that prefers nothing.
pub fn uniform(k: usize) -> Vec<f32> {
    vec![1.0 / k as f32; k]
}

/// A model given as functions.
pub trait FakeWorld {
    /// Sizes.
    fn spec(&self) -> ModelSpec;
    /// [K] p(z | s).
    fn code_probs(&self, s: &[f32]) -> Vec<f32>;
    /// [K] p(z' | z, s).
    fn outcome_probs(&self, s: &[f32], z: u32) -> Vec<f32>;
    /// Decoder row; `zp` is None for a one-token decode.
    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode;
    /// The spread of R̂0(s, z) over a decoder ensemble; None (the default) for a world without
    /// one (then no row has a spread).
    fn r0_spread(&self, _s: &[f32], _z: u32) -> Option<f32> {
        None
    }
}

/// An [`Evaluator`] over a [`FakeWorld`] that logs every call.
#[derive(Debug, Clone)]
pub struct WorldEvaluator<W> {
    /// The model.
    pub world: W,
    /// (kind, rows) of every call, in order.
    pub calls: Vec<(RequestKind, usize)>,
}

impl<W: FakeWorld> WorldEvaluator<W> {
    /// An evaluator with an empty call log.
    pub fn new(world: W) -> Self {
        WorldEvaluator {
            world,
            calls: Vec::new(),
        }
    }
}

impl<W: FakeWorld> Evaluator for WorldEvaluator<W> {
    fn spec(&self) -> ModelSpec {
        self.world.spec()
    }

    fn evaluate(&mut self, request: &ModelRequest) -> Result<ModelResponse, EvalError> {
        let spec = self.world.spec();
        let o = spec.obs_dim;
        let n = request
            .validate(&spec)
            .map_err(|e| EvalError::new(e.to_string()))?;
        self.calls.push((request.kind(), n));
        let states = request.states();
        let row = |i: usize| &states[i * o..(i + 1) * o];
        Ok(match request {
            ModelRequest::CodeProbs { .. } => {
                ModelResponse::Probs((0..n).flat_map(|i| self.world.code_probs(row(i))).collect())
            }
            ModelRequest::OutcomeProbs { codes, .. } => ModelResponse::Probs(
                (0..n)
                    .flat_map(|i| self.world.outcome_probs(row(i), codes[i]))
                    .collect(),
            ),
            ModelRequest::Decode {
                codes,
                outcomes,
                with_spread,
                ..
            } => {
                let mut b = DecodedBatch::default();
                for i in 0..n {
                    let zp = outcomes.as_ref().map(|v| v[i]);
                    let d = self.world.decode(row(i), codes[i], zp);
                    b.r0.push(d.r0);
                    if *with_spread {
                        b.r0_spread.extend(self.world.r0_spread(row(i), codes[i]));
                    }
                    b.s0.extend_from_slice(&d.s0);
                    b.macro0.extend_from_slice(&d.macro0);
                    if zp.is_some() {
                        b.r1.push(d.r1);
                        b.s1.extend_from_slice(&d.s1);
                        b.p_term.push(d.p_term);
                    }
                }
                ModelResponse::Decoded(b)
            }
        })
    }
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn hash(seed: u64, s: &[f32], tags: &[u64]) -> u64 {
    let mut h = splitmix(seed);
    for x in s {
        h = splitmix(h ^ x.to_bits() as u64);
    }
    for &t in tags {
        h = splitmix(h ^ t);
    }
    h
}

/// A seeded pseudo-random world on a grid of states (multiples of 0.25 in [-2, 2]), so that
/// predicted states repeat (deduplication, shared states). Returns lie in [-1, 1]; p(z|s) has
/// zero entries; p(z'|z,s) has a support of about three codes.
#[derive(Debug, Clone)]
pub struct RandomWorld {
    /// Sizes.
    pub spec: ModelSpec,
    /// World seed.
    pub seed: u64,
}

impl RandomWorld {
    /// A world with these sizes and seed.
    pub fn new(spec: ModelSpec, seed: u64) -> Self {
        RandomWorld { spec, seed }
    }

    fn unit(&self, s: &[f32], tags: &[u64]) -> f32 {
        (hash(self.seed, s, tags) % 2001) as f32 / 1000.0 - 1.0
    }

    fn probs(&self, s: &[f32], tags: &[u64], keep_below: u64) -> Vec<f32> {
        let k = self.spec.codebook_size;
        let mut w: Vec<f32> = (0..k as u64)
            .map(|c| {
                let mut t = tags.to_vec();
                t.push(c);
                let h = hash(self.seed, s, &t) % 100;
                if h < keep_below {
                    (h + 1) as f32
                } else {
                    0.0
                }
            })
            .collect();
        if w.iter().all(|&x| x == 0.0) {
            let i = (hash(self.seed, s, tags) % k as u64) as usize;
            w[i] = 1.0;
        }
        let sum: f32 = w.iter().sum();
        w.iter().map(|x| x / sum).collect()
    }
}

impl FakeWorld for RandomWorld {
    fn spec(&self) -> ModelSpec {
        self.spec
    }

    fn code_probs(&self, s: &[f32]) -> Vec<f32> {
        self.probs(s, &[1], 70)
    }

    fn outcome_probs(&self, s: &[f32], z: u32) -> Vec<f32> {
        let keep = (300 / self.spec.codebook_size.max(1) as u64).clamp(1, 100);
        self.probs(s, &[2, z as u64], keep)
    }

    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode {
        let mw = self.spec.macro_width();
        let macro0 = (0..mw as u64)
            .map(|i| self.unit(&[], &[3, z as u64, i]))
            .collect();
        let zp = zp.unwrap_or(0) as u64;
        let s1 = s
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let step = (hash(self.seed, &[], &[4, z as u64, zp, i as u64]) % 5) as f32 - 2.0;
                (x + 0.25 * step).clamp(-2.0, 2.0)
            })
            .collect();
        FakeDecode {
            r0: self.unit(s, &[5, z as u64]),
            s0: s.iter().map(|x| x + 1e-3).collect(),
            macro0,
            r1: self.unit(s, &[6, z as u64, zp]),
            s1,
            p_term: 0.0,
        }
    }
}
