//! What a decision reports: its answer and the statistics of its search.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::model::RequestKind;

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
    pub(super) fn record(&mut self, kind: RequestKind, rows: usize) {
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
    /// The deadline made pre-construction stop before its levels; the search expanded the rest
    /// online.
    pub prebuild_cut: bool,
    /// The deadline stopped the search before the iteration cap.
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
    /// The tree could not answer before the deadline: the decision is the prior's most likely
    /// code decoded at the observation, without search ([`crate::EpisodeSearch::fall_back`]).
    pub prior_fallback: bool,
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
