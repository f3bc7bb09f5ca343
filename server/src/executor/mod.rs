//! The model executor: a pool of dedicated OS threads (the *planner threads*, `planner_threads`
//! of them). Each owns an evaluator (over the shared packed weights, or a fake) and runs the
//! tree code of its episodes' decisions; an episode is placed on the thread with the fewest open
//! episodes when it starts ([`Executor::place`]) and stays there, where its warm tree is, so
//! that each thread batches its own episodes' forward passes and the threads share nothing but
//! the weights. What follows is one thread's.
//!
//! ```text
//!  gRPC handlers ──try_send(ActJob)──► the episode's thread's bounded channel ──► planner thread
//!       ▲                                                   │ begin_decision, poll each search
//!       │                                                   │ until it needs the model
//!       │                                                   │ plan_batches: per request kind,
//!       │                                                   │ by priority and deadline, ≤ max rows
//!       │                                                   │ one forward pass per group
//!       └────────── oneshot reply (decision) ◄──────────────┘ split rows, poll again
//! ```
//!
//! - `thread`: a thread's supervision (build, warm up, rebuild after a panic) and its loop; a
//!   panic or a failed evaluator fails only that thread's jobs.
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
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use crate::config::ExecutorConfig;
use crate::error::ServeError;
use crate::sessions::SearchSlot;
use lmap_planner::{Clock, Decision, EpisodeSearch, Evaluator, ModelSpec, SystemClock};

pub use batching::{plan_batches, Pass, Pending, Priority, Slice};

/// Builds a planner thread's evaluator, on that thread (called again after a panic in its
/// model); the argument is the thread's index.
pub type EvaluatorFactory = Arc<dyn Fn(usize) -> Result<Box<dyn Evaluator>, String> + Send + Sync>;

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

/// State of a planner thread, or of the pool ([`Executor::state`]).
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

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Every planner thread's state and the pool's, which health reports: Ready once every thread
/// is, Failed as soon as one is (its episodes could not be served).
struct States {
    each: Mutex<Vec<ExecState>>,
    all: watch::Sender<ExecState>,
}

impl States {
    fn new(threads: usize) -> (Arc<States>, watch::Receiver<ExecState>) {
        let (all, rx) = watch::channel(ExecState::Starting);
        let each = Mutex::new(vec![ExecState::Starting; threads]);
        (Arc::new(States { each, all }), rx)
    }

    fn set(&self, thread: usize, state: ExecState) {
        let mut each = lock(&self.each);
        each[thread] = state;
        let n = each.len();
        let failed = each.iter().enumerate().find_map(|(i, s)| match s {
            ExecState::Failed(why) if n > 1 => Some(format!("planner thread {i}: {why}")),
            ExecState::Failed(why) => Some(why.clone()),
            _ => None,
        });
        self.all.send_replace(match failed {
            Some(why) => ExecState::Failed(why),
            None if each.iter().all(|s| *s == ExecState::Ready) => ExecState::Ready,
            None => ExecState::Starting,
        });
    }

    fn failed(&self, thread: usize) -> bool {
        matches!(lock(&self.each)[thread], ExecState::Failed(_))
    }
}

/// One planner thread's way to report its state.
pub(super) struct Reporter {
    states: Arc<States>,
    thread: usize,
}

impl Reporter {
    fn send(&self, state: ExecState) {
        self.states.set(self.thread, state);
    }
}

/// An episode's planner thread, held by its session: its Acts go there, where its warm tree
/// is. It counts as one of that thread's open episodes until it is dropped.
#[derive(Debug)]
pub struct Placement {
    thread: usize,
    placed: Arc<Mutex<Vec<usize>>>,
}

impl Placement {
    /// The thread's index.
    pub fn thread(&self) -> usize {
        self.thread
    }
}

impl Drop for Placement {
    fn drop(&mut self) {
        lock(&self.placed)[self.thread] -= 1;
    }
}

/// The `lmap_planner_queue_depth` series of thread `thread` of `model`.
pub(crate) fn queue_depth_gauge(model: &str, thread: &str) -> metrics::Gauge {
    metrics::gauge!(crate::metrics::QUEUE_DEPTH, "model" => model.to_string(), "thread" => thread.to_string())
}

/// Handle to the planner threads. Dropping it stops them after their queued jobs.
pub struct Executor {
    /// Each thread's queue.
    queues: Vec<SyncSender<Msg>>,
    states: Arc<States>,
    state: watch::Receiver<ExecState>,
    /// Open episodes placed on each thread.
    placed: Arc<Mutex<Vec<usize>>>,
    /// Each thread's `lmap_planner_queue_depth`: raised here before a job is queued, lowered by
    /// the thread when it takes the job.
    queue_depth: Vec<metrics::Gauge>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
}

impl Executor {
    /// Starts the planner threads.
    pub fn start(factory: EvaluatorFactory, spec: ModelSpec, cfg: ExecutorConfig) -> Executor {
        Self::start_with_clock(factory, spec, cfg, Arc::new(SystemClock))
    }

    /// As [`Executor::start`], the threads reading deadlines and pass times from `clock` (tests
    /// give a [`lmap_planner::ManualClock`] that their fake model advances).
    pub fn start_with_clock(
        factory: EvaluatorFactory,
        spec: ModelSpec,
        cfg: ExecutorConfig,
        clock: Arc<dyn Clock>,
    ) -> Executor {
        Self::start_model("default", factory, spec, cfg, clock)
    }

    /// The planner threads of the served model `model` (the `model` label of their metrics).
    pub fn start_model(
        model: &str,
        factory: EvaluatorFactory,
        spec: ModelSpec,
        cfg: ExecutorConfig,
        clock: Arc<dyn Clock>,
    ) -> Executor {
        crate::metrics::register_model(model);
        let n = cfg.planner_threads.max(1) as usize;
        let (states, state) = States::new(n);
        let mut queues = Vec::with_capacity(n);
        let mut threads = Vec::with_capacity(n);
        let queue_depth = (0..n)
            .map(|i| queue_depth_gauge(model, &i.to_string()))
            .collect();
        for i in 0..n {
            let (tx, rx) = mpsc::sync_channel(cfg.queue_capacity.max(1) as usize);
            queues.push(tx);
            let (factory, cfg, clock) = (factory.clone(), cfg.clone(), clock.clone());
            let model = model.to_string();
            let state = Reporter {
                states: states.clone(),
                thread: i,
            };
            let spawned = std::thread::Builder::new()
                .name(format!("lmap-planner-{i}"))
                .spawn(move || thread::thread_main(model, i, factory, spec, cfg, rx, state, clock));
            match spawned {
                Ok(h) => threads.push(h),
                Err(e) => {
                    tracing::error!(thread = i, error = %e, "could not spawn a planner thread");
                    states.set(i, ExecState::Failed(format!("could not spawn: {e}")));
                }
            }
        }
        Executor {
            queues,
            states,
            state,
            placed: Arc::new(Mutex::new(vec![0; n])),
            queue_depth,
            threads: Mutex::new(threads),
        }
    }

    /// A handle with no planner thread behind it: every [`Executor::submit`] answers UNAVAILABLE.
    /// The fuzz targets ([`crate::service::fuzzing`]) run the handlers' validation on it.
    pub(crate) fn stopped() -> Executor {
        let (tx, _) = mpsc::sync_channel(1);
        let (states, state) = States::new(1);
        states.set(0, ExecState::Failed("no planner thread".into()));
        Executor {
            queues: vec![tx],
            states,
            state,
            placed: Arc::new(Mutex::new(vec![0])),
            queue_depth: vec![metrics::Gauge::noop()],
            threads: Mutex::new(Vec::new()),
        }
    }

    /// Places a new episode on the thread with the fewest open episodes (the first of equals),
    /// passing over threads whose evaluator could not be built while another one can serve.
    pub fn place(&self) -> Placement {
        let mut placed = lock(&self.placed);
        let usable = |i: &usize| !self.states.failed(*i);
        let all = 0..placed.len();
        let thread = match all.clone().filter(usable).min_by_key(|&i| placed[i]) {
            Some(i) => i,
            None => all.min_by_key(|&i| placed[i]).unwrap_or(0),
        };
        placed[thread] += 1;
        Placement {
            thread,
            placed: self.placed.clone(),
        }
    }

    /// Queues an Act on the episode's thread. On a full queue the job is handed back with
    /// RESOURCE_EXHAUSTED.
    pub fn submit(&self, on: &Placement, job: ActJob) -> Result<(), (Box<ActJob>, ServeError)> {
        // Raised first: the thread may take the job (and lower it) before try_send returns.
        let depth = &self.queue_depth[on.thread];
        depth.increment(1.0);
        let sent = self.queues[on.thread].try_send(Msg::Act(Box::new(job)));
        if sent.is_err() {
            depth.decrement(1.0);
        }
        match sent {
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

    /// The pool's state: Starting until every thread is warm, Failed once one failed.
    pub fn state(&self) -> watch::Receiver<ExecState> {
        self.state.clone()
    }

    /// Planner threads.
    pub fn threads(&self) -> usize {
        self.queues.len()
    }

    /// Stops the threads after the jobs already queued, and joins them.
    pub fn shutdown(&self) {
        for q in &self.queues {
            let _ = q.send(Msg::Shutdown);
        }
        let handles = std::mem::take(&mut *lock(&self.threads));
        for h in handles {
            let _ = h.join();
        }
    }
}

impl Drop for Executor {
    fn drop(&mut self) {
        for q in &self.queues {
            let _ = q.try_send(Msg::Shutdown);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pool_is_ready_once_every_thread_is_and_failed_once_one_is() {
        let (states, rx) = States::new(2);
        states.set(0, ExecState::Ready);
        assert_eq!(*rx.borrow(), ExecState::Starting);
        states.set(1, ExecState::Ready);
        assert_eq!(*rx.borrow(), ExecState::Ready);
        states.set(1, ExecState::Failed("no model".into()));
        let failed = ExecState::Failed("planner thread 1: no model".into());
        assert_eq!(*rx.borrow(), failed);
    }
}
