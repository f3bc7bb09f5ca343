//! In-process tests of the gRPC service: every RPC and every error path, against a fake model
//! (seeded random world) on an ephemeral loopback port, called with the generated tonic client.
//! Each error test asserts the status code, that the message names the field, and the
//! `lmap-error-field` / `lmap-error-reason` trailers.

mod common;

use std::time::Duration;

use common::*;
use lmap_server::proto;
use tonic::Code;

#[tokio::test]
async fn model_info_reports_sizes_defaults_and_limits() {
    let mut t = start(test_config()).await;
    let info = t
        .client
        .get_model_info(proto::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (
            info.obs_dim,
            info.act_dim,
            info.macro_len,
            info.codebook_size
        ),
        (4, 2, 3, 32)
    );
    assert_eq!(info.env_id, "fake/random-world");
    assert_eq!(info.model_digest, "sha256:fake");
    assert_eq!(
        (info.precision.as_str(), info.precision_reason.as_str()),
        ("f32", "fake: configured")
    );
    let d = info.planner_defaults.unwrap();
    assert_eq!(d.iterations, Some(20));
    assert_eq!(d.root_candidates, Some(16));
    assert_eq!(d.selection.as_deref(), Some("uct"));
    let l = info.limits.unwrap();
    assert_eq!(l.max_budget_ms, 10_000);
    assert_eq!(l.max_message_bytes, 1 << 20);
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn an_episode_starts_acts_and_ends_and_is_then_not_found_ended() {
    let mut t = start(test_config()).await;
    let s = t
        .client
        .start_episode(start_req("ep-1", 5))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.episode_id, "ep-1");
    assert_eq!(s.seed, 5);
    assert_eq!(s.settings.unwrap().iterations, Some(20));
    for i in 1..=3u64 {
        let a = t
            .client
            .act(act_req("ep-1", obs(i as f32 * 0.25)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(a.action.len(), 2);
        assert_eq!(a.macro_actions.len(), 6);
        assert_eq!(&a.macro_actions[..2], &a.action[..]);
        assert_eq!(a.decision, i);
        let st = a.stats.unwrap();
        assert_eq!(st.iterations, 20);
        assert!(st.nodes > 0 && st.model_calls > 0 && st.max_batch > 0);
        assert!(a.search_seconds > 0.0 && a.queue_seconds >= 0.0);
    }
    let e = t
        .client
        .end_episode(proto::EndEpisodeRequest {
            episode_id: "ep-1".into(),
        })
        .await
        .unwrap();
    assert_eq!(e.into_inner().decisions, 3);
    let err = t.client.act(act_req("ep-1", obs(0.0))).await.unwrap_err();
    assert_status(&err, Code::NotFound, "episode_id", Some("ended"));
    let err = t
        .client
        .end_episode(proto::EndEpisodeRequest {
            episode_id: "ep-1".into(),
        })
        .await
        .unwrap_err();
    assert_status(&err, Code::NotFound, "episode_id", Some("ended"));
    let err = t.client.act(act_req("never", obs(0.0))).await.unwrap_err();
    assert_status(&err, Code::NotFound, "episode_id", Some("unknown"));
    // A server-chosen id, and a reopened id.
    let s = t
        .client
        .start_episode(start_req("", 1))
        .await
        .unwrap()
        .into_inner();
    assert!(s.episode_id.starts_with("ep-"));
    t.client.start_episode(start_req("ep-1", 5)).await.unwrap();
    t.client.act(act_req("ep-1", obs(0.0))).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn a_seed_and_an_iteration_cap_make_decisions_reproducible() {
    let mut t = start(test_config()).await;
    let mut runs = Vec::new();
    for id in ["a", "b"] {
        t.client.start_episode(start_req(id, 42)).await.unwrap();
        let mut acts = Vec::new();
        for i in 0..3 {
            let mut r = act_req(id, obs(i as f32 * 0.5));
            r.max_iterations = Some(15);
            r.budget_ms = Some(5000);
            acts.push(t.client.act(r).await.unwrap().into_inner().macro_actions);
        }
        runs.push(acts);
    }
    assert_eq!(runs[0], runs[1]);
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn invalid_requests_name_their_field_and_disturb_nothing() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("ok", 1)).await.unwrap();
    let c = &mut t.client;
    let cases: Vec<(proto::ActRequest, &str)> = vec![
        (act_req("ok", vec![0.0; 3]), "observation"),
        (act_req("ok", vec![0.0; 5]), "observation"),
        (act_req("ok", vec![0.0, f32::NAN, 0.0, 0.0]), "observation"),
        (
            act_req("ok", vec![f32::INFINITY, 0.0, 0.0, 0.0]),
            "observation",
        ),
        (
            proto::ActRequest {
                budget_ms: Some(0),
                ..act_req("ok", obs(0.0))
            },
            "budget_ms",
        ),
        (
            proto::ActRequest {
                budget_ms: Some(10_001),
                ..act_req("ok", obs(0.0))
            },
            "budget_ms",
        ),
        (
            proto::ActRequest {
                max_iterations: Some(0),
                ..act_req("ok", obs(0.0))
            },
            "max_iterations",
        ),
        (
            proto::ActRequest {
                max_iterations: Some(100_001),
                ..act_req("ok", obs(0.0))
            },
            "max_iterations",
        ),
        (
            proto::ActRequest {
                execute_actions: Some(0),
                ..act_req("ok", obs(0.0))
            },
            "execute_actions",
        ),
        (
            proto::ActRequest {
                execute_actions: Some(4),
                ..act_req("ok", obs(0.0))
            },
            "execute_actions",
        ),
        (act_req("bad id!", obs(0.0)), "episode_id"),
        (act_req("", obs(0.0)), "episode_id"),
        (act_req(&"x".repeat(65), obs(0.0)), "episode_id"),
    ];
    for (req, field) in cases {
        let e = c.act(req).await.unwrap_err();
        assert_status(&e, Code::InvalidArgument, field, None);
    }
    let ov = |o: proto::PlannerSettings| proto::StartEpisodeRequest {
        overrides: Some(o),
        ..start_req("new", 1)
    };
    let starts: Vec<(proto::StartEpisodeRequest, &str)> = vec![
        (
            ov(proto::PlannerSettings {
                depth: Some(9),
                ..Default::default()
            }),
            "overrides.depth",
        ),
        (
            ov(proto::PlannerSettings {
                depth: Some(0),
                ..Default::default()
            }),
            "overrides.depth",
        ),
        (
            ov(proto::PlannerSettings {
                iterations: Some(100_001),
                ..Default::default()
            }),
            "overrides.iterations",
        ),
        (
            ov(proto::PlannerSettings {
                root_candidates: Some(257),
                ..Default::default()
            }),
            "overrides.root_candidates",
        ),
        // Within the server limit but larger than the codebook (32): the planner's own check.
        (
            ov(proto::PlannerSettings {
                root_candidates: Some(33),
                ..Default::default()
            }),
            "overrides.root_candidates",
        ),
        (
            ov(proto::PlannerSettings {
                leaf_parallelism: Some(65),
                ..Default::default()
            }),
            "overrides.leaf_parallelism",
        ),
        (
            ov(proto::PlannerSettings {
                keep_ratio: Some(f32::NAN),
                ..Default::default()
            }),
            "overrides.keep_ratio",
        ),
        (
            ov(proto::PlannerSettings {
                keep_ratio: Some(1.5),
                ..Default::default()
            }),
            "overrides.keep_ratio",
        ),
        (
            ov(proto::PlannerSettings {
                selection: Some("best".into()),
                ..Default::default()
            }),
            "overrides.selection",
        ),
        (
            ov(proto::PlannerSettings {
                compat: Some("x".into()),
                ..Default::default()
            }),
            "overrides.compat",
        ),
        (
            ov(proto::PlannerSettings {
                value_backup: Some("rewards".into()),
                ..Default::default()
            }),
            "overrides.value_backup",
        ),
        // The official planner backs up leaf returns only.
        (
            ov(proto::PlannerSettings {
                compat: Some("official".into()),
                value_backup: Some("path_rewards".into()),
                ..Default::default()
            }),
            "overrides.value_backup",
        ),
        // A valid measure that this model (no decoder ensemble) cannot give.
        (
            ov(proto::PlannerSettings {
                support_penalty: Some(1.0),
                support_measure: Some("ensemble".into()),
                ..Default::default()
            }),
            "overrides.support_measure",
        ),
        (
            proto::StartEpisodeRequest {
                default_budget_ms: Some(0),
                ..start_req("new", 1)
            },
            "default_budget_ms",
        ),
        (start_req("sp ace", 1), "episode_id"),
        (start_req(&"y".repeat(65), 1), "episode_id"),
    ];
    for (req, field) in starts {
        let e = c.start_episode(req).await.unwrap_err();
        assert_status(&e, Code::InvalidArgument, field, None);
    }
    let e = c
        .end_episode(proto::EndEpisodeRequest {
            episode_id: "a/b".into(),
        })
        .await
        .unwrap_err();
    assert_status(&e, Code::InvalidArgument, "episode_id", None);
    // Nothing was disturbed: the episode answers, and no rejected start opened an episode.
    let a = c.act(act_req("ok", obs(0.0))).await.unwrap().into_inner();
    assert_eq!(a.decision, 1);
    assert_eq!(t.running.sessions(), 1);
    // Valid overrides are applied and reported.
    let s = c
        .start_episode(ov(proto::PlannerSettings {
            depth: Some(2),
            selection: Some("puct".into()),
            leaf_parallelism: Some(4),
            no_search: Some(false),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner();
    let st = s.settings.unwrap();
    assert_eq!(
        (st.depth, st.selection.as_deref(), st.leaf_parallelism),
        (Some(2), Some("puct"), Some(4))
    );
    assert_eq!(st.root_candidates, Some(16));
    c.act(act_req("new", obs(0.0))).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn oversized_messages_are_out_of_range_and_name_the_request() {
    let mut t = start(test_config()).await;
    t.client.start_episode(start_req("big", 1)).await.unwrap();
    // 300k floats ≈ 1.2 MB > the 1 MiB limit.
    let e = t
        .client
        .act(act_req("big", vec![0.0; 300_000]))
        .await
        .unwrap_err();
    assert_status(&e, Code::OutOfRange, "request", None);
    // Just under the limit: decoded, then rejected for its length.
    let e = t
        .client
        .act(act_req("big", vec![0.0; 200_000]))
        .await
        .unwrap_err();
    assert_status(&e, Code::InvalidArgument, "observation", None);
    t.client.act(act_req("big", obs(0.0))).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn duplicate_ids_and_full_tables_are_refused() {
    let mut cfg = test_config();
    cfg.limits.max_sessions = 2;
    let mut t = start(cfg).await;
    t.client.start_episode(start_req("d1", 1)).await.unwrap();
    let e = t
        .client
        .start_episode(start_req("d1", 1))
        .await
        .unwrap_err();
    assert_status(&e, Code::AlreadyExists, "episode_id", None);
    t.client.start_episode(start_req("d2", 1)).await.unwrap();
    let e = t
        .client
        .start_episode(start_req("d3", 1))
        .await
        .unwrap_err();
    assert_status(&e, Code::ResourceExhausted, "episode_id", None);
    t.client
        .end_episode(proto::EndEpisodeRequest {
            episode_id: "d1".into(),
        })
        .await
        .unwrap();
    t.client.start_episode(start_req("d3", 1)).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn idle_episodes_expire_and_node_budget_evicts_the_least_recently_used() {
    let mut cfg = test_config();
    cfg.limits.session_idle_ttl_s = 1;
    cfg.limits.max_tree_nodes = 300;
    cfg.limits.global_max_nodes = 300;
    cfg.planner.iterations = 200;
    cfg.planner.max_nodes = 300;
    let mut t = start(cfg).await;
    t.client.start_episode(start_req("old", 1)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    // The reaper (every second) may have expired it already.
    t.running.expire_now();
    let e = t.client.act(act_req("old", obs(0.0))).await.unwrap_err();
    assert_status(&e, Code::NotFound, "episode_id", Some("expired"));

    t.client.start_episode(start_req("lru", 1)).await.unwrap();
    t.client.start_episode(start_req("mru", 2)).await.unwrap();
    let n1 = t
        .client
        .act(act_req("lru", obs(0.0)))
        .await
        .unwrap()
        .into_inner()
        .stats
        .unwrap()
        .nodes;
    let n2 = t
        .client
        .act(act_req("mru", obs(0.5)))
        .await
        .unwrap()
        .into_inner()
        .stats
        .unwrap()
        .nodes;
    assert!(n1 <= 300 && n2 <= 300, "per-tree budget: {n1}, {n2}");
    assert!(
        n1 + n2 > 300,
        "the test needs two trees over the global budget: {n1} + {n2}"
    );
    assert!(t.running.total_nodes() <= 300);
    let e = t.client.act(act_req("lru", obs(0.0))).await.unwrap_err();
    assert_status(&e, Code::NotFound, "episode_id", Some("evicted"));
    t.client.act(act_req("mru", obs(0.5))).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn the_bearer_token_guards_the_planner_but_not_health() {
    let mut cfg = test_config();
    cfg.auth_token = Some(lmap_server::config::Secret::new("s3cret"));
    assert!(
        !format!("{cfg:?}").contains("s3cret"),
        "Debug must redact the token"
    );
    let mut t = start(cfg).await;
    let e = t
        .client
        .get_model_info(proto::GetModelInfoRequest::default())
        .await
        .unwrap_err();
    assert_status(&e, Code::Unauthenticated, "authorization", None);
    let mut bad = tonic::Request::new(start_req("t", 1));
    bad.metadata_mut()
        .insert("authorization", "Bearer s3creT".parse().unwrap());
    let e = t.client.start_episode(bad).await.unwrap_err();
    assert_status(&e, Code::Unauthenticated, "authorization", None);
    let mut good = tonic::Request::new(start_req("t", 1));
    good.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    t.client.start_episode(good).await.unwrap();
    // Health stays open.
    let ch = tonic::transport::Channel::from_shared(format!("http://{}", t.running.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    // Health turns SERVING right after the planner reports ready (a separate task), so poll.
    let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
    let mut status = -1;
    for _ in 0..100 {
        status = h
            .check(tonic_health::pb::HealthCheckRequest {
                service: "lmap.v1.Planner".into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status;
        if status == serving {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(status, serving);
    t.running.stop().await.unwrap();
}

#[tokio::test]
async fn act_stream_answers_in_order_and_stays_open_after_errors() {
    use proto::stream_request::Request as Rq;
    use proto::stream_response::Response as Rs;
    let mut t = start(test_config()).await;
    let msgs = vec![
        proto::StreamRequest {
            request_id: 1,
            request: Some(Rq::Start(start_req("s", 3))),
        },
        proto::StreamRequest {
            request_id: 2,
            request: Some(Rq::Act(act_req("s", obs(0.0)))),
        },
        proto::StreamRequest {
            request_id: 3,
            request: Some(Rq::Act(act_req("s", vec![f32::NAN; 4]))),
        },
        proto::StreamRequest {
            request_id: 4,
            request: None,
        },
        proto::StreamRequest {
            request_id: 5,
            request: Some(Rq::Act(act_req("s", obs(0.5)))),
        },
        proto::StreamRequest {
            request_id: 6,
            request: Some(Rq::End(proto::EndEpisodeRequest {
                episode_id: "s".into(),
            })),
        },
        proto::StreamRequest {
            request_id: 7,
            request: Some(Rq::Act(act_req("s", obs(0.5)))),
        },
    ];
    let out: Vec<proto::StreamResponse> = {
        use tokio_stream::StreamExt;
        let resp = t
            .client
            .act_stream(tokio_stream::iter(msgs))
            .await
            .unwrap()
            .into_inner();
        resp.map(|r| r.unwrap()).collect().await
    };
    assert_eq!(
        out.iter().map(|r| r.request_id).collect::<Vec<_>>(),
        vec![1, 2, 3, 4, 5, 6, 7]
    );
    assert!(matches!(&out[0].response, Some(Rs::Started(s)) if s.episode_id == "s"));
    assert!(matches!(&out[1].response, Some(Rs::Action(a)) if a.decision == 1));
    match &out[2].response {
        Some(Rs::Error(e)) => {
            assert_eq!(
                (e.code, e.field.as_str()),
                (Code::InvalidArgument as i32, "observation")
            );
            assert!(e.message.starts_with("observation:"));
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(&out[3].response, Some(Rs::Error(e)) if e.field == "request"));
    assert!(matches!(&out[4].response, Some(Rs::Action(a)) if a.decision == 2));
    assert!(matches!(&out[5].response, Some(Rs::Ended(e)) if e.decisions == 2));
    assert!(
        matches!(&out[6].response, Some(Rs::Error(e)) if e.code == Code::NotFound as i32 && e.reason == "ended")
    );
    t.running.stop().await.unwrap();
}
