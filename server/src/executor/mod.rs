//! The model executor: one dedicated OS thread (the *planner thread*) owns the evaluator (the
//! tch model, or a fake) and also runs the tree code of every active decision.
//!
//! ```text
//!  gRPC handlers ──try_send(ActJob)──► bounded channel ──► planner thread
//!       ▲                                                   │ begin_decision, poll each search
//!       │                                                   │ until it needs the model
//!       │                                                   │ plan_batches: per request kind,
//!       │                                                   │ by priority and deadline, ≤ max rows
//!       │                                                   │ one forward pass per group
//!       └────────── oneshot reply (decision) ◄──────────────┘ split rows, poll again
//! ```
//!
//! - `thread`: the thread's supervision (build, warm up, rebuild after a panic) and its loop.
//! - [`batching`]: which pending requests go into which forward pass ([`plan_batches`], pure).
//! - [`margin`]: the learned deadline safety margin.
//! - `cost`: the learned cost per row of each kind of forward pass.
//! - `job`: one Act on the thread and the guard that always puts its search back.
//!
//! A pass holds at most `max_batch_rows` rows: a larger request is served in slices over several
//! loops. Searches that cannot answer yet go first (with at most half of a pass while others
//! wait), then the rest earliest deadline first, and last the requests that the learned cost per
//! row says cannot finish before their deadline, so that one search's big level or round never
//! holds back another search's root, and work a deadline will discard delays nobody.
//!
//! The soft deadline given to the search is the hard deadline less a safety margin learned from
//! how far recent searches ran past their soft deadline (p99 of the last 128, plus
//! `min_margin_ms`; at most half of the call's budget), so that a search normally answers before
//! its hard deadline. Only searches that iterated past the root count: the root expansion is
//! never cut, so its time says nothing about the margin. Searches cut by the hard deadline
//! count too, with how far they got: leaving them out would hide the overshoots that matter.

pub mod batching;
mod cost;
mod job;
pub mod margin;
mod thread;

use std::sync::mpsc::{self, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use crate::config::ExecutorConfig;
use crate::error::ServeError;
use crate::sessions::SearchSlot;
use lmap_planner::{Clock, Decision, EpisodeSearch, Evaluator, ModelSpec, SystemClock};

pub use batching::{plan_batches, Pass, Pending, Priority, Slice};

/// Builds the evaluator on the planner thread (called again after a panic in the model).
pub type EvaluatorFactory = Box<dyn FnMut() -> Result<Box<dyn Evaluator>, String> + Send>;

/// One Act for the planner thread.
pub struct ActJob {
    /// The episode's session.
    pub slot: Arc<dyn SearchSlot>,
    /// The episode's search, taken out of the session for this call.
    pub search: EpisodeSearch,
    /// [obs_dim] normalized observation.
    pub obs: Vec<f32>,
    /// When the call arrived.
    pub arrived: Instant,
    /// min(budget, grpc-timeout, server maximum) after arrival.
    pub deadline: Instant,
    /// Iteration cap of this call.
    pub iteration_cap: Option<u32>,
    /// Actions of the previous macro executed since the previous decision.
    pub executed: usize,
    /// Actions of this decision's macro the client will execute.
    pub execute_next: usize,
    /// The answer.
    pub reply: oneshot::Sender<Result<ActOutcome, ServeError>>,
    /// The request's span.
    pub span: tracing::Span,
}

/// What a finished Act gets back.
#[derive(Debug, Clone)]
pub struct ActOutcome {
    /// The decision (raw actions).
    pub decision: Decision,
    /// Decisions of the episode so far, this one included.
    pub decisions: u64,
    /// Arrival to search start.
    pub queue: Duration,
    /// Search start to decision.
    pub search: Duration,
    /// Soft deadline (what the search was given) after arrival.
    pub soft_budget: Duration,
    /// Merged forward passes this search took part in.
    pub batches: u32,
    /// Largest merged forward pass, rows.
    pub max_batch_rows: u32,
    /// Sum of the rows of the merged forward passes.
    pub batch_rows: u64,
    /// The hard deadline cut the search (best so far returned).
    pub hard_cut: bool,
}

/// State of the planner thread.
#[derive(Debug, Clone, PartialEq)]
pub enum ExecState {
    /// Building the evaluator or warming up.
    Starting,
    /// Serving.
    Ready,
    /// The evaluator could not be built.
    Failed(String),
}

enum Msg {
    Act(Box<ActJob>),
    Shutdown,
}

/// Handle to the planner thread. Dropping it stops the thread after the queued jobs.
pub struct Executor {
    tx: SyncSender<Msg>,
    state: watch::Receiver<ExecState>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Executor {
    /// Starts the planner thread.
    pub fn start(factory: EvaluatorFactory, spec: ModelSpec, cfg: ExecutorConfig) -> Executor {
        Self::start_with_clock(factory, spec, cfg, Arc::new(SystemClock))
    }

    /// As [`Executor::start`], the thread reading deadlines and pass times from `clock` (tests
    /// give a [`lmap_planner::ManualClock`] that their fake model advances).
    pub fn start_with_clock(
        factory: EvaluatorFactory,
        spec: ModelSpec,
        cfg: ExecutorConfig,
        clock: Arc<dyn Clock>,
    ) -> Executor {
        let (tx, rx) = mpsc::sync_channel(cfg.queue_capacity.max(1) as usize);
        let (state_tx, state) = watch::channel(ExecState::Starting);
        let thread = std::thread::Builder::new()
            .name("lmap-planner".into())
            .spawn(move || thread::thread_main(factory, spec, cfg, rx, state_tx, clock))
            .ok();
        if thread.is_none() {
            tracing::error!("could not spawn the planner thread");
        }
        Executor {
            tx,
            state,
            thread: Mutex::new(thread),
        }
    }

    /// A handle with no planner thread behind it: every [`Executor::submit`] answers UNAVAILABLE.
    /// The fuzz targets ([`crate::service::fuzzing`]) run the handlers' validation on it.
    pub(crate) fn stopped() -> Executor {
        let (tx, _) = mpsc::sync_channel(1);
        let (_, state) = watch::channel(ExecState::Failed("no planner thread".into()));
        Executor {
            tx,
            state,
            thread: Mutex::new(None),
        }
    }

    /// Queues an Act. On a full queue the job is handed back with RESOURCE_EXHAUSTED.
    pub fn submit(&self, job: ActJob) -> Result<(), (Box<ActJob>, ServeError)> {
        match self.tx.try_send(Msg::Act(Box::new(job))) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(Msg::Act(j))) => Err((
                j,
                ServeError::Exhausted {
                    field: "request",
                    message: "the planner queue is full".into(),
                },
            )),
            Err(TrySendError::Disconnected(Msg::Act(j))) => Err((
                j,
                ServeError::Unavailable("the planner thread is not running".into()),
            )),
            // submit only ever sends Msg::Act.
            Err(_) => Ok(()),
        }
    }

    /// The thread's state (Starting until warm-up is done).
    pub fn state(&self) -> watch::Receiver<ExecState> {
        self.state.clone()
    }

    /// Stops the thread after the jobs already queued, and joins it.
    pub fn shutdown(&self) {
        let _ = self.tx.send(Msg::Shutdown);
        let handle = self.thread.lock().ok().and_then(|mut g| g.take());
        if let Some(h) = handle {
            let _ = h.join();
        }
    }
}

impl Drop for Executor {
    fn drop(&mut self) {
        let _ = self.tx.try_send(Msg::Shutdown);
    }
}
