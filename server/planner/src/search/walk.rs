//! The tree operations of one decision in progress: expansion of a node from its table,
//! selection (UCT / pUCT with virtual loss), progressive widening, descent and backup.
//!
//! A [`Walk`] borrows everything a tree-mode stage reads and writes, so that no stage needs to
//! ask whether a tree or a decision exists: the phase that owns them made the walk.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::round::Round;
use super::{Ctx, Flow, Step};
use crate::clock::Clock;
use crate::config::{Compat, PlannerConfig, Selection};
use crate::error::PlannerError;
use crate::model::ModelSpec;
use crate::store::{EntryId, StateStore, TableId, TableStore};
use crate::tree::Tree;

/// A decision in progress on its tree.
pub(super) struct Walk<'a> {
    pub(super) spec: &'a ModelSpec,
    pub(super) config: &'a PlannerConfig,
    pub(super) rng: &'a mut ChaCha8Rng,
    pub(super) clock: &'a dyn Clock,
    pub(super) states: &'a mut StateStore,
    pub(super) tables: &'a mut TableStore,
    pub(super) tree: &'a mut Tree,
    pub(super) ctx: &'a mut Ctx,
}

/// How a chance node's outcome table entry is read (ALGORITHM §4, compat differences).
#[derive(Clone, Copy, PartialEq)]
pub(super) enum Read {
    /// Right after its own online decode.
    Fresh,
    /// From the cache.
    Cached,
}

/// Where a descent ended.
#[derive(Debug, Clone, Copy)]
pub(super) enum End {
    /// An unexpanded decision node.
    Leaf(u32),
    /// An expanded node at the depth limit: reuse its value.
    Memo(u32),
    /// A chance node that widens.
    Widen(u32),
}

/// What the end of a descent needs.
pub(super) enum Resolved {
    /// Nothing: back up this decision node's value.
    Ready(u32),
    /// Widen this chance node (marked pending).
    Widen(u32),
    /// Expand this decision node's state (marked pending).
    Expand(u32),
    /// The leaf is already pending in this round.
    Collision,
}

impl Walk<'_> {
    /// γ^L.
    pub(super) fn disc(&self) -> f64 {
        self.config.macro_discount(self.spec.macro_len)
    }

    /// Ends pre-construction with `levels` levels available; the leaf rounds start.
    pub(super) fn start_search(&mut self, levels: u32) -> Flow {
        self.ctx.stats.depth_built = levels.max(1);
        self.ctx.max_depth = levels.max(1) - 1;
        Flow::Next(Step::Select(Round::default()))
    }

    pub(super) fn cached_table(&self, d: u32) -> Option<TableId> {
        self.tables.table_of(self.tree.decisions[d as usize].state)
    }

    /// Expands decision node `d` from its state's table; returns (v, w).
    pub(super) fn expand_node(&mut self, d: u32, table: TableId, read: Read) -> (f64, f64) {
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
        let penalty = self.config.support_penalty as f64;
        let children: Vec<(EntryId, f64)> = self
            .tables
            .kept_of(table)
            .iter()
            .map(|&e| (e, self.tables.q(e, g, penalty, self.config.value_backup)))
            .collect();
        let (cw, vw) = if official {
            (n1, n1 * children.len() as f64)
        } else {
            (1.0, 1.0)
        };
        let floor = children.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        self.ctx.q_floor = self.ctx.q_floor.min(floor);
        let v = self
            .tree
            .expand(self.tables, d, table, &children, cw, vw, penalty);
        (v, vw)
    }

    /// UCT / pUCT child of the expanded decision node `d` (ties at random).
    fn select_child(&mut self, d: u32) -> Result<u32, PlannerError> {
        let vlw = self.config.virtual_loss as f64;
        let c_explore = self.config.exploration as f64;
        let puct = self.config.selection == Selection::Puct;
        let official = self.config.compat == Compat::Official;
        let q_floor = if self.ctx.q_floor.is_finite() {
            self.ctx.q_floor
        } else {
            0.0
        };
        let tree = &*self.tree;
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
        // Tables keep at least one code, so only scores that compare with nothing (NaN, e.g.
        // exploration 0 × an infinite bonus) leave no candidate.
        match ties.len() {
            0 => Err(PlannerError::Protocol(
                "selection found no child with a comparable score",
            )),
            1 => Ok(ties[0]),
            n => Ok(ties[self.rng.random_range(0..n)]),
        }
    }

    /// The widening test at chance node `c`.
    fn widens(&self, c: u32) -> bool {
        if !self.config.widening {
            return false;
        }
        let ch = &self.tree.chances[c as usize];
        let count = match self.config.compat {
            Compat::Lmap => ch.n_distinct,
            // As coded: the number of the chance node's siblings (its parent's children).
            Compat::Official => self.tree.decisions[ch.parent as usize].n_chance,
        };
        let threshold =
            self.config.widening_epsilon as f64 * ch.n.powf(self.config.widening_alpha as f64);
        (count as f64) < threshold
    }

    /// Descends from decision node `d`, appending the chosen chance nodes to `path`.
    pub(super) fn descend(&mut self, mut d: u32, path: &mut Vec<u32>) -> Result<End, PlannerError> {
        loop {
            let node = &self.tree.decisions[d as usize];
            if !node.expanded() {
                return Ok(End::Leaf(d));
            }
            if node.depth >= self.ctx.max_depth {
                return Ok(End::Memo(d));
            }
            let c = self.select_child(d)?;
            path.push(c);
            if self.widens(c) {
                return Ok(End::Widen(c));
            }
            let n_out = self.tree.chances[c as usize].n_outcomes;
            let i = self.rng.random_range(0..n_out);
            let s = self.tree.outcome_state(self.tables, c, i);
            d = self.tree.child_for(c, s);
        }
    }

    /// Adds (or removes) one virtual loss on each chance node of `path`.
    pub(super) fn set_vl(&mut self, path: &[u32], add: bool) {
        set_vl(self.tree, path, add);
    }

    /// Backs the value of decision node `leaf` up `path`; one iteration completed.
    pub(super) fn backup_node(&mut self, leaf: u32, path: &[u32]) {
        let n = &self.tree.decisions[leaf as usize];
        let (v, w) = (n.value, n.value_weight);
        let disc = self.disc();
        self.tree.backup(
            self.tables,
            leaf,
            path,
            v,
            w,
            disc,
            self.config.value_backup,
        );
        self.ctx.completed += 1;
    }

    /// Turns the end of a descent into a leaf ready for backup (expanding a cached leaf inline),
    /// a pending job (model work needed), or a collision with a pending job of this round.
    pub(super) fn resolve(&mut self, end: End) -> Resolved {
        match end {
            End::Leaf(d) => {
                if let Some(t) = self.cached_table(d) {
                    self.expand_node(d, t, Read::Cached);
                    Resolved::Ready(d)
                } else if self.tree.decisions[d as usize].pending {
                    Resolved::Collision
                } else {
                    self.tree.decisions[d as usize].pending = true;
                    Resolved::Expand(d)
                }
            }
            End::Memo(d) => Resolved::Ready(d),
            End::Widen(c) => {
                let ch = &mut self.tree.chances[c as usize];
                if ch.pending_widen {
                    Resolved::Collision
                } else {
                    ch.pending_widen = true;
                    Resolved::Widen(c)
                }
            }
        }
    }

    /// Whether the search must stop selecting now, with `pending` leaves in flight.
    pub(super) fn should_stop(&mut self, pending: usize) -> bool {
        let now = self.clock.now();
        let bound = (self.ctx.max_depth + 2 + self.config.max_children()) as usize;
        let nodes = self.tree.nodes();
        let root_expanded = self.tree.decisions[self.tree.root as usize].expanded();
        let max_nodes = self.config.max_nodes as usize;
        let ctx = &mut *self.ctx;
        if !root_expanded {
            // The root expansion is always done: without it there is no answer.
            return pending > 0;
        }
        if ctx.max_depth == 0 {
            return true;
        }
        if ctx.completed as usize + pending >= ctx.cap as usize {
            return true;
        }
        if let Some(dl) = ctx.deadline {
            if now >= dl {
                ctx.stats.budget_cut = true;
                return true;
            }
        }
        if nodes + (pending + 1) * bound > max_nodes {
            ctx.stats.node_budget_hit = true;
            return true;
        }
        false
    }
}

/// Adds (or removes) one virtual loss on each chance node of `path`.
pub(super) fn set_vl(tree: &mut Tree, path: &[u32], add: bool) {
    for &c in path {
        let ch = &mut tree.chances[c as usize];
        if add {
            ch.vl += 1;
        } else {
            ch.vl = ch.vl.saturating_sub(1);
        }
    }
}
