//! Heavy requests do not starve the other episodes, on the real planner thread with a manual
//! clock: the fake model advances the clock by a cost per pass and per row, so deadlines, soft
//! deadlines and the learned costs are all virtual and nothing depends on the machine's speed.
//!
//! Sixteen normal episodes (the server's default planner, 100 ms budget, 100 iterations) and
//! three heavy ones (every code at every state, 64 outcomes, a long budget) call Act back to
//! back, overloading the thread several times over. Every normal decision must be answered (none
//! DEADLINE_EXCEEDED), fewer than 1 % of them past their deadline once the start has settled, and
//! with a search past the root at least 60 % of the time (a decision whose round cannot be
//! served in time answers early with what it has, 70–75 % here); the heavy episodes are answered
//! too. (Before the scheduling by priority, the cut decisions' overshoot counted in the margin,
//! the bounded share of a pass and the early answers, about 20 % were late; now 0–0.2 %.)

use std::sync::{Arc, Mutex};
use std::time::Duration;

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{
    Clock, EpisodeSearch, EvalError, Evaluator, ManualClock, ModelRequest, ModelResponse,
    ModelSpec, PlannerConfig,
};
use lmap_server::config::{ExecutorConfig, ServerConfig};
use lmap_server::executor::{ActJob, Executor};
use lmap_server::sessions::SearchSlot;

const SPEC: ModelSpec = ModelSpec {
    obs_dim: 4,
    act_dim: 2,
    macro_len: 3,
    codebook_size: 32,
};

/// The fake model, charging 200 µs per pass and 4 µs per row to the manual clock.
struct Timed {
    inner: WorldEvaluator<RandomWorld>,
    clock: ManualClock,
}

impl Evaluator for Timed {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn evaluate(&mut self, r: &ModelRequest) -> Result<ModelResponse, EvalError> {
        let rows = r.rows(SPEC.obs_dim) as u64;
        self.clock.advance(Duration::from_micros(200 + 4 * rows));
        self.inner.evaluate(r)
    }
}

/// Where an episode's search waits between its decisions.
#[derive(Default)]
struct Slot(Mutex<Option<EpisodeSearch>>);

impl SearchSlot for Slot {
    fn put_back(&self, search: EpisodeSearch, decided: Option<usize>) -> u64 {
        *self.0.lock().unwrap() = Some(search);
        u64::from(decided.is_some())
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

/// One episode calling Act back to back until the clock reaches `until`.
fn episode(
    ex: Arc<Executor>,
    clock: ManualClock,
    config: PlannerConfig,
    seed: u64,
    budget: Duration,
    until: std::time::Instant,
) -> Tally {
    let slot = Arc::new(Slot::default());
    let on = ex.place();
    let mut search =
        Some(EpisodeSearch::with_clock(SPEC, config, seed, Box::new(clock.clone())).unwrap());
    let mut tally = Tally::default();
    let settle = clock.now() + SETTLE;
    let mut k = 0u64;
    while clock.now() < until {
        let s = search.take().expect("the search came back");
        let (tx, rx) = tokio::sync::oneshot::channel();
        let arrived = clock.now();
        k += 1;
        let job = ActJob {
            slot: slot.clone(),
            search: s,
            obs: vec![
                (seed + k) as f32 * 0.07 % 1.0,
                0.25,
                -0.5,
                k as f32 * 0.01 % 1.0,
            ],
            arrived,
            deadline: arrived + budget,
            iteration_cap: Some(config_cap(seed)),
            executed: 0,
            execute_next: 1,
            reply: tx,
            span: tracing::Span::none(),
        };
        if ex.submit(&on, job).is_err() {
            panic!("the planner queue refused a job");
        }
        match rx.blocking_recv().expect("an answer") {
            Ok(out) => {
                tally.decisions += 1;
                let now = clock.now();
                let late = out.hard_cut || now > arrived + budget;
                tally.late += usize::from(late);
                if arrived >= settle {
                    tally.settled += 1;
                    tally.settled_late += usize::from(late);
                }
                if out.hard_cut {
                    tally.cut += 1;
                }
                if out.decision.stats.iterations > 1 {
                    tally.deep += 1;
                }
                tally.fallbacks += usize::from(out.decision.stats.prior_fallback);
            }
            Err(_) => tally.errors += 1,
        }
        search = slot.0.lock().unwrap().take();
    }
    tally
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
fn timed_executor(clock: &ManualClock) -> Arc<Executor> {
    let cfg = ExecutorConfig {
        // One thread: the fake model advances one clock.
        planner_threads: 1,
        // No real-time batch wait: the clock is virtual.
        max_wait_us: 0,
        // The warm-up seeds the deadline margin, as in the server.
        warmup: true,
        ..ExecutorConfig::default()
    };
    let factory_clock = clock.clone();
    Arc::new(Executor::start_with_clock(
        Arc::new(move |_thread| {
            Ok(Box::new(Timed {
                inner: WorldEvaluator::new(RandomWorld::new(SPEC, 11)),
                clock: factory_clock.clone(),
            }) as Box<dyn Evaluator>)
        }),
        SPEC,
        cfg,
        Arc::new(clock.clone()),
    ))
}

#[test]
fn heavy_requests_do_not_starve_the_other_episodes() {
    let clock = ManualClock::new();
    let ex = timed_executor(&clock);
    let normal = ServerConfig::default_planner();
    let heavy = PlannerConfig {
        root_candidates: 32,
        codes_per_state: 32,
        outcome_samples: 64,
        ..ServerConfig::default_planner()
    };
    let until = clock.now() + Duration::from_secs(3);
    let mut threads = Vec::new();
    for i in 0..19u64 {
        let (ex, clock) = (ex.clone(), clock.clone());
        let (config, seed, budget) = if i < 16 {
            (normal.clone(), i, Duration::from_millis(100))
        } else {
            (heavy.clone(), 100 + i, Duration::from_millis(1500))
        };
        threads.push(std::thread::spawn(move || {
            episode(ex, clock, config, seed, budget, until)
        }));
    }
    let tallies: Vec<Tally> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    ex.shutdown();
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
/// the prior (two one-row calls); none is DEADLINE_EXCEEDED, few late. (Without the fallback,
/// 20 of 4,237 decisions failed and 97 % of the settled ones were late; with it, about 60 % of
/// 8,000 fall back.)
#[test]
fn an_overloaded_thread_answers_every_decision_falling_back_to_the_prior() {
    let clock = ManualClock::new();
    let ex = timed_executor(&clock);
    let until = clock.now() + Duration::from_secs(2);
    let threads: Vec<_> = (0..64u64)
        .map(|seed| {
            let (ex, clock) = (ex.clone(), clock.clone());
            let config = ServerConfig::default_planner();
            let budget = Duration::from_millis(30);
            std::thread::spawn(move || episode(ex, clock, config, seed, budget, until))
        })
        .collect();
    let tallies: Vec<Tally> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    ex.shutdown();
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
