//! The holes an outside client found below and around the handlers, one test each: answers
//! lost behind a stream's error, undecodable requests answered INTERNAL, oversized metadata
//! answered by the transport (uncounted), slow-loris connections that starve real clients,
//! server-side deadlines answered CANCELLED, cancelled Acts missing from the Act histogram,
//! node-budget stops reported as budget cuts, over-advertised limits, and reflection v1alpha.
//! (Its own test binary: the metrics recorder is global to the process.)

mod common;

use std::time::{Duration, Instant};

use bytes::{Buf, BufMut};
use common::*;
use lmap_server::proto::{self, stream_request::Request as Rq, stream_response::Response as Rs};
use tokio::io::AsyncWriteExt;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::transport::Channel;
use tonic::Code;

/// Sends the bytes of a message as they are, so that a test can send what no encoder makes.
#[derive(Clone, Default)]
struct RawCodec;

struct RawBytes;

impl Encoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        let mut v = vec![0; src.remaining()];
        src.copy_to_slice(&mut v);
        Ok(Some(v))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawBytes;
    type Decoder = RawBytes;
    fn encoder(&mut self) -> RawBytes {
        RawBytes
    }
    fn decoder(&mut self) -> RawBytes {
        RawBytes
    }
}

/// A channel to the server (tests that need more than the planner client).
async fn channel(addr: std::net::SocketAddr) -> Result<Channel, tonic::transport::Error> {
    Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
}

async fn raw_call(addr: std::net::SocketAddr, path: &'static str, body: Vec<u8>) -> tonic::Status {
    let mut grpc = tonic::client::Grpc::new(channel(addr).await.unwrap());
    grpc.ready().await.unwrap();
    grpc.unary(
        tonic::Request::new(body),
        http::uri::PathAndQuery::from_static(path),
        RawCodec,
    )
    .await
    .expect_err("the server must refuse the bytes")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_act_stream_answers_every_accepted_message_before_the_error_that_ends_it() {
    let mut cfg = test_config();
    cfg.limits.max_message_bytes = 1 << 20;
    let t = start(cfg).await;
    let mut c = t.client.clone();
    let msg = |id: u64, request: Rq| proto::StreamRequest {
        request_id: id,
        request: Some(request),
    };
    let mut act = act_req("s-a", obs(0.1));
    act.budget_ms = Some(150);
    let oversized = act_req(&"x".repeat(2 << 20), obs(0.1));
    let msgs = vec![
        msg(1, Rq::Start(start_req("s-a", 1))),
        msg(2, Rq::Act(act)),
        msg(3, Rq::Act(oversized)),
    ];
    let mut answers = c
        .act_stream(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    let end = loop {
        match answers.message().await {
            Ok(Some(a)) => got.push(a),
            Ok(None) => panic!("the stream ended without the oversize status"),
            Err(s) => break s,
        }
    };
    let ids: Vec<u64> = got.iter().map(|a| a.request_id).collect();
    assert_eq!(ids, vec![1, 2], "every accepted message is answered first");
    assert!(matches!(got[0].response, Some(Rs::Started(_))), "{got:?}");
    assert!(matches!(got[1].response, Some(Rs::Action(_))), "{got:?}");
    assert_status(&end, Code::OutOfRange, "request", None);
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_cannot_be_decoded_is_invalid_argument_and_counted() {
    let t = start(test_config()).await;
    let before = metric_sum(
        &render(),
        "lmap_requests_total",
        &[("rpc", "Act"), ("code", "INVALID_ARGUMENT")],
    );
    // Field 1 (episode_id, a string) with two bytes that are not UTF-8.
    let s = raw_call(
        t.running.addr,
        "/lmap.v1.Planner/Act",
        vec![0x0a, 0x02, 0xff, 0xfe],
    )
    .await;
    assert_status(&s, Code::InvalidArgument, "request", None);
    let after = metric_sum(
        &render(),
        "lmap_requests_total",
        &[("rpc", "Act"), ("code", "INVALID_ARGUMENT")],
    );
    assert_eq!(after - before, 1.0);
    // The same inside a stream: the stream ends with INVALID_ARGUMENT, not INTERNAL.
    let mut grpc = tonic::client::Grpc::new(channel(t.running.addr).await.unwrap());
    grpc.ready().await.unwrap();
    // StreamRequest field 3 (act) holding the undecodable ActRequest.
    let bad = vec![0x1a, 0x04, 0x0a, 0x02, 0xff, 0xfe];
    let r = grpc
        .streaming(
            tonic::Request::new(tokio_stream::iter(vec![bad])),
            http::uri::PathAndQuery::from_static("/lmap.v1.Planner/ActStream"),
            RawCodec,
        )
        .await;
    let status = match r {
        Err(s) => s,
        Ok(resp) => {
            let mut st = resp.into_inner();
            loop {
                match st.message().await {
                    Ok(Some(_)) => continue,
                    Ok(None) => panic!("the stream ended OK"),
                    Err(s) => break s,
                }
            }
        }
    };
    assert_status(&status, Code::InvalidArgument, "request", None);
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_over_the_limit_is_resource_exhausted_named_and_counted() {
    let t = start(test_config()).await;
    let count = || {
        metric_sum(
            &render(),
            "lmap_requests_total",
            &[("rpc", "GetModelInfo"), ("code", "RESOURCE_EXHAUSTED")],
        )
    };
    let before = count();
    for size in [20_000usize, 100_000] {
        let mut c = t.client.clone();
        let mut req = tonic::Request::new(proto::GetModelInfoRequest::default());
        req.metadata_mut()
            .insert("x-big", "a".repeat(size).parse().unwrap());
        let s = c.get_model_info(req).await.unwrap_err();
        assert_status(&s, Code::ResourceExhausted, "metadata", None);
        assert!(s.message().contains("max_metadata_bytes"), "{s:?}");
    }
    assert_eq!(count() - before, 2.0);
    // Ordinary metadata still passes.
    let mut c = t.client.clone();
    let mut req = tonic::Request::new(proto::GetModelInfoRequest::default());
    req.metadata_mut()
        .insert("x-small", "a".repeat(1000).parse().unwrap());
    c.get_model_info(req).await.unwrap();
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_loris_connections_are_closed_and_real_clients_get_through() {
    let mut cfg = test_config();
    cfg.limits.max_connections = 16;
    cfg.limits.handshake_timeout_ms = 500;
    let t = start(cfg).await;
    let addr = t.running.addr;
    let dropped = |reason: &str| {
        metric_sum(
            &render(),
            "lmap_connections_dropped_total",
            &[("reason", reason)],
        )
    };
    let (limit0, handshake0) = (dropped("limit"), dropped("handshake_timeout"));
    // 40 connections that send 12 bytes of the HTTP/2 preface and then nothing.
    let mut loris = Vec::new();
    for _ in 0..40 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let _ = s.write_all(b"PRI * HTTP/2").await;
        loris.push(s);
    }
    // A new client gets an answer once the handshake timeout has freed the slots.
    let t0 = Instant::now();
    let info = loop {
        let attempt = tokio::time::timeout(Duration::from_secs(2), async {
            let ch = channel(addr).await.ok()?;
            proto::planner_client::PlannerClient::new(ch)
                .get_model_info(proto::GetModelInfoRequest::default())
                .await
                .ok()
        })
        .await;
        if let Ok(Some(info)) = attempt {
            break info;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no client got through"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(info.into_inner().model_name, "fake");
    // Every slow connection is closed, by the limit or by the handshake timeout.
    wait_until("every slow connection closed", || {
        dropped("handshake_timeout") - handshake0 + dropped("limit") - limit0 >= 40.0
    })
    .await;
    assert!(dropped("handshake_timeout") - handshake0 >= 8.0);
    assert!(dropped("limit") - limit0 >= 24.0, "over-limit connections");
    let open = metric_sum(&render(), "lmap_connections_open", &[]);
    assert!(open <= 16.0, "open connections {open}");
    drop(loris);
    t.running.stop().await.unwrap();
}

/// One unary call over a bare HTTP/2 connection with the given `grpc-timeout` header: unlike a
/// gRPC client, nothing on the client side enforces the deadline, so the answer is the server's.
/// Returns grpc-status and grpc-message.
async fn h2_call(
    addr: std::net::SocketAddr,
    path: &str,
    message: Vec<u8>,
    grpc_timeout: &str,
) -> (i32, String) {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (h2, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(conn);
    let mut h2 = h2.ready().await.unwrap();
    let req = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", grpc_timeout)
        .body(())
        .unwrap();
    let (resp, mut send) = h2.send_request(req, false).unwrap();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(message.len() as u32).to_be_bytes());
    frame.extend_from_slice(&message);
    send.send_data(frame.into(), true).unwrap();
    let (parts, mut body) = resp.await.unwrap().into_parts();
    let status_of = |h: &http::HeaderMap| {
        h.get("grpc-status").map(|v| {
            let code = v.to_str().unwrap().parse::<i32>().unwrap();
            let msg = h
                .get("grpc-message")
                .map(|m| m.to_str().unwrap().to_string())
                .unwrap_or_default();
            (code, msg)
        })
    };
    if let Some(s) = status_of(&parts.headers) {
        return s;
    }
    while let Some(d) = body.data().await {
        let _ = d.unwrap();
    }
    let trailers = body.trailers().await.unwrap().expect("trailers");
    status_of(&trailers).expect("grpc-status")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deadline_that_passes_on_the_server_is_deadline_exceeded() {
    use prost::Message;
    let t = start(test_config()).await;
    let mut c = t.client.clone();
    c.start_episode(start_req("d-1", 1)).await.unwrap();
    // Every forward pass takes 300 ms: the planner thread cannot answer within 100 ms.
    t.knobs
        .delay_us
        .store(300_000, std::sync::atomic::Ordering::SeqCst);
    let act = act_req("d-1", obs(0.2)).encode_to_vec();
    let (code, message) = h2_call(t.running.addr, "/lmap.v1.Planner/Act", act, "100m").await;
    assert_eq!(code, Code::DeadlineExceeded as i32, "{message}");
    assert!(message.starts_with("budget_ms"), "{message}");
    t.knobs
        .delay_us
        .store(0, std::sync::atomic::Ordering::SeqCst);
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_act_is_in_the_act_histogram() {
    let t = start(test_config()).await;
    let cancelled = || {
        metric_sum(
            &render(),
            "lmap_act_duration_seconds_count",
            &[("outcome", "cancelled")],
        )
    };
    let before = cancelled();
    let mut c = t.client.clone();
    c.start_episode(start_req("c-1", 1)).await.unwrap();
    t.knobs
        .delay_us
        .store(200_000, std::sync::atomic::Ordering::SeqCst);
    // The client gives up (no grpc-timeout): the call is dropped on the server.
    let r = tokio::time::timeout(Duration::from_millis(50), c.act(act_req("c-1", obs(0.3)))).await;
    assert!(r.is_err(), "the Act should still be running");
    wait_until("the cancelled Act recorded", || cancelled() - before >= 1.0).await;
    t.knobs
        .delay_us
        .store(0, std::sync::atomic::Ordering::SeqCst);
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_search_stopped_by_the_node_budget_says_so_and_not_budget_cut() {
    let mut cfg = test_config();
    cfg.limits.max_tree_nodes = 300;
    cfg.planner.max_nodes = 300;
    cfg.planner.iterations = 100_000;
    cfg.limits.max_iterations = 100_000;
    let t = start(cfg).await;
    let mut c = t.client.clone();
    c.start_episode(start_req("n-1", 1)).await.unwrap();
    let mut req = act_req("n-1", obs(0.4));
    req.budget_ms = Some(10_000);
    let t0 = Instant::now();
    let a = c.act(req).await.unwrap().into_inner();
    let s = a.stats.unwrap();
    assert!(s.node_budget_hit, "{s:?}");
    assert!(!s.budget_cut, "{s:?}");
    assert!(s.nodes <= 300, "{s:?}");
    assert!(
        t0.elapsed() < Duration::from_secs(9),
        "stopped by the node budget, not the clock"
    );
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_advertised_candidate_limit_is_the_accepted_one() {
    let t = start(test_config()).await;
    let mut c = t.client.clone();
    let info = c
        .get_model_info(proto::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    let max = info.limits.unwrap().max_root_candidates;
    assert_eq!(max, SPEC.codebook_size as u32);
    let with = |id: &str, n: u32| {
        let mut r = start_req(id, 1);
        r.overrides = Some(proto::PlannerSettings {
            root_candidates: Some(n),
            ..Default::default()
        });
        r
    };
    c.start_episode(with("r-ok", max)).await.unwrap();
    let s = c.start_episode(with("r-no", max + 1)).await.unwrap_err();
    assert_status(&s, Code::InvalidArgument, "overrides.root_candidates", None);
    t.running.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_answers_v1_and_v1alpha() {
    use tonic_reflection::pb::{v1, v1alpha};
    let t = start(test_config()).await;
    let ch = channel(t.running.addr).await.unwrap();
    let mut a = v1::server_reflection_client::ServerReflectionClient::new(ch.clone());
    let req = v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut r = a
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let v1_answer = format!("{:?}", r.message().await.unwrap().unwrap());
    assert!(v1_answer.contains("lmap.v1.Planner"), "{v1_answer}");
    let mut b = v1alpha::server_reflection_client::ServerReflectionClient::new(ch);
    let req = v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    };
    let mut r = b
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let alpha_answer = format!("{:?}", r.message().await.unwrap().unwrap());
    assert!(alpha_answer.contains("lmap.v1.Planner"), "{alpha_answer}");
    t.running.stop().await.unwrap();
}
