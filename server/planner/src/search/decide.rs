//! The end of a decision: the most visited root code, its macro (decoded again at the actual
//! observation when the cached one was decoded elsewhere), and the final statistics.

use std::time::{Duration, Instant};

use super::expansion::expect_decoded;
use super::walk::Walk;
use super::{Await, Ctx, Decision, Flow, SearchStats};
use crate::config::Compat;
use crate::error::PlannerError;
use crate::model::{ModelRequest, ModelResponse};
use crate::store::TableStore;
use crate::tree::Tree;

/// Most visited root child; ties go to the higher Q, then to the first.
pub(super) fn best_root_child(tree: &Tree) -> Option<u32> {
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

/// The tree's size into `stats` (and the cached decode tables, which exist without a tree too).
pub(super) fn fill_tree_stats(tree: Option<&Tree>, tables: &TableStore, stats: &mut SearchStats) {
    if let Some(t) = tree {
        stats.decision_nodes = t.decisions.len() as u32;
        stats.chance_nodes = t.chances.len() as u32;
        stats.nodes = t.nodes() as u32;
    }
    stats.cached_states = tables.len() as u32;
}

/// The decision's statistics as of `now`: iterations, and the tree time (wall minus model).
pub(super) fn final_stats(ctx: &Ctx, now: Instant) -> SearchStats {
    let mut s = ctx.stats.clone();
    s.iterations = ctx.completed;
    let total = ctx
        .start
        .map_or(Duration::ZERO, |t| now.saturating_duration_since(t));
    s.tree_time = total.saturating_sub(s.model_time);
    s
}

impl Walk<'_> {
    /// Chooses the root code; decodes it again when its cached macro does not fit.
    pub(super) fn decide(&mut self) -> Result<Flow, PlannerError> {
        let c = best_root_child(self.tree).ok_or(PlannerError::Protocol(
            "root has no children at the decision",
        ))?;
        let entry = self.tree.chances[c as usize].entry;
        if self.config.compat == Compat::Official || self.ctx.stats.rerooted {
            // The official code decodes the chosen code again; after re-rooting the cached
            // macro was decoded at the predicted state, so decode at the actual observation.
            return Ok(Flow::Wait(
                Await::FinalDecode(c),
                ModelRequest::Decode {
                    states: self.ctx.obs.clone(),
                    codes: vec![self.tables.e_code[entry as usize]],
                    outcomes: None,
                    with_spread: false,
                },
            ));
        }
        let m = self.tables.macro0(entry).to_vec();
        Ok(self.finish(c, m))
    }

    /// Takes the final decode of root child `c`.
    pub(super) fn final_decode(
        &mut self,
        c: u32,
        resp: ModelResponse,
    ) -> Result<Flow, PlannerError> {
        let d = expect_decoded(resp, self.spec, 1, false, "final decode")?;
        Ok(self.finish(c, d.macro0))
    }

    fn finish(&mut self, c: u32, macro_actions: Vec<f32>) -> Flow {
        let ch = &self.tree.chances[c as usize];
        let (code, q) = (self.tables.e_code[ch.entry as usize], ch.q);
        let mut stats = final_stats(self.ctx, self.clock.now());
        fill_tree_stats(Some(self.tree), self.tables, &mut stats);
        Flow::Done(
            Decision {
                action: macro_actions[..self.spec.act_dim].to_vec(),
                macro_actions,
                code,
                expected_return: q as f32,
                stats,
            },
            c,
        )
    }
}
