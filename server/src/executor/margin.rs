//! The deadline safety margin: how much earlier than its hard deadline a search is told to
//! stop, learned from how far recent budget-cut searches overshot the soft deadline they were
//! given (p99 of the last [`WINDOW`], plus a floor): the margin is there for the tail, and an
//! overshoot past it is a late answer.

use std::collections::VecDeque;
use std::time::Duration;

use crate::metrics as m;

/// Overshoots remembered.
pub const WINDOW: usize = 128;

/// The learned margin (owned by a planner thread: each learns from its own searches).
#[derive(Debug)]
pub struct MarginLearner {
    floor: Duration,
    recent: VecDeque<Duration>,
    current: Duration,
    /// The `model` and `thread` labels of the margin's gauge.
    model: String,
    thread: String,
}

impl MarginLearner {
    /// A learner with the floor `min_margin_ms` for the planner thread `thread` of `model`;
    /// until it is seeded or learns, the margin is the floor plus 1 ms.
    pub fn new(min_margin_ms: f64, model: String, thread: String) -> Self {
        let floor = Duration::from_secs_f64(min_margin_ms.max(0.0) / 1e3);
        MarginLearner {
            floor,
            recent: VecDeque::new(),
            current: floor + Duration::from_millis(1),
            model,
            thread,
        }
    }

    /// Seeds the window with the warm-up's measure: until searches report overshoots, the
    /// margin is two model rounds of the largest shape.
    pub fn seed(&mut self, round: Duration) {
        self.recent.push_back(round * 2);
        self.publish();
    }

    /// Records how far a budget-cut search ran past its soft deadline.
    pub fn record(&mut self, overshoot: Duration) {
        if self.recent.len() >= WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(overshoot);
        self.publish();
    }

    /// The margin now.
    pub fn current(&self) -> Duration {
        self.current
    }

    fn publish(&mut self) {
        let mut v: Vec<Duration> = self.recent.iter().copied().collect();
        v.sort();
        let p99 = v
            .get(((v.len() as f64) * 0.99) as usize)
            .or(v.last())
            .copied()
            .unwrap_or_default();
        self.current = self.floor + p99;
        metrics::gauge!(m::DEADLINE_MARGIN, "model" => self.model.clone(), "thread" => self.thread.clone())
            .set(self.current.as_secs_f64());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn the_margin_is_the_floor_plus_the_p99_of_the_recent_overshoots() {
        let mut l = MarginLearner::new(0.5, "m".into(), "0".into());
        assert_eq!(l.current(), MS / 2 + MS);
        l.seed(3 * MS);
        assert_eq!(l.current(), MS / 2 + 6 * MS);
        // 1..=100 ms after the seed: index 99 of the 101 sorted values is 99 ms.
        for i in 1..=100 {
            l.record(i * MS);
        }
        assert_eq!(l.current(), MS / 2 + 99 * MS);
    }

    #[test]
    fn old_overshoots_leave_the_window() {
        let mut l = MarginLearner::new(0.0, "m".into(), "0".into());
        l.record(1000 * MS);
        for _ in 0..WINDOW {
            l.record(2 * MS);
        }
        assert_eq!(l.current(), 2 * MS);
    }
}
