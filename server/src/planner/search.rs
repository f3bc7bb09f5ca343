//! The search of one episode, as a state machine over model calls (ALGORITHM §4–5).
//!
//! A decision runs in phases: pre-construction (one [`ExpansionBatch`] per level: one
//! `CodeProbs`, one `OutcomeProbs` and one `Decode` call), then rounds of MCTS iterations
//! (leaf-parallel: up to `leaf_batch` leaves selected with virtual loss, their widenings and
//! expansions merged into one call per kind), then the decision. Each call to
//! [`EpisodeSearch::poll`] runs tree code until the next model request or the decision.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::clock::{Clock, SystemClock};
use super::config::{Compat, PlannerConfig, PlannerMode, Selection};
use super::error::PlannerError;
use super::model::{DecodedBatch, Evaluator, ModelRequest, ModelResponse, ModelSpec, RequestKind};
use super::sampling;
use super::store::{EntryId, NewEntry, StateId, StateStore, TableId, TableStore, NONE};
use super::tree::{Tree, TreeSnapshot};

/// Aggregate of the model calls of one kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CallStats {
    /// Number of calls.
    pub calls: u32,
    /// Rows over all calls.
    pub rows: u64,
    /// Largest call, in rows.
    pub max_rows: u32,
}

impl CallStats {
    fn record(&mut self, rows: usize) {
        self.calls += 1;
        self.rows += rows as u64;
        self.max_rows = self.max_rows.max(rows as u32);
    }
}

/// Model calls of one decision, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelCalls {
    /// p(z|s) calls.
    pub code_probs: CallStats,
    /// p(z'|z,s) calls.
    pub outcome_probs: CallStats,
    /// One-token decodes.
    pub decode_one: CallStats,
    /// Two-token decodes.
    pub decode_two: CallStats,
}

impl ModelCalls {
    fn record(&mut self, kind: RequestKind, rows: usize) {
        match kind {
            RequestKind::CodeProbs => self.code_probs.record(rows),
            RequestKind::OutcomeProbs => self.outcome_probs.record(rows),
            RequestKind::DecodeOne => self.decode_one.record(rows),
            RequestKind::DecodeTwo => self.decode_two.record(rows),
        }
    }

    /// Calls of all kinds.
    pub fn total_calls(&self) -> u32 {
        self.code_probs.calls
            + self.outcome_probs.calls
            + self.decode_one.calls
            + self.decode_two.calls
    }
}

/// What one decision did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SearchStats {
    /// MCTS iterations completed (the first one expands the root).
    pub iterations: u32,
    /// Decision + chance nodes in the tree at the end.
    pub nodes: u32,
    /// Decision nodes.
    pub decision_nodes: u32,
    /// Chance nodes.
    pub chance_nodes: u32,
    /// States with a cached decode table.
    pub cached_states: u32,
    /// Levels available to the search (pre-constructed or reused); max depth = this − 1.
    pub depth_built: u32,
    /// The deadline made pre-construction stop before `depth` levels.
    pub depth_reduced: bool,
    /// The deadline stopped the search before the iteration cap (or reduced the depth).
    pub budget_cut: bool,
    /// The node budget stopped the search.
    pub node_budget_hit: bool,
    /// Leaves expanded with model calls during the iterations.
    pub online_expansions: u32,
    /// Progressive-widening events.
    pub widenings: u32,
    /// Selections dropped because they hit a leaf already pending in the same round.
    pub collisions: u32,
    /// Model calls, by kind.
    pub model_calls: ModelCalls,
    /// Time from issuing requests to receiving their responses (includes executor queueing).
    pub model_time: Duration,
    /// The rest of the decision's wall time (tree code).
    pub tree_time: Duration,
    /// The tree was re-rooted from the previous decision's.
    pub rerooted: bool,
    /// RMS distance between the observation and the matched predicted state.
    pub reroot_distance: Option<f32>,
    /// Nodes carried over from the previous tree.
    pub reused_nodes: u32,
    /// Cached decode tables carried over from the previous tree.
    pub reused_tables: u32,
    /// The decision resumed the tree of an aborted one at the same observation.
    pub resumed: bool,
}

/// The answer of one decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// [act_dim] first primitive action of the chosen macro, raw action units.
    pub action: Vec<f32>,
    /// [macro_len * act_dim] the whole macro, raw action units.
    pub macro_actions: Vec<f32>,
    /// The chosen code.
    pub code: u32,
    /// Q of the chosen root code (normalized return-to-go); R̂0 for the no-search mode.
    pub expected_return: f32,
    /// What the search did.
    pub stats: SearchStats,
}

/// The result of [`EpisodeSearch::poll`].
#[derive(Debug, Clone, PartialEq)]
pub enum Poll {
    /// Evaluate this request and pass the response to the next `poll`.
    NeedModel(ModelRequest),
    /// The decision is made; the search is idle until the next `begin_decision`.
    Done(Decision),
}

/// How a chance node's outcome table entry is read (ALGORITHM §4, compat differences).
#[derive(Clone, Copy, PartialEq)]
enum Read {
    /// Right after its own online decode.
    Fresh,
    /// From the cache.
    Cached,
}

/// One batched expansion of several states: sample codes, sample outcomes, decode, store tables.
#[derive(Debug)]
struct ExpansionBatch {
    /// [S] states to expand (distinct, uncached).
    states: Vec<StateId>,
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

#[derive(Debug, Clone, Copy, PartialEq)]
enum BatchStage {
    Codes,
    Outcomes,
    Decode,
    Done,
}

fn gather(states: &StateStore, ids: impl Iterator<Item = StateId>) -> Vec<f32> {
    let mut v = Vec::new();
    for s in ids {
        v.extend_from_slice(states.get(s));
    }
    v
}

fn expect_probs(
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

fn expect_decoded(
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
    fn new(states: Vec<StateId>, n_codes: u32, keep: Option<u32>) -> Self {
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
    fn decode_rows(&self, n_out: usize) -> usize {
        self.n_codes.iter().map(|&c| c as usize).sum::<usize>() * n_out
    }

    fn request(&self, st: &StateStore, n_out: usize) -> Option<ModelRequest> {
        match self.stage {
            BatchStage::Codes => Some(ModelRequest::CodeProbs {
                states: gather(st, self.states.iter().copied()),
            }),
            BatchStage::Outcomes => Some(ModelRequest::OutcomeProbs {
                states: gather(st, self.row_state.iter().map(|&i| self.states[i as usize])),
                codes: self.codes.clone(),
            }),
            BatchStage::Decode => Some(ModelRequest::Decode {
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
            }),
            BatchStage::Done => None,
        }
    }

    fn deliver(
        &mut self,
        resp: ModelResponse,
        rng: &mut ChaCha8Rng,
        spec: &ModelSpec,
        states: &mut StateStore,
        tables: &mut TableStore,
        disc: f64,
    ) -> Result<(), PlannerError> {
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
                        entries.push(NewEntry {
                            code: self.codes[r],
                            prior: self.priors[r],
                            // Token 0 depends on (s, z) only: take the first outcome's row.
                            r0: d.r0[base],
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
                            (e.r0 as f64 + disc * s1) / (n_out as f64 + 1.0)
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
                self.stage = BatchStage::Done;
            }
            BatchStage::Done => {
                return Err(PlannerError::Protocol("response to a finished batch"));
            }
        }
        Ok(())
    }
}

/// Where a descent ended.
#[derive(Debug, Clone, Copy)]
enum End {
    /// An unexpanded decision node.
    Leaf(u32),
    /// An expanded node at the depth limit: reuse its value.
    Memo(u32),
    /// A chance node that widens.
    Widen(u32),
}

#[derive(Debug)]
enum JobKind {
    Widen(u32),
    Expand(u32),
    Ready(u32),
}

/// One selected path whose leaf needs model work.
#[derive(Debug)]
struct Job {
    /// Chance nodes from the root down (virtual loss applied on each).
    path: Vec<u32>,
    kind: JobKind,
}

#[derive(Debug)]
enum RoundStage {
    Select,
    /// Widening of the `Widen` jobs: outcome probs (WidenOutcomes), then decode (WidenDecode,
    /// holding the job indices and, once sampled, their outcome codes).
    WidenOutcomes,
    WidenDecode(Vec<usize>, Vec<u32>),
    Expand(Option<ExpansionBatch>),
    Finish,
}

#[derive(Debug)]
struct Round {
    jobs: Vec<Job>,
    stage: RoundStage,
}

impl Round {
    fn new() -> Self {
        Round {
            jobs: Vec::new(),
            stage: RoundStage::Select,
        }
    }
}

#[derive(Debug)]
enum NoSearchStage {
    Start,
    Probs,
    Decode(u32),
}

#[derive(Debug, Default)]
enum Phase {
    #[default]
    Idle,
    NoSearch(NoSearchStage),
    Precon {
        level: u32,
        frontier: Vec<StateId>,
        batch: Option<ExpansionBatch>,
        level_start: Option<Instant>,
    },
    Search(Round),
    FinalDecode {
        chance: u32,
        issued: bool,
    },
}

/// Per-decision bookkeeping.
#[derive(Debug)]
struct Ctx {
    /// [obs_dim] the actual normalized observation.
    obs: Vec<f32>,
    deadline: Option<Instant>,
    cap: u32,
    start: Option<Instant>,
    stats: SearchStats,
    max_depth: u32,
    completed: u32,
    /// Lowest q seen (virtual-loss value).
    q_floor: f64,
    /// Wall time and decode rows of the last constructed level (budget estimate).
    last_level: Option<(Duration, usize)>,
}

/// The warm search state of one episode: its RNG, its tree and cached decodes, and the decision
/// in progress. See the module docs of [`crate::planner`] for the poll protocol.
pub struct EpisodeSearch {
    spec: ModelSpec,
    config: PlannerConfig,
    rng: ChaCha8Rng,
    clock: Box<dyn Clock>,
    states: StateStore,
    tables: TableStore,
    tree: Option<Tree>,
    /// Root chance node chosen by the last decision (re-rooting starts from its outcomes).
    last_choice: Option<u32>,
    phase: Phase,
    /// When the outstanding request was issued.
    awaiting: Option<Instant>,
    ctx: Option<Ctx>,
    /// The tree is what an aborted decision built: a decision at the same observation resumes it.
    resumable: bool,
}

impl std::fmt::Debug for EpisodeSearch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeSearch")
            .field("spec", &self.spec)
            .field("phase", &self.phase)
            .field("nodes", &self.tree.as_ref().map(|t| t.nodes()))
            .finish()
    }
}

fn rms(a: &[f32], b: &[f32]) -> f32 {
    let s: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.len().max(1) as f64).sqrt() as f32
}

enum Flow {
    Wait(Phase, ModelRequest),
    Next(Phase),
    Done(Decision),
}

impl EpisodeSearch {
    /// A search for one episode with the system clock. Fails with the offending field if the
    /// config does not fit the model.
    pub fn new(spec: ModelSpec, config: PlannerConfig, seed: u64) -> Result<Self, PlannerError> {
        Self::with_clock(spec, config, seed, Box::new(SystemClock))
    }

    /// As [`EpisodeSearch::new`], reading time from `clock` (tests use a
    /// [`super::ManualClock`]).
    pub fn with_clock(
        spec: ModelSpec,
        config: PlannerConfig,
        seed: u64,
        clock: Box<dyn Clock>,
    ) -> Result<Self, PlannerError> {
        config.validate(&spec)?;
        let n_out = config.outcome_samples as usize;
        Ok(EpisodeSearch {
            spec,
            rng: ChaCha8Rng::seed_from_u64(seed),
            clock,
            states: StateStore::new(spec.obs_dim),
            tables: TableStore::new(n_out, spec.macro_width()),
            tree: None,
            last_choice: None,
            resumable: false,
            phase: Phase::Idle,
            awaiting: None,
            ctx: None,
            config,
        })
    }

    /// The model sizes.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The options.
    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// Whether a decision is in progress (between `begin_decision` and `Poll::Done`).
    pub fn in_progress(&self) -> bool {
        !matches!(self.phase, Phase::Idle)
    }

    /// Nodes in the current tree.
    pub fn nodes(&self) -> usize {
        self.tree.as_ref().map_or(0, |t| t.nodes())
    }

    /// Statistics so far of the decision in progress (re-rooting is decided in
    /// `begin_decision`, so `rerooted` and the reuse counts are final from then on).
    pub fn decision_stats(&self) -> Option<&SearchStats> {
        self.ctx.as_ref().map(|c| &c.stats)
    }

    /// A copy of the current tree (None before the first decision or in no-search mode).
    pub fn snapshot(&self) -> Option<TreeSnapshot> {
        self.tree
            .as_ref()
            .map(|t| t.snapshot(&self.states, &self.tables))
    }

    /// Starts a decision for the normalized observation `obs` ([obs_dim]).
    ///
    /// - `deadline`: stop iterating at this instant (pre-construction reduces its depth when
    ///   its estimate does not fit); None = no wall-clock limit.
    /// - `iteration_cap`: overrides `config.iterations`.
    /// - `executed_actions`: how many primitive actions of the previous decision's macro were
    ///   executed since (0 for the first call of an episode). Re-rooting is tried only when it
    ///   equals the macro length.
    pub fn begin_decision(
        &mut self,
        obs: &[f32],
        deadline: Option<Instant>,
        iteration_cap: Option<u32>,
        executed_actions: usize,
    ) -> Result<(), PlannerError> {
        if self.in_progress() {
            return Err(PlannerError::Protocol(
                "begin_decision while a decision is in progress (call abort_decision first)",
            ));
        }
        if obs.len() != self.spec.obs_dim {
            return Err(PlannerError::Input {
                field: "observation",
                reason: format!(
                    "has {} values, expected obs_dim {}",
                    obs.len(),
                    self.spec.obs_dim
                ),
            });
        }
        if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
            return Err(PlannerError::Input {
                field: "observation",
                reason: format!("value {i} is not finite"),
            });
        }
        if executed_actions > self.spec.macro_len {
            return Err(PlannerError::Input {
                field: "executed_actions",
                reason: format!(
                    "{executed_actions} exceeds the macro length {}",
                    self.spec.macro_len
                ),
            });
        }
        if iteration_cap == Some(0) {
            return Err(PlannerError::Input {
                field: "iteration_cap",
                reason: "must be at least 1".into(),
            });
        }
        let mut ctx = Ctx {
            obs: obs.to_vec(),
            deadline,
            cap: iteration_cap.unwrap_or(self.config.iterations),
            start: None,
            stats: SearchStats::default(),
            max_depth: 0,
            completed: 0,
            q_floor: f64::INFINITY,
            last_level: None,
        };
        if self.config.mode == PlannerMode::PriorArgmax {
            self.tree = None;
            self.last_choice = None;
            self.phase = Phase::NoSearch(NoSearchStage::Start);
            self.ctx = Some(ctx);
            return Ok(());
        }
        let resumed = std::mem::take(&mut self.resumable) && self.root_state_is(obs);
        if resumed {
            ctx.stats.resumed = true;
            ctx.stats.reused_nodes = self.nodes() as u32;
            ctx.stats.reused_tables = self.tables.len() as u32;
        }
        let rerooted = !resumed
            && self.config.warm_trees
            && executed_actions == self.spec.macro_len
            && self.try_reroot(obs, &mut ctx.stats);
        if !resumed && !rerooted {
            self.states = StateStore::new(self.spec.obs_dim);
            self.tables = TableStore::new(
                self.config.outcome_samples as usize,
                self.spec.macro_width(),
            );
            let root = self.states.intern(obs);
            self.tree = Some(Tree::new(root));
            ctx.stats = SearchStats::default();
        }
        self.last_choice = None;
        let root_state = self
            .tree
            .as_ref()
            .map(|t| t.decisions[t.root as usize].state)
            .unwrap_or(0);
        self.phase = Phase::Precon {
            level: 0,
            frontier: vec![root_state],
            batch: None,
            level_start: None,
        };
        self.ctx = Some(ctx);
        Ok(())
    }

    /// Drops the decision in progress (e.g. the caller gave up waiting). The tree keeps what the
    /// search built, with the virtual loss of selections still in flight undone: a decision at
    /// the same observation resumes it (a client that retries after a timeout loses no work);
    /// any other observation starts cold.
    pub fn abort_decision(&mut self) {
        let phase = std::mem::take(&mut self.phase);
        let mut keep = self.tree.is_some() && !matches!(phase, Phase::NoSearch(_));
        if let Phase::Search(round) = &phase {
            for job in &round.jobs {
                keep &= self.set_vl(&job.path, false).is_ok();
            }
        }
        self.awaiting = None;
        self.ctx = None;
        self.last_choice = None;
        self.resumable = keep;
        if !keep {
            self.discard();
        }
    }

    /// Forgets the tree (after an error, whose tree may be half-updated).
    fn discard(&mut self) {
        self.phase = Phase::Idle;
        self.awaiting = None;
        self.ctx = None;
        self.tree = None;
        self.last_choice = None;
        self.resumable = false;
    }

    /// The tree's root state is exactly `obs`.
    fn root_state_is(&self, obs: &[f32]) -> bool {
        self.tree.as_ref().is_some_and(|t| {
            let s = self.states.get(t.decisions[t.root as usize].state);
            s.len() == obs.len() && s.iter().zip(obs).all(|(a, b)| a.to_bits() == b.to_bits())
        })
    }

    /// The decision the search would return now (the most visited root code so far, its cached
    /// macro decoded at the root state), or None before the root is expanded. Does not change
    /// the search.
    pub fn best_so_far(&self) -> Option<Decision> {
        let tree = self.tree.as_ref()?;
        let c = self.best_root_child(tree)?;
        let ch = &tree.chances[c as usize];
        let m = self.tables.macro0(ch.entry).to_vec();
        let mut stats = self
            .ctx
            .as_ref()
            .map(|c| c.stats.clone())
            .unwrap_or_default();
        self.fill_tree_stats(&mut stats);
        Some(Decision {
            action: m[..self.spec.act_dim].to_vec(),
            macro_actions: m,
            code: self.tables.e_code[ch.entry as usize],
            expected_return: ch.q as f32,
            stats,
        })
    }

    /// Advances the decision. Pass None on the first call after `begin_decision`, then the
    /// response to each `Poll::NeedModel` request.
    pub fn poll(&mut self, response: Option<ModelResponse>) -> Result<Poll, PlannerError> {
        let r = self.poll_inner(response);
        if r.is_err() {
            self.discard();
        }
        r
    }

    fn poll_inner(&mut self, response: Option<ModelResponse>) -> Result<Poll, PlannerError> {
        let now = self.clock.now();
        let ctx = self
            .ctx
            .as_mut()
            .ok_or(PlannerError::Protocol("poll without begin_decision"))?;
        if ctx.start.is_none() {
            ctx.start = Some(now);
        }
        match (self.awaiting.take(), &response) {
            (Some(t), Some(_)) => ctx.stats.model_time += now.saturating_duration_since(t),
            (None, None) => {}
            (Some(_), None) => {
                return Err(PlannerError::Protocol(
                    "poll(None) while a model response is expected",
                ))
            }
            (None, Some(_)) => {
                return Err(PlannerError::Protocol(
                    "a response was given but none was requested",
                ))
            }
        }
        let mut resp = response;
        loop {
            let phase = std::mem::take(&mut self.phase);
            let flow = match phase {
                Phase::Idle => return Err(PlannerError::Protocol("no decision in progress")),
                Phase::NoSearch(st) => self.no_search(st, resp.take())?,
                Phase::Precon {
                    level,
                    frontier,
                    batch,
                    level_start,
                } => self.precon(level, frontier, batch, level_start, resp.take())?,
                Phase::Search(round) => self.search(round, resp.take())?,
                Phase::FinalDecode { chance, issued } => {
                    self.final_decode(chance, issued, resp.take())?
                }
            };
            match flow {
                Flow::Wait(phase, req) => {
                    self.phase = phase;
                    let rows = req.rows(self.spec.obs_dim);
                    let now = self.clock.now();
                    if let Some(ctx) = self.ctx.as_mut() {
                        ctx.stats.model_calls.record(req.kind(), rows);
                    }
                    self.awaiting = Some(now);
                    return Ok(Poll::NeedModel(req));
                }
                Flow::Next(phase) => self.phase = phase,
                Flow::Done(d) => {
                    self.phase = Phase::Idle;
                    self.ctx = None;
                    return Ok(Poll::Done(d));
                }
            }
        }
    }

    fn ctx(&mut self) -> Result<&mut Ctx, PlannerError> {
        self.ctx
            .as_mut()
            .ok_or(PlannerError::Protocol("no decision in progress"))
    }

    fn tree(&self) -> Result<&Tree, PlannerError> {
        self.tree.as_ref().ok_or(PlannerError::Protocol("no tree"))
    }

    fn tree_mut(&mut self) -> Result<&mut Tree, PlannerError> {
        self.tree.as_mut().ok_or(PlannerError::Protocol("no tree"))
    }

    /// γ^L.
    fn disc(&self) -> f64 {
        (self.config.tree_discount as f64).powi(self.spec.macro_len as i32)
    }

    // ------------------------------------------------------------------ no search

    fn no_search(
        &mut self,
        st: NoSearchStage,
        resp: Option<ModelResponse>,
    ) -> Result<Flow, PlannerError> {
        let obs = self.ctx()?.obs.clone();
        match (st, resp) {
            (NoSearchStage::Start, None) => Ok(Flow::Wait(
                Phase::NoSearch(NoSearchStage::Probs),
                ModelRequest::CodeProbs { states: obs },
            )),
            (NoSearchStage::Probs, Some(r)) => {
                let p = expect_probs(r, 1, self.spec.codebook_size, "code_probs")?;
                let z = sampling::argmax(&p, "code_probs")?;
                Ok(Flow::Wait(
                    Phase::NoSearch(NoSearchStage::Decode(z)),
                    ModelRequest::Decode {
                        states: obs,
                        codes: vec![z],
                        outcomes: None,
                    },
                ))
            }
            (NoSearchStage::Decode(z), Some(r)) => {
                let d = expect_decoded(r, &self.spec, 1, false, "decode")?;
                let stats = self.finish_stats()?;
                Ok(Flow::Done(Decision {
                    action: d.macro0[..self.spec.act_dim].to_vec(),
                    macro_actions: d.macro0.clone(),
                    code: z,
                    expected_return: d.r0[0],
                    stats,
                }))
            }
            _ => Err(PlannerError::Protocol(
                "unexpected response in no-search mode",
            )),
        }
    }

    // ------------------------------------------------------------------ pre-construction

    fn precon(
        &mut self,
        mut level: u32,
        mut frontier: Vec<StateId>,
        mut batch: Option<ExpansionBatch>,
        mut level_start: Option<Instant>,
        mut resp: Option<ModelResponse>,
    ) -> Result<Flow, PlannerError> {
        let n_out = self.config.outcome_samples as usize;
        let depth = self.config.depth;
        // Levels below `built` are left to the search's online expansion.
        let built = self.config.prebuild_levels();
        let disc = self.disc();
        loop {
            if let Some(b) = batch.as_mut() {
                if let Some(r) = resp.take() {
                    b.deliver(
                        r,
                        &mut self.rng,
                        &self.spec,
                        &mut self.states,
                        &mut self.tables,
                        disc,
                    )?;
                }
                if let Some(req) = b.request(&self.states, n_out) {
                    return Ok(Flow::Wait(
                        Phase::Precon {
                            level,
                            frontier,
                            batch,
                            level_start,
                        },
                        req,
                    ));
                }
                let rows = b.decode_rows(n_out);
                let now = self.clock.now();
                if let Some(t0) = level_start.take() {
                    self.ctx()?.last_level = Some((now.saturating_duration_since(t0), rows));
                }
                batch = None;
                level += 1;
                if level >= built {
                    return self.start_search(depth);
                }
                frontier = self.next_frontier(&frontier);
                continue;
            }
            if resp.is_some() {
                return Err(PlannerError::Protocol(
                    "unexpected response in pre-construction",
                ));
            }
            let uncached: Vec<StateId> = frontier
                .iter()
                .copied()
                .filter(|&s| self.tables.table_of(s).is_none())
                .collect();
            if uncached.is_empty() {
                level += 1;
                if level >= built {
                    return self.start_search(depth);
                }
                if frontier.is_empty() {
                    return self.start_search(level.min(depth));
                }
                frontier = self.next_frontier(&frontier);
                continue;
            }
            let is_root = level == 0;
            let b = if is_root {
                ExpansionBatch::new(
                    uncached,
                    self.config.root_candidates,
                    Some(self.config.root_keep()),
                )
            } else {
                ExpansionBatch::new(
                    uncached,
                    self.config.codes_per_state,
                    Some(self.config.deep_keep()),
                )
            };
            if level > 0 && !self.level_fits(b.decode_rows(n_out))? {
                let ctx = self.ctx()?;
                ctx.stats.depth_reduced = true;
                ctx.stats.budget_cut = true;
                return self.start_search(level);
            }
            level_start = Some(self.clock.now());
            batch = Some(b);
        }
    }

    /// Whether a level of `rows` decode rows is expected to finish before the deadline: the
    /// last level's wall time scaled linearly by rows (conservative on batched hardware).
    fn level_fits(&mut self, rows: usize) -> Result<bool, PlannerError> {
        let now = self.clock.now();
        let ctx = self.ctx()?;
        let Some(deadline) = ctx.deadline else {
            return Ok(true);
        };
        if now >= deadline {
            return Ok(false);
        }
        Ok(match ctx.last_level {
            Some((t, prev_rows)) if prev_rows > 0 => {
                let est = t.as_secs_f64() * rows as f64 / prev_rows as f64;
                now + Duration::from_secs_f64(est.min(1e6)) <= deadline
            }
            _ => true,
        })
    }

    /// Distinct next states of the kept codes of the (cached) states of `frontier`, in order.
    fn next_frontier(&self, frontier: &[StateId]) -> Vec<StateId> {
        next_frontier(&self.tables, frontier)
    }

    fn start_search(&mut self, levels: u32) -> Result<Flow, PlannerError> {
        let ctx = self.ctx()?;
        ctx.stats.depth_built = levels.max(1);
        ctx.max_depth = levels.max(1) - 1;
        Ok(Flow::Next(Phase::Search(Round::new())))
    }

    // ------------------------------------------------------------------ iterations

    fn is_cached(&self, d: u32) -> Result<Option<TableId>, PlannerError> {
        let t = self.tree()?;
        Ok(self.tables.table_of(t.decisions[d as usize].state))
    }

    /// Expands decision node `d` from its state's table; returns (v, w).
    fn expand_node(
        &mut self,
        d: u32,
        table: TableId,
        read: Read,
    ) -> Result<(f64, f64), PlannerError> {
        let disc = self.disc();
        let official = self.config.compat == Compat::Official;
        let n1 = self.config.outcome_samples as f64 + 1.0;
        // compat = official: cached tables carry γ^L already applied in place, so reading them
        // applies it again (γ^{2L}).
        let g = if official && read == Read::Cached {
            disc * disc
        } else {
            disc
        };
        let kept = self.tables.kept_of(table).to_vec();
        let children: Vec<(EntryId, f64)> =
            kept.iter().map(|&e| (e, self.tables.q(e, g))).collect();
        let (cw, vw) = if official {
            (n1, n1 * children.len() as f64)
        } else {
            (1.0, 1.0)
        };
        let floor = children.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        let ctx = self.ctx()?;
        ctx.q_floor = ctx.q_floor.min(floor);
        let tables = &self.tables;
        let tree = self
            .tree
            .as_mut()
            .ok_or(PlannerError::Protocol("no tree"))?;
        let v = tree.expand(tables, d, table, &children, cw, vw);
        Ok((v, vw))
    }

    /// UCT / pUCT child of decision node `d` (ties at random).
    fn select_child(&mut self, d: u32) -> Result<u32, PlannerError> {
        let vlw = self.config.virtual_loss as f64;
        let c_explore = self.config.exploration as f64;
        let puct = self.config.selection == Selection::Puct;
        let official = self.config.compat == Compat::Official;
        let q_floor = self.ctx()?.q_floor;
        let q_floor = if q_floor.is_finite() { q_floor } else { 0.0 };
        let tree = self.tree()?;
        let node = &tree.decisions[d as usize];
        let range = tree.chance_range(d);
        let vl_sum: f64 = range.clone().map(|c| tree.chances[c].vl as f64 * vlw).sum();
        let ns = if official {
            tree.ns_state
                .get(node.state as usize)
                .copied()
                .unwrap_or(0.0)
        } else {
            node.child_visits
        } + vl_sum;
        let ln = ns.max(1.0).ln();
        let mut best = f64::NEG_INFINITY;
        let mut ties: Vec<u32> = Vec::new();
        for c in range {
            let ch = &tree.chances[c];
            let vl = ch.vl as f64 * vlw;
            let n_eff = (ch.n + vl).max(f64::MIN_POSITIVE);
            let q_eff = if vl > 0.0 {
                (ch.q * ch.n + vl * q_floor) / n_eff
            } else {
                ch.q
            };
            let mut explore = c_explore * (ln / n_eff).sqrt();
            if puct {
                explore *= self.tables.e_prior[ch.entry as usize] as f64;
            }
            let score = q_eff + explore;
            if score > best {
                best = score;
                ties.clear();
                ties.push(c as u32);
            } else if score == best {
                ties.push(c as u32);
            }
        }
        match ties.len() {
            0 => Err(PlannerError::Protocol(
                "selection at a node without children",
            )),
            1 => Ok(ties[0]),
            n => {
                let i = self.rng.random_range(0..n);
                Ok(ties[i])
            }
        }
    }

    /// The widening test at chance node `c`.
    fn widens(&self, c: u32) -> Result<bool, PlannerError> {
        if !self.config.widening {
            return Ok(false);
        }
        let tree = self.tree()?;
        let ch = &tree.chances[c as usize];
        let count = match self.config.compat {
            Compat::Lmap => ch.n_distinct,
            // As coded: the number of the chance node's siblings (its parent's children).
            Compat::Official => tree.decisions[ch.parent as usize].n_chance,
        };
        let threshold =
            self.config.widening_epsilon as f64 * ch.n.powf(self.config.widening_alpha as f64);
        Ok((count as f64) < threshold)
    }

    /// Descends from decision node `d`, appending the chosen chance nodes to `path`.
    fn descend(&mut self, mut d: u32, path: &mut Vec<u32>) -> Result<End, PlannerError> {
        let max_depth = self.ctx()?.max_depth;
        loop {
            let node = &self.tree()?.decisions[d as usize];
            if !node.expanded() {
                return Ok(End::Leaf(d));
            }
            if node.depth >= max_depth {
                return Ok(End::Memo(d));
            }
            let c = self.select_child(d)?;
            path.push(c);
            if self.widens(c)? {
                return Ok(End::Widen(c));
            }
            let n_out = self.tree()?.chances[c as usize].n_outcomes;
            let i = self.rng.random_range(0..n_out);
            let tables = &self.tables;
            let tree = self
                .tree
                .as_mut()
                .ok_or(PlannerError::Protocol("no tree"))?;
            let s = tree.outcome_state(tables, c, i);
            d = tree.child_for(c, s);
        }
    }

    fn set_vl(&mut self, path: &[u32], add: bool) -> Result<(), PlannerError> {
        let tree = self.tree_mut()?;
        for &c in path {
            let ch = &mut tree.chances[c as usize];
            if add {
                ch.vl += 1;
            } else {
                ch.vl = ch.vl.saturating_sub(1);
            }
        }
        Ok(())
    }

    fn backup(&mut self, leaf: u32, path: &[u32], v: f64, w: f64) -> Result<(), PlannerError> {
        let disc = self.disc();
        self.tree_mut()?.backup(leaf, path, v, w, disc);
        self.ctx()?.completed += 1;
        Ok(())
    }

    /// Turns the end of a descent into a leaf ready for backup (expanding a cached leaf inline),
    /// a pending job (model work needed), or a collision with a pending job of this round.
    fn resolve(&mut self, end: End) -> Result<Resolved, PlannerError> {
        match end {
            End::Leaf(d) => {
                if let Some(t) = self.is_cached(d)? {
                    self.expand_node(d, t, Read::Cached)?;
                    Ok(Resolved::Ready(d))
                } else if self.tree()?.decisions[d as usize].pending {
                    Ok(Resolved::Collision)
                } else {
                    self.tree_mut()?.decisions[d as usize].pending = true;
                    Ok(Resolved::Job(JobKind::Expand(d)))
                }
            }
            End::Memo(d) => Ok(Resolved::Ready(d)),
            End::Widen(c) => {
                if self.tree()?.chances[c as usize].pending_widen {
                    Ok(Resolved::Collision)
                } else {
                    self.tree_mut()?.chances[c as usize].pending_widen = true;
                    Ok(Resolved::Job(JobKind::Widen(c)))
                }
            }
        }
    }

    /// Why the search must stop selecting now, if it must.
    fn should_stop(&mut self, pending: usize) -> Result<bool, PlannerError> {
        let now = self.clock.now();
        let bound = {
            let ctx = self.ctx.as_ref().ok_or(PlannerError::Protocol("no ctx"))?;
            (ctx.max_depth + 2 + self.config.max_children()) as usize
        };
        let nodes = self.tree()?.nodes();
        let root_expanded = {
            let t = self.tree()?;
            t.decisions[t.root as usize].expanded()
        };
        let max_nodes = self.config.max_nodes as usize;
        let ctx = self.ctx()?;
        if !root_expanded {
            // The root expansion is always done: without it there is no answer.
            return Ok(pending > 0);
        }
        if ctx.max_depth == 0 {
            return Ok(true);
        }
        if ctx.completed as usize + pending >= ctx.cap as usize {
            return Ok(true);
        }
        if let Some(dl) = ctx.deadline {
            if now >= dl {
                ctx.stats.budget_cut = true;
                return Ok(true);
            }
        }
        if nodes + (pending + 1) * bound > max_nodes {
            ctx.stats.node_budget_hit = true;
            return Ok(true);
        }
        Ok(false)
    }

    fn search(
        &mut self,
        mut round: Round,
        mut resp: Option<ModelResponse>,
    ) -> Result<Flow, PlannerError> {
        let n_out = self.config.outcome_samples as usize;
        let k = self.spec.codebook_size;
        let p = self.config.leaf_batch as usize;
        loop {
            match std::mem::replace(&mut round.stage, RoundStage::Finish) {
                RoundStage::Select => {
                    if resp.is_some() {
                        return Err(PlannerError::Protocol(
                            "unexpected response during selection",
                        ));
                    }
                    // Collisions end the round after `p` of them: the virtual loss steers later
                    // selections elsewhere, but a narrow tree can keep hitting the same leaf.
                    let mut collisions = 0;
                    while round.jobs.len() < p
                        && collisions < p
                        && !self.should_stop(round.jobs.len())?
                    {
                        let mut path = Vec::new();
                        let root = self.tree()?.root;
                        let end = self.descend(root, &mut path)?;
                        match self.resolve(end)? {
                            Resolved::Ready(d) => {
                                let n = &self.tree()?.decisions[d as usize];
                                let (v, w) = (n.value, n.value_weight);
                                self.backup(d, &path, v, w)?;
                            }
                            Resolved::Job(kind) => {
                                self.set_vl(&path, true)?;
                                round.jobs.push(Job { path, kind });
                            }
                            Resolved::Collision => {
                                self.ctx()?.stats.collisions += 1;
                                collisions += 1;
                            }
                        }
                    }
                    if round.jobs.is_empty() {
                        return self.decide();
                    }
                    round.stage = RoundStage::WidenOutcomes;
                }
                RoundStage::WidenOutcomes => {
                    let widen: Vec<usize> = round
                        .jobs
                        .iter()
                        .enumerate()
                        .filter(|(_, j)| matches!(j.kind, JobKind::Widen(_)))
                        .map(|(i, _)| i)
                        .collect();
                    if widen.is_empty() {
                        round.stage = RoundStage::Expand(None);
                        continue;
                    }
                    let (states, codes) = self.widen_rows(&round, &widen)?;
                    round.stage = RoundStage::WidenDecode(widen, Vec::new());
                    return Ok(Flow::Wait(
                        Phase::Search(round),
                        ModelRequest::OutcomeProbs { states, codes },
                    ));
                }
                RoundStage::WidenDecode(widen, sampled) if sampled.is_empty() => {
                    let r = resp
                        .take()
                        .ok_or(PlannerError::Protocol("missing widening outcome probs"))?;
                    let probs = expect_probs(r, widen.len(), k, "outcome_probs")?;
                    let mut sampled = Vec::with_capacity(widen.len());
                    for i in 0..widen.len() {
                        let row = &probs[i * k..(i + 1) * k];
                        let z = sampling::with_replacement(&mut self.rng, row, 1, "outcome_probs")?;
                        sampled.push(z[0]);
                    }
                    let (states, codes) = self.widen_rows(&round, &widen)?;
                    round.stage = RoundStage::WidenDecode(widen, sampled.clone());
                    return Ok(Flow::Wait(
                        Phase::Search(round),
                        ModelRequest::Decode {
                            states,
                            codes,
                            outcomes: Some(sampled),
                        },
                    ));
                }
                RoundStage::WidenDecode(widen, _sampled) => {
                    let r = resp
                        .take()
                        .ok_or(PlannerError::Protocol("missing widening decode"))?;
                    let d = expect_decoded(r, &self.spec, widen.len(), true, "decode")?;
                    let o = self.spec.obs_dim;
                    let official = self.config.compat == Compat::Official;
                    for (row, &ji) in widen.iter().enumerate() {
                        let JobKind::Widen(c) = round.jobs[ji].kind else {
                            return Err(PlannerError::Protocol("widening job changed kind"));
                        };
                        // As coded, the official widening takes token 0's state (≈ s).
                        let src = if official { &d.s0 } else { &d.s1 };
                        let s = self.states.intern(&src[row * o..(row + 1) * o]);
                        let tables = &self.tables;
                        let tree = self
                            .tree
                            .as_mut()
                            .ok_or(PlannerError::Protocol("no tree"))?;
                        tree.chances[c as usize].pending_widen = false;
                        tree.chances[c as usize].widenings += 1;
                        if !official {
                            tree.add_outcome(tables, c, s);
                        }
                        let child = tree.child_for(c, s);
                        self.ctx()?.stats.widenings += 1;
                        let before = round.jobs[ji].path.len();
                        let mut path = std::mem::take(&mut round.jobs[ji].path);
                        let end = self.descend(child, &mut path)?;
                        self.set_vl(&path[before..], true)?;
                        round.jobs[ji].path = path;
                        match self.resolve(end)? {
                            Resolved::Ready(d) => round.jobs[ji].kind = JobKind::Ready(d),
                            Resolved::Job(kind) => round.jobs[ji].kind = kind,
                            Resolved::Collision => {
                                self.ctx()?.stats.collisions += 1;
                                let path = std::mem::take(&mut round.jobs[ji].path);
                                self.set_vl(&path, false)?;
                                round.jobs[ji].kind = JobKind::Ready(NONE);
                            }
                        }
                    }
                    // Resumed descents may widen again.
                    round.stage = RoundStage::WidenOutcomes;
                }
                RoundStage::Expand(None) => {
                    let mut seen = HashSet::new();
                    let mut states = Vec::new();
                    for j in &round.jobs {
                        if let JobKind::Expand(d) = j.kind {
                            let s = self.tree()?.decisions[d as usize].state;
                            if self.tables.table_of(s).is_none() && seen.insert(s) {
                                states.push(s);
                            }
                        }
                    }
                    if states.is_empty() {
                        self.complete_expands(&mut round, &HashSet::new())?;
                        round.stage = RoundStage::Finish;
                        continue;
                    }
                    self.ctx()?.stats.online_expansions += states.len() as u32;
                    let b = ExpansionBatch::new(states, self.config.online_codes(), None);
                    let req = b
                        .request(&self.states, n_out)
                        .ok_or(PlannerError::Protocol("empty expansion batch"))?;
                    round.stage = RoundStage::Expand(Some(b));
                    return Ok(Flow::Wait(Phase::Search(round), req));
                }
                RoundStage::Expand(Some(mut b)) => {
                    let r = resp
                        .take()
                        .ok_or(PlannerError::Protocol("missing expansion response"))?;
                    let disc = self.disc();
                    b.deliver(
                        r,
                        &mut self.rng,
                        &self.spec,
                        &mut self.states,
                        &mut self.tables,
                        disc,
                    )?;
                    if let Some(req) = b.request(&self.states, n_out) {
                        round.stage = RoundStage::Expand(Some(b));
                        return Ok(Flow::Wait(Phase::Search(round), req));
                    }
                    let fresh: HashSet<StateId> = b.states.iter().copied().collect();
                    self.complete_expands(&mut round, &fresh)?;
                    round.stage = RoundStage::Finish;
                }
                RoundStage::Finish => {
                    if resp.is_some() {
                        return Err(PlannerError::Protocol("unexpected response at round end"));
                    }
                    let jobs = std::mem::take(&mut round.jobs);
                    for j in jobs {
                        let JobKind::Ready(d) = j.kind else {
                            return Err(PlannerError::Protocol("job unfinished at round end"));
                        };
                        if d == NONE {
                            continue; // dropped after a collision
                        }
                        self.set_vl(&j.path, false)?;
                        let tree = self.tree_mut()?;
                        tree.decisions[d as usize].pending = false;
                        let n = &tree.decisions[d as usize];
                        let (v, w) = (n.value, n.value_weight);
                        self.backup(d, &j.path, v, w)?;
                    }
                    round = Round::new();
                }
            }
        }
    }

    /// Expands the leaves of the `Expand` jobs from their (now cached) tables.
    fn complete_expands(
        &mut self,
        round: &mut Round,
        fresh: &HashSet<StateId>,
    ) -> Result<(), PlannerError> {
        for ji in 0..round.jobs.len() {
            if let JobKind::Expand(d) = round.jobs[ji].kind {
                let s = self.tree()?.decisions[d as usize].state;
                let t = self
                    .tables
                    .table_of(s)
                    .ok_or(PlannerError::Protocol("expanded state has no table"))?;
                if !self.tree()?.decisions[d as usize].expanded() {
                    let read = if fresh.contains(&s) {
                        Read::Fresh
                    } else {
                        Read::Cached
                    };
                    self.expand_node(d, t, read)?;
                }
                round.jobs[ji].kind = JobKind::Ready(d);
            }
        }
        Ok(())
    }

    /// Rows (state of the parent, code) of the widening jobs.
    fn widen_rows(
        &self,
        round: &Round,
        widen: &[usize],
    ) -> Result<(Vec<f32>, Vec<u32>), PlannerError> {
        let tree = self.tree()?;
        let mut states = Vec::new();
        let mut codes = Vec::new();
        for &ji in widen {
            let JobKind::Widen(c) = round.jobs[ji].kind else {
                return Err(PlannerError::Protocol("not a widening job"));
            };
            let ch = &tree.chances[c as usize];
            states.extend_from_slice(self.states.get(tree.decisions[ch.parent as usize].state));
            codes.push(self.tables.e_code[ch.entry as usize]);
        }
        Ok((states, codes))
    }

    // ------------------------------------------------------------------ decision

    /// Most visited root child; ties go to the higher Q, then to the first.
    fn best_root_child(&self, tree: &Tree) -> Option<u32> {
        let mut best: Option<u32> = None;
        for c in tree.chance_range(tree.root) {
            let ch = &tree.chances[c];
            best = match best {
                None => Some(c as u32),
                Some(b) => {
                    let bb = &tree.chances[b as usize];
                    if ch.n > bb.n || (ch.n == bb.n && ch.q > bb.q) {
                        Some(c as u32)
                    } else {
                        Some(b)
                    }
                }
            };
        }
        best
    }

    fn decide(&mut self) -> Result<Flow, PlannerError> {
        let c = {
            let tree = self.tree()?;
            self.best_root_child(tree)
                .ok_or(PlannerError::Protocol("root has no children"))?
        };
        let rerooted = self.ctx()?.stats.rerooted;
        if self.config.compat == Compat::Official || rerooted {
            // The official code decodes the chosen code again; after re-rooting the cached
            // macro was decoded at the predicted state, so decode at the actual observation.
            return Ok(Flow::Next(Phase::FinalDecode {
                chance: c,
                issued: false,
            }));
        }
        let entry = self.tree()?.chances[c as usize].entry;
        let m = self.tables.macro0(entry).to_vec();
        self.finish(c, m)
    }

    fn final_decode(
        &mut self,
        c: u32,
        issued: bool,
        resp: Option<ModelResponse>,
    ) -> Result<Flow, PlannerError> {
        let entry = self.tree()?.chances[c as usize].entry;
        let code = self.tables.e_code[entry as usize];
        if !issued {
            let obs = self.ctx()?.obs.clone();
            return Ok(Flow::Wait(
                Phase::FinalDecode {
                    chance: c,
                    issued: true,
                },
                ModelRequest::Decode {
                    states: obs,
                    codes: vec![code],
                    outcomes: None,
                },
            ));
        }
        let r = resp.ok_or(PlannerError::Protocol("missing final decode"))?;
        let d = expect_decoded(r, &self.spec, 1, false, "final decode")?;
        self.finish(c, d.macro0)
    }

    fn fill_tree_stats(&self, stats: &mut SearchStats) {
        if let Some(t) = &self.tree {
            stats.decision_nodes = t.decisions.len() as u32;
            stats.chance_nodes = t.chances.len() as u32;
            stats.nodes = t.nodes() as u32;
        }
        stats.cached_states = self.tables.len() as u32;
    }

    fn finish_stats(&mut self) -> Result<SearchStats, PlannerError> {
        let now = self.clock.now();
        let mut stats = {
            let ctx = self.ctx()?;
            let mut s = ctx.stats.clone();
            s.iterations = ctx.completed;
            let total = ctx
                .start
                .map_or(Duration::ZERO, |t| now.saturating_duration_since(t));
            s.tree_time = total.saturating_sub(s.model_time);
            s
        };
        if self.config.mode == PlannerMode::Mcts {
            self.fill_tree_stats(&mut stats);
        }
        Ok(stats)
    }

    fn finish(&mut self, c: u32, macro_actions: Vec<f32>) -> Result<Flow, PlannerError> {
        let (code, q) = {
            let tree = self.tree()?;
            let ch = &tree.chances[c as usize];
            (self.tables.e_code[ch.entry as usize], ch.q)
        };
        let stats = self.finish_stats()?;
        self.last_choice = Some(c);
        Ok(Flow::Done(Decision {
            action: macro_actions[..self.spec.act_dim].to_vec(),
            macro_actions,
            code,
            expected_return: q as f32,
            stats,
        }))
    }

    // ------------------------------------------------------------------ warm trees

    /// Re-roots at the outcome of the last chosen root code that matches `obs`; false (and
    /// nothing changed) when none is within the tolerance.
    fn try_reroot(&mut self, obs: &[f32], stats: &mut SearchStats) -> bool {
        let (Some(tree), Some(c)) = (self.tree.as_ref(), self.last_choice) else {
            return false;
        };
        if c as usize >= tree.chances.len() || tree.chances[c as usize].parent != tree.root {
            return false;
        }
        let mut best: Option<(StateId, f32)> = None;
        for s in tree.outcome_states(&self.tables, c) {
            let dist = rms(obs, self.states.get(s));
            if dist <= self.config.reroot_tolerance && best.is_none_or(|(_, b)| dist < b) {
                best = Some((s, dist));
            }
        }
        let Some((matched, dist)) = best else {
            return false;
        };
        let old_child = tree
            .children_of(c)
            .into_iter()
            .find(|&d| tree.decisions[d as usize].state == matched);

        // Tables to keep: those the pre-construction of the new root will walk (D levels
        // below it in the cache graph), and those the kept subtree was expanded from.
        let mut keep_tables: Vec<TableId> = Vec::new();
        let mut seen_t: HashSet<TableId> = HashSet::new();
        let mut frontier = vec![matched];
        for level in 0..self.config.depth {
            for &s in &frontier {
                if let Some(t) = self.tables.table_of(s) {
                    if seen_t.insert(t) {
                        keep_tables.push(t);
                    }
                }
            }
            if level + 1 < self.config.depth {
                frontier = next_frontier(&self.tables, &frontier);
            }
        }
        if let Some(d0) = old_child {
            let mut stack = vec![d0];
            while let Some(d) = stack.pop() {
                let n = &tree.decisions[d as usize];
                if n.expanded() && seen_t.insert(n.table) {
                    keep_tables.push(n.table);
                }
                for ci in tree.chance_range(d) {
                    stack.extend(tree.children_of(ci as u32));
                }
            }
        }

        let mut new_states = StateStore::new(self.spec.obs_dim);
        let mut new_tables = TableStore::new(self.tables.n_out, self.tables.macro_w);
        let mut smap = std::collections::HashMap::new();
        let old_states = &self.states;
        let mut map_state = |s: StateId, ns: &mut StateStore| -> StateId {
            *smap
                .entry(s)
                .or_insert_with(|| ns.intern(old_states.get(s)))
        };
        let new_root_state = map_state(matched, &mut new_states);
        let old = &self.tables;
        let mut tmap = std::collections::HashMap::new();
        for &t in &keep_tables {
            let first = old.t_first[t as usize];
            let len = old.t_len[t as usize];
            let mut entries = Vec::with_capacity(len as usize);
            for e in first..first + len {
                let outs = old
                    .outcomes(e)
                    .map(|o| {
                        (
                            old.o_code[o],
                            old.o_r1[o],
                            map_state(old.o_next[o], &mut new_states),
                            old.o_pterm[o],
                        )
                    })
                    .collect();
                entries.push(NewEntry {
                    code: old.e_code[e as usize],
                    prior: old.e_prior[e as usize],
                    r0: old.e_r0[e as usize],
                    macro0: old.macro0(e),
                    outcomes: outs,
                });
            }
            let kept: Vec<usize> = old
                .kept_of(t)
                .iter()
                .map(|&e| (e - first) as usize)
                .collect();
            let s = map_state(old.t_state[t as usize], &mut new_states);
            let nt = new_tables.insert(s, &entries, &kept);
            tmap.insert(t, (nt, new_tables.t_first[nt as usize]));
        }
        let new_tree = match old_child {
            Some(d0) => {
                let mut ms = |s: StateId| map_state(s, &mut new_states);
                tree.extract(d0, &mut ms, |t| tmap.get(&t).copied(), old)
            }
            None => Tree::new(new_root_state),
        };
        let bound = (self.config.depth + 2 + self.config.max_children()) as usize;
        if new_tree.nodes() + bound > self.config.max_nodes as usize {
            return false;
        }
        stats.rerooted = true;
        stats.reroot_distance = Some(dist);
        stats.reused_nodes = if old_child.is_some() {
            new_tree.nodes() as u32
        } else {
            0
        };
        stats.reused_tables = new_tables.len() as u32;
        self.states = new_states;
        self.tables = new_tables;
        self.tree = Some(new_tree);
        true
    }
}

enum Resolved {
    Ready(u32),
    Job(JobKind),
    Collision,
}

fn next_frontier(tables: &TableStore, frontier: &[StateId]) -> Vec<StateId> {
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

/// Drives `search` to its decision, answering every request with `evaluator`.
pub fn plan<E: Evaluator + ?Sized>(
    evaluator: &mut E,
    search: &mut EpisodeSearch,
) -> Result<Decision, PlannerError> {
    let mut resp = None;
    loop {
        match search.poll(resp.take())? {
            Poll::NeedModel(req) => match evaluator.evaluate(&req) {
                Ok(r) => resp = Some(r),
                Err(e) => {
                    search.abort_decision();
                    return Err(e.into());
                }
            },
            Poll::Done(d) => return Ok(d),
        }
    }
}

/// `begin_decision` then [`plan`].
pub fn decide<E: Evaluator + ?Sized>(
    evaluator: &mut E,
    search: &mut EpisodeSearch,
    obs: &[f32],
    deadline: Option<Instant>,
    iteration_cap: Option<u32>,
    executed_actions: usize,
) -> Result<Decision, PlannerError> {
    search.begin_decision(obs, deadline, iteration_cap, executed_actions)?;
    plan(evaluator, search)
}

// Sessions move searches between worker threads.
const _: fn() = || {
    fn is_send<T: Send>() {}
    is_send::<EpisodeSearch>();
};
