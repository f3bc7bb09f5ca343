//! The planner pool through the gRPC service against the fake model, two threads: episodes are
//! placed on the thread with the fewest open episodes and every Act of an episode runs there
//! (the fake model counts each thread's passes); a panic in one thread's model fails only that
//! thread's calls; health waits for every thread; the per-thread metrics carry `thread`. Acts
//! run one at a time where a test reads which thread ran them, so nothing depends on timing.

mod common;

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use common::*;
use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::Evaluator;
use lmap_server::config::ExecutorConfig;
use lmap_server::executor::{ExecState, Executor};
use tonic::Code;

fn two_threads() -> lmap_server::config::ServerConfig {
    let mut c = test_config();
    c.executor.planner_threads = 2;
    c
}

/// The thread whose pass count an Act of `id` raised (exactly one must have).
async fn act_on(t: &mut TestServer, id: &str, x: f32) -> usize {
    let count = |t: &TestServer| [0, 1].map(|i| t.knobs.forwards_on[i].load(Ordering::SeqCst));
    let before = count(t);
    t.client.act(act_req(id, obs(x))).await.unwrap();
    let after = count(t);
    let ran: Vec<usize> = (0..2).filter(|&i| after[i] > before[i]).collect();
    assert_eq!(
        ran.len(),
        1,
        "{id}: the passes of one Act ran on threads {ran:?}"
    );
    ran[0]
}

#[tokio::test]
async fn episodes_are_spread_over_the_threads_and_each_keeps_its_own() {
    let mut t = start(two_threads()).await;
    let ids = ["a", "b", "c", "d"];
    for (i, id) in ids.iter().enumerate() {
        t.client
            .start_episode(start_req(id, i as u64))
            .await
            .unwrap();
    }
    let mut home: HashMap<&str, usize> = HashMap::new();
    for round in 0..3 {
        for id in ids {
            let ran = act_on(&mut t, id, round as f32 * 0.1).await;
            let first = *home.entry(id).or_insert(ran);
            assert_eq!(ran, first, "{id} moved from thread {first} to {ran}");
        }
    }
    let on = |home: &HashMap<&str, usize>, i| home.values().filter(|&&h| h == i).count();
    assert_eq!((on(&home, 0), on(&home, 1)), (2, 2), "{home:?}");
    // Ending both episodes of one thread makes it the least loaded: the next two start there.
    let emptied = home["a"];
    for id in ids.iter().filter(|id| home[**id] == emptied) {
        t.client
            .end_episode(lmap_server::proto::EndEpisodeRequest {
                episode_id: id.to_string(),
            })
            .await
            .unwrap();
    }
    for (i, id) in ["e", "f"].into_iter().enumerate() {
        t.client
            .start_episode(start_req(id, 10 + i as u64))
            .await
            .unwrap();
        assert_eq!(act_on(&mut t, id, 0.0).await, emptied, "{id}");
    }
    // Rows per pass, busy time, queue depth and the searches in progress are reported per thread.
    let text = render();
    for thread in ["0", "1"] {
        let passes = metric_sum(&text, "lmap_model_batch_rows_count", &[("thread", thread)]);
        assert!(passes > 0.0, "no passes of thread {thread} in\n{text}");
        let loops = metric_sum(
            &text,
            "lmap_planner_loop_seconds_count",
            &[("thread", thread)],
        );
        assert!(loops > 0.0, "no busy loops of thread {thread} in\n{text}");
        let label = format!("thread=\"{thread}\"");
        for series in ["lmap_active_searches{", "lmap_planner_queue_depth{"] {
            assert!(
                text.lines()
                    .any(|l| l.starts_with(series) && l.contains(&label)),
                "no {series} of thread {thread} in\n{text}"
            );
        }
    }
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn a_panic_in_one_threads_model_fails_only_that_threads_calls() {
    let mut t = start(two_threads()).await;
    let built = t.knobs.builds.load(Ordering::SeqCst);
    t.client.start_episode(start_req("p", 1)).await.unwrap();
    t.client.start_episode(start_req("q", 2)).await.unwrap();
    let (p_home, q_home) = (
        act_on(&mut t, "p", 0.0).await,
        act_on(&mut t, "q", 0.0).await,
    );
    assert_ne!(p_home, q_home);
    // q searches on its thread (slow passes, a long budget) while p's model panics on the other.
    t.knobs.delay_us.store(10_000, Ordering::Relaxed);
    let before = t.knobs.forwards_on[q_home].load(Ordering::SeqCst);
    let mut c2 = t.client.clone();
    let q = tokio::spawn(async move {
        let mut r = act_req("q", obs(0.1));
        r.budget_ms = Some(1000);
        r.max_iterations = Some(100_000);
        c2.act(r).await
    });
    wait_until("q's search on its thread", || {
        t.knobs.forwards_on[q_home].load(Ordering::SeqCst) > before
    })
    .await;
    let e = t
        .client
        .act(act_req("p", vec![PANIC_VALUE, 0.0, 0.0, 0.0]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Internal, "{e:?}");
    // With one planner thread, the panic would have failed q's call too (the thread restarts).
    let q = q
        .await
        .unwrap()
        .expect("q's call on the other thread answers");
    assert_eq!(q.into_inner().decision, 2, "q's session kept its decisions");
    assert_eq!(
        t.knobs.builds.load(Ordering::SeqCst),
        built + 1,
        "one rebuild"
    );
    assert_eq!(t.running.sessions(), 2);
    t.knobs.delay_us.store(0, Ordering::Relaxed);
    assert_eq!(act_on(&mut t, "p", 0.2).await, p_home);
    assert_eq!(act_on(&mut t, "q", 0.2).await, q_home);
    t.running.stop().await.unwrap();
}

#[test]
fn the_pool_is_failed_when_one_thread_is_and_new_episodes_go_to_the_others() {
    let ex = Executor::start(
        Arc::new(|thread| match thread {
            0 => Err("no model here".into()),
            _ => {
                Ok(Box::new(WorldEvaluator::new(RandomWorld::new(SPEC, 11))) as Box<dyn Evaluator>)
            }
        }),
        SPEC,
        ExecutorConfig {
            planner_threads: 2,
            ..ExecutorConfig::default()
        },
    );
    let mut state = ex.state();
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let s = rt.block_on(async {
        loop {
            let s = state.borrow_and_update().clone();
            if !matches!(s, ExecState::Starting) {
                return s;
            }
            state.changed().await.unwrap();
        }
    });
    assert_eq!(
        s,
        ExecState::Failed("planner thread 0: no model here".into())
    );
    let (a, b) = (ex.place(), ex.place());
    assert_eq!((a.thread(), b.thread()), (1, 1));
    ex.shutdown();
}
