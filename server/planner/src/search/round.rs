//! The leaf round of the MCTS iterations (leaf parallelism): select up to `round_leaves` leaves
//! (`leaf_batch`, fewer for heavy settings) under virtual loss, widen the chance nodes that widen (outcome probs, then one decode), expand
//! the uncached leaves in one batch, back every leaf up. One function per stage.

use std::collections::HashSet;

use super::expansion::{expect_decoded, expect_probs, ExpansionBatch};
use super::walk::{set_vl, Read, Resolved, Walk};
use super::{Await, Flow, Step};
use crate::config::Compat;
use crate::error::PlannerError;
use crate::model::{ModelRequest, ModelResponse};
use crate::sampling;
use crate::store::StateId;
use crate::tree::Tree;

/// The leaves selected in one round, in selection order (which fixes the order of node
/// creation, sampling and backup).
#[derive(Debug, Default)]
pub(super) struct Round {
    jobs: Vec<Job>,
}

/// One selected path whose end needs model work.
#[derive(Debug)]
struct Job {
    /// Chance nodes from the root down (virtual loss applied on each).
    path: Vec<u32>,
    kind: JobKind,
}

#[derive(Debug)]
enum JobKind {
    /// The chance node at the end of the path widens.
    Widen(u32),
    Leaf(Leaf),
}

/// A selected decision node once no widening is left.
#[derive(Debug)]
enum Leaf {
    /// Needs its state expanded.
    Expand(u32),
    /// Ready for backup.
    Ready(u32),
    /// Dropped after a collision during a widened descent (its virtual loss is undone).
    Dropped,
}

/// The round once every widening is done: only leaves.
#[derive(Debug)]
pub(super) struct Leaves {
    jobs: Vec<(Vec<u32>, Leaf)>,
}

/// The widenings of a round: (job index, chance node), in job order.
type Widenings = Vec<(usize, u32)>;

/// The round's paths with the decision node each backs up (None: dropped after a collision).
type Ready = Vec<(Vec<u32>, Option<u32>)>;

impl Round {
    /// The virtual-loss paths of the selections in flight.
    pub(super) fn paths(&self) -> impl Iterator<Item = &[u32]> {
        self.jobs.iter().map(|j| j.path.as_slice())
    }

    fn widenings(&self) -> Widenings {
        self.jobs
            .iter()
            .enumerate()
            .filter_map(|(i, j)| match j.kind {
                JobKind::Widen(c) => Some((i, c)),
                JobKind::Leaf(_) => None,
            })
            .collect()
    }

    /// The leaves, when no job widens any more.
    fn into_leaves(self) -> Result<Leaves, Round> {
        if self
            .jobs
            .iter()
            .any(|j| matches!(j.kind, JobKind::Widen(_)))
        {
            return Err(self);
        }
        let jobs = self
            .jobs
            .into_iter()
            .filter_map(|j| match j.kind {
                JobKind::Leaf(l) => Some((j.path, l)),
                JobKind::Widen(_) => None,
            })
            .collect();
        Ok(Leaves { jobs })
    }
}

impl Leaves {
    /// The virtual-loss paths of the selections in flight.
    pub(super) fn paths(&self) -> impl Iterator<Item = &[u32]> {
        self.jobs.iter().map(|(p, _)| p.as_slice())
    }
}

/// Undoes the virtual loss of every path (a decision aborted in the middle of a round).
pub(super) fn undo_virtual_loss<'a>(tree: &mut Tree, paths: impl Iterator<Item = &'a [u32]>) {
    for p in paths {
        set_vl(tree, p, false);
    }
}

impl Walk<'_> {
    /// Selects the round's leaves; the decision when there is none left to select.
    pub(super) fn select_leaves(&mut self, mut round: Round) -> Result<Flow, PlannerError> {
        let p = self.config.round_leaves() as usize;
        // Collisions end the round after `p` of them: the virtual loss steers later selections
        // elsewhere, but a narrow tree can keep hitting the same leaf.
        let mut collisions = 0;
        while round.jobs.len() < p && collisions < p && !self.should_stop(round.jobs.len()) {
            let mut path = Vec::new();
            let end = self.descend(self.tree.root, &mut path)?;
            match self.resolve(end) {
                Resolved::Ready(d) => self.backup_node(d, &path),
                Resolved::Widen(c) => self.push_job(&mut round, path, JobKind::Widen(c)),
                Resolved::Expand(d) => {
                    self.push_job(&mut round, path, JobKind::Leaf(Leaf::Expand(d)))
                }
                Resolved::Collision => {
                    self.ctx.stats.collisions += 1;
                    collisions += 1;
                }
            }
        }
        if round.jobs.is_empty() {
            return self.decide();
        }
        self.widen_or_expand(round)
    }

    fn push_job(&mut self, round: &mut Round, path: Vec<u32>, kind: JobKind) {
        self.set_vl(&path, true);
        round.jobs.push(Job { path, kind });
    }

    /// Widens while any job widens, then expands the leaves.
    fn widen_or_expand(&mut self, round: Round) -> Result<Flow, PlannerError> {
        match round.into_leaves() {
            Ok(leaves) => self.expand_leaves(leaves),
            Err(round) => {
                let widen = round.widenings();
                let (states, codes) = self.widen_rows(&widen);
                Ok(Flow::Wait(
                    Await::WidenOutcomes(round, widen),
                    ModelRequest::OutcomeProbs { states, codes },
                ))
            }
        }
    }

    /// Rows (state of the parent, code) of the widening chance nodes.
    fn widen_rows(&self, widen: &Widenings) -> (Vec<f32>, Vec<u32>) {
        let mut states = Vec::new();
        let mut codes = Vec::new();
        for &(_, c) in widen {
            let ch = &self.tree.chances[c as usize];
            states.extend_from_slice(
                self.states
                    .get(self.tree.decisions[ch.parent as usize].state),
            );
            codes.push(self.tables.e_code[ch.entry as usize]);
        }
        (states, codes)
    }

    /// Samples one outcome code per widening and asks for its decode.
    pub(super) fn widen_outcomes(
        &mut self,
        round: Round,
        widen: Widenings,
        resp: ModelResponse,
    ) -> Result<Flow, PlannerError> {
        let k = self.spec.codebook_size;
        let probs = expect_probs(resp, widen.len(), k, "outcome_probs")?;
        let mut sampled = Vec::with_capacity(widen.len());
        for i in 0..widen.len() {
            let row = &probs[i * k..(i + 1) * k];
            let z = sampling::with_replacement(self.rng, row, 1, "outcome_probs")?;
            sampled.push(z[0]);
        }
        let (states, codes) = self.widen_rows(&widen);
        Ok(Flow::Wait(
            Await::WidenDecode(round, widen),
            ModelRequest::Decode {
                states,
                codes,
                outcomes: Some(sampled),
                with_spread: false,
            },
        ))
    }

    /// Adds each decoded outcome to its chance node and resumes the descent below it.
    pub(super) fn widen_decoded(
        &mut self,
        mut round: Round,
        widen: Widenings,
        resp: ModelResponse,
    ) -> Result<Flow, PlannerError> {
        let d = expect_decoded(resp, self.spec, widen.len(), true, "decode")?;
        let o = self.spec.obs_dim;
        let official = self.config.compat == Compat::Official;
        for (row, &(ji, c)) in widen.iter().enumerate() {
            // As coded, the official widening takes token 0's state (≈ s).
            let src = if official { &d.s0 } else { &d.s1 };
            let s = self.states.intern(&src[row * o..(row + 1) * o]);
            self.tree.chances[c as usize].pending_widen = false;
            self.tree.chances[c as usize].widenings += 1;
            if !official {
                self.tree
                    .add_outcome(self.tables, c, s, d.r1[row], d.p_term[row]);
            }
            let child = self.tree.child_for(c, s);
            self.ctx.stats.widenings += 1;
            let job = &mut round.jobs[ji];
            let before = job.path.len();
            let end = self.descend(child, &mut job.path)?;
            set_vl(self.tree, &job.path[before..], true);
            job.kind = match self.resolve(end) {
                Resolved::Ready(d) => JobKind::Leaf(Leaf::Ready(d)),
                Resolved::Widen(c) => JobKind::Widen(c),
                Resolved::Expand(d) => JobKind::Leaf(Leaf::Expand(d)),
                Resolved::Collision => {
                    self.ctx.stats.collisions += 1;
                    let path = std::mem::take(&mut job.path);
                    set_vl(self.tree, &path, false);
                    JobKind::Leaf(Leaf::Dropped)
                }
            };
        }
        // Resumed descents may widen again.
        self.widen_or_expand(round)
    }

    /// Expands the uncached leaf states in one batch, or backs up at once when all are cached.
    fn expand_leaves(&mut self, leaves: Leaves) -> Result<Flow, PlannerError> {
        let mut seen = HashSet::new();
        let mut states = Vec::new();
        for (_, leaf) in &leaves.jobs {
            if let Leaf::Expand(d) = *leaf {
                let s = self.tree.decisions[d as usize].state;
                if self.tables.table_of(s).is_none() && seen.insert(s) {
                    states.push(s);
                }
            }
        }
        if states.is_empty() {
            let ready = self.complete_expands(leaves, &HashSet::new())?;
            return Ok(self.finish_round(ready));
        }
        self.ctx.stats.online_expansions += states.len() as u32;
        let batch = ExpansionBatch::new(states, self.config.online_codes(), None);
        let req = batch.request(
            self.states,
            self.config.outcome_samples as usize,
            self.config.uses_spread(),
        );
        Ok(Flow::Wait(Await::Expand(leaves, batch), req))
    }

    /// Takes a response of the leaves' expansion batch.
    pub(super) fn expansion_response(
        &mut self,
        leaves: Leaves,
        mut batch: ExpansionBatch,
        resp: ModelResponse,
    ) -> Result<Flow, PlannerError> {
        let next = batch.deliver(resp, self)?;
        if let Some(req) = next {
            return Ok(Flow::Wait(Await::Expand(leaves, batch), req));
        }
        let fresh: HashSet<StateId> = batch.states.iter().copied().collect();
        let ready = self.complete_expands(leaves, &fresh)?;
        Ok(self.finish_round(ready))
    }

    /// Expands the `Expand` leaves from their (now cached) tables: every leaf is then ready
    /// for backup (None: dropped after a collision).
    fn complete_expands(
        &mut self,
        leaves: Leaves,
        fresh: &HashSet<StateId>,
    ) -> Result<Ready, PlannerError> {
        let mut ready = Vec::with_capacity(leaves.jobs.len());
        for (path, leaf) in leaves.jobs {
            let d = match leaf {
                Leaf::Ready(d) => Some(d),
                Leaf::Dropped => None,
                Leaf::Expand(d) => {
                    let s = self.tree.decisions[d as usize].state;
                    let t = self
                        .tables
                        .table_of(s)
                        .ok_or(PlannerError::Protocol("expanded state has no table"))?;
                    if !self.tree.decisions[d as usize].expanded() {
                        let read = if fresh.contains(&s) {
                            Read::Fresh
                        } else {
                            Read::Cached
                        };
                        self.expand_node(d, t, read);
                    }
                    Some(d)
                }
            };
            ready.push((path, d));
        }
        Ok(ready)
    }

    /// Backs every leaf up, then the next round.
    fn finish_round(&mut self, ready: Ready) -> Flow {
        for (path, d) in ready {
            let Some(d) = d else {
                continue; // dropped after a collision
            };
            self.set_vl(&path, false);
            self.tree.decisions[d as usize].pending = false;
            self.backup_node(d, &path);
        }
        Flow::Next(Step::Select(Round::default()))
    }
}
