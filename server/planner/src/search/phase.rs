//! What is valid in each phase of a decision: the phase owns the decision's bookkeeping and, in
//! tree mode, its tree; a stage that waits for a model response holds when it was issued and
//! exactly what the response completes; between decisions the tree is kept warm.

use std::time::{Duration, Instant};

use super::expansion::{ExpansionBatch, Level, LevelBatch};
use super::round::{Leaves, Round};
use super::{Decision, SearchStats};
use crate::model::ModelRequest;
use crate::tree::Tree;

/// Per-decision bookkeeping.
#[derive(Debug)]
pub(super) struct Ctx {
    /// [obs_dim] the actual normalized observation.
    pub(super) obs: Vec<f32>,
    pub(super) deadline: Option<Instant>,
    pub(super) cap: u32,
    /// The first poll of the decision.
    pub(super) start: Option<Instant>,
    pub(super) stats: SearchStats,
    pub(super) max_depth: u32,
    pub(super) completed: u32,
    /// Lowest q seen (virtual-loss value).
    pub(super) q_floor: f64,
    /// Wall time and decode rows of the last constructed level (budget estimate).
    pub(super) last_level: Option<(Duration, usize)>,
}

/// Tree-mode work that runs without a model response.
#[derive(Debug)]
pub(super) enum Step {
    /// The next pre-construction level.
    Precon(Level),
    /// The next leaf round's selection (the decision when nothing is left to select).
    Select(Round),
}

/// A tree-mode model request in flight, with what its response completes.
#[derive(Debug)]
pub(super) enum Await {
    /// A pre-construction level's batch.
    Level(LevelBatch),
    /// Outcome probs of the round's widenings: (job, chance node) pairs.
    WidenOutcomes(Round, Vec<(usize, u32)>),
    /// The decodes of the widenings' sampled outcomes.
    WidenDecode(Round, Vec<(usize, u32)>),
    /// The expansion batch of the round's leaves.
    Expand(Leaves, ExpansionBatch),
    /// The final decode of this root chance node.
    FinalDecode(u32),
}

/// What a tree-mode stage leads to.
pub(super) enum Flow {
    Wait(Await, ModelRequest),
    Next(Step),
    /// The decision, and the root chance node it chose (re-rooting starts from its outcomes).
    Done(Decision, u32),
}

/// The requests of the no-search mode (the prior's argmax code, decoded at the observation).
#[derive(Debug)]
pub(super) enum NoSearch {
    Probs,
    Decode(u32),
}

/// Where a decision stands: ready to run, or waiting for the response to a request issued at
/// an instant.
#[derive(Debug)]
pub(super) enum Stage<S, A> {
    Run(S),
    Wait(A, Instant),
}

// One phase per episode, moved once per poll: boxing the tree variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Default)]
pub(super) enum Phase {
    #[default]
    Idle,
    NoSearch {
        ctx: Ctx,
        stage: Stage<(), NoSearch>,
    },
    Tree {
        ctx: Ctx,
        tree: Tree,
        stage: Stage<Step, Await>,
    },
}

/// How the tree kept between decisions came to be.
#[derive(Debug)]
pub(super) enum Kept {
    /// The last decision chose this root chance node: the next one may re-root below it.
    Decided(u32),
    /// An aborted decision built it: a decision at the same observation resumes it.
    Aborted,
    /// A decision answered before its search ended (a deadline cut it) chose this root chance
    /// node: the next one may re-root below it, as after [`Kept::Decided`], and a decision at the
    /// same observation (a client's retry) resumes it, as after [`Kept::Aborted`].
    Answered(u32),
}

/// The tree kept between decisions.
#[derive(Debug)]
pub(super) struct Warm {
    pub(super) tree: Tree,
    pub(super) kept: Kept,
}
