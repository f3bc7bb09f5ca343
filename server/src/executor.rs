//! The model executor: one dedicated OS thread (the *planner thread*) owns the evaluator (the
//! tch model, or a fake) and also runs the tree code of every active decision.
//!
//! ```text
//!  gRPC handlers ──try_send(ActJob)──► bounded channel ──► planner thread
//!       ▲                                                   │ begin_decision, poll each search
//!       │                                                   │ until it needs the model
//!       │                                                   │ group pending requests by kind,
//!       │                                                   │ earliest deadline first, ≤ max rows
//!       │                                                   │ one forward pass per group
//!       └────────── oneshot reply (decision) ◄──────────────┘ split rows, poll again
//! ```
//!
//! Each loop: take new jobs (waiting at most `max_wait_us` for more while the batch is not
//! full), start them, drop the jobs whose caller went away (the reply channel is closed: the
//! decision is aborted and the search goes back to its session) and cut those past their hard
//! deadline (best decision so far, or DEADLINE_EXCEEDED when the root is not expanded yet), then
//! run one merged forward pass per request kind and hand each search its rows. A pass holds at most
//! `max_batch_rows` rows: a larger request is served in slices over several loops, earliest
//! deadline first, so that one search's big pre-construction level never holds back another
//! search's root; its rows are collected until the request is complete.
//!
//! The soft deadline given to the search is the hard deadline less a safety margin learned from
//! how far recent budget-cut searches overshot their soft deadline (p95 of the last 128, plus
//! `min_margin_ms`; at most half of the call's budget), so that a search normally answers before
//! its hard deadline. Only searches that iterated past the root count: the root expansion is
//! never cut, so its time says nothing about the margin.
//!
//! Panics: every `poll` and every forward pass runs under `catch_unwind`; a panic fails only the
//! requests involved (INTERNAL), and after a panic in the model the evaluator is rebuilt. If
//! the loop itself panics, the thread rebuilds the evaluator and starts over; in-flight jobs
//! are dropped, which puts their searches back and answers their callers INTERNAL.

use std::collections::{BTreeMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use crate::config::ExecutorConfig;
use crate::error::ServeError;
use crate::metrics as m;
use lmap_planner::{
    Decision, EpisodeSearch, Evaluator, ModelRequest, ModelResponse, ModelSpec, PlannerError, Poll,
    RequestKind,
};

/// Builds the evaluator on the planner thread (called again after a panic in the model).
pub type EvaluatorFactory = Box<dyn FnMut() -> Result<Box<dyn Evaluator>, String> + Send>;

/// Where a job's search comes from and goes back to (the episode's session).
pub trait SearchSlot: Send + Sync {
    /// Puts the search back and frees the episode for the next Act. `decided` is Some(actions
    /// the client will execute) when a decision was delivered; returns the episode's decision
    /// count.
    fn put_back(&self, search: EpisodeSearch, decided: Option<usize>) -> u64;
}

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
    /// Merged forward passes this search took part in, and their rows.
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
    margin_ns: Arc<AtomicU64>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Executor {
    /// Starts the planner thread.
    pub fn start(factory: EvaluatorFactory, spec: ModelSpec, cfg: ExecutorConfig) -> Executor {
        let (tx, rx) = mpsc::sync_channel(cfg.queue_capacity.max(1) as usize);
        let (state_tx, state) = watch::channel(ExecState::Starting);
        let margin_ns = Arc::new(AtomicU64::new(
            (cfg.min_margin_ms.max(0.0) * 1e6) as u64 + 1_000_000,
        ));
        let margin = margin_ns.clone();
        let thread = std::thread::Builder::new()
            .name("lmap-planner".into())
            .spawn(move || thread_main(factory, spec, cfg, rx, state_tx, margin))
            .ok();
        if thread.is_none() {
            tracing::error!("could not spawn the planner thread");
        }
        Executor {
            tx,
            state,
            margin_ns,
            thread: Mutex::new(thread),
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

    /// The current learned deadline safety margin.
    pub fn margin(&self) -> Duration {
        Duration::from_nanos(self.margin_ns.load(Ordering::Relaxed))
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

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".to_string()
    }
}

fn thread_main(
    mut factory: EvaluatorFactory,
    spec: ModelSpec,
    cfg: ExecutorConfig,
    rx: mpsc::Receiver<Msg>,
    state: watch::Sender<ExecState>,
    margin: Arc<AtomicU64>,
) {
    let mut first = true;
    let mut margins = MarginLearner::new(cfg.min_margin_ms, margin);
    loop {
        let built = catch_unwind(AssertUnwindSafe(&mut factory));
        let mut evaluator = match built {
            Ok(Ok(e)) => e,
            Ok(Err(e)) => {
                fail_all(&rx, &state, e);
                return;
            }
            Err(p) => {
                fail_all(
                    &rx,
                    &state,
                    format!("evaluator panicked: {}", panic_message(&*p)),
                );
                return;
            }
        };
        if first {
            if cfg.warmup {
                match warmup(evaluator.as_mut(), &spec, &cfg) {
                    Ok(t) => margins.seed(t),
                    Err(e) => {
                        fail_all(&rx, &state, format!("warm-up failed: {e}"));
                        return;
                    }
                }
            }
            let _ = state.send(ExecState::Ready);
            first = false;
        }
        let mut lp = Loop {
            cfg: cfg.clone(),
            spec,
            active: Vec::new(),
            margins: &mut margins,
            rebuild: false,
        };
        match catch_unwind(AssertUnwindSafe(|| lp.run(&rx, evaluator.as_mut()))) {
            Ok(true) => return,
            Ok(false) => {
                tracing::warn!("rebuilding the evaluator after a panic in the model");
                metrics::counter!(m::EXECUTOR_RESTARTS).increment(1);
            }
            Err(p) => {
                tracing::error!(panic = %panic_message(&*p), "planner loop panicked; restarting");
                metrics::counter!(m::EXECUTOR_RESTARTS).increment(1);
            }
        }
    }
}

/// Answers every queued and future job UNAVAILABLE (the evaluator could not be built).
fn fail_all(rx: &mpsc::Receiver<Msg>, state: &watch::Sender<ExecState>, why: String) {
    tracing::error!(error = %why, "planner thread failed");
    let _ = state.send(ExecState::Failed(why.clone()));
    while let Ok(msg) = rx.recv() {
        match msg {
            Msg::Act(job) => {
                let mut h = Held::new(*job);
                h.fail(ServeError::Unavailable(format!("model unavailable: {why}")));
            }
            Msg::Shutdown => return,
        }
    }
}

/// Batch-size buckets: 1, 2, 4, ... up to `max` (and `max` itself).
pub fn buckets(max: usize) -> Vec<usize> {
    let max = max.max(1);
    let mut v = Vec::new();
    let mut b = 1;
    while b < max {
        v.push(b);
        b *= 2;
    }
    v.push(max);
    v
}

/// One forward pass per request kind and bucket; returns the time of one round (all four kinds)
/// at the largest bucket (the initial deadline margin).
fn warmup(
    ev: &mut dyn Evaluator,
    spec: &ModelSpec,
    cfg: &ExecutorConfig,
) -> Result<Duration, String> {
    let max = if cfg.max_batch_rows == 0 {
        64
    } else {
        cfg.max_batch_rows as usize
    };
    let t0 = Instant::now();
    let mut round = Duration::ZERO;
    for b in buckets(max) {
        let states = vec![0.0f32; b * spec.obs_dim];
        let codes = vec![0u32; b];
        let reqs = [
            ModelRequest::CodeProbs {
                states: states.clone(),
            },
            ModelRequest::OutcomeProbs {
                states: states.clone(),
                codes: codes.clone(),
            },
            ModelRequest::Decode {
                states: states.clone(),
                codes: codes.clone(),
                outcomes: None,
            },
            ModelRequest::Decode {
                states,
                codes: codes.clone(),
                outcomes: Some(codes),
            },
        ];
        let t = Instant::now();
        for r in &reqs {
            ev.evaluate(r).map_err(|e| e.to_string())?;
        }
        // Until searches report overshoots, the margin is two rounds of the largest bucket.
        round = t.elapsed();
    }
    tracing::info!(seconds = t0.elapsed().as_secs_f64(), buckets = ?buckets(max), "warm-up done");
    Ok(round)
}

/// The learned safety margin: p95 of recent overshoots past the soft deadline, plus a floor.
struct MarginLearner {
    floor: Duration,
    recent: VecDeque<Duration>,
    out: Arc<AtomicU64>,
}

impl MarginLearner {
    fn new(min_margin_ms: f64, out: Arc<AtomicU64>) -> Self {
        MarginLearner {
            floor: Duration::from_secs_f64(min_margin_ms.max(0.0) / 1e3),
            recent: VecDeque::new(),
            out,
        }
    }

    fn seed(&mut self, round: Duration) {
        // Until searches report overshoots: two model rounds of the largest shape.
        self.recent.push_back(round * 2);
        self.publish();
    }

    fn record(&mut self, overshoot: Duration) {
        if self.recent.len() >= 128 {
            self.recent.pop_front();
        }
        self.recent.push_back(overshoot);
        self.publish();
    }

    fn current(&self) -> Duration {
        Duration::from_nanos(self.out.load(Ordering::Relaxed))
    }

    fn publish(&self) {
        let mut v: Vec<Duration> = self.recent.iter().copied().collect();
        v.sort();
        let p95 = v
            .get(((v.len() as f64) * 0.95) as usize)
            .or(v.last())
            .copied()
            .unwrap_or_default();
        let margin = self.floor + p95;
        self.out.store(margin.as_nanos() as u64, Ordering::Relaxed);
        metrics::gauge!(m::DEADLINE_MARGIN).set(margin.as_secs_f64());
    }
}

/// A job plus the guard that puts its search back, whatever happens.
struct Held {
    job: Option<ActJob>,
    started: Option<Instant>,
    soft: Instant,
    pending: Option<ModelRequest>,
    /// Rows of `pending` already evaluated, and their responses in order.
    done_rows: usize,
    parts: Vec<ModelResponse>,
    batches: u32,
    max_rows: u32,
    rows: u64,
}

impl Held {
    fn new(job: ActJob) -> Self {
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

    fn deadline(&self) -> Instant {
        self.job.as_ref().map_or_else(Instant::now, |j| j.deadline)
    }

    fn cancelled(&self) -> bool {
        self.job.as_ref().is_none_or(|j| j.reply.is_closed())
    }

    /// Aborts the decision, puts the search back, answers `err`.
    fn fail(&mut self, err: ServeError) {
        if let Some(mut job) = self.job.take() {
            job.search.abort_decision();
            let _ = job.slot.put_back(job.search, None);
            let _ = job.reply.send(Err(err));
        }
    }

    /// Puts the search back and answers with the decision.
    fn finish(&mut self, decision: Decision, hard_cut: bool) -> Option<ActOutcome> {
        let mut job = self.job.take()?;
        if hard_cut {
            job.search.abort_decision();
        }
        let now = Instant::now();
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

fn planner_error(e: PlannerError) -> ServeError {
    match e {
        PlannerError::Input { field, reason } => ServeError::invalid(field, reason),
        PlannerError::Config { field, reason } => {
            ServeError::invalid(format!("overrides.{field}"), reason)
        }
        other => ServeError::Internal(other.to_string()),
    }
}

enum Step {
    Pending(ModelRequest),
    Done(Decision),
    Failed(ServeError),
}

fn step(h: &mut Held, resp: Option<ModelResponse>) -> Step {
    let Some(job) = h.job.as_mut() else {
        return Step::Failed(ServeError::Internal("job already finished".into()));
    };
    let _e = job.span.enter();
    match catch_unwind(AssertUnwindSafe(|| job.search.poll(resp))) {
        Ok(Ok(Poll::NeedModel(r))) => Step::Pending(r),
        Ok(Ok(Poll::Done(d))) => Step::Done(d),
        Ok(Err(e)) => Step::Failed(planner_error(e)),
        Err(p) => {
            let msg = panic_message(&*p);
            tracing::error!(panic = %msg, "panic in the search");
            metrics::counter!(m::PANICS, "where" => "search").increment(1);
            Step::Failed(ServeError::Internal(format!("search panicked: {msg}")))
        }
    }
}

fn kind_label(k: RequestKind) -> &'static str {
    match k {
        RequestKind::CodeProbs => "code_probs",
        RequestKind::OutcomeProbs => "outcome_probs",
        RequestKind::DecodeOne => "decode_one",
        RequestKind::DecodeTwo => "decode_two",
    }
}

fn model_label(k: RequestKind) -> &'static str {
    match k {
        RequestKind::CodeProbs | RequestKind::OutcomeProbs => "prior",
        RequestKind::DecodeOne | RequestKind::DecodeTwo => "vqvae",
    }
}

struct Loop<'a> {
    cfg: ExecutorConfig,
    spec: ModelSpec,
    active: Vec<Held>,
    margins: &'a mut MarginLearner,
    /// A forward pass panicked: rebuild the evaluator.
    rebuild: bool,
}

impl Loop<'_> {
    /// Runs until shutdown (true) or until the evaluator must be rebuilt (false).
    fn run(&mut self, rx: &mpsc::Receiver<Msg>, ev: &mut dyn Evaluator) -> bool {
        let batching = self.cfg.max_batch_rows > 0;
        let max_wait = Duration::from_micros(self.cfg.max_wait_us);
        loop {
            let mut shutdown = false;
            if self.active.is_empty() {
                match rx.recv() {
                    Ok(Msg::Act(j)) => self.start(*j),
                    Ok(Msg::Shutdown) | Err(_) => return true,
                }
            }
            loop {
                match rx.try_recv() {
                    Ok(Msg::Act(j)) => self.start(*j),
                    Ok(Msg::Shutdown) => {
                        shutdown = true;
                        break;
                    }
                    Err(_) => break,
                }
            }
            if batching && !max_wait.is_zero() && !shutdown {
                let until = Instant::now() + max_wait;
                while self.fullest_group() < self.cfg.max_batch_rows as usize {
                    let now = Instant::now();
                    if now >= until {
                        break;
                    }
                    match rx.recv_timeout(until - now) {
                        Ok(Msg::Act(j)) => self.start(*j),
                        Ok(Msg::Shutdown) => {
                            shutdown = true;
                            break;
                        }
                        Err(RecvTimeoutError::Timeout) => break,
                        Err(RecvTimeoutError::Disconnected) => {
                            shutdown = true;
                            break;
                        }
                    }
                }
            }
            metrics::gauge!(m::ACTIVE_SEARCHES).set(self.active.len() as f64);
            self.sweep();
            if !self.active.is_empty() {
                self.run_batches(ev);
            }
            if self.rebuild {
                return false;
            }
            if shutdown {
                // Finish what is in flight, then stop.
                while !self.active.is_empty() && !self.rebuild {
                    self.sweep();
                    self.run_batches(ev);
                }
                return true;
            }
        }
    }

    /// Rows of the largest group of pending requests of one kind.
    fn fullest_group(&self) -> usize {
        let mut rows: BTreeMap<RequestKind, usize> = BTreeMap::new();
        for h in &self.active {
            if let Some(r) = &h.pending {
                *rows.entry(r.kind()).or_default() += r.rows(self.spec.obs_dim) - h.done_rows;
            }
        }
        rows.values().copied().max().unwrap_or(0)
    }

    fn start(&mut self, job: ActJob) {
        let mut h = Held::new(job);
        if h.cancelled() {
            metrics::counter!(m::CANCELLED, "stage" => "queued").increment(1);
            return; // Drop puts the search back.
        }
        let now = Instant::now();
        metrics::histogram!(m::QUEUE_SECONDS).record(
            now.saturating_duration_since(h.job.as_ref().map_or(now, |j| j.arrived))
                .as_secs_f64(),
        );
        // The margin never takes more than half of the call's budget.
        let deadline = h.deadline();
        let budget = h.job.as_ref().map_or(Duration::ZERO, |j| {
            deadline.saturating_duration_since(j.arrived)
        });
        let margin = self.margins.current().min(budget / 2);
        h.soft = deadline.checked_sub(margin).unwrap_or(now).max(now);
        h.started = Some(now);
        let soft = h.soft;
        let begun = {
            let Some(job) = h.job.as_mut() else { return };
            let _e = job.span.enter();
            let (obs, cap, executed) = (
                std::mem::take(&mut job.obs),
                job.iteration_cap,
                job.executed,
            );
            catch_unwind(AssertUnwindSafe(|| {
                job.search.begin_decision(&obs, Some(soft), cap, executed)
            }))
        };
        match begun {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return h.fail(planner_error(e)),
            Err(p) => {
                metrics::counter!(m::PANICS, "where" => "search").increment(1);
                return h.fail(ServeError::Internal(format!(
                    "search panicked: {}",
                    panic_message(&*p)
                )));
            }
        }
        match step(&mut h, None) {
            Step::Pending(r) => {
                h.pending = Some(r);
                self.active.push(h);
            }
            Step::Done(d) => self.done(h, d, false),
            Step::Failed(e) => h.fail(e),
        }
    }

    /// Drops cancelled jobs and cuts those past their hard deadline.
    fn sweep(&mut self) {
        let now = Instant::now();
        let mut i = 0;
        while i < self.active.len() {
            if self.active[i].cancelled() {
                let h = self.active.swap_remove(i);
                metrics::counter!(m::CANCELLED, "stage" => "search").increment(1);
                drop(h); // aborts the decision, puts the search back
                continue;
            }
            if now >= self.active[i].deadline() {
                let mut h = self.active.swap_remove(i);
                let best = h.job.as_ref().and_then(|j| j.search.best_so_far());
                match best {
                    Some(mut d) => {
                        d.stats.budget_cut = true;
                        self.done(h, d, true);
                    }
                    None => {
                        metrics::counter!(m::DEADLINE_OVERRUNS, "outcome" => "no_decision")
                            .increment(1);
                        let ms = h
                            .job
                            .as_ref()
                            .map(|j| {
                                j.deadline
                                    .saturating_duration_since(j.arrived)
                                    .as_secs_f64()
                                    * 1e3
                            })
                            .unwrap_or_default();
                        h.fail(ServeError::Deadline(ms));
                    }
                }
                continue;
            }
            i += 1;
        }
    }

    fn done(&mut self, mut h: Held, d: Decision, hard_cut: bool) {
        let now = Instant::now();
        let (soft, hard) = (h.soft, h.deadline());
        // Only searches that iterated past the (mandatory) root expansion tell how far a search
        // runs past its soft deadline; a root-only search would feed its root time back into the
        // margin and keep it high.
        if d.stats.budget_cut && !hard_cut && d.stats.iterations >= 2 {
            self.margins.record(now.saturating_duration_since(soft));
        }
        if hard_cut {
            metrics::counter!(m::DEADLINE_OVERRUNS, "outcome" => "cut").increment(1);
        } else if now > hard {
            metrics::counter!(m::DEADLINE_OVERRUNS, "outcome" => "late").increment(1);
        }
        let slack = if hard >= now {
            hard.duration_since(now).as_secs_f64()
        } else {
            -now.duration_since(hard).as_secs_f64()
        };
        metrics::histogram!(m::BUDGET_SLACK).record(slack);
        let s = &d.stats;
        metrics::histogram!(m::ITERATIONS).record(s.iterations as f64);
        metrics::histogram!(m::TREE_NODES).record(s.nodes as f64);
        metrics::histogram!(m::REUSED_NODES).record(s.reused_nodes as f64);
        metrics::counter!(m::DECISIONS, "rerooted" => if s.rerooted { "true" } else { "false" }, "budget_cut" => if s.budget_cut { "true" } else { "false" }).increment(1);
        if let Some(out) = h.finish(d, hard_cut) {
            metrics::histogram!(m::SEARCH_SECONDS).record(out.search.as_secs_f64());
        }
    }

    /// One merged forward pass per kind (earliest deadline first, at most max rows), then polls
    /// every search that got its rows.
    fn run_batches(&mut self, ev: &mut dyn Evaluator) {
        let o = self.spec.obs_dim;
        let mut by_kind: BTreeMap<RequestKind, Vec<usize>> = BTreeMap::new();
        for (i, h) in self.active.iter().enumerate() {
            if let Some(r) = &h.pending {
                by_kind.entry(r.kind()).or_default().push(i);
            }
        }
        let max_rows = self.cfg.max_batch_rows as usize;
        // (active index, response) pairs to deliver.
        let mut deliveries: Vec<(usize, Result<ModelResponse, ServeError>)> = Vec::new();
        for (kind, mut idx) in by_kind {
            idx.sort_by_key(|&i| self.active[i].deadline());
            // (active index, row range of its pending request) in this pass.
            let mut group: Vec<(usize, std::ops::Range<usize>)> = Vec::new();
            if max_rows == 0 {
                // No batching: the earliest request alone, whole.
                if let Some(&i) = idx.first() {
                    let r = self.active[i].pending.as_ref().map_or(0, |p| p.rows(o));
                    group.push((i, 0..r));
                }
            } else {
                let mut room = max_rows;
                for i in idx {
                    if room == 0 {
                        break;
                    }
                    let h = &self.active[i];
                    let r = h.pending.as_ref().map_or(0, |p| p.rows(o));
                    let take = (r - h.done_rows).min(room);
                    room -= take;
                    group.push((i, h.done_rows..h.done_rows + take));
                }
            }
            let parts: Vec<ModelRequest> = group
                .iter()
                .filter_map(|(i, range)| {
                    let p = self.active[*i].pending.as_ref()?;
                    Some(if range.start == 0 && range.end == p.rows(o) {
                        p.clone()
                    } else {
                        p.slice(o, range.clone())
                    })
                })
                .collect();
            let rows: Vec<usize> = group.iter().map(|(_, r)| r.len()).collect();
            let total: usize = rows.iter().sum();
            let result = self.forward(ev, kind, &parts, total);
            match result.and_then(|r| {
                r.split(&self.spec, &rows)
                    .map_err(|e| ServeError::Internal(e.to_string()))
            }) {
                Ok(split) => {
                    for ((i, range), part) in group.iter().zip(split) {
                        let h = &mut self.active[*i];
                        h.batches += 1;
                        h.max_rows = h.max_rows.max(total as u32);
                        h.rows += total as u64;
                        h.done_rows = range.end;
                        h.parts.push(part);
                        let complete = h.pending.as_ref().is_some_and(|p| h.done_rows >= p.rows(o));
                        if complete {
                            h.pending = None;
                            h.done_rows = 0;
                            let parts = std::mem::take(&mut h.parts);
                            let whole = if parts.len() == 1 {
                                parts
                                    .into_iter()
                                    .next()
                                    .ok_or_else(|| ServeError::Internal("no response".into()))
                            } else {
                                ModelResponse::concat(parts)
                                    .map_err(|e| ServeError::Internal(e.to_string()))
                            };
                            deliveries.push((*i, whole));
                        }
                    }
                }
                Err(e) => {
                    for (i, _) in &group {
                        let h = &mut self.active[*i];
                        h.pending = None;
                        h.done_rows = 0;
                        h.parts.clear();
                        deliveries.push((*i, Err(e.clone())));
                    }
                }
            }
        }
        // Deliver, highest index first so that swap_remove keeps the other indices valid.
        deliveries.sort_by_key(|(i, _)| std::cmp::Reverse(*i));
        for (i, resp) in deliveries {
            match resp {
                Err(e) => {
                    let mut h = self.active.swap_remove(i);
                    h.fail(e);
                }
                Ok(part) => match step(&mut self.active[i], Some(part)) {
                    Step::Pending(r) => self.active[i].pending = Some(r),
                    Step::Done(d) => {
                        let h = self.active.swap_remove(i);
                        self.done(h, d, false);
                    }
                    Step::Failed(e) => {
                        let mut h = self.active.swap_remove(i);
                        h.fail(e);
                    }
                },
            }
        }
    }

    fn forward(
        &mut self,
        ev: &mut dyn Evaluator,
        kind: RequestKind,
        parts: &[ModelRequest],
        total: usize,
    ) -> Result<ModelResponse, ServeError> {
        let merged = if parts.len() == 1 {
            parts[0].clone()
        } else {
            ModelRequest::concat(parts).map_err(|e| ServeError::Internal(e.to_string()))?
        };
        let t = Instant::now();
        let r = catch_unwind(AssertUnwindSafe(|| ev.evaluate(&merged)));
        let secs = t.elapsed().as_secs_f64();
        let (model, kl) = (model_label(kind), kind_label(kind));
        metrics::histogram!(m::FORWARD_SECONDS, "model" => model, "kind" => kl).record(secs);
        metrics::histogram!(m::BATCH_ROWS, "model" => model, "kind" => kl).record(total as f64);
        metrics::histogram!(m::BATCH_REQUESTS, "model" => model, "kind" => kl)
            .record(parts.len() as f64);
        tracing::trace!(
            kind = kl,
            rows = total,
            requests = parts.len(),
            seconds = secs,
            "forward pass"
        );
        match r {
            Ok(Ok(resp)) => Ok(resp),
            Ok(Err(e)) => {
                metrics::counter!(m::MODEL_ERRORS, "model" => model, "kind" => kl).increment(1);
                Err(ServeError::Internal(e.to_string()))
            }
            Err(p) => {
                let msg = panic_message(&*p);
                tracing::error!(panic = %msg, kind = kl, "panic in the model");
                metrics::counter!(m::PANICS, "where" => "model").increment(1);
                self.rebuild = true;
                Err(ServeError::Internal(format!("model panicked: {msg}")))
            }
        }
    }
}

impl Drop for Loop<'_> {
    fn drop(&mut self) {
        // On rebuild, the jobs in flight are answered INTERNAL (their searches go back).
        for mut h in self.active.drain(..) {
            h.fail(ServeError::Internal("the planner thread restarted".into()));
        }
    }
}
