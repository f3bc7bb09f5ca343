//! Which pending model requests go into which forward pass: a pure function of the requests'
//! kinds, sizes and deadlines and of the row limit, so that it can be tested (and the planner
//! thread's passes checked against it) without a model, a thread or a clock.
//!
//! Per request kind, one pass: the requests sorted by hard deadline (earliest first, ties in
//! the order given), each contributing the rows it still needs until the pass holds
//! `max_rows`; a request that does not fit whole gives a slice and waits for the next pass
//! for the rest. `max_rows == 0` turns merging off: the earliest request of each kind alone,
//! whole.

use std::collections::BTreeMap;
use std::ops::Range;
use std::time::Instant;

use lmap_planner::RequestKind;

/// One search's pending model request, as batching sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pending {
    /// Its kind (requests merge only with requests of the same kind).
    pub kind: RequestKind,
    /// Rows of the whole request.
    pub rows: usize,
    /// Rows already evaluated by earlier passes (`< rows`).
    pub done: usize,
    /// Its call's hard deadline: earlier deadlines go first.
    pub deadline: Instant,
}

impl Pending {
    /// Rows not evaluated yet.
    pub fn remaining(&self) -> usize {
        self.rows.saturating_sub(self.done)
    }
}

/// Rows `rows` of pending request number `request` in a forward pass.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Slice {
    /// Index into the `pending` slice given to [`plan_batches`].
    pub request: usize,
    /// Row range of that request (within `done..rows`).
    pub rows: Range<usize>,
}

/// One merged forward pass.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pass {
    /// The kind of every request in it.
    pub kind: RequestKind,
    /// The slices, in the order they are concatenated (earliest deadline first).
    pub slices: Vec<Slice>,
}

impl Pass {
    /// Rows of the merged request.
    pub fn rows(&self) -> usize {
        self.slices.iter().map(|s| s.rows.len()).sum()
    }
}

/// The forward passes of one round over `pending`, one per request kind present, in
/// [`RequestKind`] order. A request whose rows are all done is skipped.
pub fn plan_batches(pending: &[Pending], max_rows: usize) -> Vec<Pass> {
    let mut by_kind: BTreeMap<RequestKind, Vec<usize>> = BTreeMap::new();
    for (i, p) in pending.iter().enumerate() {
        if p.remaining() > 0 {
            by_kind.entry(p.kind).or_default().push(i);
        }
    }
    by_kind
        .into_iter()
        .map(|(kind, mut idx)| {
            // Stable: equal deadlines keep the order given.
            idx.sort_by_key(|&i| pending[i].deadline);
            let slices = if max_rows == 0 {
                idx.first()
                    .map(|&i| Slice {
                        request: i,
                        rows: pending[i].done..pending[i].rows,
                    })
                    .into_iter()
                    .collect()
            } else {
                let mut room = max_rows;
                let mut slices = Vec::new();
                for i in idx {
                    if room == 0 {
                        break;
                    }
                    let p = &pending[i];
                    let take = p.remaining().min(room);
                    room -= take;
                    slices.push(Slice {
                        request: i,
                        rows: p.done..p.done + take,
                    });
                }
                slices
            };
            Pass { kind, slices }
        })
        .collect()
}

/// Rows still needed by the largest group of pending requests of one kind (the planner thread
/// waits for more requests while this is below the row limit).
pub fn fullest_kind_rows(pending: &[Pending]) -> usize {
    let mut rows: BTreeMap<RequestKind, usize> = BTreeMap::new();
    for p in pending {
        *rows.entry(p.kind).or_default() += p.remaining();
    }
    rows.values().copied().max().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn p(kind: RequestKind, rows: usize, done: usize, at_ms: u64, t0: Instant) -> Pending {
        Pending {
            kind,
            rows,
            done,
            deadline: t0 + Duration::from_millis(at_ms),
        }
    }

    fn s(request: usize, rows: Range<usize>) -> Slice {
        Slice { request, rows }
    }

    #[test]
    fn one_pass_per_kind_earliest_deadline_first_within_the_row_limit() {
        use RequestKind::*;
        let t0 = Instant::now();
        let pending = [
            p(DecodeTwo, 40, 0, 30, t0),
            p(CodeProbs, 1, 0, 20, t0),
            p(DecodeTwo, 40, 0, 10, t0),
            p(DecodeTwo, 40, 0, 20, t0),
            p(CodeProbs, 1, 0, 10, t0),
        ];
        let passes = plan_batches(&pending, 64);
        assert_eq!(
            passes,
            vec![
                Pass {
                    kind: CodeProbs,
                    slices: vec![s(4, 0..1), s(1, 0..1)],
                },
                // 40 rows of the earliest, 24 of the next; the latest waits.
                Pass {
                    kind: DecodeTwo,
                    slices: vec![s(2, 0..40), s(3, 0..24)],
                },
            ]
        );
        assert_eq!(passes[1].rows(), 64);
        assert_eq!(fullest_kind_rows(&pending), 120);
    }

    #[test]
    fn a_partly_done_request_continues_where_it_stopped() {
        let t0 = Instant::now();
        let pending = [
            p(RequestKind::DecodeOne, 100, 64, 5, t0),
            p(RequestKind::DecodeOne, 10, 0, 1, t0),
        ];
        let passes = plan_batches(&pending, 32);
        assert_eq!(passes.len(), 1);
        assert_eq!(passes[0].slices, vec![s(1, 0..10), s(0, 64..86)]);
        assert_eq!(fullest_kind_rows(&pending), 46);
    }

    #[test]
    fn equal_deadlines_keep_the_order_given() {
        let t0 = Instant::now();
        let pending = [
            p(RequestKind::OutcomeProbs, 3, 0, 7, t0),
            p(RequestKind::OutcomeProbs, 3, 0, 7, t0),
            p(RequestKind::OutcomeProbs, 3, 0, 7, t0),
        ];
        let passes = plan_batches(&pending, 7);
        assert_eq!(passes[0].slices, vec![s(0, 0..3), s(1, 0..3), s(2, 0..1)]);
    }

    #[test]
    fn without_merging_the_earliest_request_of_each_kind_goes_alone_and_whole() {
        use RequestKind::*;
        let t0 = Instant::now();
        let pending = [
            p(DecodeTwo, 500, 0, 9, t0),
            p(DecodeTwo, 2, 0, 3, t0),
            p(OutcomeProbs, 8, 0, 4, t0),
        ];
        let passes = plan_batches(&pending, 0);
        assert_eq!(
            passes,
            vec![
                Pass {
                    kind: OutcomeProbs,
                    slices: vec![s(2, 0..8)],
                },
                Pass {
                    kind: DecodeTwo,
                    slices: vec![s(1, 0..2)],
                },
            ]
        );
    }

    #[test]
    fn nothing_pending_plans_nothing() {
        let t0 = Instant::now();
        assert!(plan_batches(&[], 64).is_empty());
        assert!(plan_batches(&[p(RequestKind::CodeProbs, 4, 4, 0, t0)], 64).is_empty());
        assert_eq!(fullest_kind_rows(&[]), 0);
    }
}
