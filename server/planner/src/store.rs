//! Contiguous storage for states and for the cached decode tables of states.
//!
//! A state is interned once by its exact f32 bit pattern (the official code keys its cache on
//! exact float tuples), so equal predicted states share an id, and frontiers deduplicate by id.

use std::collections::HashMap;

use crate::config::ValueBackup;

/// Index of a state in a [`StateStore`].
pub(crate) type StateId = u32;
/// Index of a table in a [`TableStore`].
pub(crate) type TableId = u32;
/// Index of a code entry (one sampled code at one state) in a [`TableStore`].
pub(crate) type EntryId = u32;
/// "No index".
pub(crate) const NONE: u32 = u32::MAX;

/// Interned normalized states.
#[derive(Debug, Clone)]
pub(crate) struct StateStore {
    obs_dim: usize,
    /// [n_states, obs_dim] row-major.
    data: Vec<f32>,
    /// exact bit pattern → id.
    index: HashMap<Box<[u32]>, StateId>,
}

impl StateStore {
    pub(crate) fn new(obs_dim: usize) -> Self {
        StateStore {
            obs_dim,
            data: Vec::new(),
            index: HashMap::new(),
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.data.len() / self.obs_dim
    }

    /// The id of `s` ([obs_dim]), adding it if new.
    pub(crate) fn intern(&mut self, s: &[f32]) -> StateId {
        let key: Box<[u32]> = s.iter().map(|x| x.to_bits()).collect();
        if let Some(&id) = self.index.get(&key) {
            return id;
        }
        let id = self.len() as StateId;
        self.data.extend_from_slice(s);
        self.index.insert(key, id);
        id
    }

    /// The state `id`, [obs_dim].
    pub(crate) fn get(&self, id: StateId) -> &[f32] {
        let i = id as usize * self.obs_dim;
        &self.data[i..i + self.obs_dim]
    }
}

/// Decode tables of states: for each cached state, the codes sampled there, their N outcomes
/// and the decoded returns / next states, plus which codes were kept (in rank order).
#[derive(Debug, Clone)]
pub(crate) struct TableStore {
    /// N: outcomes per entry.
    pub(crate) n_out: usize,
    /// L·A: macro width.
    pub(crate) macro_w: usize,
    // ---- per table [n_tables]
    /// The state the table was decoded from.
    pub(crate) t_state: Vec<StateId>,
    /// First entry of the table; its entries are contiguous.
    pub(crate) t_first: Vec<EntryId>,
    /// Number of entries.
    pub(crate) t_len: Vec<u32>,
    /// First position of the table's kept list in `kept`.
    pub(crate) t_kept_first: Vec<u32>,
    /// Length of the kept list.
    pub(crate) t_kept_len: Vec<u32>,
    // ---- per entry [n_entries]
    /// Action code z.
    pub(crate) e_code: Vec<u32>,
    /// p(z | s).
    pub(crate) e_prior: Vec<f32>,
    /// R̂0(s, z), normalized.
    pub(crate) e_r0: Vec<f32>,
    /// How far outside the data (s, z) lies, by the configured support measure.
    pub(crate) e_support: Vec<f32>,
    /// [n_entries, L·A] macro of z at s, raw action units.
    pub(crate) e_macro0: Vec<f32>,
    // ---- per outcome [n_entries, N]
    /// Outcome code z'.
    pub(crate) o_code: Vec<u32>,
    /// R̂1(s, z, z'), normalized, undiscounted.
    pub(crate) o_r1: Vec<f32>,
    /// Predicted next state ŝ1.
    pub(crate) o_next: Vec<StateId>,
    /// Predicted terminal probability of token 1 (`value_backup = path_rewards` reads it).
    pub(crate) o_pterm: Vec<f32>,
    // ---- kept lists, concatenated
    /// Entry ids, best q first.
    pub(crate) kept: Vec<EntryId>,
    /// state id → table id (NONE when not cached); grows with the state store.
    by_state: Vec<TableId>,
}

/// A code's value when it is created, from its decoded returns: `(R̂0 + g·Σ_j R̂1_j) / (N + 1)`
/// under `leaf_returns` (the official short backup), R̂0 under `path_rewards` (its own
/// return-to-go: the outcomes' returns come in only through the backups); less `penalty`, β times
/// its distance from the data.
pub(crate) fn first_value(
    backup: ValueBackup,
    r0: f64,
    sum_r1: f64,
    n_out: usize,
    g: f64,
    penalty: f64,
) -> f64 {
    let q = match backup {
        ValueBackup::LeafReturns => (r0 + g * sum_r1) / (n_out as f64 + 1.0),
        ValueBackup::PathRewards => r0,
    };
    q - penalty
}

/// β times a distance from the data, 0 at β = 0 whatever the distance.
pub(crate) fn support_cost(penalty: f64, support: f32) -> f64 {
    if penalty > 0.0 {
        penalty * support as f64
    } else {
        0.0
    }
}

/// One code decoded at a state, before it is stored.
pub(crate) struct NewEntry<'a> {
    pub(crate) code: u32,
    pub(crate) prior: f32,
    pub(crate) r0: f32,
    /// How far outside the data (s, z) lies (`SupportMeasure`).
    pub(crate) support: f32,
    /// [L·A]
    pub(crate) macro0: &'a [f32],
    /// [N] (outcome code, r1, next state, p_term)
    pub(crate) outcomes: Vec<(u32, f32, StateId, f32)>,
}

impl TableStore {
    pub(crate) fn new(n_out: usize, macro_w: usize) -> Self {
        TableStore {
            n_out,
            macro_w,
            t_state: Vec::new(),
            t_first: Vec::new(),
            t_len: Vec::new(),
            t_kept_first: Vec::new(),
            t_kept_len: Vec::new(),
            e_code: Vec::new(),
            e_prior: Vec::new(),
            e_r0: Vec::new(),
            e_support: Vec::new(),
            e_macro0: Vec::new(),
            o_code: Vec::new(),
            o_r1: Vec::new(),
            o_next: Vec::new(),
            o_pterm: Vec::new(),
            kept: Vec::new(),
            by_state: Vec::new(),
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.t_state.len()
    }

    pub(crate) fn table_of(&self, s: StateId) -> Option<TableId> {
        match self.by_state.get(s as usize) {
            Some(&t) if t != NONE => Some(t),
            _ => None,
        }
    }

    /// Stores a table for `state` (first writer wins: an existing table is kept and returned).
    /// `kept` are indices into `entries`, best first.
    pub(crate) fn insert(
        &mut self,
        state: StateId,
        entries: &[NewEntry<'_>],
        kept: &[usize],
    ) -> TableId {
        if let Some(t) = self.table_of(state) {
            return t;
        }
        let t = self.len() as TableId;
        let first = self.e_code.len() as EntryId;
        for e in entries {
            self.e_code.push(e.code);
            self.e_prior.push(e.prior);
            self.e_r0.push(e.r0);
            self.e_support.push(e.support);
            self.e_macro0.extend_from_slice(e.macro0);
            for &(z, r1, next, pt) in &e.outcomes {
                self.o_code.push(z);
                self.o_r1.push(r1);
                self.o_next.push(next);
                self.o_pterm.push(pt);
            }
        }
        self.t_state.push(state);
        self.t_first.push(first);
        self.t_len.push(entries.len() as u32);
        self.t_kept_first.push(self.kept.len() as u32);
        self.t_kept_len.push(kept.len() as u32);
        self.kept.extend(kept.iter().map(|&k| first + k as u32));
        if self.by_state.len() <= state as usize {
            self.by_state.resize(state as usize + 1, NONE);
        }
        self.by_state[state as usize] = t;
        t
    }

    /// Kept entries of table `t`, best first.
    pub(crate) fn kept_of(&self, t: TableId) -> &[EntryId] {
        let f = self.t_kept_first[t as usize] as usize;
        &self.kept[f..f + self.t_kept_len[t as usize] as usize]
    }

    /// The outcome slots of entry `e`: indices into the `o_*` arrays.
    pub(crate) fn outcomes(&self, e: EntryId) -> std::ops::Range<usize> {
        let f = e as usize * self.n_out;
        f..f + self.n_out
    }

    /// Σ_j R̂1 of entry `e`.
    pub(crate) fn sum_r1(&self, e: EntryId) -> f64 {
        self.o_r1[self.outcomes(e)].iter().map(|&r| r as f64).sum()
    }

    /// The first value of entry `e` ([`first_value`]) with outcome discount `g`.
    pub(crate) fn q(&self, e: EntryId, g: f64, penalty: f64, backup: ValueBackup) -> f64 {
        first_value(
            backup,
            self.e_r0[e as usize] as f64,
            self.sum_r1(e),
            self.n_out,
            g,
            support_cost(penalty, self.e_support[e as usize]),
        )
    }

    /// The sums of R̂1 and p_term over the cached outcomes of entry `e` that lead to `state`, and
    /// how many there are: (Σ R̂1, Σ p_term, count).
    pub(crate) fn arrivals_at(&self, e: EntryId, state: StateId) -> (f64, f64, u32) {
        let mut acc = (0.0, 0.0, 0);
        for o in self.outcomes(e) {
            if self.o_next[o] == state {
                acc.0 += self.o_r1[o] as f64;
                acc.1 += self.o_pterm[o] as f64;
                acc.2 += 1;
            }
        }
        acc
    }

    /// Macro of entry `e`, [L·A].
    pub(crate) fn macro0(&self, e: EntryId) -> &[f32] {
        let f = e as usize * self.macro_w;
        &self.e_macro0[f..f + self.macro_w]
    }
}
