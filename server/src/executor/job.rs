//! One Act on the planner thread: the job plus the guard that puts its search back into its
//! session whatever happens (answered, failed, cancelled, or dropped by a restarting loop), its
//! pending model request with the rows collected so far, and the batching it took part in.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

use lmap_planner::{
    Decision, EpisodeSearch, ModelRequest, ModelResponse, PlannerError, Poll, RequestKind,
};

use super::batching::{Pending, Priority};
use super::{ActJob, ActOutcome};
use crate::error::ServeError;
use crate::metrics as m;

/// A job plus the guard that puts its search back, whatever happens.
pub(super) struct Held {
    job: Option<ActJob>,
    /// When its search started.
    pub started: Option<Instant>,
    /// The soft deadline the search was given.
    pub soft: Instant,
    /// The model request it waits for.
    pub pending: Option<ModelRequest>,
    /// Rows of `pending` already evaluated, and their responses in order.
    pub done_rows: usize,
    pub parts: Vec<ModelResponse>,
    /// Merged forward passes it took part in.
    pub batches: u32,
    /// Rows of the largest of them.
    pub max_rows: u32,
    /// Rows of all of them.
    pub rows: u64,
}

impl Held {
    pub fn new(job: ActJob) -> Self {
        let soft = job.deadline;
        Held {
            job: Some(job),
            started: None,
            soft,
            pending: None,
            done_rows: 0,
            parts: Vec::new(),
            batches: 0,
            max_rows: 0,
            rows: 0,
        }
    }

    /// The job, until it is answered.
    pub fn job(&self) -> Option<&ActJob> {
        self.job.as_ref()
    }

    pub fn job_mut(&mut self) -> Option<&mut ActJob> {
        self.job.as_mut()
    }

    /// The call's hard deadline.
    pub fn deadline(&self) -> Instant {
        self.job.as_ref().map_or_else(Instant::now, |j| j.deadline)
    }

    /// The caller went away (or the job is answered).
    pub fn cancelled(&self) -> bool {
        self.job.as_ref().is_none_or(|j| j.reply.is_closed())
    }

    /// Its pending request as batching sees it.
    /// `finish_at` estimates when the request's remaining rows would be evaluated if it had every
    /// pass to itself from now.
    pub fn batching_view(
        &self,
        obs_dim: usize,
        finish_at: impl Fn(RequestKind, usize) -> Instant,
    ) -> Option<Pending> {
        let r = self.pending.as_ref()?;
        let (kind, rows, deadline) = (r.kind(), r.rows(obs_dim), self.deadline());
        let priority = if finish_at(kind, rows.saturating_sub(self.done_rows)) > deadline {
            Priority::Doomed
        } else if self.job.as_ref().is_some_and(|j| !j.search.has_answer()) {
            Priority::Urgent
        } else {
            Priority::Normal
        };
        Some(Pending {
            kind,
            rows,
            done: self.done_rows,
            deadline,
            priority,
        })
    }

    /// Aborts the decision, puts the search back, answers `err`.
    pub fn fail(&mut self, err: ServeError) {
        if let Some(mut job) = self.job.take() {
            job.search.abort_decision();
            let _ = job.slot.put_back(job.search, None);
            let _ = job.reply.send(Err(err));
        }
    }

    /// Puts the search back and answers with the decision (`now`: the planner thread's time).
    /// `interrupted`: the decision was answered with the search's best so far before it ended (its
    /// tree is kept as answered: the next observation may re-root into it, a retry resumes it);
    /// `hard_cut`: by the hard deadline.
    pub fn finish(
        &mut self,
        decision: Decision,
        interrupted: bool,
        hard_cut: bool,
        now: Instant,
    ) -> Option<ActOutcome> {
        let mut job = self.job.take()?;
        if interrupted {
            job.search.keep_answered();
        }
        let started = self.started.unwrap_or(now);
        let decisions = job.slot.put_back(job.search, Some(job.execute_next));
        let out = ActOutcome {
            decision,
            decisions,
            queue: started.saturating_duration_since(job.arrived),
            search: now.saturating_duration_since(started),
            soft_budget: self.soft.saturating_duration_since(job.arrived),
            batches: self.batches,
            max_batch_rows: self.max_rows,
            batch_rows: self.rows,
            hard_cut,
        };
        let _ = job.reply.send(Ok(out.clone()));
        Some(out)
    }

    /// Advances the search with the response to its pending request (None right after
    /// `begin_decision`), catching a panic in the tree code.
    pub fn step(&mut self, resp: Option<ModelResponse>) -> Step {
        self.drive(|search| search.poll(resp))
    }

    /// Gives up the tree of a search that cannot answer in time for the prior's answer
    /// ([`lmap_planner::EpisodeSearch::fall_back`]): the pending request and the rows collected
    /// for it are dropped; the fallback's first request is the next step.
    pub fn fall_back(&mut self) -> Step {
        self.pending = None;
        self.done_rows = 0;
        self.parts.clear();
        self.drive(|search| search.fall_back())
    }

    fn drive(&mut self, f: impl FnOnce(&mut EpisodeSearch) -> Result<Poll, PlannerError>) -> Step {
        let Some(job) = self.job.as_mut() else {
            return Step::Failed(ServeError::Internal("job already finished".into()));
        };
        let _e = job.span.enter();
        match catch_unwind(AssertUnwindSafe(|| f(&mut job.search))) {
            Ok(Ok(Poll::NeedModel(r))) => Step::Pending(r),
            Ok(Ok(Poll::Done(d))) => Step::Done(d),
            Ok(Err(e)) => Step::Failed(e.into()),
            Err(p) => {
                let msg = panic_message(&*p);
                tracing::error!(panic = %msg, "panic in the search");
                metrics::counter!(m::PANICS, "where" => "search").increment(1);
                Step::Failed(ServeError::Internal(format!("search panicked: {msg}")))
            }
        }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        if let Some(mut job) = self.job.take() {
            job.search.abort_decision();
            let _ = job.slot.put_back(job.search, None);
            // Dropping the reply sender tells the caller (INTERNAL).
        }
    }
}

/// What a poll of the search asks for next.
pub(super) enum Step {
    Pending(ModelRequest),
    Done(Decision),
    Failed(ServeError),
}

/// The message of a caught panic.
pub(super) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".to_string()
    }
}
