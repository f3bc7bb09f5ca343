//! Heavy requests do not starve the other episodes, on the real planner thread with a manual
//! clock. Everything is virtual, so the debug and the release build see the same schedule on
//! any machine: the fake model advances the clock by a cost per pass and per row; the warm-up
//! that seeds the deadline margin is timed on that clock; and each episode asks again from the
//! planner thread itself, at the instant its search is put back (back to back, as a client on a
//! fast environment), so no real thread's speed decides when a request arrives. (When episodes
//! were threads of their own, a release build failed 6 of 6 runs on a quiet machine: its fast
//! planner thread ran passes before the episodes had asked again.)
//!
//! Sixteen normal episodes (the server's default planner, 100 ms budget, 100 iterations) and
//! three heavy ones (every code at every state, 64 outcomes, a long budget) call Act back to
//! back, overloading the thread several times over. Every normal decision must be answered (none
//! DEADLINE_EXCEEDED), fewer than 1 % of them past their deadline once the start has settled, and
//! with a search past the root at least 60 % of the time (a decision whose round cannot be
//! served in time answers early with what it has, 70–75 % here); the heavy episodes are answered
//! too. (Before the scheduling by priority, the cut decisions' overshoot counted in the margin,
//! the bounded share of a pass and the early answers, about 20 % were late; now none of 538,
//! 470 of them past the root: every run and build gives the same schedule.)

use std::sync::{mpsc, Arc, Condvar, Mutex, Weak};
use std::time::{Duration, Instant};

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{
    Clock, EpisodeSearch, EvalError, Evaluator, ManualClock, ModelRequest, ModelResponse,
    ModelSpec, PlannerConfig,
};
use lmap_server::config::{ExecutorConfig, ServerConfig};
use lmap_server::error::ServeError;
use lmap_server::executor::{ActJob, ActOutcome, ExecState, Executor, Placement};
use lmap_server::sessions::SearchSlot;
use tokio::sync::oneshot;

const SPEC: ModelSpec = ModelSpec {
    obs_dim: 4,
    act_dim: 2,
    macro_len: 3,
    codebook_size: 32,
};

/// Holds the planner thread's next pass while the episodes make their first requests, so that
/// they all arrive at one virtual instant, after the warm-up (when the server would start
/// serving), and all but the first are seen by the same loop.
#[derive(Default)]
struct Gate {
    state: Mutex<(bool, bool)>, // (closed, a pass is waiting)
    changed: Condvar,
}

impl Gate {
    fn set_closed(&self, closed: bool) {
        self.state.lock().unwrap().0 = closed;
        self.changed.notify_all();
    }
    /// Returns once a pass waits at the closed gate.
    fn until_held(&self) {
        let mut st = self.state.lock().unwrap();
        while !st.1 {
            st = self.changed.wait(st).unwrap();
        }
    }
    /// Where a pass waits while the gate is closed.
    fn pass(&self) {
        let mut st = self.state.lock().unwrap();
        st.1 = st.0;
        self.changed.notify_all();
        while st.0 {
            st = self.changed.wait(st).unwrap();
        }
        st.1 = false;
    }
}

/// The fake model, charging 200 µs per pass and 4 µs per row to the manual clock.
struct Timed {
    inner: WorldEvaluator<RandomWorld>,
    clock: ManualClock,
    gate: Arc<Gate>,
}

impl Evaluator for Timed {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn evaluate(&mut self, r: &ModelRequest) -> Result<ModelResponse, EvalError> {
        self.gate.pass();
        let rows = r.rows(SPEC.obs_dim) as u64;
        self.clock.advance(Duration::from_micros(200 + 4 * rows));
        self.inner.evaluate(r)
    }
}

/// One Act: when it arrived, when its search was put back, and its answer.
struct Call {
    arrived: Instant,
    back: Option<Instant>,
    answer: oneshot::Receiver<Result<ActOutcome, ServeError>>,
}

/// One episode calling Act back to back until the clock reaches `until`. Its search waits here
/// between decisions, and its next Act is submitted when the executor puts the search back.
struct Episode {
    me: Weak<Episode>,
    ex: Weak<Executor>,
    on: Placement,
    clock: ManualClock,
    seed: u64,
    budget: Duration,
    until: Instant,
    calls: Mutex<Vec<Call>>,
    decisions: Mutex<u64>,
    finished: mpsc::Sender<()>,
}

impl Episode {
    fn ask(&self, search: EpisodeSearch, calls: &mut Vec<Call>) {
        let (tx, rx) = oneshot::channel();
        let arrived = self.clock.now();
        let k = calls.len() as u64 + 1;
        let job = ActJob {
            slot: self.me.upgrade().expect("the episode lives"),
            search,
            obs: vec![
                (self.seed + k) as f32 * 0.07 % 1.0,
                0.25,
                -0.5,
                k as f32 * 0.01 % 1.0,
            ],
            arrived,
            deadline: arrived + self.budget,
            iteration_cap: Some(config_cap(self.seed)),
            executed: 0,
            execute_next: 1,
            reply: tx,
            span: tracing::Span::none(),
        };
        let ex = self.ex.upgrade().expect("the executor lives");
        if ex.submit(&self.on, job).is_err() {
            panic!("the planner queue refused a job");
        }
        calls.push(Call {
            arrived,
            back: None,
            answer: rx,
        });
    }

    /// What its calls got, once it has finished.
    fn tally(&self, settle: Instant) -> Tally {
        let mut tally = Tally::default();
        for call in self.calls.lock().unwrap().iter_mut() {
            match call.answer.try_recv() {
                Ok(Ok(out)) => {
                    tally.decisions += 1;
                    let back = call.back.expect("an answered search was put back");
                    let late = out.hard_cut || back > call.arrived + self.budget;
                    tally.late += usize::from(late);
                    if call.arrived >= settle {
                        tally.settled += 1;
                        tally.settled_late += usize::from(late);
                    }
                    tally.cut += usize::from(out.hard_cut);
                    tally.deep += usize::from(out.decision.stats.iterations > 1);
                    tally.fallbacks += usize::from(out.decision.stats.prior_fallback);
                }
                Ok(Err(_)) | Err(_) => tally.errors += 1,
            }
        }
        tally
    }
}

impl SearchSlot for Episode {
    fn put_back(&self, search: EpisodeSearch, decided: Option<usize>) -> u64 {
        let now = self.clock.now();
        let mut calls = self.calls.lock().unwrap();
        if let Some(c) = calls.last_mut() {
            c.back = Some(now);
        }
        let decisions = {
            let mut d = self.decisions.lock().unwrap();
            *d += u64::from(decided.is_some());
            *d
        };
        if now < self.until {
            self.ask(search, &mut calls);
        } else {
            let _ = self.finished.send(());
        }
        decisions
    }
}

#[derive(Debug, Default)]
struct Tally {
    decisions: usize,
    /// Answered after the hard deadline, or cut by it.
    late: usize,
    /// Decisions, and late ones, that arrived after the first [`SETTLE`] (all episodes start at
    /// once, with the same deadline, before the margin has learned anything).
    settled: usize,
    settled_late: usize,
    errors: usize,
    /// Of the late ones, cut by the deadline.
    cut: usize,
    /// Decisions that searched past the root expansion.
    deep: usize,
    /// Decisions answered from the prior, the tree being too late.
    fallbacks: usize,
}

/// Runs `episodes` (config, seed, budget) against the timed executor for `length` of virtual
/// time and returns each one's tally.
fn run(episodes: Vec<(PlannerConfig, u64, Duration)>, length: Duration) -> Vec<Tally> {
    let clock = ManualClock::new();
    let gate = Arc::new(Gate::default());
    let ex = timed_executor(&clock, &gate);
    let (finished, all_finished) = mpsc::channel();
    let mut state = ex.state();
    while *state.borrow_and_update() != ExecState::Ready {
        std::thread::sleep(Duration::from_millis(1));
    }
    gate.set_closed(true);
    let until = clock.now() + length;
    let settle = clock.now() + SETTLE;
    let mut started = Vec::new();
    for (i, (config, seed, budget)) in episodes.into_iter().enumerate() {
        let episode = Arc::new_cyclic(|me| Episode {
            me: me.clone(),
            ex: Arc::downgrade(&ex),
            on: ex.place(),
            clock: clock.clone(),
            seed,
            budget,
            until,
            calls: Mutex::new(Vec::new()),
            decisions: Mutex::new(0),
            finished: finished.clone(),
        });
        let search =
            EpisodeSearch::with_clock(SPEC, config, seed, Box::new(clock.clone())).unwrap();
        episode.ask(search, &mut episode.calls.lock().unwrap());
        if i == 0 {
            gate.until_held(); // the first request's pass: the rest wait in the queue for the next loop
        }
        started.push(episode);
    }
    gate.set_closed(false);
    for _ in &started {
        all_finished
            .recv_timeout(Duration::from_secs(600))
            .expect("every episode reaches the end of its virtual time");
    }
    ex.shutdown();
    started.iter().map(|e| e.tally(settle)).collect()
}

/// How long the start counts as settling.
const SETTLE: Duration = Duration::from_millis(500);

/// Normal episodes (seeds below 100) stop at 100 iterations; heavy ones never do.
fn config_cap(seed: u64) -> u32 {
    if seed < 100 {
        100
    } else {
        100_000
    }
}

/// The planner thread on the timed fake model, with the server's executor defaults.
fn timed_executor(clock: &ManualClock, gate: &Arc<Gate>) -> Arc<Executor> {
    let cfg = ExecutorConfig {
        // One thread: the fake model advances one clock.
        planner_threads: 1,
        // No real-time batch wait: the clock is virtual.
        max_wait_us: 0,
        // The warm-up seeds the deadline margin, as in the server.
        warmup: true,
        ..ExecutorConfig::default()
    };
    let (factory_clock, gate) = (clock.clone(), gate.clone());
    Arc::new(Executor::start_with_clock(
        Arc::new(move |_thread| {
            Ok(Box::new(Timed {
                inner: WorldEvaluator::new(RandomWorld::new(SPEC, 11)),
                clock: factory_clock.clone(),
                gate: gate.clone(),
            }) as Box<dyn Evaluator>)
        }),
        SPEC,
        cfg,
        Arc::new(clock.clone()),
    ))
}

#[test]
fn heavy_requests_do_not_starve_the_other_episodes() {
    let normal = ServerConfig::default_planner();
    let heavy = PlannerConfig {
        root_candidates: 32,
        codes_per_state: 32,
        outcome_samples: 64,
        ..ServerConfig::default_planner()
    };
    let episodes = (0..19u64)
        .map(|i| {
            if i < 16 {
                (normal.clone(), i, Duration::from_millis(100))
            } else {
                (heavy.clone(), 100 + i, Duration::from_millis(1500))
            }
        })
        .collect();
    let tallies = run(episodes, Duration::from_secs(3));
    let sum = |f: fn(&Tally) -> usize, r: std::ops::Range<usize>| -> usize {
        tallies[r].iter().map(f).sum()
    };
    let (decisions, late, errors, deep) = (
        sum(|t| t.decisions, 0..16),
        sum(|t| t.late, 0..16),
        sum(|t| t.errors, 0..16),
        sum(|t| t.deep, 0..16),
    );
    let (settled, settled_late) = (sum(|t| t.settled, 0..16), sum(|t| t.settled_late, 0..16));
    eprintln!("episodes: {tallies:?}");
    assert_eq!(errors, 0, "normal decisions answered DEADLINE_EXCEEDED");
    assert!(
        decisions >= 16 * 25,
        "{decisions} normal decisions in 3 virtual seconds"
    );
    // The thread is overloaded several times over, and a cut is counted late: what is asked is
    // that the heavy episodes' work does not push the others past their deadlines. The start
    // (sixteen decisions with one deadline, the margin not learned yet) varies most.
    assert!(
        late * 50 < decisions,
        "{late} of {decisions} normal decisions late"
    );
    assert!(
        settled_late * 100 < settled,
        "{settled_late} of {settled} settled normal decisions late"
    );
    assert!(
        deep * 10 > decisions * 6,
        "only {deep} of {decisions} searched past the root"
    );
    let heavy_answers = sum(|t| t.decisions, 16..19);
    assert!(heavy_answers >= 3, "{heavy_answers} heavy decisions");
}

/// Far more episodes than the thread can expand roots for within their budget: each decision
/// is still answered, on time, either by its tree or, when the root would come too late, from
/// the prior (two one-row calls); none is DEADLINE_EXCEEDED, few late. All 64 ask at the same
/// instant after the warm-up. (Without the fallback, 20 of 4,237 decisions failed and 97 % of
/// the settled ones were late; with it, 5,403 of 8,533 fall back and none of the settled ones
/// is late. Judging the first loops at their mean rather than the slowest, 4 of the first 64
/// failed.)
#[test]
fn an_overloaded_thread_answers_every_decision_falling_back_to_the_prior() {
    let episodes = (0..64u64)
        .map(|seed| {
            (
                ServerConfig::default_planner(),
                seed,
                Duration::from_millis(30),
            )
        })
        .collect();
    let tallies = run(episodes, Duration::from_secs(2));
    let sum = |f: fn(&Tally) -> usize| -> usize { tallies.iter().map(f).sum() };
    let (decisions, errors, fallbacks, deep) = (
        sum(|t| t.decisions),
        sum(|t| t.errors),
        sum(|t| t.fallbacks),
        sum(|t| t.deep),
    );
    let (settled, settled_late) = (sum(|t| t.settled), sum(|t| t.settled_late));
    eprintln!(
        "{decisions} decisions, {errors} errors, {fallbacks} fallbacks, {deep} past the root, \
         {settled_late} of {settled} settled late"
    );
    assert_eq!(errors, 0, "decisions answered DEADLINE_EXCEEDED");
    assert!(
        decisions >= 64 * 20,
        "{decisions} decisions in 2 virtual seconds"
    );
    assert!(fallbacks > 0, "the thread was not overloaded");
    // 0.2–0.8 % on a quiet machine; without the fallback, 97 %.
    assert!(
        settled_late * 100 < settled * 3,
        "{settled_late} of {settled} settled decisions late"
    );
}
