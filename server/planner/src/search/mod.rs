//! The search of one episode, as a state machine over model calls (ALGORITHM §4–5).
//!
//! A decision runs in phases: pre-construction (one expansion batch per level: one
//! `CodeProbs`, one `OutcomeProbs` and one `Decode` call; [`expansion`]), then rounds of MCTS
//! iterations (leaf-parallel: up to `leaf_batch` leaves selected with virtual loss, their
//! widenings and expansions merged into one call per kind; [`round`], over the tree operations
//! of [`walk`]), then the decision ([`decide`]). Each call to [`EpisodeSearch::poll`] runs tree
//! code until the next model request or the decision.
//!
//! The phase owns what is valid in it: a decision in progress owns its bookkeeping ([`Ctx`])
//! and, in tree mode, its tree; a stage that waits for a model response ([`Await`]) holds when
//! it was issued and exactly what the response completes. Between decisions the tree is kept
//! warm ([`Warm`]).

mod decide;
mod expansion;
mod phase;
mod reroot;
mod round;
mod stats;
mod walk;

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::clock::{Clock, SystemClock};
use crate::config::{PlannerConfig, PlannerMode};
use crate::error::PlannerError;
use crate::model::{Evaluator, ModelRequest, ModelResponse, ModelSpec};
use crate::sampling;
use crate::store::{EntryId, StateStore, TableStore};
use crate::tree::{Tree, TreeSnapshot};

use expansion::{expect_decoded, expect_probs, Level, EXPANSION_REQUESTS};
use phase::{Await, Ctx, Flow, Kept, NoSearch, Phase, Stage, Step, Warm};
use walk::Walk;

pub use stats::{CallStats, Decision, ModelCalls, SearchStats};

/// The result of [`EpisodeSearch::poll`].
#[derive(Debug, Clone, PartialEq)]
pub enum Poll {
    /// Evaluate this request and pass the response to the next `poll`.
    NeedModel(ModelRequest),
    /// The decision is made; the search is idle until the next `begin_decision`.
    Done(Decision),
}

/// The warm search state of one episode: its RNG, its tree and cached decodes, and the decision
/// in progress. See the crate docs for the poll protocol.
pub struct EpisodeSearch {
    spec: ModelSpec,
    config: PlannerConfig,
    rng: ChaCha8Rng,
    clock: Box<dyn Clock>,
    states: StateStore,
    tables: TableStore,
    /// The last decision's tree (None before the first, in no-search mode, after an error).
    warm: Option<Warm>,
    phase: Phase,
}

impl std::fmt::Debug for EpisodeSearch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeSearch")
            .field("spec", &self.spec)
            .field("phase", &self.phase)
            .field("nodes", &self.current_tree().map(|t| t.nodes()))
            .finish()
    }
}

impl EpisodeSearch {
    /// A search for one episode with the system clock. Fails with the offending field if the
    /// config does not fit the model.
    pub fn new(spec: ModelSpec, config: PlannerConfig, seed: u64) -> Result<Self, PlannerError> {
        Self::with_clock(spec, config, seed, Box::new(SystemClock))
    }

    /// As [`EpisodeSearch::new`], reading time from `clock` (tests use a
    /// [`crate::ManualClock`]).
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
            warm: None,
            phase: Phase::Idle,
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

    /// The tree of the decision in progress, else the warm one.
    fn current_tree(&self) -> Option<&Tree> {
        match &self.phase {
            Phase::Tree { tree, .. } => Some(tree),
            _ => self.warm.as_ref().map(|w| &w.tree),
        }
    }

    fn current_ctx(&self) -> Option<&Ctx> {
        match &self.phase {
            Phase::Idle => None,
            Phase::NoSearch { ctx, .. } | Phase::Tree { ctx, .. } => Some(ctx),
        }
    }

    /// Nodes in the current tree.
    pub fn nodes(&self) -> usize {
        self.current_tree().map_or(0, |t| t.nodes())
    }

    /// Statistics so far of the decision in progress (re-rooting is decided in
    /// `begin_decision`, so `rerooted` and the reuse counts are final from then on).
    pub fn decision_stats(&self) -> Option<&SearchStats> {
        self.current_ctx().map(|c| &c.stats)
    }

    /// A copy of the current tree (None before the first decision or in no-search mode).
    pub fn snapshot(&self) -> Option<TreeSnapshot> {
        self.current_tree()
            .map(|t| t.snapshot(&self.states, &self.tables))
    }

    /// Starts a decision for the normalized observation `obs` ([obs_dim]).
    ///
    /// - `deadline`: stop iterating at this instant (pre-construction leaves a level to the
    ///   online expansion when its estimate does not fit); None = no wall-clock limit.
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
        self.check_begin(obs, iteration_cap, executed_actions)?;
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
        let warm = self.warm.take();
        if self.config.mode == PlannerMode::PriorArgmax {
            self.phase = Phase::NoSearch {
                ctx,
                stage: Stage::Run(()),
            };
            return Ok(());
        }
        let tree = match warm {
            Some(Warm {
                tree,
                kept: Kept::Aborted | Kept::Answered(_),
            }) if self.root_state_is(&tree, obs) => {
                ctx.stats.resumed = true;
                ctx.stats.reused_nodes = tree.nodes() as u32;
                ctx.stats.reused_tables = self.tables.len() as u32;
                Some(tree)
            }
            Some(Warm {
                tree,
                kept: Kept::Decided(c) | Kept::Answered(c),
            }) if self.config.warm_trees && executed_actions == self.spec.macro_len => {
                self.try_reroot(&tree, c, obs, &mut ctx.stats)
            }
            _ => None,
        };
        let tree = tree.unwrap_or_else(|| {
            self.states = StateStore::new(self.spec.obs_dim);
            self.tables = TableStore::new(
                self.config.outcome_samples as usize,
                self.spec.macro_width(),
            );
            ctx.stats = SearchStats::default();
            Tree::new(self.states.intern(obs))
        });
        let root_state = tree.decisions[tree.root as usize].state;
        self.phase = Phase::Tree {
            ctx,
            tree,
            stage: Stage::Run(Step::Precon(Level {
                level: 0,
                frontier: vec![root_state],
            })),
        };
        Ok(())
    }

    fn check_begin(
        &self,
        obs: &[f32],
        iteration_cap: Option<u32>,
        executed_actions: usize,
    ) -> Result<(), PlannerError> {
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
        Ok(())
    }

    /// Drops the decision in progress (e.g. the caller gave up waiting). The tree keeps what the
    /// search built, with the virtual loss of selections still in flight undone: a decision at
    /// the same observation resumes it (a client that retries after a timeout loses no work);
    /// any other observation starts cold.
    pub fn abort_decision(&mut self) {
        self.warm = match std::mem::take(&mut self.phase) {
            Phase::Tree { tree, stage, .. } => Some(unwind(tree, &stage)),
            // No search, or one that fell back from its tree: keep the tree it had.
            Phase::Idle | Phase::NoSearch { .. } => self.warm.take().map(|w| w.tree),
        }
        .map(|tree| Warm {
            tree,
            kept: Kept::Aborted,
        });
        if self.warm.is_none() {
            self.discard();
        }
    }

    /// Ends the decision in progress whose answer was taken from [`EpisodeSearch::best_so_far`]
    /// (its deadline cut the search): the tree is kept as after [`EpisodeSearch::abort_decision`],
    /// and when the answer was a root code, as that code's decision too, so that the observation
    /// after its macro re-roots below it (a cut decision used to leave the next one cold) while a
    /// retry at the same observation still resumes it.
    pub fn keep_answered(&mut self) {
        let chosen = match &self.phase {
            Phase::Tree { tree, .. } => decide::best_root_child(tree),
            _ => None,
        };
        self.abort_decision();
        if let (Some(c), Some(warm)) = (chosen, self.warm.as_mut()) {
            warm.kept = Kept::Answered(c);
        }
    }

    /// Whether the decision in progress is a tree search that cannot answer yet (its root is
    /// not expanded), so that [`EpisodeSearch::fall_back`] applies.
    pub fn can_fall_back(&self) -> bool {
        matches!(&self.phase, Phase::Tree { tree, .. } if decide::best_root_child(tree).is_none())
    }

    /// Answers the decision in progress without search, when its tree cannot answer in time:
    /// the prior's most likely code at the observation, decoded (as `no_search` does; two small
    /// model calls instead of the root's expansion). The tree built so far is kept as an aborted
    /// one, so a decision at the same observation resumes it; `stats.prior_fallback` says so
    /// (and `budget_cut`: the clock is why a search falls back).
    /// The request in flight, if any, is abandoned; returns the first request of the fallback.
    pub fn fall_back(&mut self) -> Result<Poll, PlannerError> {
        if !self.can_fall_back() {
            return Err(PlannerError::Protocol(
                "fall_back needs a tree decision whose root is not expanded",
            ));
        }
        let Phase::Tree {
            mut ctx,
            tree,
            stage,
        } = std::mem::take(&mut self.phase)
        else {
            return Err(PlannerError::Protocol("fall_back without a tree decision"));
        };
        self.warm = Some(Warm {
            tree: unwind(tree, &stage),
            kept: Kept::Aborted,
        });
        ctx.stats.prior_fallback = true;
        ctx.stats.budget_cut = true;
        self.phase = Phase::NoSearch {
            ctx,
            stage: Stage::Run(()),
        };
        self.poll(None)
    }

    /// Model calls still to be answered, the one in flight included, before the decision in
    /// progress can answer: 0 once it can ([`EpisodeSearch::has_answer`]) or when none is in
    /// progress; else what is left of the root's expansion, or of the no-search decode.
    pub fn requests_to_answer(&self) -> usize {
        match &self.phase {
            Phase::Idle => 0,
            Phase::NoSearch { stage, .. } => match stage {
                Stage::Run(()) | Stage::Wait(NoSearch::Probs, _) => 2,
                Stage::Wait(NoSearch::Decode(_), _) => 1,
            },
            Phase::Tree { tree, .. } if decide::best_root_child(tree).is_some() => 0,
            Phase::Tree { stage, .. } => match stage {
                Stage::Wait(Await::Level(lb), _) => lb.requests_left(),
                Stage::Wait(Await::Expand(_, batch), _) => batch.requests_left(),
                _ => EXPANSION_REQUESTS,
            },
        }
    }

    /// Forgets the tree (after an error, whose tree may be half-updated).
    fn discard(&mut self) {
        self.phase = Phase::Idle;
        self.warm = None;
    }

    /// The tree's root state is exactly `obs`.
    fn root_state_is(&self, tree: &Tree, obs: &[f32]) -> bool {
        let s = self.states.get(tree.decisions[tree.root as usize].state);
        s.len() == obs.len() && s.iter().zip(obs).all(|(a, b)| a.to_bits() == b.to_bits())
    }

    /// The decision the search would return now, or None before anything at the root is
    /// decoded: the most visited root code so far, its cached macro decoded at the root state;
    /// before the root is expanded (a decision cut during `compat = official`'s full
    /// pre-construction, or during a root expansion's later stages), the best kept code of the
    /// root state's decoded table by q. Does not change the search.
    pub fn best_so_far(&self) -> Option<Decision> {
        let tree = self.current_tree()?;
        let (entry, q) = self.answer_entry(tree)?;
        let m = self.tables.macro0(entry).to_vec();
        let mut stats = self
            .current_ctx()
            .map(|c| decide::final_stats(c, self.clock.now()))
            .unwrap_or_default();
        decide::fill_tree_stats(Some(tree), &self.tables, &mut stats);
        Some(Decision {
            action: m[..self.spec.act_dim].to_vec(),
            macro_actions: m,
            code: self.tables.e_code[entry as usize],
            expected_return: q as f32,
            stats,
        })
    }

    /// Whether [`EpisodeSearch::best_so_far`] has an answer, without building it.
    pub fn has_answer(&self) -> bool {
        self.current_tree()
            .is_some_and(|t| self.answer_entry(t).is_some())
    }

    /// The root code [`EpisodeSearch::best_so_far`] answers with, and its value.
    fn answer_entry(&self, tree: &Tree) -> Option<(EntryId, f64)> {
        if let Some(c) = decide::best_root_child(tree) {
            let ch = &tree.chances[c as usize];
            return Some((ch.entry, ch.q));
        }
        // The root's table belongs to this decision's observation only while it is in progress.
        if !matches!(self.phase, Phase::Tree { .. }) {
            return None;
        }
        let table = self
            .tables
            .table_of(tree.decisions[tree.root as usize].state)?;
        let disc = self.config.macro_discount(self.spec.macro_len);
        let penalty = self.config.support_penalty as f64;
        self.tables
            .kept_of(table)
            .iter()
            .map(|&e| (e, self.tables.q(e, disc, penalty, self.config.value_backup)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// Advances the decision. Pass None on the first call after `begin_decision`, then the
    /// response to each `Poll::NeedModel` request.
    pub fn poll(&mut self, response: Option<ModelResponse>) -> Result<Poll, PlannerError> {
        let r = match std::mem::take(&mut self.phase) {
            Phase::Idle => Err(PlannerError::Protocol("poll without begin_decision")),
            Phase::NoSearch { ctx, stage } => self.poll_no_search(ctx, stage, response),
            Phase::Tree { ctx, tree, stage } => self.poll_tree(ctx, tree, stage, response),
        };
        if r.is_err() {
            self.discard();
        }
        r
    }

    /// Pairs the response with the stage (one only where a request is outstanding) and counts
    /// the time it took.
    fn take_response<S, A>(
        &self,
        ctx: &mut Ctx,
        stage: Stage<S, A>,
        response: Option<ModelResponse>,
    ) -> Result<Result<S, (A, ModelResponse)>, PlannerError> {
        let now = self.clock.now();
        ctx.start.get_or_insert(now);
        match (stage, response) {
            (Stage::Run(s), None) => Ok(Ok(s)),
            (Stage::Wait(a, issued), Some(r)) => {
                ctx.stats.model_time += now.saturating_duration_since(issued);
                Ok(Err((a, r)))
            }
            (Stage::Wait(..), None) => Err(PlannerError::Protocol(
                "poll(None) while a model response is expected",
            )),
            (Stage::Run(_), Some(_)) => Err(PlannerError::Protocol(
                "a response was given but none was requested",
            )),
        }
    }

    /// Counts a request about to be returned; the instant it is issued.
    fn issue(&self, ctx: &mut Ctx, req: &ModelRequest) -> Instant {
        ctx.stats
            .model_calls
            .record(req.kind(), req.rows(self.spec.obs_dim));
        self.clock.now()
    }

    fn poll_tree(
        &mut self,
        mut ctx: Ctx,
        mut tree: Tree,
        stage: Stage<Step, Await>,
        response: Option<ModelResponse>,
    ) -> Result<Poll, PlannerError> {
        let mut next = self.take_response(&mut ctx, stage, response)?;
        loop {
            let mut w = Walk {
                spec: &self.spec,
                config: &self.config,
                rng: &mut self.rng,
                clock: self.clock.as_ref(),
                states: &mut self.states,
                tables: &mut self.tables,
                tree: &mut tree,
                ctx: &mut ctx,
            };
            let flow = match next {
                Ok(Step::Precon(level)) => w.precon(level)?,
                Ok(Step::Select(round)) => w.select_leaves(round)?,
                Err((Await::Level(lb), r)) => w.precon_response(lb, r)?,
                Err((Await::WidenOutcomes(round, widen), r)) => {
                    w.widen_outcomes(round, widen, r)?
                }
                Err((Await::WidenDecode(round, widen), r)) => w.widen_decoded(round, widen, r)?,
                Err((Await::Expand(leaves, batch), r)) => w.expansion_response(leaves, batch, r)?,
                Err((Await::FinalDecode(c), r)) => w.final_decode(c, r)?,
            };
            match flow {
                Flow::Next(step) => next = Ok(step),
                Flow::Wait(a, req) => {
                    let issued = self.issue(&mut ctx, &req);
                    self.phase = Phase::Tree {
                        ctx,
                        tree,
                        stage: Stage::Wait(a, issued),
                    };
                    return Ok(Poll::NeedModel(req));
                }
                Flow::Done(d, c) => {
                    self.warm = Some(Warm {
                        tree,
                        kept: Kept::Decided(c),
                    });
                    return Ok(Poll::Done(d));
                }
            }
        }
    }

    fn poll_no_search(
        &mut self,
        mut ctx: Ctx,
        stage: Stage<(), NoSearch>,
        response: Option<ModelResponse>,
    ) -> Result<Poll, PlannerError> {
        let (next, req) = match self.take_response(&mut ctx, stage, response)? {
            Ok(()) => (
                NoSearch::Probs,
                ModelRequest::CodeProbs {
                    states: ctx.obs.clone(),
                },
            ),
            Err((NoSearch::Probs, r)) => {
                let p = expect_probs(r, 1, self.spec.codebook_size, "code_probs")?;
                let z = sampling::argmax(&p, "code_probs")?;
                (
                    NoSearch::Decode(z),
                    ModelRequest::Decode {
                        states: ctx.obs.clone(),
                        codes: vec![z],
                        outcomes: None,
                        with_spread: false,
                    },
                )
            }
            Err((NoSearch::Decode(z), r)) => {
                let d = expect_decoded(r, &self.spec, 1, false, "decode")?;
                return Ok(Poll::Done(Decision {
                    action: d.macro0[..self.spec.act_dim].to_vec(),
                    expected_return: d.r0[0],
                    macro_actions: d.macro0,
                    code: z,
                    stats: decide::final_stats(&ctx, self.clock.now()),
                }));
            }
        };
        let issued = self.issue(&mut ctx, &req);
        self.phase = Phase::NoSearch {
            ctx,
            stage: Stage::Wait(next, issued),
        };
        Ok(Poll::NeedModel(req))
    }
}

/// The tree of a decision that stops at `stage`, with the virtual loss of the selections still
/// in flight undone and their in-flight marks cleared.
fn unwind(mut tree: Tree, stage: &Stage<Step, Await>) -> Tree {
    match stage {
        Stage::Wait(Await::WidenOutcomes(r, _) | Await::WidenDecode(r, _), _) => {
            round::undo_virtual_loss(&mut tree, r.paths())
        }
        Stage::Wait(Await::Expand(leaves, _), _) => {
            round::undo_virtual_loss(&mut tree, leaves.paths())
        }
        _ => {}
    }
    tree.clear_pending();
    tree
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
