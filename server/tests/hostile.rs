//! A hostile client: random order of Start/Act/End over a small pool of ids (duplicates,
//! unknown, ended, expired, evicted), NaN/Inf/wrong-size observations, out-of-range budgets,
//! oversized messages, bad ids, bursts of concurrent Acts on one episode. Afterwards the server
//! still answers correctly, every error was one of the contract's codes with the field named,
//! and `lmap_requests_total` accounts for every call made. (Its own test binary: the metrics
//! recorder is global to the process.)

mod common;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::*;
use lmap_server::error::FIELD_KEY;
use lmap_server::proto;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tonic::Code;

fn check_error(s: &tonic::Status) {
    let allowed = [
        Code::InvalidArgument,
        Code::NotFound,
        Code::AlreadyExists,
        Code::FailedPrecondition,
        Code::ResourceExhausted,
        Code::OutOfRange,
        Code::DeadlineExceeded,
    ];
    assert!(allowed.contains(&s.code()), "unexpected status {s:?}");
    let field = s
        .metadata()
        .get(FIELD_KEY)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_else(|| panic!("no {FIELD_KEY} on {s:?}"))
        .to_string();
    assert!(s.message().starts_with(&format!("{field}:")), "{s:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_client_leaves_the_server_correct_and_fully_accounted() {
    let mut cfg = test_config();
    cfg.limits.max_sessions = 4;
    cfg.limits.session_idle_ttl_s = 1;
    cfg.limits.max_tree_nodes = 400;
    cfg.limits.global_max_nodes = 900;
    cfg.planner.max_nodes = 400;
    cfg.planner.iterations = 30;
    let t = start(cfg).await;
    let calls = Arc::new(AtomicU64::new(0));
    let ok = Arc::new(AtomicU64::new(0));
    let opened = Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let mut tasks = Vec::new();
    for w in 0..4u64 {
        let mut c = t.client.clone();
        let (calls, ok, opened) = (calls.clone(), ok.clone(), opened.clone());
        tasks.push(tokio::spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(w);
            for _ in 0..70 {
                let id = match rng.random_range(0..10) {
                    0 => "bad id!".to_string(),
                    1 => String::new(),
                    n => format!("h{}", n % 6),
                };
                let op = rng.random_range(0..100);
                let mut n_calls = 1;
                let res: Vec<Result<(), tonic::Status>> = if op < 25 {
                    let r = c.start_episode(start_req(&id, rng.random())).await;
                    if let Ok(r) = &r {
                        opened.lock().unwrap().push(r.get_ref().episode_id.clone());
                    }
                    vec![r.map(|_| ())]
                } else if op < 65 {
                    let o = match rng.random_range(0..10) {
                        0 => vec![f32::NAN, 0.0, 0.0, 0.0],
                        1 => vec![0.0, f32::NEG_INFINITY, 0.0, 0.0],
                        2 => vec![0.0; rng.random_range(0..9)],
                        _ => obs(rng.random_range(-4..4) as f32 * 0.25),
                    };
                    let mut r = act_req(&id, o);
                    r.budget_ms = match rng.random_range(0..6) {
                        0 => Some(0),
                        1 => Some(20_000),
                        2 => Some(1),
                        _ => None,
                    };
                    if rng.random_bool(0.2) {
                        r.execute_actions = Some(rng.random_range(0..5));
                    }
                    vec![c.act(r).await.map(|_| ())]
                } else if op < 80 {
                    let r = proto::EndEpisodeRequest { episode_id: id };
                    vec![c.end_episode(r).await.map(|_| ())]
                } else if op < 85 {
                    vec![c.act(act_req(&id, vec![0.5; 400_000])).await.map(|_| ())]
                } else if op < 90 {
                    vec![c
                        .get_model_info(proto::GetModelInfoRequest::default())
                        .await
                        .map(|_| ())]
                } else {
                    // A burst of concurrent Acts on one episode: at most one runs at a time.
                    n_calls = 3;
                    let mut js = Vec::new();
                    for _ in 0..3 {
                        let mut c = c.clone();
                        let id = id.clone();
                        js.push(tokio::spawn(async move {
                            c.act(act_req(&id, obs(0.0))).await.map(|_| ())
                        }));
                    }
                    let mut out = Vec::new();
                    for j in js {
                        out.push(j.await.unwrap());
                    }
                    out
                };
                calls.fetch_add(n_calls, Ordering::Relaxed);
                for r in res {
                    match r {
                        Ok(()) => {
                            ok.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(s) => check_error(&s),
                    }
                }
            }
        }));
        if w == 1 {
            // Let some episodes expire while the others keep going.
            tokio::time::sleep(Duration::from_millis(1100)).await;
            t.running.expire_now();
        }
    }
    for task in tasks {
        task.await.unwrap();
    }
    let mut c = t.client.clone();
    // The server still answers correctly.
    let mut ids: Vec<String> = opened.lock().unwrap().clone();
    ids.sort();
    ids.dedup();
    for id in ids {
        let _ = c
            .end_episode(proto::EndEpisodeRequest { episode_id: id })
            .await;
        calls.fetch_add(1, Ordering::Relaxed);
    }
    assert_eq!(t.running.sessions(), 0);
    c.start_episode(start_req("final", 9)).await.unwrap();
    let a = c
        .act(act_req("final", obs(0.25)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a.decision, 1);
    assert_eq!(a.action.len(), 2);
    let e = c
        .end_episode(proto::EndEpisodeRequest {
            episode_id: "final".into(),
        })
        .await
        .unwrap();
    assert_eq!(e.into_inner().decisions, 1);
    calls.fetch_add(3, Ordering::Relaxed);
    assert_eq!(t.running.total_nodes(), 0);
    // Every call is counted once, under its status code.
    let text = render();
    let mut counted = 0.0;
    for rpc in [
        "GetModelInfo",
        "StartEpisode",
        "Act",
        "EndEpisode",
        "ActStream",
        "unknown",
    ] {
        counted += metric_sum(&text, "lmap_requests_total", &[("rpc", rpc)]);
    }
    let made = calls.load(Ordering::Relaxed) as f64;
    assert_eq!(counted, made, "requests_total {counted} vs calls {made}");
    let okc = metric_sum(&text, "lmap_requests_total", &[("code", "OK")]);
    assert!(okc >= ok.load(Ordering::Relaxed) as f64 + 3.0);
    for bad in ["INTERNAL", "UNKNOWN", "CANCELLED"] {
        assert_eq!(
            metric_sum(&text, "lmap_requests_total", &[("code", bad)]),
            0.0,
            "{bad}"
        );
    }
    assert!(metric_sum(&text, "lmap_requests_total", &[("code", "OUT_OF_RANGE")]) > 0.0);
    assert!(metric_sum(&text, "lmap_requests_total", &[("code", "NOT_FOUND")]) > 0.0);
    t.running.stop().await.unwrap();
}
