//! The planner thread's running estimate of what a forward pass costs per row, per request kind,
//! from the passes it ran: how long a request's remaining rows would take with every pass to
//! itself (batching demotes the requests that could not finish before their deadline even so).

use std::time::Duration;

use lmap_planner::RequestKind;

/// Weight of the newest pass in the running means.
const ALPHA: f64 = 0.1;

/// Running means of pass seconds and pass rows, per request kind.
#[derive(Debug, Default, Clone)]
pub(super) struct RowCosts {
    /// (mean seconds, mean rows) per kind; None before its first pass.
    means: [Option<(f64, f64)>; 4],
}

fn slot(kind: RequestKind) -> usize {
    match kind {
        RequestKind::CodeProbs => 0,
        RequestKind::OutcomeProbs => 1,
        RequestKind::DecodeOne => 2,
        RequestKind::DecodeTwo => 3,
    }
}

impl RowCosts {
    /// Counts a pass of `rows` rows that took `secs`.
    pub(super) fn record(&mut self, kind: RequestKind, secs: f64, rows: usize) {
        if rows == 0 || !secs.is_finite() || secs < 0.0 {
            return;
        }
        let m = &mut self.means[slot(kind)];
        *m = Some(match *m {
            None => (secs, rows as f64),
            Some((s, r)) => (s + ALPHA * (secs - s), r + ALPHA * (rows as f64 - r)),
        });
    }

    /// Time `rows` rows of `kind` take at the mean cost per row of recent passes (zero before
    /// the first pass of that kind: nothing is judged late before anything is measured).
    pub(super) fn time(&self, kind: RequestKind, rows: usize) -> Duration {
        match self.means[slot(kind)] {
            Some((s, r)) if r > 0.0 => Duration::from_secs_f64((s / r * rows as f64).min(1e6)),
            _ => Duration::ZERO,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cost_per_row_follows_the_recent_passes_of_each_kind() {
        let mut c = RowCosts::default();
        assert_eq!(c.time(RequestKind::DecodeTwo, 1000), Duration::ZERO);
        c.record(RequestKind::DecodeTwo, 0.010, 100);
        assert_eq!(
            c.time(RequestKind::DecodeTwo, 1000),
            Duration::from_millis(100)
        );
        // Another kind is unaffected; zero-row and non-finite passes are ignored.
        assert_eq!(c.time(RequestKind::CodeProbs, 1000), Duration::ZERO);
        c.record(RequestKind::DecodeTwo, f64::NAN, 100);
        c.record(RequestKind::DecodeTwo, 1.0, 0);
        assert_eq!(
            c.time(RequestKind::DecodeTwo, 1000),
            Duration::from_millis(100)
        );
        // Many slower passes move the estimate to their cost.
        for _ in 0..200 {
            c.record(RequestKind::DecodeTwo, 0.020, 100);
        }
        let t = c.time(RequestKind::DecodeTwo, 1000).as_secs_f64();
        assert!((t - 0.2).abs() < 1e-3, "{t}");
    }
}
