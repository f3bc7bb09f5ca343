//! Warm trees: the next decision re-roots the last one's tree at the predicted state that
//! matches the new observation, keeping the subtree below it and the decode tables that the new
//! root's pre-construction will read.

use std::collections::{HashMap, HashSet};

use super::expansion::next_frontier;
use super::{EpisodeSearch, SearchStats};
use crate::store::{NewEntry, StateId, StateStore, TableId, TableStore};
use crate::tree::Tree;

/// RMS distance between two states.
fn rms(a: &[f32], b: &[f32]) -> f32 {
    let s: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (s / a.len().max(1) as f64).sqrt() as f32
}

impl EpisodeSearch {
    /// Re-roots at the outcome of the root code `c` chosen by the last decision on `tree` that
    /// matches `obs`: the kept subtree, with the state and table stores rebuilt around it. None
    /// (and nothing changed) when no outcome is within the tolerance or the kept tree would not
    /// fit the node budget.
    pub(super) fn try_reroot(
        &mut self,
        tree: &Tree,
        c: u32,
        obs: &[f32],
        stats: &mut SearchStats,
    ) -> Option<Tree> {
        if c as usize >= tree.chances.len() || tree.chances[c as usize].parent != tree.root {
            return None;
        }
        let mut best: Option<(StateId, f32)> = None;
        for s in tree.outcome_states(&self.tables, c) {
            let dist = rms(obs, self.states.get(s));
            if dist <= self.config.reroot_tolerance && best.is_none_or(|(_, b)| dist < b) {
                best = Some((s, dist));
            }
        }
        let (matched, dist) = best?;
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
        let mut smap = HashMap::new();
        let old_states = &self.states;
        let mut map_state = |s: StateId, ns: &mut StateStore| -> StateId {
            *smap
                .entry(s)
                .or_insert_with(|| ns.intern(old_states.get(s)))
        };
        let new_root_state = map_state(matched, &mut new_states);
        let old = &self.tables;
        let mut tmap = HashMap::new();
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
                    support: old.e_support[e as usize],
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
            return None;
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
        Some(new_tree)
    }
}
