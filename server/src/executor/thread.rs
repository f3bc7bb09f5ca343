//! A planner thread: its supervision (build the evaluator, warm up, run the loop, rebuild
//! after a panic) and the loop itself. Each thread of the pool runs its own, over its own
//! episodes; the metrics where a thread's view matters carry its index as `thread`.
//!
//! Each loop: take new jobs (waiting at most `max_wait_us` for more while the fullest kind
//! has fewer than `max_batch_rows` rows and an episode seen within the last second has no
//! decision in flight, so a lone episode never waits for requests that cannot come), start
//! them, drop the jobs whose caller went away (the decision is aborted and the search goes back
//! to its session), cut those past their hard deadline (best decision so far, or
//! DEADLINE_EXCEEDED when the root is not expanded yet) and answer early those whose pending
//! rows cannot be evaluated before it (best decision so far; a search whose root would come
//! too late falls back to the prior's answer), then run the forward passes that [`plan_batches`] plans for the pending requests and
//! hand each search its rows; a search whose request was served in slices gets the whole
//! response once its last slice is in.
//!
//! Panics: every `poll` and every forward pass runs under `catch_unwind`; a panic fails only the
//! requests involved (INTERNAL), and after a panic in the model the evaluator is rebuilt. If
//! the loop itself panics, the thread rebuilds the evaluator and starts over; in-flight jobs
//! are dropped, which puts their searches back and answers their callers INTERNAL.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use lmap_planner::{
    Clock, Decision, Evaluator, ModelRequest, ModelResponse, ModelSpec, RequestKind,
};

use super::batching::{fullest_kind_rows, plan_batches, Pending};
use super::cost::RowCosts;
use super::job::{panic_message, Held, Step};
use super::margin::MarginLearner;
use super::{ActJob, EvaluatorFactory, ExecState, Msg, Reporter};
use crate::config::ExecutorConfig;
use crate::error::ServeError;
use crate::metrics as m;

/// The body of planner thread number `thread`.
// The served model and thread labels, the model, the config, the queue and the clock are all
// the thread's own: bundling them would only rename them.
#[allow(clippy::too_many_arguments)]
pub(super) fn thread_main(
    model: String,
    thread: usize,
    factory: EvaluatorFactory,
    spec: ModelSpec,
    cfg: ExecutorConfig,
    rx: mpsc::Receiver<Msg>,
    state: Reporter,
    clock: Arc<dyn Clock>,
) {
    let mut first = true;
    let label = thread.to_string();
    let mut margins = MarginLearner::new(cfg.min_margin_ms, model.clone(), label.clone());
    let depth = super::queue_depth_gauge(&model, &label);
    loop {
        let built = catch_unwind(AssertUnwindSafe(|| factory(thread)));
        let mut evaluator = match built {
            Ok(Ok(e)) => e,
            Ok(Err(e)) => return fail_all(&rx, &state, &depth, e),
            Err(p) => {
                let why = format!("evaluator panicked: {}", panic_message(&*p));
                return fail_all(&rx, &state, &depth, why);
            }
        };
        if first {
            if cfg.warmup {
                match warmup(evaluator.as_mut(), &spec, &cfg, clock.as_ref()) {
                    Ok(t) => margins.seed(t),
                    Err(e) => return fail_all(&rx, &state, &depth, format!("warm-up failed: {e}")),
                }
            }
            state.send(ExecState::Ready);
            first = false;
        }
        let mut lp = Loop {
            cfg: cfg.clone(),
            spec,
            active: Vec::new(),
            margins: &mut margins,
            rebuild: false,
            clock: clock.clone(),
            recent: HashMap::new(),
            costs: RowCosts::default(),
            loop_secs: None,
            thread: label.clone(),
            model: model.clone(),
            recent_loops: Default::default(),
            queue_depth: depth.clone(),
            loop_seconds: metrics::histogram!(m::LOOP_SECONDS, "model" => model.clone(), "thread" => label.clone()),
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
fn fail_all(rx: &mpsc::Receiver<Msg>, state: &Reporter, depth: &metrics::Gauge, why: String) {
    tracing::error!(error = %why, "planner thread failed");
    state.send(ExecState::Failed(why.clone()));
    while let Ok(msg) = rx.recv() {
        match msg {
            Msg::Act(job) => {
                depth.decrement(1.0);
                let mut h = Held::new(*job);
                h.fail(ServeError::Unavailable(format!("model unavailable: {why}")));
            }
            Msg::Shutdown => return,
        }
    }
}

/// Batch-size buckets: 1, 2, 4, ... up to `max` (and `max` itself).
fn buckets(max: usize) -> Vec<usize> {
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
    clock: &dyn Clock,
) -> Result<Duration, String> {
    let max = if cfg.max_batch_rows == 0 {
        64
    } else {
        cfg.max_batch_rows as usize
    };
    // Timed on the executor's clock, like the deadlines the margin it seeds is for.
    let t0 = clock.now();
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
                with_spread: false,
            },
            ModelRequest::Decode {
                states,
                codes: codes.clone(),
                outcomes: Some(codes),
                with_spread: false,
            },
        ];
        let t = clock.now();
        for r in &reqs {
            ev.evaluate(r).map_err(|e| e.to_string())?;
        }
        round = clock.now().saturating_duration_since(t);
    }
    let seconds = clock.now().saturating_duration_since(t0).as_secs_f64();
    tracing::info!(seconds, buckets = ?buckets(max), "warm-up done");
    Ok(round)
}

fn kind_label(k: RequestKind) -> &'static str {
    match k {
        RequestKind::CodeProbs => "code_probs",
        RequestKind::OutcomeProbs => "outcome_probs",
        RequestKind::DecodeOne => "decode_one",
        RequestKind::DecodeTwo => "decode_two",
    }
}

fn network_label(k: RequestKind) -> &'static str {
    match k {
        RequestKind::CodeProbs | RequestKind::OutcomeProbs => "prior",
        RequestKind::DecodeOne | RequestKind::DecodeTwo => "vqvae",
    }
}

/// The loop of one evaluator's life.
struct Loop<'a> {
    cfg: ExecutorConfig,
    spec: ModelSpec,
    active: Vec<Held>,
    margins: &'a mut MarginLearner,
    /// A forward pass panicked: rebuild the evaluator.
    rebuild: bool,
    /// Deadlines and pass times are read here (tests drive a manual clock; the batch wait is
    /// always real time).
    clock: Arc<dyn Clock>,
    /// The episodes (by session) that started a decision within [`RECENT`], and when.
    recent: HashMap<usize, Instant>,
    /// What a forward pass costs per row, from the passes run.
    costs: RowCosts,
    /// Running mean of one loop's passes, seconds (None before the first).
    loop_secs: Option<f64>,
    /// The `thread` label of this thread's metrics.
    thread: String,
    /// The `model` label of this thread's metrics: the served model's name.
    model: String,
    /// The last [`LOOP_WINDOW`] loops' times, seconds: an early answer or a fallback must come
    /// before the slow loops too, so both are judged at their 90th percentile.
    recent_loops: std::collections::VecDeque<f64>,
    /// This thread's `lmap_planner_queue_depth`, lowered as each job is taken.
    queue_depth: metrics::Gauge,
    /// This thread's `lmap_planner_loop_seconds`.
    loop_seconds: metrics::Histogram,
}

/// Loops in [`Loop::recent_loops`].
const LOOP_WINDOW: usize = 64;

/// Loops timed before their 90th percentile counts (then at most one of every ten may stall).
const PERCENTILE_LOOPS: usize = 16;

/// Weight of the newest loop in [`Loop::loop_secs`].
const LOOP_ALPHA: f64 = 0.1;

/// Why a decision ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cut {
    /// The search finished (iteration cap, soft deadline, node budget).
    No,
    /// Its pending request could not finish before the hard deadline: answered early.
    Doomed,
    /// The hard deadline came first.
    Deadline,
}

/// A decision ended early (and why), or the error to answer.
type Answer = Result<(Decision, Cut), ServeError>;

/// How long an episode counts as one that may ask again soon.
const RECENT: Duration = Duration::from_secs(1);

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
            self.forget_quiet_episodes();
            // Waiting pays only when another episode may ask soon: one seen lately that has no
            // decision in flight. A lone episode's next request comes after this decision.
            let others_expected = self.others_expected();
            if batching && !max_wait.is_zero() && !shutdown && others_expected {
                let until = Instant::now() + max_wait;
                while fullest_kind_rows(&self.pending().1) < self.cfg.max_batch_rows as usize {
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
            metrics::gauge!(m::ACTIVE_SEARCHES, "model" => self.model.clone(), "thread" => self.thread.clone())
                .set(self.active.len() as f64);
            self.sweep();
            if !self.active.is_empty() {
                let t = self.clock.now();
                self.run_batches(ev);
                let secs = self.clock.now().saturating_duration_since(t).as_secs_f64();
                self.loop_seconds.record(secs);
                self.loop_secs = Some(match self.loop_secs {
                    None => secs,
                    Some(m) => m + LOOP_ALPHA * (secs - m),
                });
                if self.recent_loops.len() == LOOP_WINDOW {
                    self.recent_loops.pop_front();
                }
                self.recent_loops.push_back(secs);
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

    /// Another episode may ask soon: one seen within [`RECENT`] has no decision in flight.
    fn others_expected(&self) -> bool {
        self.recent.len() > self.active.len()
    }

    /// The row limit of a pass: the configured one, except for a lone search that nobody else
    /// may join (one decision in flight, no other episode seen lately), whose requests go whole
    /// as without batching: cutting them at the limit only adds passes (a single episode with
    /// batching on ran at 0.82x its throughput with batching off; lmap-load, hopper-mod, AMD
    /// EPYC). 0: no limit, one request per kind per pass.
    fn pass_rows(&self) -> usize {
        if self.active.len() == 1 && !self.others_expected() {
            0
        } else {
            self.cfg.max_batch_rows as usize
        }
    }

    /// The pending requests as batching sees them, with the index in `active` of each.
    fn pending(&self) -> (Vec<usize>, Vec<Pending>) {
        let o = self.spec.obs_dim;
        let now = self.clock.now();
        let finish_at = |kind, rows| now + self.costs.time(kind, rows);
        self.active
            .iter()
            .enumerate()
            .filter_map(|(i, h)| h.batching_view(o, finish_at).map(|p| (i, p)))
            .unzip()
    }

    /// Drops the episodes not seen within [`RECENT`].
    fn forget_quiet_episodes(&mut self) {
        let now = self.clock.now();
        self.recent
            .retain(|_, seen| now.saturating_duration_since(*seen) < RECENT);
    }

    fn start(&mut self, job: ActJob) {
        self.queue_depth.decrement(1.0);
        // The session's address identifies the episode while it lives.
        let episode = Arc::as_ptr(&job.slot) as *const () as usize;
        self.recent.insert(episode, self.clock.now());
        let mut h = Held::new(job);
        if h.cancelled() {
            metrics::counter!(m::CANCELLED, "stage" => "queued").increment(1);
            return; // Drop puts the search back.
        }
        let now = self.clock.now();
        let arrived = h.job().map_or(now, |j| j.arrived);
        metrics::histogram!(m::QUEUE_SECONDS, "model" => self.model.clone())
            .record(now.saturating_duration_since(arrived).as_secs_f64());
        // The margin never takes more than half of the call's budget.
        let deadline = h.deadline();
        let budget = deadline.saturating_duration_since(arrived);
        let margin = self.margins.current().min(budget / 2);
        h.soft = deadline.checked_sub(margin).unwrap_or(now).max(now);
        h.started = Some(now);
        let soft = h.soft;
        let begun = {
            let Some(job) = h.job_mut() else { return };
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
            Ok(Err(e)) => return h.fail(e.into()),
            Err(p) => {
                metrics::counter!(m::PANICS, "where" => "search").increment(1);
                return h.fail(ServeError::Internal(format!(
                    "search panicked: {}",
                    panic_message(&*p)
                )));
            }
        }
        match h.step(None) {
            Step::Pending(r) => {
                h.pending = Some(r);
                self.active.push(h);
            }
            Step::Done(d) => self.done(h, d, Cut::No),
            Step::Failed(e) => h.fail(e),
        }
    }

    /// Drops cancelled jobs, cuts those past their hard deadline, and answers now those that
    /// cannot be served before it ([`Loop::answer_the_unreachable`]).
    fn sweep(&mut self) {
        let now = self.clock.now();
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
                match h.job().and_then(|j| j.search.best_so_far()) {
                    Some(mut d) => {
                        d.stats.budget_cut = true;
                        self.done(h, d, Cut::Deadline);
                    }
                    None => {
                        metrics::counter!(m::DEADLINE_OVERRUNS, "model" => self.model.clone(), "outcome" => "no_decision")
                            .increment(1);
                        let ms = h
                            .job()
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
        self.answer_the_unreachable(now);
    }

    /// Answers now, with their best decision so far, the searches whose pending request cannot
    /// be served before their hard deadline: the rows that go before it in the passes (by
    /// priority and deadline, the same kind) and its own take that many loops, each at the
    /// recent loops' 90th percentile on a shared thread (at their mean for a lone search). The
    /// decision would be the same at the deadline; now, it is on time and its rows go to
    /// searches that can still use them. (Judged at the mean loop, 5 % of the decisions of 64
    /// episodes on two threads were late on the server: loops vary with the kinds pending, and
    /// the deadline falls in the long ones; lmap-load, AMD EPYC.) A search
    /// without an answer yet whose root would not be expanded a loop before its deadline (its
    /// pending request, then one loop per call left, counted the same way), on a thread it
    /// shares, falls back to the prior's answer, two one-row calls, instead of answering
    /// DEADLINE_EXCEEDED at the deadline. Nothing is judged before a loop is timed (a warm-up
    /// round at the largest batch is no loop time: it made a lone episode fall back).
    fn answer_the_unreachable(&mut self, now: Instant) {
        let Some(loop_secs) = self.loop_secs else {
            return;
        };
        let slow_secs = self.slow_loop_secs().max(loop_secs);
        let loops = |n: usize| Duration::from_secs_f64((n as f64 * loop_secs).min(1e6));
        let slow_loops = |n: usize| Duration::from_secs_f64((n as f64 * slow_secs).min(1e6));
        let (ids, wants) = self.pending();
        let max_rows = self.pass_rows();
        let mut order: Vec<usize> = (0..wants.len()).collect();
        order.sort_by_key(|&k| (wants[k].kind, wants[k].priority, wants[k].deadline));
        let (mut early, mut fall_back) = (Vec::new(), Vec::new());
        // Alone, a search's loops are its own calls: the recent loop times (its own big levels
        // and rounds among them) say nothing of its root's next, small calls, and no other
        // search would get the rows it gives up. So a lone search is judged at the mean loop and
        // never falls back (at the slow loops, a lone 500 ms decision of the debug build answered
        // after 90 ms with no iteration).
        let shared = self.active.len() > 1;
        let (mut kind, mut rows_ahead, mut ahead) = (None, 0usize, 0usize);
        for &k in &order {
            let p = &wants[k];
            if kind != Some(p.kind) {
                (kind, rows_ahead, ahead) = (Some(p.kind), 0, 0);
            }
            // Without merging, one request per loop; with it, `max_rows` rows per loop.
            let n = if max_rows == 0 {
                ahead + 1
            } else {
                (rows_ahead + p.remaining()).div_ceil(max_rows)
            };
            let Some(search) = self.active[ids[k]].job().map(|j| &j.search) else {
                continue;
            };
            if search.has_answer() {
                let finish = now + if shared { slow_loops(n) } else { loops(n) };
                if finish > p.deadline {
                    early.push(ids[k]); // its rows leave the queue
                    continue;
                }
            } else if shared && search.can_fall_back() {
                // Falling back late is an error, early only a shallower answer.
                let answer = now + slow_loops(n + search.requests_to_answer().saturating_sub(1));
                if answer + slow_loops(1) > p.deadline {
                    fall_back.push(ids[k]); // so do these
                    continue;
                }
            }
            rows_ahead += p.remaining();
            ahead += 1;
        }
        // Answers and failures, removed from `active` from the highest index down.
        let mut finished: Vec<(usize, Answer)> = Vec::new();
        for i in fall_back {
            metrics::counter!(m::FALLBACKS, "model" => self.model.clone()).increment(1);
            match self.active[i].fall_back() {
                Step::Pending(r) => self.active[i].pending = Some(r),
                Step::Done(d) => finished.push((i, Ok((d, Cut::No)))),
                Step::Failed(e) => finished.push((i, Err(e))),
            }
        }
        for i in early {
            if let Some(mut d) = self.active[i].job().and_then(|j| j.search.best_so_far()) {
                d.stats.budget_cut = true;
                finished.push((i, Ok((d, Cut::Doomed))));
            }
        }
        finished.sort_unstable_by_key(|(i, _)| std::cmp::Reverse(*i));
        for (i, outcome) in finished {
            let mut h = self.active.swap_remove(i);
            match outcome {
                Ok((d, cut)) => self.done(h, d, cut),
                Err(e) => h.fail(e),
            }
        }
    }

    /// The 90th percentile of the recent loops' times, seconds, once [`PERCENTILE_LOOPS`] are
    /// timed; before, the slowest of the few (0 before the first). Not the slowest once there
    /// are enough: one stalled loop would make every search answer early for many loops after.
    /// At the start it is the right caution: 64 episodes asking at once after the warm-up, their
    /// first loops each longer than the last, were judged at the mean and 4 of them answered
    /// DEADLINE_EXCEEDED (`server/tests/fairness.rs`, whose schedule is virtual).
    fn slow_loop_secs(&self) -> f64 {
        if self.recent_loops.len() < PERCENTILE_LOOPS {
            return self.recent_loops.iter().copied().fold(0.0, f64::max);
        }
        let mut v: Vec<f64> = self.recent_loops.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        v[(v.len() * 9 / 10).min(v.len() - 1)]
    }

    fn done(&mut self, mut h: Held, d: Decision, cut: Cut) {
        let hard_cut = cut == Cut::Deadline;
        let now = self.clock.now();
        let (soft, hard) = (h.soft, h.deadline());
        // Only searches that iterated past the (mandatory) root expansion tell how far a round
        // in flight runs past the soft deadline (a root-only search would feed its root time back
        // into the margin and keep it high). A cut search ran at least as far as it got, or, cut
        // because its round could not finish, to the hard deadline: leaving the cut ones out
        // would hide exactly the overshoots the margin is for.
        let overshoot = match cut {
            Cut::Doomed => Some(hard.saturating_duration_since(soft)),
            Cut::No | Cut::Deadline if now > soft => Some(now.duration_since(soft)),
            _ => None,
        };
        if let (Some(o), true) = (overshoot, d.stats.iterations >= 2) {
            self.margins.record(o);
        }
        if hard_cut {
            metrics::counter!(m::DEADLINE_OVERRUNS, "model" => self.model.clone(), "outcome" => "cut").increment(1);
        } else if now > hard {
            metrics::counter!(m::DEADLINE_OVERRUNS, "model" => self.model.clone(), "outcome" => "late").increment(1);
        }
        let slack = if hard >= now {
            hard.duration_since(now).as_secs_f64()
        } else {
            -now.duration_since(hard).as_secs_f64()
        };
        metrics::histogram!(m::BUDGET_SLACK).record(slack);
        let s = &d.stats;
        metrics::histogram!(m::ITERATIONS, "model" => self.model.clone())
            .record(s.iterations as f64);
        metrics::histogram!(m::TREE_NODES).record(s.nodes as f64);
        metrics::histogram!(m::REUSED_NODES).record(s.reused_nodes as f64);
        metrics::counter!(m::DECISIONS, "model" => self.model.clone(), "rerooted" => if s.rerooted { "true" } else { "false" }, "budget_cut" => if s.budget_cut { "true" } else { "false" }).increment(1);
        if let Some(out) = h.finish(d, cut != Cut::No, hard_cut, now) {
            metrics::histogram!(m::SEARCH_SECONDS, "model" => self.model.clone())
                .record(out.search.as_secs_f64());
        }
    }

    /// Runs the passes [`plan_batches`] plans for the pending requests, then polls every
    /// search whose request is complete.
    fn run_batches(&mut self, ev: &mut dyn Evaluator) {
        let o = self.spec.obs_dim;
        let (ids, wants) = self.pending();
        let passes = plan_batches(&wants, self.pass_rows());
        // (active index, response) pairs to deliver.
        let mut deliveries: Vec<(usize, Result<ModelResponse, ServeError>)> = Vec::new();
        for pass in passes {
            // (active index, row range of its pending request) in this pass.
            let group: Vec<(usize, std::ops::Range<usize>)> = pass
                .slices
                .iter()
                .map(|s| (ids[s.request], s.rows.clone()))
                .collect();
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
            let total = pass.rows();
            let result = self.forward(ev, pass.kind, &parts, total);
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
                Ok(part) => match self.active[i].step(Some(part)) {
                    Step::Pending(r) => self.active[i].pending = Some(r),
                    Step::Done(d) => {
                        let h = self.active.swap_remove(i);
                        self.done(h, d, Cut::No);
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
        let t = self.clock.now();
        let r = catch_unwind(AssertUnwindSafe(|| ev.evaluate(&merged)));
        let secs = self.clock.now().saturating_duration_since(t).as_secs_f64();
        self.costs.record(kind, secs, total);
        let (network, kl) = (network_label(kind), kind_label(kind));
        let (model, thread) = (self.model.clone(), self.thread.clone());
        metrics::histogram!(m::FORWARD_SECONDS, "model" => model.clone(), "network" => network, "kind" => kl).record(secs);
        metrics::histogram!(m::BATCH_ROWS, "model" => model.clone(), "network" => network, "kind" => kl, "thread" => thread)
            .record(total as f64);
        metrics::histogram!(m::BATCH_REQUESTS, "model" => model.clone(), "network" => network, "kind" => kl)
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
                metrics::counter!(m::MODEL_ERRORS, "model" => model, "network" => network, "kind" => kl).increment(1);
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

#[cfg(test)]
mod tests {
    #[test]
    fn warm_up_buckets_double_up_to_the_row_limit() {
        assert_eq!(super::buckets(1), vec![1]);
        assert_eq!(super::buckets(6), vec![1, 2, 4, 6]);
        assert_eq!(super::buckets(64), vec![1, 2, 4, 8, 16, 32, 64]);
    }
}
