//! Which pending model requests go into which forward pass: a pure function of the requests'
//! kinds, sizes, deadlines and priorities and of the row limit, so that it can be tested (and
//! the planner thread's passes checked against it) without a model, a thread or a clock.
//!
//! Per request kind, one pass of at most `max_rows` rows, filled by [`Priority`]: urgent requests
//! first (their search has no answer yet), earliest hard deadline first; then the normal requests,
//! earliest deadline first; each request with at most half of the pass while another waits, so
//! that a heavy root, level or round cannot hold every pass (what that leaves goes by class and
//! deadline); doomed requests (they cannot finish before their deadline even alone) get only
//! what is left, so that work the deadline will throw away never delays work it will not. Each request
//! contributes the rows it still needs as one contiguous slice; a request that does not fit
//! whole waits for the next pass for the rest. `max_rows == 0` turns merging off: the first
//! request of each kind in that order alone, whole.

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
    /// Its class.
    pub priority: Priority,
}

/// A pending request's class, in the order passes serve them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Priority {
    /// Its search cannot answer yet (the root is not expanded).
    Urgent,
    /// Its search can answer; more rows make it better.
    Normal,
    /// Its rows cannot all be evaluated before its deadline, even alone.
    Doomed,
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
    /// The slices, in the order they are concatenated (by priority, each class earliest
    /// deadline first).
    pub slices: Vec<Slice>,
}

impl Pass {
    /// Rows of the merged request.
    pub fn rows(&self) -> usize {
        self.slices.iter().map(|s| s.rows.len()).sum()
    }
}

/// Gives each request of `order` (all of one class) what it still needs, each at most `cap` rows
/// in all, in order, until `room` rows are given; `take` holds what each was given so far.
/// Returns the rows given.
fn fill_capped(
    pending: &[Pending],
    order: &[usize],
    take: &mut [usize],
    mut room: usize,
    cap: usize,
) -> usize {
    let start = room;
    for (&i, t) in order.iter().zip(take.iter_mut()) {
        if room == 0 {
            break;
        }
        let more = (pending[i].remaining() - *t)
            .min(cap.saturating_sub(*t))
            .min(room);
        *t += more;
        room -= more;
    }
    start - room
}

/// [`fill_capped`] without a cap.
fn fill(pending: &[Pending], order: &[usize], take: &mut [usize], room: usize) -> usize {
    fill_capped(pending, order, take, room, usize::MAX)
}

/// The rows of one kind's pass, by priority, each class in deadline order.
fn plan_kind(pending: &[Pending], mut idx: Vec<usize>, max_rows: usize) -> Vec<Slice> {
    // Stable: equal keys keep the order given.
    idx.sort_by_key(|&i| (pending[i].priority, pending[i].deadline));
    if max_rows == 0 {
        return idx
            .first()
            .map(|&i| Slice {
                request: i,
                rows: pending[i].done..pending[i].rows,
            })
            .into_iter()
            .collect();
    }
    let class = |c: Priority| -> Vec<usize> {
        idx.iter()
            .copied()
            .filter(|&i| pending[i].priority == c)
            .collect()
    };
    let (urgent, normal, doomed) = (
        class(Priority::Urgent),
        class(Priority::Normal),
        class(Priority::Doomed),
    );
    // One decision's rows per pass are bounded while others wait, so that a heavy root, level
    // or round cannot hold every pass; what the bound leaves goes by class and deadline.
    let share = if idx.len() > 1 {
        max_rows / 2
    } else {
        max_rows
    };
    let mut take_u = vec![0; urgent.len()];
    let mut take_n = vec![0; normal.len()];
    let mut take_d = vec![0; doomed.len()];
    let mut used = fill_capped(pending, &urgent, &mut take_u, max_rows, share);
    used += fill_capped(pending, &normal, &mut take_n, max_rows - used, share);
    used += fill(pending, &urgent, &mut take_u, max_rows - used);
    used += fill(pending, &normal, &mut take_n, max_rows - used);
    fill(pending, &doomed, &mut take_d, max_rows - used);
    urgent
        .iter()
        .zip(&take_u)
        .chain(normal.iter().zip(&take_n))
        .chain(doomed.iter().zip(&take_d))
        .filter(|(_, &t)| t > 0)
        .map(|(&i, &t)| Slice {
            request: i,
            rows: pending[i].done..pending[i].done + t,
        })
        .collect()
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
        .map(|(kind, idx)| Pass {
            kind,
            slices: plan_kind(pending, idx, max_rows),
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
            priority: Priority::Normal,
        }
    }

    fn urgent(p: Pending) -> Pending {
        Pending {
            priority: Priority::Urgent,
            ..p
        }
    }

    fn doomed(p: Pending) -> Pending {
        Pending {
            priority: Priority::Doomed,
            ..p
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
                // Half a pass each for the two earliest; the latest waits.
                Pass {
                    kind: DecodeTwo,
                    slices: vec![s(2, 0..32), s(3, 0..32)],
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
    fn urgent_requests_go_first_each_with_at_most_half_a_pass_while_others_wait() {
        use RequestKind::*;
        let t0 = Instant::now();
        let pending = [
            p(DecodeTwo, 100, 0, 10, t0),
            // A heavy root expansion with a late deadline, and a light one.
            urgent(p(DecodeTwo, 500, 0, 900, t0)),
            urgent(p(DecodeTwo, 8, 0, 20, t0)),
            p(DecodeTwo, 100, 0, 30, t0),
        ];
        let passes = plan_batches(&pending, 64);
        // The light root whole, half a pass of the heavy one, the rest to the earliest other.
        assert_eq!(passes[0].slices, vec![s(2, 0..8), s(1, 0..32), s(0, 0..24)]);
        assert_eq!(passes[0].rows(), 64);
        // Many light roots take the whole pass.
        let roots: Vec<Pending> = (0..8)
            .map(|i| urgent(p(DecodeTwo, 16, 0, 50 + i, t0)))
            .chain([p(DecodeTwo, 100, 0, 1, t0)])
            .collect();
        assert_eq!(plan_batches(&roots, 64)[0].slices.len(), 4);
        assert!(plan_batches(&roots, 64)[0]
            .slices
            .iter()
            .all(|x| x.request < 8));
    }

    #[test]
    fn room_one_class_leaves_goes_to_the_other() {
        use RequestKind::*;
        let t0 = Instant::now();
        // Few other rows: urgent ones take the rest of the pass.
        let pending = [
            urgent(p(DecodeOne, 100, 0, 50, t0)),
            p(DecodeOne, 10, 0, 5, t0),
        ];
        let passes = plan_batches(&pending, 64);
        assert_eq!(passes[0].slices, vec![s(0, 0..54), s(1, 0..10)]);
        // Few urgent rows: the others take the rest.
        let pending = [
            urgent(p(DecodeOne, 4, 0, 50, t0)),
            p(DecodeOne, 100, 0, 5, t0),
            p(DecodeOne, 100, 0, 6, t0),
        ];
        let passes = plan_batches(&pending, 64);
        assert_eq!(passes[0].slices, vec![s(0, 0..4), s(1, 0..32), s(2, 0..28)]);
        // Only urgent requests: the whole pass.
        let pending = [urgent(p(DecodeOne, 100, 0, 50, t0))];
        assert_eq!(plan_batches(&pending, 64)[0].slices, vec![s(0, 0..64)]);
    }

    #[test]
    fn without_merging_an_urgent_request_goes_before_an_earlier_deadline() {
        let t0 = Instant::now();
        let pending = [
            p(RequestKind::CodeProbs, 1, 0, 1, t0),
            urgent(p(RequestKind::CodeProbs, 1, 0, 9, t0)),
        ];
        assert_eq!(plan_batches(&pending, 0)[0].slices, vec![s(1, 0..1)]);
    }

    #[test]
    fn one_request_takes_at_most_half_a_pass_while_another_waits_then_what_is_left() {
        let t0 = Instant::now();
        let pending = [
            p(RequestKind::DecodeTwo, 1000, 0, 1, t0),
            p(RequestKind::DecodeTwo, 10, 0, 9, t0),
        ];
        let passes = plan_batches(&pending, 64);
        assert_eq!(passes[0].slices, vec![s(0, 0..54), s(1, 0..10)]);
        // Alone, it takes the whole pass.
        assert_eq!(plan_batches(&pending[..1], 64)[0].slices, vec![s(0, 0..64)]);
    }

    #[test]
    fn doomed_requests_get_only_the_rows_nobody_else_needs() {
        use RequestKind::*;
        let t0 = Instant::now();
        let pending = [
            doomed(p(DecodeTwo, 5000, 0, 1, t0)),
            p(DecodeTwo, 40, 0, 90, t0),
            urgent(p(DecodeTwo, 8, 0, 95, t0)),
        ];
        let passes = plan_batches(&pending, 64);
        assert_eq!(passes[0].slices, vec![s(2, 0..8), s(1, 0..40), s(0, 0..16)]);
        // Without merging, a doomed request goes alone only when nothing else waits.
        assert_eq!(plan_batches(&pending, 0)[0].slices, vec![s(2, 0..8)]);
        assert_eq!(
            plan_batches(&pending[..1], 0)[0].slices,
            vec![s(0, 0..5000)]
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
