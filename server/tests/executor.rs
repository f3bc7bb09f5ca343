//! The planner thread's forward passes are the ones [`plan_batches`] plans. A reference loop
//! (begin every search, then per round: plan, evaluate each pass, hand out rows, poll the
//! searches whose request is complete) runs the same searches against the same fake model,
//! and the real executor, given the same jobs all at once, must run exactly the same passes
//! (kind and rows, in order) and report the same batching per job. Deterministic: the jobs'
//! deadlines are an hour away and distinct, iteration caps end the searches, and every job is
//! queued before the planner thread starts.

use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{
    EpisodeSearch, EvalError, Evaluator, ModelRequest, ModelResponse, ModelSpec, PlannerConfig,
    Poll, RequestKind,
};
use lmap_server::config::{ExecutorConfig, ServerConfig};
use lmap_server::executor::{plan_batches, ActJob, Executor, Pending, Priority};
use lmap_server::sessions::SearchSlot;

const SPEC: ModelSpec = ModelSpec {
    obs_dim: 4,
    act_dim: 2,
    macro_len: 3,
    codebook_size: 32,
};

type Log = Arc<Mutex<Vec<(RequestKind, usize)>>>;

/// The fake model, logging (kind, rows) of every forward pass.
struct Logged {
    inner: WorldEvaluator<RandomWorld>,
    log: Log,
}

impl Logged {
    fn new(log: Log) -> Self {
        Logged {
            inner: WorldEvaluator::new(RandomWorld::new(SPEC, 11)),
            log,
        }
    }
}

impl Evaluator for Logged {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn evaluate(&mut self, r: &ModelRequest) -> Result<ModelResponse, EvalError> {
        self.log
            .lock()
            .unwrap()
            .push((r.kind(), r.rows(SPEC.obs_dim)));
        self.inner.evaluate(r)
    }
}

/// One job: seed, observation, iteration cap, deadline (seconds from the base).
struct Job {
    seed: u64,
    obs: Vec<f32>,
    cap: u32,
    deadline_s: u64,
}

fn jobs() -> Vec<Job> {
    (0..7u64)
        .map(|i| Job {
            seed: 100 + i,
            obs: vec![i as f32 * 0.3 - 1.0, 0.25, -0.5, i as f32 * 0.1],
            cap: 4 + 5 * (i as u32 % 3),
            // Deadline order differs from submission order.
            deadline_s: (i * 5) % 7,
        })
        .collect()
}

fn planner() -> PlannerConfig {
    PlannerConfig {
        leaf_batch: 4,
        ..ServerConfig::default_planner()
    }
}

/// What a job's caller learns about batching, and its decision.
#[derive(Debug, PartialEq)]
struct Seen {
    batches: u32,
    max_rows: u32,
    rows: u64,
    macro_actions: Vec<f32>,
    iterations: u32,
}

/// The reference loop over `plan_batches`.
fn reference(
    jobs: Vec<Job>,
    max_rows: usize,
    base: Instant,
) -> (Vec<(RequestKind, usize)>, Vec<Seen>) {
    struct Sim {
        search: EpisodeSearch,
        pending: Option<ModelRequest>,
        done: usize,
        parts: Vec<ModelResponse>,
        deadline: Instant,
        seen: Seen,
    }
    let o = SPEC.obs_dim;
    let log: Log = Arc::default();
    let mut ev = Logged::new(log.clone());
    let mut sims: Vec<Sim> = jobs
        .into_iter()
        .map(|j| {
            let deadline = base + Duration::from_secs(j.deadline_s);
            let mut search = EpisodeSearch::new(SPEC, planner(), j.seed).unwrap();
            search
                .begin_decision(&j.obs, Some(deadline), Some(j.cap), 0)
                .unwrap();
            let Poll::NeedModel(r) = search.poll(None).unwrap() else {
                panic!("a search that needs no model")
            };
            Sim {
                search,
                pending: Some(r),
                done: 0,
                parts: Vec::new(),
                deadline,
                seen: Seen {
                    batches: 0,
                    max_rows: 0,
                    rows: 0,
                    macro_actions: Vec::new(),
                    iterations: 0,
                },
            }
        })
        .collect();
    loop {
        let live: Vec<usize> = (0..sims.len())
            .filter(|&i| sims[i].pending.is_some())
            .collect();
        if live.is_empty() {
            break;
        }
        let wants: Vec<Pending> = live
            .iter()
            .map(|&i| {
                let r = sims[i].pending.as_ref().unwrap();
                Pending {
                    kind: r.kind(),
                    rows: r.rows(o),
                    done: sims[i].done,
                    deadline: sims[i].deadline,
                    priority: if sims[i].search.has_answer() {
                        Priority::Normal
                    } else {
                        Priority::Urgent
                    },
                }
            })
            .collect();
        let mut complete = Vec::new();
        for pass in plan_batches(&wants, max_rows) {
            let parts: Vec<ModelRequest> = pass
                .slices
                .iter()
                .map(|s| {
                    let r = sims[live[s.request]].pending.as_ref().unwrap();
                    r.slice(o, s.rows.clone())
                })
                .collect();
            let rows: Vec<usize> = pass.slices.iter().map(|s| s.rows.len()).collect();
            let total = pass.rows();
            let resp = ev.evaluate(&ModelRequest::concat(&parts).unwrap()).unwrap();
            for (s, part) in pass.slices.iter().zip(resp.split(&SPEC, &rows).unwrap()) {
                let i = live[s.request];
                let sim = &mut sims[i];
                sim.seen.batches += 1;
                sim.seen.max_rows = sim.seen.max_rows.max(total as u32);
                sim.seen.rows += total as u64;
                sim.done = s.rows.end;
                sim.parts.push(part);
                if sim.done == sim.pending.as_ref().unwrap().rows(o) {
                    sim.pending = None;
                    sim.done = 0;
                    let whole = ModelResponse::concat(std::mem::take(&mut sim.parts)).unwrap();
                    complete.push((i, whole));
                }
            }
        }
        for (i, whole) in complete {
            let sim = &mut sims[i];
            match sim.search.poll(Some(whole)).unwrap() {
                Poll::NeedModel(r) => sim.pending = Some(r),
                Poll::Done(d) => {
                    sim.seen.macro_actions = d.macro_actions;
                    sim.seen.iterations = d.stats.iterations;
                }
            }
        }
    }
    let passes = log.lock().unwrap().clone();
    (passes, sims.into_iter().map(|s| s.seen).collect())
}

/// Puts the search back; the test only needs the decision count.
struct Slot;

impl SearchSlot for Slot {
    fn put_back(&self, _search: EpisodeSearch, decided: Option<usize>) -> u64 {
        u64::from(decided.is_some())
    }
}

/// The real executor, every job queued before its thread builds the evaluator.
fn executor(
    jobs: Vec<Job>,
    max_rows: usize,
    base: Instant,
) -> (Vec<(RequestKind, usize)>, Vec<Seen>) {
    let log: Log = Arc::default();
    let (open, gate) = mpsc::channel::<()>();
    let factory_log = log.clone();
    let cfg = ExecutorConfig {
        // One thread's passes.
        planner_threads: 1,
        max_batch_rows: max_rows as u32,
        warmup: false,
        ..ExecutorConfig::default()
    };
    let gate = std::sync::Mutex::new(gate);
    let ex = Executor::start(
        Arc::new(move |_thread| {
            let _ = gate.lock().unwrap().recv();
            Ok(Box::new(Logged::new(factory_log.clone())) as Box<dyn Evaluator>)
        }),
        SPEC,
        cfg,
    );
    let on = ex.place();
    let mut replies = Vec::new();
    for j in jobs {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job = ActJob {
            slot: Arc::new(Slot),
            search: EpisodeSearch::new(SPEC, planner(), j.seed).unwrap(),
            obs: j.obs,
            arrived: Instant::now(),
            deadline: base + Duration::from_secs(j.deadline_s),
            iteration_cap: Some(j.cap),
            executed: 0,
            execute_next: 1,
            reply: tx,
            span: tracing::Span::none(),
        };
        assert!(ex.submit(&on, job).is_ok());
        replies.push(rx);
    }
    open.send(()).unwrap();
    let seen = replies
        .into_iter()
        .map(|rx| {
            let out = rx.blocking_recv().unwrap().unwrap();
            assert!(!out.hard_cut);
            Seen {
                batches: out.batches,
                max_rows: out.max_batch_rows,
                rows: out.batch_rows,
                macro_actions: out.decision.macro_actions,
                iterations: out.decision.stats.iterations,
            }
        })
        .collect();
    ex.shutdown();
    let passes = log.lock().unwrap().clone();
    (passes, seen)
}

#[test]
fn the_planner_threads_passes_are_the_planned_ones() {
    // An hour away, so that no deadline cuts or shapes a search.
    let base = Instant::now() + Duration::from_secs(3600);
    // No merging; slices (a pre-construction level is 64 decode rows); everything fits.
    for max_rows in [0, 24, 4096] {
        let (want_passes, want_seen) = reference(jobs(), max_rows, base);
        let (passes, seen) = executor(jobs(), max_rows, base);
        assert_eq!(passes, want_passes, "max_batch_rows {max_rows}");
        assert_eq!(seen, want_seen, "max_batch_rows {max_rows}");
        // The cases differ: one search per pass, or merging (and slicing at 24 rows).
        let memberships: u32 = seen.iter().map(|s| s.batches).sum();
        match max_rows {
            0 => assert_eq!(memberships as usize, passes.len()),
            _ => assert!(
                memberships as usize > passes.len(),
                "no pass merged searches"
            ),
        }
        if max_rows == 24 {
            assert_eq!(passes.iter().map(|p| p.1).max(), Some(24));
        }
    }
}

#[test]
fn a_lone_searchs_requests_go_whole_as_without_batching() {
    let base = Instant::now() + Duration::from_secs(3600);
    let lone = || jobs().into_iter().take(1).collect::<Vec<_>>();
    // Nobody can join it: cutting its 64-row levels at 24 rows would only add passes.
    let (want_passes, want_seen) = reference(lone(), 0, base);
    let (passes, seen) = executor(lone(), 24, base);
    assert_eq!(passes, want_passes);
    assert_eq!(seen, want_seen);
    assert!(passes.iter().any(|p| p.1 > 24), "{passes:?}");
}
