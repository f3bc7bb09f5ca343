//! In-process tests of how Acts run on the planner thread, through the gRPC service against
//! the fake model: one Act at a time per episode, deadlines, a client that goes away, a panic
//! in the model, shutdown with a call in flight, and cross-episode batching. Where a test needs
//! the planner thread at a given point it waits for the fake model's pass count (or holds the
//! thread's start), never for a fixed time.

mod common;

use std::sync::atomic::Ordering;
use std::time::Duration;

use common::*;
use lmap_server::proto;
use tonic::Code;

#[tokio::test]
async fn a_second_concurrent_act_is_busy_and_the_first_still_answers() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("busy", 1)).await.unwrap();
    t.knobs.delay_us.store(20_000, Ordering::Relaxed);
    let before = t.knobs.forwards.load(Ordering::SeqCst);
    let mut c2 = t.client.clone();
    let first = tokio::spawn(async move {
        let mut r = act_req("busy", obs(0.0));
        r.budget_ms = Some(3000);
        c2.act(r).await
    });
    // Its search is on the planner thread once the model sees its first pass.
    wait_for_forwards(&t.knobs, before + 1).await;
    let e = t.client.act(act_req("busy", obs(0.0))).await.unwrap_err();
    assert_status(&e, Code::FailedPrecondition, "episode_id", Some("busy"));
    t.knobs.delay_us.store(0, Ordering::Relaxed);
    let a = first.await.unwrap().unwrap().into_inner();
    assert_eq!(a.decision, 1);
    let a = t
        .client
        .act(act_req("busy", obs(0.0)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.decision, 2);
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn deadlines_cut_the_search_and_fail_only_without_a_root_decision() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("dl", 1)).await.unwrap();
    // Budget cut: many iterations, 40 ms.
    t.knobs.delay_us.store(500, Ordering::Relaxed);
    let mut r = act_req("dl", obs(0.0));
    r.budget_ms = Some(40);
    r.max_iterations = Some(100_000);
    let before = t.knobs.forwards.load(Ordering::SeqCst);
    let a = t.client.act(r).await.unwrap().into_inner();
    let passes = t.knobs.forwards.load(Ordering::SeqCst) - before;
    let st = a.stats.unwrap();
    assert!(st.budget_cut, "{st:?}");
    // On a starved machine the cut can come before the first iteration after the root.
    assert!(st.iterations < 100_000);
    assert!(st.deadline_seconds <= 0.040);
    // The search stopped at the budget: passes run one after another and each sleeps 500 µs,
    // so at most 80 start within the 40 ms, plus the rest of the round under way at the
    // deadline (one pass per request kind, 4 kinds). A slower machine only runs fewer; the
    // 100_000 iterations would need thousands.
    assert!(
        passes <= 80 + 3,
        "{passes} forward passes in a 40 ms budget"
    );
    // The grpc-timeout is a deadline too.
    let mut req = tonic::Request::new(proto::ActRequest {
        budget_ms: Some(5000),
        max_iterations: Some(100_000),
        ..act_req("dl", obs(0.0))
    });
    req.set_timeout(Duration::from_millis(100));
    let a = t.client.act(req).await.unwrap().into_inner();
    let st = a.stats.unwrap();
    assert!(st.budget_cut && st.deadline_seconds <= 0.100, "{st:?}");
    // No root decision possible: each forward pass takes longer than the budget.
    // (A new observation: at the same one the search would resume the cut decision's tree.)
    t.knobs.delay_us.store(30_000, Ordering::Relaxed);
    let mut r = act_req("dl", obs(0.3));
    r.budget_ms = Some(5);
    let e = t.client.act(r).await.unwrap_err();
    assert_status(&e, Code::DeadlineExceeded, "budget_ms", None);
    // The episode survives.
    t.knobs.delay_us.store(0, Ordering::Relaxed);
    let a = t
        .client
        .act(act_req("dl", obs(0.0)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.decision, 3);
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn a_client_that_goes_away_frees_its_episode() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("gone", 1)).await.unwrap();
    t.knobs.delay_us.store(20_000, Ordering::Relaxed);
    let mut r = act_req("gone", obs(0.0));
    r.budget_ms = Some(5000);
    r.max_iterations = Some(100_000);
    let before = t.knobs.forwards.load(Ordering::SeqCst);
    let mut c2 = t.client.clone();
    let call = tokio::spawn(async move { c2.act(r).await });
    // Once the model has seen two of its passes, the client gives up (its future is dropped;
    // no grpc-timeout was sent).
    wait_for_forwards(&t.knobs, before + 2).await;
    call.abort();
    assert!(call.await.unwrap_err().is_cancelled());
    t.knobs.delay_us.store(0, Ordering::Relaxed);
    // The planner notices the closed reply channel, aborts, and puts the search back; until
    // then the episode is busy. Had the search run on instead, it would have been cut at its
    // 5 s deadline with a decision, and the next call would be decision 2.
    let a = loop {
        match t.client.act(act_req("gone", obs(0.0))).await {
            Ok(a) => break a.into_inner(),
            Err(e) if e.code() == Code::FailedPrecondition => {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            Err(e) => panic!("{e:?}"),
        }
    };
    assert_eq!(a.decision, 1, "the cancelled call made no decision");
    // The same observation again: the search resumes the cancelled call's tree.
    let st = a.stats.unwrap();
    assert!(st.reused_nodes > 0, "{st:?}");
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn a_panic_in_the_model_fails_one_call_and_the_server_recovers() {
    let mut t = start(test_config()).await;
    // One evaluator per planner thread so far.
    let built = t.knobs.builds.load(Ordering::Relaxed);
    t.client.start_episode(start_req("p", 1)).await.unwrap();
    t.client.start_episode(start_req("q", 2)).await.unwrap();
    let e = t
        .client
        .act(act_req("p", vec![common::PANIC_VALUE, 0.0, 0.0, 0.0]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Internal);
    assert!(e.message().starts_with("server:"), "{e:?}");
    t.client.act(act_req("p", obs(0.0))).await.unwrap();
    assert_eq!(
        t.knobs.builds.load(Ordering::Relaxed),
        built + 1,
        "the evaluator was rebuilt"
    );
    t.client.act(act_req("q", obs(0.0))).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn shutdown_finishes_the_call_in_flight() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("sd", 1)).await.unwrap();
    t.knobs.delay_us.store(5_000, Ordering::Relaxed);
    let before = t.knobs.forwards.load(Ordering::SeqCst);
    let mut c2 = t.client.clone();
    let call = tokio::spawn(async move {
        let mut r = act_req("sd", obs(0.0));
        r.budget_ms = Some(300);
        r.max_iterations = Some(100_000);
        c2.act(r).await
    });
    wait_for_forwards(&t.knobs, before + 1).await;
    t.running.stop().await.unwrap();
    let a = call.await.unwrap().unwrap().into_inner();
    assert!(a.stats.unwrap().budget_cut);
}

#[tokio::test]
async fn cross_episode_batching_merges_requests_into_one_forward_pass() {
    let n = 8;
    let mut cfg = test_config();
    // Room for every search's largest request together: no request is cut into slices, so
    // each search takes part in exactly one pass per request, merged or alone.
    cfg.executor.max_batch_rows = 4096;
    let mut t = start_held(cfg).await;
    for i in 0..n {
        for id in [format!("b{i}"), format!("solo{i}")] {
            t.client.start_episode(start_req(&id, i)).await.unwrap();
        }
    }
    let req = |id: String, i: u64| proto::ActRequest {
        budget_ms: Some(10_000),
        ..act_req(&id, obs(i as f32 * 0.25))
    };
    let mut tasks = Vec::new();
    for i in 0..n {
        let mut c = t.client.clone();
        let r = req(format!("b{i}"), i);
        tasks.push(tokio::spawn(
            async move { c.act(r).await.unwrap().into_inner() },
        ));
    }
    // Every Act has taken its search and is queued before the planner thread starts, so all
    // eight begin in its first loop and their roots share its first forward pass.
    wait_until("8 Acts queued", || t.running.acts_in_flight() == n as usize).await;
    t.knobs.hold.store(false, Ordering::SeqCst);
    let mut merged = Vec::new();
    for task in tasks {
        merged.push(task.await.unwrap());
    }
    // The same searches one at a time: every pass holds one search's request.
    for (i, m) in merged.iter().enumerate() {
        let s = t
            .client
            .act(req(format!("solo{i}"), i as u64))
            .await
            .unwrap()
            .into_inner();
        // Merging changes nothing in any search...
        assert_eq!(m.macro_actions, s.macro_actions, "episode {i}");
        let (ms, ss) = (m.stats.unwrap(), s.stats.unwrap());
        assert_eq!(
            (ms.iterations, ms.nodes, ms.model_calls),
            (ss.iterations, ss.nodes, ss.model_calls),
            "episode {i}"
        );
        // ...but its passes hold other searches' rows too: as many passes, more rows.
        assert!(
            ms.mean_batch > ss.mean_batch && ms.max_batch >= ss.max_batch,
            "episode {i}: merged {ms:?}, alone {ss:?}"
        );
    }
    t.running.stop().await.unwrap();
}
