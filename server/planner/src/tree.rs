//! The search tree: two arenas (decision nodes, chance nodes) linked by indices.
//!
//! A decision node is a state at some depth (in macros). Its chance nodes, one per code kept at
//! that state, are created together and are contiguous in the chance arena. The decision
//! children of a chance node (its outcome states) are created lazily, when selection first
//! descends into them, and form a singly linked list. Statistics (Q, N) live on chance nodes.

use serde::{Deserialize, Serialize};

use super::config::ValueBackup;
use super::store::{support_cost, EntryId, StateId, StateStore, TableId, TableStore, NONE};

#[derive(Debug, Clone)]
pub(crate) struct DecisionNode {
    pub(crate) state: StateId,
    /// Depth in macros below the root.
    pub(crate) depth: u32,
    /// Parent chance node (NONE at the root).
    pub(crate) parent: u32,
    /// Chance children: `first_chance .. first_chance + n_chance`.
    pub(crate) first_chance: u32,
    pub(crate) n_chance: u32,
    /// Next decision child of the same parent chance node.
    pub(crate) next_sibling: u32,
    /// Table the node was expanded from (NONE while unexpanded).
    pub(crate) table: TableId,
    /// An expansion of this leaf is in flight (leaf-parallel rounds).
    pub(crate) pending: bool,
    /// Leaf value v (mean q of its children at expansion) and its backup weight.
    pub(crate) value: f64,
    pub(crate) value_weight: f64,
    /// Σ weights of the backups that started at or passed through this node.
    pub(crate) visit_weight: f64,
    /// Σ weights of the backups that started at this node, and how many there were.
    pub(crate) leaf_weight: f64,
    pub(crate) leaf_evals: u32,
    /// Σ_z N(s, z) over its chance children.
    pub(crate) child_visits: f64,
}

impl DecisionNode {
    pub(crate) fn expanded(&self) -> bool {
        self.table != NONE
    }
}

#[derive(Debug, Clone)]
pub(crate) struct ChanceNode {
    pub(crate) parent: u32,
    /// The table entry of its code (code, prior, the N cached outcomes).
    pub(crate) entry: EntryId,
    /// Weighted running mean of its backups, and its weighted visit count.
    pub(crate) q: f64,
    pub(crate) n: f64,
    /// Weight of the creation-time statistic (1, or N+1 under compat = official).
    pub(crate) create_weight: f64,
    /// β times its entry's distance from the data (`support_penalty`): in its creation-time
    /// `q`, and taken off every value backed up into it, so that the penalty of a code outside
    /// the data lasts however often the search visits it.
    pub(crate) penalty: f64,
    /// Pending selections through this node in the current round.
    pub(crate) vl: u32,
    /// A widening of this node is in flight.
    pub(crate) pending_widen: bool,
    /// Decision children, linked through `DecisionNode::next_sibling`.
    pub(crate) first_child: u32,
    /// Outcomes added by widening: a linked list in `Tree::extras`.
    pub(crate) extra_head: u32,
    pub(crate) extra_tail: u32,
    /// Outcomes to pick from: the N cached ones plus those added by widening.
    pub(crate) n_outcomes: u32,
    /// |C(s,z)|: distinct outcome states (cached ones count from creation).
    pub(crate) n_distinct: u32,
    /// Distinct outcome states at creation.
    pub(crate) initial_distinct: u32,
    /// How many times widening fired here.
    pub(crate) widenings: u32,
}

#[derive(Debug, Clone)]
pub(crate) struct ExtraOutcome {
    pub(crate) state: StateId,
    /// The decoder's R̂1 and p_term for it (`value_backup = path_rewards` reads them).
    pub(crate) r1: f32,
    pub(crate) p_term: f32,
    pub(crate) next: u32,
}

/// The arenas of one tree.
#[derive(Debug, Clone)]
pub(crate) struct Tree {
    pub(crate) decisions: Vec<DecisionNode>,
    pub(crate) chances: Vec<ChanceNode>,
    pub(crate) extras: Vec<ExtraOutcome>,
    /// Σ N(s, z) over every chance node whose parent has state s (compat = official shares
    /// N(s) between equal states); indexed by state id.
    pub(crate) ns_state: Vec<f64>,
    pub(crate) root: u32,
}

impl Tree {
    pub(crate) fn new(root_state: StateId) -> Self {
        let mut t = Tree {
            decisions: Vec::new(),
            chances: Vec::new(),
            extras: Vec::new(),
            ns_state: Vec::new(),
            root: 0,
        };
        t.root = t.new_decision(root_state, 0, NONE);
        t
    }

    pub(crate) fn nodes(&self) -> usize {
        self.decisions.len() + self.chances.len()
    }

    /// Clears every in-flight mark (a leaf awaiting its expansion, a chance node awaiting its
    /// widening): between decisions no job is in flight, and a mark left set would make the
    /// next decision's descents collide with a job that never comes back.
    pub(crate) fn clear_pending(&mut self) {
        for d in &mut self.decisions {
            d.pending = false;
        }
        for c in &mut self.chances {
            c.pending_widen = false;
        }
    }

    fn new_decision(&mut self, state: StateId, depth: u32, parent: u32) -> u32 {
        self.decisions.push(DecisionNode {
            state,
            depth,
            parent,
            first_chance: NONE,
            n_chance: 0,
            next_sibling: NONE,
            table: NONE,
            pending: false,
            value: 0.0,
            value_weight: 0.0,
            visit_weight: 0.0,
            leaf_weight: 0.0,
            leaf_evals: 0,
            child_visits: 0.0,
        });
        (self.decisions.len() - 1) as u32
    }

    pub(crate) fn chance_range(&self, d: u32) -> std::ops::Range<usize> {
        let n = &self.decisions[d as usize];
        if n.n_chance == 0 {
            0..0
        } else {
            n.first_chance as usize..(n.first_chance + n.n_chance) as usize
        }
    }

    pub(crate) fn add_ns(&mut self, s: StateId, w: f64) {
        if self.ns_state.len() <= s as usize {
            self.ns_state.resize(s as usize + 1, 0.0);
        }
        self.ns_state[s as usize] += w;
    }

    /// Expands decision node `d` with one chance child per `(entry, q)`, each starting at
    /// `Q = q, N = create_weight` (q already penalized by `support_penalty` β); records the leaf
    /// value (mean q) with backup weight `value_weight`. Returns the leaf value.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn expand(
        &mut self,
        tables: &TableStore,
        d: u32,
        table: TableId,
        children: &[(EntryId, f64)],
        create_weight: f64,
        value_weight: f64,
        support_penalty: f64,
    ) -> f64 {
        let first = self.chances.len() as u32;
        for &(entry, q) in children {
            let outs = tables.outcomes(entry);
            let mut distinct: Vec<StateId> = tables.o_next[outs.clone()].to_vec();
            distinct.sort_unstable();
            distinct.dedup();
            self.chances.push(ChanceNode {
                parent: d,
                entry,
                q,
                n: create_weight,
                create_weight,
                penalty: support_cost(support_penalty, tables.e_support[entry as usize]),
                vl: 0,
                pending_widen: false,
                first_child: NONE,
                extra_head: NONE,
                extra_tail: NONE,
                n_outcomes: outs.len() as u32,
                n_distinct: distinct.len() as u32,
                initial_distinct: distinct.len() as u32,
                widenings: 0,
            });
        }
        let k = children.len().max(1) as f64;
        let v = children.iter().map(|&(_, q)| q).sum::<f64>() / k;
        let state = self.decisions[d as usize].state;
        self.add_ns(state, create_weight * children.len() as f64);
        let node = &mut self.decisions[d as usize];
        node.first_chance = first;
        node.n_chance = children.len() as u32;
        node.table = table;
        node.value = v;
        node.value_weight = value_weight;
        node.child_visits += create_weight * children.len() as f64;
        v
    }

    /// The i-th outcome state of chance node `c` (cached ones first, then widened ones).
    pub(crate) fn outcome_state(&self, tables: &TableStore, c: u32, i: u32) -> StateId {
        let ch = &self.chances[c as usize];
        let n_cached = tables.n_out as u32;
        if i < n_cached {
            return tables.o_next[tables.outcomes(ch.entry).start + i as usize];
        }
        let mut x = ch.extra_head;
        for _ in 0..(i - n_cached) {
            x = self.extras[x as usize].next;
        }
        self.extras[x as usize].state
    }

    /// All outcome states of `c`, in order.
    pub(crate) fn outcome_states(&self, tables: &TableStore, c: u32) -> Vec<StateId> {
        let ch = &self.chances[c as usize];
        let mut v: Vec<StateId> = tables.o_next[tables.outcomes(ch.entry)].to_vec();
        let mut x = ch.extra_head;
        while x != NONE {
            v.push(self.extras[x as usize].state);
            x = self.extras[x as usize].next;
        }
        v
    }

    /// Adds a widened outcome state to `c` (it becomes pickable), with the decoder's R̂1 and
    /// p_term for it; counts it in |C| if new.
    pub(crate) fn add_outcome(
        &mut self,
        tables: &TableStore,
        c: u32,
        state: StateId,
        r1: f32,
        p_term: f32,
    ) {
        let known = self.outcome_states(tables, c).contains(&state);
        let id = self.extras.len() as u32;
        self.extras.push(ExtraOutcome {
            state,
            r1,
            p_term,
            next: NONE,
        });
        let ch = &mut self.chances[c as usize];
        if ch.extra_tail == NONE {
            ch.extra_head = id;
        } else {
            let tail = ch.extra_tail as usize;
            self.extras[tail].next = id;
        }
        let ch = &mut self.chances[c as usize];
        ch.extra_tail = id;
        ch.n_outcomes += 1;
        if !known {
            ch.n_distinct += 1;
        }
    }

    /// The decision child of `c` with state `s`, created (at the end of the list) if missing.
    pub(crate) fn child_for(&mut self, c: u32, s: StateId) -> u32 {
        let mut x = self.chances[c as usize].first_child;
        let mut last = NONE;
        while x != NONE {
            if self.decisions[x as usize].state == s {
                return x;
            }
            last = x;
            x = self.decisions[x as usize].next_sibling;
        }
        let depth = self.decisions[self.chances[c as usize].parent as usize].depth + 1;
        let d = self.new_decision(s, depth, c);
        if last == NONE {
            self.chances[c as usize].first_child = d;
        } else {
            self.decisions[last as usize].next_sibling = d;
        }
        d
    }

    /// Decision children of `c`, in creation order.
    pub(crate) fn children_of(&self, c: u32) -> Vec<u32> {
        let mut v = Vec::new();
        let mut x = self.chances[c as usize].first_child;
        while x != NONE {
            v.push(x);
            x = self.decisions[x as usize].next_sibling;
        }
        v
    }

    /// Backs the leaf value `v` (weight `w`) up from `leaf` along `path` (chance nodes from the
    /// root down; `leaf` is a child of the last), by `backup` (`disc = γ^L`):
    /// - `leaf_returns`: the j-th chance ancestor (j = 1 directly above the leaf) averages in
    ///   `disc^j · v` with weight `w`, less the support penalties of the path from it down (its
    ///   own, and each one below discounted by its distance), so that a penalized node's Q stays
    ///   penalized and a path's penalties add up;
    /// - `path_rewards`: each chance node averages in `G = R̂0 − penalty + disc·(1 − p_term)·(G'
    ///   − R̂1)`, with G' the target of the node below (v below the last) and R̂1, p_term those of
    ///   its outcomes that lead to the path's next state. Penalties add up the same way.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backup(
        &mut self,
        tables: &TableStore,
        leaf: u32,
        path: &[u32],
        v: f64,
        w: f64,
        disc: f64,
        backup: ValueBackup,
    ) {
        let node = &mut self.decisions[leaf as usize];
        node.visit_weight += w;
        node.leaf_weight += w;
        node.leaf_evals += 1;
        let mut g = 1.0;
        // The discounted penalties of the path's chance nodes below the current one.
        let mut below = 0.0;
        // path_rewards: the target of the node below, and the decision node under the current one.
        let (mut target_below, mut under) = (v, leaf);
        for &c in path.iter().rev() {
            g *= disc;
            let target = match backup {
                ValueBackup::LeafReturns => {
                    let ch = &self.chances[c as usize];
                    let t = g * v - below - ch.penalty;
                    below = disc * (below + ch.penalty);
                    t
                }
                ValueBackup::PathRewards => {
                    debug_assert_eq!(self.decisions[under as usize].parent, c);
                    let (r1, p_term) =
                        self.arrival(tables, c, self.decisions[under as usize].state);
                    let ch = &self.chances[c as usize];
                    let r0 = tables.e_r0[ch.entry as usize] as f64;
                    r0 - ch.penalty + disc * (1.0 - p_term) * (target_below - r1)
                }
            };
            (target_below, under) = (target, self.chances[c as usize].parent);
            let ch = &mut self.chances[c as usize];
            ch.q = (ch.q * ch.n + target * w) / (ch.n + w);
            ch.n += w;
            let parent = ch.parent as usize;
            let node = &mut self.decisions[parent];
            node.child_visits += w;
            node.visit_weight += w;
            let s = node.state;
            self.add_ns(s, w);
        }
    }

    /// The mean R̂1 and p_term of the outcomes of chance node `c` (cached and widened) that lead
    /// to `state`; (0, 1) if none does (nothing is counted past it).
    fn arrival(&self, tables: &TableStore, c: u32, state: StateId) -> (f64, f64) {
        let ch = &self.chances[c as usize];
        let (mut r1, mut p_term, mut n) = tables.arrivals_at(ch.entry, state);
        let mut x = ch.extra_head;
        while x != NONE {
            let e = &self.extras[x as usize];
            if e.state == state {
                r1 += e.r1 as f64;
                p_term += e.p_term as f64;
                n += 1;
            }
            x = e.next;
        }
        if n == 0 {
            return (0.0, 1.0);
        }
        (r1 / n as f64, (p_term / n as f64).clamp(0.0, 1.0))
    }

    /// Copies the subtree below decision node `from` into a new tree (depths shifted so that
    /// `from` is the root), mapping states and table entries through the given closures.
    pub(crate) fn extract(
        &self,
        from: u32,
        mut map_state: impl FnMut(StateId) -> StateId,
        mut map_table: impl FnMut(TableId) -> Option<(TableId, EntryId)>,
        old_tables: &TableStore,
    ) -> Tree {
        let mut t = Tree {
            decisions: Vec::new(),
            chances: Vec::new(),
            extras: Vec::new(),
            ns_state: Vec::new(),
            root: 0,
        };
        let shift = self.decisions[from as usize].depth;
        // Breadth-first over decision nodes, so that each node's chance children stay contiguous.
        let mut queue: std::collections::VecDeque<(u32, u32)> = std::collections::VecDeque::new();
        let root_state = map_state(self.decisions[from as usize].state);
        let mut root = self.decisions[from as usize].clone();
        root.state = root_state;
        root.depth -= shift;
        root.parent = NONE;
        root.next_sibling = NONE;
        root.pending = false;
        t.decisions.push(root);
        queue.push_back((from, 0));
        while let Some((old_d, new_d)) = queue.pop_front() {
            let od = &self.decisions[old_d as usize];
            let mapped = if od.expanded() {
                map_table(od.table)
            } else {
                None
            };
            let Some((new_table, new_first_entry)) = mapped else {
                // Unexpanded (or its table was not kept): copied as a leaf.
                let nd = &mut t.decisions[new_d as usize];
                nd.first_chance = NONE;
                nd.n_chance = 0;
                nd.table = NONE;
                nd.child_visits = 0.0;
                continue;
            };
            let old_first_entry = old_tables.t_first[od.table as usize];
            let first = t.chances.len() as u32;
            t.decisions[new_d as usize].table = new_table;
            t.decisions[new_d as usize].first_chance = first;
            for oc in self.chance_range(old_d) {
                let mut c = self.chances[oc].clone();
                c.parent = new_d;
                c.entry = new_first_entry + (c.entry - old_first_entry);
                c.vl = 0;
                c.pending_widen = false;
                c.first_child = NONE;
                c.extra_head = NONE;
                c.extra_tail = NONE;
                let extras: Vec<ExtraOutcome> = {
                    let mut v = Vec::new();
                    let mut x = self.chances[oc].extra_head;
                    while x != NONE {
                        v.push(self.extras[x as usize].clone());
                        x = self.extras[x as usize].next;
                    }
                    v
                };
                let new_c = t.chances.len() as u32;
                t.chances.push(c);
                for e in extras {
                    let id = t.extras.len() as u32;
                    t.extras.push(ExtraOutcome {
                        state: map_state(e.state),
                        next: NONE,
                        ..e
                    });
                    let ch = &mut t.chances[new_c as usize];
                    if ch.extra_tail == NONE {
                        ch.extra_head = id;
                    } else {
                        let tail = ch.extra_tail as usize;
                        t.extras[tail].next = id;
                    }
                    t.chances[new_c as usize].extra_tail = id;
                }
                let mut last = NONE;
                for od_child in self.children_of(oc as u32) {
                    let mut n = self.decisions[od_child as usize].clone();
                    n.state = map_state(n.state);
                    n.depth -= shift;
                    n.parent = new_c;
                    n.next_sibling = NONE;
                    n.pending = false;
                    let nd = t.decisions.len() as u32;
                    t.decisions.push(n);
                    if last == NONE {
                        t.chances[new_c as usize].first_child = nd;
                    } else {
                        t.decisions[last as usize].next_sibling = nd;
                    }
                    last = nd;
                    queue.push_back((od_child, nd));
                }
            }
        }
        // N(s) per state, recomputed from the copied statistics.
        for i in 0..t.chances.len() {
            let s = t.decisions[t.chances[i].parent as usize].state;
            let n = t.chances[i].n;
            t.add_ns(s, n);
        }
        t
    }

    /// A serializable copy of the whole tree.
    pub(crate) fn snapshot(&self, states: &StateStore, tables: &TableStore) -> TreeSnapshot {
        TreeSnapshot {
            decision_nodes: self.decisions.len(),
            chance_nodes: self.chances.len(),
            root: self.snap_decision(states, tables, self.root),
        }
    }

    fn snap_decision(&self, states: &StateStore, tables: &TableStore, d: u32) -> DecisionSnapshot {
        let n = &self.decisions[d as usize];
        DecisionSnapshot {
            state: states.get(n.state).to_vec(),
            depth: n.depth,
            expanded: n.expanded(),
            value: n.value,
            value_weight: n.value_weight,
            visit_weight: n.visit_weight,
            leaf_weight: n.leaf_weight,
            leaf_evals: n.leaf_evals,
            chances: self
                .chance_range(d)
                .map(|c| {
                    let ch = &self.chances[c];
                    ChanceSnapshot {
                        code: tables.e_code[ch.entry as usize],
                        prior: tables.e_prior[ch.entry as usize],
                        q: ch.q,
                        visits: ch.n,
                        create_weight: ch.create_weight,
                        outcomes: ch.n_outcomes,
                        distinct_outcomes: ch.n_distinct,
                        initial_distinct: ch.initial_distinct,
                        widenings: ch.widenings,
                        children: self
                            .children_of(c as u32)
                            .into_iter()
                            .map(|x| self.snap_decision(states, tables, x))
                            .collect(),
                    }
                })
                .collect(),
        }
    }
}

/// The whole tree of a search, for golden tests, debugging and invariant checks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TreeSnapshot {
    /// Decision nodes in the arena.
    pub decision_nodes: usize,
    /// Chance nodes in the arena.
    pub chance_nodes: usize,
    /// The root and, recursively, everything below it.
    pub root: DecisionSnapshot,
}

/// One decision node (a state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionSnapshot {
    /// [obs_dim] normalized state.
    pub state: Vec<f32>,
    /// Depth in macros (root = 0).
    pub depth: u32,
    /// Whether its chance children exist.
    pub expanded: bool,
    /// Leaf value v (mean q of its children at expansion).
    pub value: f64,
    /// Backup weight of `value`.
    pub value_weight: f64,
    /// Σ weights of the backups that started at or passed through it.
    pub visit_weight: f64,
    /// Σ weights of the backups that started at it.
    pub leaf_weight: f64,
    /// Number of backups that started at it.
    pub leaf_evals: u32,
    /// Its chance children, in creation (rank) order.
    pub chances: Vec<ChanceSnapshot>,
}

/// One chance node (a code at a state).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChanceSnapshot {
    /// Action code z.
    pub code: u32,
    /// p(z | s).
    pub prior: f32,
    /// Q(s, z).
    pub q: f64,
    /// N(s, z) (weighted).
    pub visits: f64,
    /// Weight of the creation-time q in `visits`.
    pub create_weight: f64,
    /// Outcomes to pick from (cached + widened).
    pub outcomes: u32,
    /// |C(s, z)|.
    pub distinct_outcomes: u32,
    /// |C(s, z)| at creation.
    pub initial_distinct: u32,
    /// Widening events.
    pub widenings: u32,
    /// Decision children created so far.
    pub children: Vec<DecisionSnapshot>,
}
