//! Prometheus metrics. Base units (seconds), low-cardinality labels (never an episode id).
//! Series of the planner threads carry `model`, the served model's name (`network` then tells the
//! prior from the VQ-VAE).
//! Served as Prometheus text at `GET /metrics` on the metrics port ([`serve_metrics`]). Where one
//! planner thread's view matters (its load, its passes, its margin) the series carry `thread`
//! (its index, `0`..`planner_threads`); everything else is the whole server's.
//!
//! | name | type | labels | meaning |
//! |---|---|---|---|
//! | `lmap_requests_total` | counter | `rpc`, `code` | finished gRPC calls by method and status code (every call, including ones rejected by auth, decoding or size limits; `CANCELLED` when the client went away) |
//! | `lmap_request_duration_seconds` | histogram | `rpc` | wall time of every gRPC call (streams: whole stream) |
//! | `lmap_act_duration_seconds` | histogram | `outcome` (`ok`, `error`, `cancelled`) | Act latency as the handler sees it (unary and stream; `cancelled`: the client went away first) |
//! | `lmap_stream_messages_total` | counter | `kind` (`start`, `act`, `end`, `empty`), `code` | ActStream messages by kind and status |
//! | `lmap_act_queue_seconds` | histogram | `model` | arrival of an Act to the start of its search |
//! | `lmap_act_search_seconds` | histogram | `model` | search time of a decision |
//! | `lmap_decision_iterations` | histogram | `model` | MCTS iterations per decision |
//! | `lmap_decisions_total` | counter | `model`, `rerooted`, `budget_cut` | decisions delivered |
//! | `lmap_tree_nodes` | histogram | | tree nodes at the end of a decision |
//! | `lmap_tree_reused_nodes` | histogram | | nodes carried over by re-rooting |
//! | `lmap_tree_nodes_total` | gauge | | nodes of all episodes' trees |
//! | `lmap_budget_slack_seconds` | histogram | | hard deadline minus answer time (negative: late) |
//! | `lmap_deadline_overruns_total` | counter | `model`, `outcome` (`cut`: best-so-far at the hard deadline, `late`: answered after it, `no_decision`: DEADLINE_EXCEEDED) | deadline overruns |
//! | `lmap_search_fallbacks_total` | counter | `model` | decisions whose tree could not answer before the deadline, answered from the prior's most likely code without search (`SearchStats.prior_fallback`) |
//! | `lmap_deadline_margin_seconds` | gauge | `model`, `thread` | current learned safety margin (each thread learns its own) |
//! | `lmap_model_forward_seconds` | histogram | `model`, `network` (`prior`, `vqvae`), `kind` | one merged forward pass |
//! | `lmap_model_batch_rows` | histogram | `model`, `network`, `kind`, `thread` | rows of a merged forward pass |
//! | `lmap_model_batch_requests` | histogram | `model`, `network`, `kind` | searches merged into one forward pass |
//! | `lmap_model_errors_total` | counter | `model`, `network`, `kind` | failed forward passes |
//! | `lmap_active_searches` | gauge | `model`, `thread` | decisions in progress on a planner thread |
//! | `lmap_planner_queue_depth` | gauge | `model`, `thread` | Acts queued for a planner thread that it has not taken yet |
//! | `lmap_planner_loop_seconds` | histogram | `model`, `thread` | one pass of a planner thread's loop over its decisions (search and forward passes; its waits for requests are not in it): `rate(…_sum)` is the thread's busy fraction |
//! | `lmap_cancelled_total` | counter | `stage` (`queued`, `search`) | Acts whose caller went away |
//! | `lmap_panics_total` | counter | `where` (`search`, `model`) | caught panics |
//! | `lmap_executor_restarts_total` | counter | | planner-loop restarts (of any thread) |
//! | `lmap_sessions_active` | gauge | | open episodes |
//! | `lmap_sessions_started_total` | counter | | episodes opened |
//! | `lmap_sessions_closed_total` | counter | `reason` (`ended`, `expired`, `evicted`) | episodes closed |
//! | `lmap_build_info` | gauge | `version`, `model_digest` | what is served: 1 for each model version taking new episodes, 0 once replaced |
//! | `lmap_model_info` | gauge | `model`, `version`, `digest` | 1 while that version of the model takes new episodes, 0 once a reload replaced it (or its folder went away); its open episodes finish on it |
//! | `lmap_model_loads_total` | counter | `model`, `outcome` (`loaded`, `refused`) | versions a model-repository rescan loaded, or refused (failed to load or warm up; the served version goes on serving) |
//! | `lmap_ready` | gauge | | 1 while health is SERVING (every planner thread warm), else 0 |
//! | `lmap_sessions_max` | gauge | | the open-episode limit (`--max-sessions`) |
//! | `lmap_tree_nodes_max` | gauge | | the node limit of all trees (`--global-max-nodes`) |
//! | `lmap_connections_open` | gauge | | open gRPC connections |
//! | `lmap_connections_max` | gauge | | the connection limit in force (`--max-connections`, below `ulimit -n`) |
//! | `lmap_connections_dropped_total` | counter | `reason` (`limit`, `handshake_timeout`) | connections closed by the server before any call |
//! | `lmap_accept_errors_total` | counter | `listener` (`grpc`, `metrics`) | failed `accept` calls (e.g. out of descriptors; retried after a growing pause) |

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::Duration;

use http_body_util::Full;
use hyper::body::{Bytes, Incoming};
use hyper::header::{HeaderValue, CONTENT_TYPE};
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::{TokioIo, TokioTimer};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use tokio::net::{TcpListener, TcpStream};

use crate::connections::accept_loop;

pub const REQUESTS: &str = "lmap_requests_total";
pub const REQUEST_SECONDS: &str = "lmap_request_duration_seconds";
pub const ACT_SECONDS: &str = "lmap_act_duration_seconds";
pub const STREAM_MESSAGES: &str = "lmap_stream_messages_total";
pub const QUEUE_SECONDS: &str = "lmap_act_queue_seconds";
pub const SEARCH_SECONDS: &str = "lmap_act_search_seconds";
pub const ITERATIONS: &str = "lmap_decision_iterations";
pub const DECISIONS: &str = "lmap_decisions_total";
pub const TREE_NODES: &str = "lmap_tree_nodes";
pub const REUSED_NODES: &str = "lmap_tree_reused_nodes";
pub const TREE_NODES_TOTAL: &str = "lmap_tree_nodes_total";
pub const BUDGET_SLACK: &str = "lmap_budget_slack_seconds";
pub const DEADLINE_OVERRUNS: &str = "lmap_deadline_overruns_total";
pub const FALLBACKS: &str = "lmap_search_fallbacks_total";
pub const DEADLINE_MARGIN: &str = "lmap_deadline_margin_seconds";
pub const FORWARD_SECONDS: &str = "lmap_model_forward_seconds";
pub const BATCH_ROWS: &str = "lmap_model_batch_rows";
pub const BATCH_REQUESTS: &str = "lmap_model_batch_requests";
pub const MODEL_ERRORS: &str = "lmap_model_errors_total";
pub const ACTIVE_SEARCHES: &str = "lmap_active_searches";
pub const QUEUE_DEPTH: &str = "lmap_planner_queue_depth";
pub const LOOP_SECONDS: &str = "lmap_planner_loop_seconds";
pub const CANCELLED: &str = "lmap_cancelled_total";
pub const PANICS: &str = "lmap_panics_total";
pub const EXECUTOR_RESTARTS: &str = "lmap_executor_restarts_total";
pub const SESSIONS_ACTIVE: &str = "lmap_sessions_active";
pub const SESSIONS_STARTED: &str = "lmap_sessions_started_total";
pub const SESSIONS_CLOSED: &str = "lmap_sessions_closed_total";
pub const BUILD_INFO: &str = "lmap_build_info";
pub const READY: &str = "lmap_ready";
pub const SESSIONS_MAX: &str = "lmap_sessions_max";
pub const TREE_NODES_MAX: &str = "lmap_tree_nodes_max";
pub const CONNECTIONS_OPEN: &str = "lmap_connections_open";
pub const CONNECTIONS_MAX: &str = "lmap_connections_max";
pub const CONNECTIONS_DROPPED: &str = "lmap_connections_dropped_total";
pub const ACCEPT_ERRORS: &str = "lmap_accept_errors_total";
pub const MODEL_INFO: &str = "lmap_model_info";
pub const MODEL_LOADS: &str = "lmap_model_loads_total";

/// Latency buckets, seconds: 50 µs to ~100 s, geometric ×1.5 (finer around 10–200 ms budgets).
pub fn latency_buckets() -> Vec<f64> {
    let mut v = Vec::new();
    let mut b = 5e-5;
    while b < 100.0 {
        v.push(b);
        b *= 1.5;
    }
    v
}

/// Slack buckets, seconds, symmetric around 0.
fn slack_buckets() -> Vec<f64> {
    let pos: Vec<f64> = latency_buckets()
        .into_iter()
        .filter(|&b| b <= 10.0)
        .collect();
    let mut v: Vec<f64> = pos.iter().rev().map(|b| -b).collect();
    v.push(0.0);
    v.extend(pos);
    v
}

/// Powers of two up to 2^20 (batch rows, iterations, nodes).
fn count_buckets() -> Vec<f64> {
    (0..=20).map(|i| (1u64 << i) as f64).collect()
}

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// Installs the global Prometheus recorder once per process (later calls return the same
/// handle). None if another recorder was installed first.
pub fn install() -> Option<PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let b = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &latency_buckets())
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(BUDGET_SLACK.into()), &slack_buckets())
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(BATCH_ROWS.into()), &count_buckets())
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(BATCH_REQUESTS.into()), &count_buckets())
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(ITERATIONS.into()), &count_buckets())
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(TREE_NODES.into()), &count_buckets())
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(REUSED_NODES.into()), &count_buckets())
                });
            let handle = b.and_then(|b| b.install_recorder()).ok()?;
            describe();
            Some(handle)
        })
        .clone()
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!(REQUESTS, "Finished gRPC calls by method and status code");
    describe_histogram!(REQUEST_SECONDS, Unit::Seconds, "Wall time of gRPC calls");
    describe_histogram!(
        ACT_SECONDS,
        Unit::Seconds,
        "Act latency by outcome (ok, error, cancelled by the client)"
    );
    describe_histogram!(QUEUE_SECONDS, Unit::Seconds, "Act arrival to search start");
    describe_histogram!(SEARCH_SECONDS, Unit::Seconds, "Search time per decision");
    describe_histogram!(ITERATIONS, "MCTS iterations per decision");
    describe_histogram!(FORWARD_SECONDS, Unit::Seconds, "Merged forward pass time");
    describe_histogram!(BATCH_ROWS, "Rows per merged forward pass");
    describe_gauge!(
        QUEUE_DEPTH,
        "Acts queued for a planner thread, not yet taken"
    );
    describe_histogram!(
        LOOP_SECONDS,
        Unit::Seconds,
        "One planner-loop pass over its decisions; rate of the sum is the busy fraction"
    );
    describe_histogram!(
        BUDGET_SLACK,
        Unit::Seconds,
        "Hard deadline minus answer time"
    );
    describe_counter!(DEADLINE_OVERRUNS, "Deadline overruns");
    describe_counter!(
        FALLBACKS,
        "Decisions answered from the prior without search: the tree could not answer in time"
    );
    describe_gauge!(SESSIONS_ACTIVE, "Open episodes");
    describe_counter!(SESSIONS_CLOSED, "Episodes closed by reason");
    describe_gauge!(TREE_NODES_TOTAL, "Nodes of all trees");
    // Counters of rare events exist from the start at 0, so that rates and alerts over them
    // have a series before the first event; so do the gauges of what is open.
    metrics::gauge!(SESSIONS_ACTIVE).set(0.0);
    metrics::gauge!(TREE_NODES_TOTAL).set(0.0);
    metrics::gauge!(CONNECTIONS_OPEN).set(0.0);
    metrics::counter!(EXECUTOR_RESTARTS).absolute(0);
    for place in ["search", "model"] {
        metrics::counter!(PANICS, "where" => place).absolute(0);
    }
    for stage in ["queued", "search"] {
        metrics::counter!(CANCELLED, "stage" => stage).absolute(0);
    }
}

/// Starts the series of a served model's rare events at 0 (so that `increase()` sees its first
/// fallback, overrun or failed forward pass too), under the executor's labels.
pub fn register_model(model: &str) {
    let model = model.to_string();
    metrics::counter!(FALLBACKS, "model" => model.clone()).absolute(0);
    for outcome in ["loaded", "refused"] {
        metrics::counter!(MODEL_LOADS, "model" => model.clone(), "outcome" => outcome).absolute(0);
    }
    for outcome in ["cut", "late", "no_decision"] {
        metrics::counter!(DEADLINE_OVERRUNS, "model" => model.clone(), "outcome" => outcome)
            .absolute(0);
    }
    for (network, kind) in [
        ("prior", "code_probs"),
        ("prior", "outcome_probs"),
        ("vqvae", "decode_one"),
        ("vqvae", "decode_two"),
    ] {
        metrics::counter!(MODEL_ERRORS, "model" => model.clone(), "network" => network, "kind" => kind)
            .absolute(0);
    }
}

/// Serves `GET /metrics` (Prometheus text; any other path or method is 404) over HTTP/1.1 on
/// `listener` until the task is dropped; also runs the recorder's upkeep. A failing accept
/// (out of file descriptors, say) is retried with a growing pause ([`accept_loop`]).
pub async fn serve_metrics(listener: TcpListener, handle: PrometheusHandle) {
    let upkeep = {
        let handle = handle.clone();
        AbortOnDrop(tokio::spawn(async move {
            let mut t = tokio::time::interval(Duration::from_secs(5));
            loop {
                t.tick().await;
                handle.run_upkeep();
            }
        }))
    };
    accept_loop(
        "metrics",
        || async { Some(listener.accept().await.map(|(sock, _)| sock)) },
        tokio::time::sleep,
        |sock| serve_connection(sock, handle.clone()),
    )
    .await;
    drop(upkeep);
}

/// Binds the metrics listener (port 0 picks a free port).
pub async fn bind(addr: SocketAddr) -> std::io::Result<TcpListener> {
    TcpListener::bind(addr).await
}

/// Aborts its task when dropped (the upkeep ends with the listener).
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// One HTTP/1.1 connection (keep-alive; headers within 5 s).
fn serve_connection(sock: TcpStream, handle: PrometheusHandle) {
    tokio::spawn(async move {
        let service = hyper::service::service_fn(move |req| {
            let handle = handle.clone();
            async move { Ok::<_, Infallible>(respond(&req, &handle)) }
        });
        let r = hyper::server::conn::http1::Builder::new()
            .timer(TokioTimer::new())
            .header_read_timeout(Duration::from_secs(5))
            .serve_connection(TokioIo::new(sock), service)
            .await;
        if let Err(e) = r {
            tracing::debug!(error = %e, "metrics connection");
        }
    });
}

fn respond(req: &Request<Incoming>, handle: &PrometheusHandle) -> Response<Full<Bytes>> {
    let (status, ctype, body) = if req.method() == Method::GET && req.uri().path() == "/metrics" {
        (StatusCode::OK, "text/plain; version=0.0.4", handle.render())
    } else {
        (
            StatusCode::NOT_FOUND,
            "text/plain",
            "not found: try /metrics\n".to_string(),
        )
    };
    let mut resp = Response::new(Full::new(Bytes::from(body)));
    *resp.status_mut() = status;
    resp.headers_mut()
        .insert(CONTENT_TYPE, HeaderValue::from_static(ctype));
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn get(addr: SocketAddr, path: &str) -> String {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut sock = TcpStream::connect(addr).await.unwrap();
        let req = format!("GET {path} HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n");
        sock.write_all(req.as_bytes()).await.unwrap();
        let mut out = String::new();
        sock.read_to_string(&mut out).await.unwrap();
        out
    }

    #[tokio::test]
    async fn metrics_are_served_over_http_and_other_paths_are_not_found() {
        let handle = install().expect("the recorder");
        let listener = bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let server = tokio::spawn(serve_metrics(listener, handle));
        let page = get(addr, "/metrics?x=1").await;
        assert!(page.starts_with("HTTP/1.1 200 OK\r\n"), "{page}");
        assert!(
            page.contains("content-type: text/plain; version=0.0.4\r\n"),
            "{page}"
        );
        assert!(page.contains("lmap_executor_restarts_total 0"), "{page}");
        let page = get(addr, "/").await;
        assert!(page.starts_with("HTTP/1.1 404 Not Found\r\n"), "{page}");
        server.abort();
    }
}
