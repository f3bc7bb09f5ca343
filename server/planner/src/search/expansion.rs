//! Expansion of states into decode tables, and the pre-construction of the latent search space
//! level by level from the root (ALGORITHM §4).
//!
//! An [`ExpansionBatch`] expands several states with three model calls: sample codes from
//! p(z|s), sample outcomes from p(z'|z,s), decode every (s, z, z') row; then it stores one table
//! per state. Pre-construction runs one batch per level on the frontier of the level above, while
//! the next level is expected to fit the deadline; the levels it leaves are expanded online.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use super::walk::Walk;
use super::{Await, Flow, Step};
use crate::config::{Compat, PlannerConfig, SupportMeasure};
use crate::error::PlannerError;
use crate::model::{DecodedBatch, ModelRequest, ModelResponse, ModelSpec};
use crate::sampling;
use crate::store::{first_value, support_cost, NewEntry, StateId, StateStore, TableStore};

/// One batched expansion of several states. Its stage says which model call it waits for.
#[derive(Debug)]
pub(super) struct ExpansionBatch {
    /// [S] states to expand (distinct, uncached).
    pub(super) states: Vec<StateId>,
    /// [S] codes to sample at each state.
    n_codes: Vec<u32>,
    /// [S] codes to keep (top by q), None = keep all in sample order.
    keep: Vec<Option<u32>>,
    stage: BatchStage,
    /// [R] index into `states` of each sampled (state, code) row; rows of a state are contiguous.
    row_state: Vec<u32>,
    /// [R] sampled codes.
    codes: Vec<u32>,
    /// [R] p(z|s) of the sampled codes.
    priors: Vec<f32>,
    /// [R, N] sampled outcome codes.
    outcomes: Vec<u32>,
}

/// Model calls of one expansion: code probs, outcome probs, decode.
pub(super) const EXPANSION_REQUESTS: usize = 3;

#[derive(Debug, Clone, Copy, PartialEq)]
enum BatchStage {
    Codes,
    Outcomes,
    Decode,
}

pub(super) fn gather(states: &StateStore, ids: impl Iterator<Item = StateId>) -> Vec<f32> {
    let mut v = Vec::new();
    for s in ids {
        v.extend_from_slice(states.get(s));
    }
    v
}

/// The probabilities of `resp`, checked to be `n` rows of `k` codes.
pub(super) fn expect_probs(
    resp: ModelResponse,
    n: usize,
    k: usize,
    what: &str,
) -> Result<Vec<f32>, PlannerError> {
    match resp {
        ModelResponse::Probs(p) if p.len() == n * k => Ok(p),
        ModelResponse::Probs(p) => Err(PlannerError::Response(format!(
            "{what}: probs has {} values, expected {n} rows × {k} codes",
            p.len()
        ))),
        ModelResponse::Decoded(_) => Err(PlannerError::Response(format!(
            "{what}: expected Probs, got Decoded"
        ))),
    }
}

/// The decodes of `resp`, checked to be `n` rows (with token 1 when `two`).
pub(super) fn expect_decoded(
    resp: ModelResponse,
    spec: &ModelSpec,
    n: usize,
    two: bool,
    what: &str,
) -> Result<DecodedBatch, PlannerError> {
    match resp {
        ModelResponse::Decoded(d) => {
            d.validate(spec, n, two)
                .map_err(|e| PlannerError::Response(format!("{what}: {e}")))?;
            Ok(d)
        }
        ModelResponse::Probs(_) => Err(PlannerError::Response(format!(
            "{what}: expected Decoded, got Probs"
        ))),
    }
}

impl ExpansionBatch {
    pub(super) fn new(states: Vec<StateId>, n_codes: u32, keep: Option<u32>) -> Self {
        let s = states.len();
        ExpansionBatch {
            states,
            n_codes: vec![n_codes; s],
            keep: vec![keep; s],
            stage: BatchStage::Codes,
            row_state: Vec::new(),
            codes: Vec::new(),
            priors: Vec::new(),
            outcomes: Vec::new(),
        }
    }

    /// Decode rows this batch will need (for the budget estimate): Σ codes · N.
    pub(super) fn decode_rows(&self, n_out: usize) -> usize {
        self.n_codes.iter().map(|&c| c as usize).sum::<usize>() * n_out
    }

    /// Model calls left until the batch's tables are stored, the one it waits for included.
    pub(super) fn requests_left(&self) -> usize {
        match self.stage {
            BatchStage::Codes => EXPANSION_REQUESTS,
            BatchStage::Outcomes => 2,
            BatchStage::Decode => 1,
        }
    }

    /// The model call the batch waits for.
    /// `with_spread`: the config's [`PlannerConfig::uses_spread`].
    pub(super) fn request(&self, st: &StateStore, n_out: usize, with_spread: bool) -> ModelRequest {
        match self.stage {
            BatchStage::Codes => ModelRequest::CodeProbs {
                states: gather(st, self.states.iter().copied()),
            },
            BatchStage::Outcomes => ModelRequest::OutcomeProbs {
                states: gather(st, self.row_state.iter().map(|&i| self.states[i as usize])),
                codes: self.codes.clone(),
            },
            BatchStage::Decode => ModelRequest::Decode {
                states: gather(
                    st,
                    self.row_state
                        .iter()
                        .flat_map(|&i| std::iter::repeat_n(self.states[i as usize], n_out)),
                ),
                codes: self
                    .codes
                    .iter()
                    .flat_map(|&z| std::iter::repeat_n(z, n_out))
                    .collect(),
                outcomes: Some(self.outcomes.clone()),
                with_spread,
            },
        }
    }

    /// Takes the response to [`ExpansionBatch::request`]. Returns the next request, or None
    /// when the decode has been stored as one table per state.
    pub(super) fn deliver(
        &mut self,
        resp: ModelResponse,
        w: &mut Walk<'_>,
    ) -> Result<Option<ModelRequest>, PlannerError> {
        let disc = w.disc();
        let (rng, spec, states, tables) = (&mut *w.rng, w.spec, &mut *w.states, &mut *w.tables);
        let k = spec.codebook_size;
        let n_out = tables.n_out;
        match self.stage {
            BatchStage::Codes => {
                let p = expect_probs(resp, self.states.len(), k, "code_probs")?;
                for i in 0..self.states.len() {
                    let row = &p[i * k..(i + 1) * k];
                    let codes = sampling::without_replacement(
                        rng,
                        row,
                        self.n_codes[i] as usize,
                        "code_probs",
                    )?;
                    for z in codes {
                        self.row_state.push(i as u32);
                        self.codes.push(z);
                        self.priors.push(row[z as usize]);
                    }
                }
                self.stage = BatchStage::Outcomes;
            }
            BatchStage::Outcomes => {
                let n = self.codes.len();
                let p = expect_probs(resp, n, k, "outcome_probs")?;
                for r in 0..n {
                    let row = &p[r * k..(r + 1) * k];
                    let outs = sampling::with_replacement(rng, row, n_out, "outcome_probs")?;
                    self.outcomes.extend(outs);
                }
                self.stage = BatchStage::Decode;
            }
            BatchStage::Decode => {
                let n = self.codes.len() * n_out;
                let d = expect_decoded(resp, spec, n, true, "decode")?;
                if w.config.uses_spread() && d.r0_spread.is_empty() {
                    return Err(PlannerError::Response(
                        "decode: support_measure = ensemble, but the model returned no ensemble \
                         spread (it has no decoder ensemble: lmap-train ensemble)"
                            .into(),
                    ));
                }
                self.store(&d, spec, states, tables, disc, w.config);
                return Ok(None);
            }
        }
        Ok(Some(self.request(states, n_out, w.config.uses_spread())))
    }

    /// One table per state from the decoded rows, its kept codes the top ones by q (with
    /// outcome discount `disc`, less `penalty` times the code's distance from the data).
    fn store(
        &self,
        d: &DecodedBatch,
        spec: &ModelSpec,
        states: &mut StateStore,
        tables: &mut TableStore,
        disc: f64,
        config: &PlannerConfig,
    ) {
        let (penalty, measure) = (config.support_penalty as f64, config.support_measure);
        let n_out = tables.n_out;
        let o = spec.obs_dim;
        let mw = spec.macro_width();
        let mut r = 0usize;
        for (i, &s) in self.states.iter().enumerate() {
            let mut entries = Vec::new();
            while r < self.codes.len() && self.row_state[r] as usize == i {
                let base = r * n_out;
                let outcomes = (0..n_out)
                    .map(|j| {
                        let row = base + j;
                        let next = states.intern(&d.s1[row * o..(row + 1) * o]);
                        (self.outcomes[row], d.r1[row], next, d.p_term[row])
                    })
                    .collect();
                // Token 0 depends on (s, z) only: take the first outcome's row.
                let support = match measure {
                    SupportMeasure::Reconstruction => {
                        reconstruction_error(&d.s0[base * o..(base + 1) * o], states.get(s))
                    }
                    // Sampled codes have mass: the log is finite.
                    SupportMeasure::Prior => -self.priors[r].max(f32::MIN_POSITIVE).ln(),
                    // Present whenever the penalty reads it (checked when the decode came
                    // back); not asked for at β = 0, where it weighs nothing.
                    SupportMeasure::Ensemble => d.r0_spread.get(base).copied().unwrap_or(0.0),
                };
                entries.push(NewEntry {
                    code: self.codes[r],
                    prior: self.priors[r],
                    r0: d.r0[base],
                    support,
                    macro0: &d.macro0[base * mw..(base + 1) * mw],
                    outcomes,
                });
                r += 1;
            }
            // Rank by q with γ^L (the official code ranks with γ^L too).
            let q: Vec<f64> = entries
                .iter()
                .map(|e| {
                    let s1: f64 = e.outcomes.iter().map(|x| x.1 as f64).sum();
                    let cost = support_cost(penalty, e.support);
                    first_value(config.value_backup, e.r0 as f64, s1, n_out, disc, cost)
                })
                .collect();
            let mut order: Vec<usize> = (0..entries.len()).collect();
            let kept: Vec<usize> = match self.keep[i] {
                Some(kk) => {
                    // Stable: equal q keeps sample order.
                    order.sort_by(|&a, &b| q[b].total_cmp(&q[a]));
                    order.truncate(kk as usize);
                    order
                }
                None => order,
            };
            tables.insert(s, &entries, &kept);
        }
    }
}

/// mean_i (ŝ0_i − s_i)²: how badly the decoder reconstructs the state it was conditioned on.
fn reconstruction_error(s0: &[f32], s: &[f32]) -> f32 {
    let sum: f64 = s0
        .iter()
        .zip(s)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum();
    (sum / s.len().max(1) as f64) as f32
}

/// Distinct next states of the kept codes of the (cached) states of `frontier`, in order.
pub(super) fn next_frontier(tables: &TableStore, frontier: &[StateId]) -> Vec<StateId> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for &s in frontier {
        if let Some(t) = tables.table_of(s) {
            for &e in tables.kept_of(t) {
                for o in tables.outcomes(e) {
                    let n = tables.o_next[o];
                    if seen.insert(n) {
                        out.push(n);
                    }
                }
            }
        }
    }
    out
}

/// The pre-construction level under way: its index and the states it expands.
#[derive(Debug)]
pub(super) struct Level {
    pub(super) level: u32,
    pub(super) frontier: Vec<StateId>,
}

/// A level's batch in flight, with when it started (for the budget estimate).
#[derive(Debug)]
pub(super) struct LevelBatch {
    level: Level,
    batch: ExpansionBatch,
    started: Instant,
}

impl LevelBatch {
    /// Model calls left in this level's batch, the one in flight included.
    pub(super) fn requests_left(&self) -> usize {
        self.batch.requests_left()
    }
}

impl Walk<'_> {
    /// Starts the next level that needs model work, or the search when the levels are built
    /// or the next one is not expected to fit the deadline.
    pub(super) fn precon(&mut self, mut at: Level) -> Result<Flow, PlannerError> {
        let n_out = self.config.outcome_samples as usize;
        let depth = self.config.depth;
        // Levels below `built` are left to the search's online expansion.
        let built = self.config.prebuild_levels();
        loop {
            let uncached: Vec<StateId> = at
                .frontier
                .iter()
                .copied()
                .filter(|&s| self.tables.table_of(s).is_none())
                .collect();
            if uncached.is_empty() {
                at.level += 1;
                if at.level >= built {
                    return Ok(self.start_search(depth));
                }
                if at.frontier.is_empty() {
                    return Ok(self.start_search(at.level.min(depth)));
                }
                at.frontier = next_frontier(self.tables, &at.frontier);
                continue;
            }
            let (n_codes, keep) = if at.level == 0 {
                (self.config.root_candidates, self.config.root_keep())
            } else {
                (self.config.codes_per_state, self.config.deep_keep())
            };
            let batch = ExpansionBatch::new(uncached, n_codes, Some(keep));
            if at.level > 0 && !self.level_fits(batch.decode_rows(n_out)) {
                self.ctx.stats.prebuild_cut = true;
                // `compat = official` searches the levels built, as the official planner,
                // which builds every level first. Otherwise the depth stays: the leaf rounds
                // expand this level's states online, the most promising first, as far as the
                // deadline lets them.
                let levels = if self.config.compat == Compat::Official {
                    at.level
                } else {
                    depth
                };
                return Ok(self.start_search(levels));
            }
            let started = self.clock.now();
            let req = batch.request(self.states, n_out, self.config.uses_spread());
            return Ok(Flow::Wait(
                Await::Level(LevelBatch {
                    level: at,
                    batch,
                    started,
                }),
                req,
            ));
        }
    }

    /// Takes the response for a level's batch: the batch's next call, or the next level.
    pub(super) fn precon_response(
        &mut self,
        mut lb: LevelBatch,
        resp: ModelResponse,
    ) -> Result<Flow, PlannerError> {
        let next = lb.batch.deliver(resp, self)?;
        if let Some(req) = next {
            return Ok(Flow::Wait(Await::Level(lb), req));
        }
        let rows = lb.batch.decode_rows(self.config.outcome_samples as usize);
        let now = self.clock.now();
        self.ctx.last_level = Some((now.saturating_duration_since(lb.started), rows));
        let mut at = lb.level;
        at.level += 1;
        if at.level >= self.config.prebuild_levels() {
            return Ok(self.start_search(self.config.depth));
        }
        at.frontier = next_frontier(self.tables, &at.frontier);
        Ok(Flow::Next(Step::Precon(at)))
    }

    /// Whether a level of `rows` decode rows is expected to finish before the deadline: the
    /// last level's wall time scaled linearly by rows. Under load that wall time holds other
    /// episodes' work too, so the estimate errs high; a miss only moves the level's work into
    /// the leaf rounds, which stop at the deadline.
    fn level_fits(&self, rows: usize) -> bool {
        let now = self.clock.now();
        let Some(deadline) = self.ctx.deadline else {
            return true;
        };
        if now >= deadline {
            return false;
        }
        match self.ctx.last_level {
            Some((t, prev_rows)) if prev_rows > 0 => {
                let est = t.as_secs_f64() * rows as f64 / prev_rows as f64;
                now + Duration::from_secs_f64(est.min(1e6)) <= deadline
            }
            _ => true,
        }
    }
}
