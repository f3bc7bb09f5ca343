//! Shared helpers of the in-process service tests: a fake backend (seeded random world, an
//! optional per-forward delay, a panic trigger, a hold on the planner thread's start), a server
//! on an ephemeral loopback port, a tonic client, and status assertions.
#![allow(dead_code)]

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{EvalError, Evaluator, ModelRequest, ModelResponse, ModelSpec};
use lmap_server::config::ServerConfig;
use lmap_server::error::{FIELD_KEY, REASON_KEY};
use lmap_server::proto::planner_client::PlannerClient;
use lmap_server::proto::{self};
use lmap_server::server::{self, Backend, Running};
use lmap_server::service::ModelIdentity;
use tonic::transport::Channel;
use tonic::Code;

pub const SPEC: ModelSpec = ModelSpec {
    obs_dim: 4,
    act_dim: 2,
    macro_len: 3,
    codebook_size: 32,
};

/// A state value that makes the fake model panic.
pub const PANIC_VALUE: f32 = 999.0;

/// Knobs of the fake model, shared with the test.
#[derive(Default)]
pub struct Knobs {
    /// Microseconds slept per forward pass.
    pub delay_us: AtomicU64,
    /// Forward passes run.
    pub forwards: AtomicU64,
    /// Forward passes run by each of the first four planner threads.
    pub forwards_on: [AtomicU64; 4],
    /// Evaluators built (1 + rebuilds).
    pub builds: AtomicU64,
    /// While set, building the evaluator waits: the planner thread has not started, and Acts
    /// stay in its queue.
    pub hold: AtomicBool,
}

struct Fake {
    inner: WorldEvaluator<RandomWorld>,
    knobs: Arc<Knobs>,
    /// Its planner thread.
    thread: usize,
}

impl Evaluator for Fake {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn evaluate(&mut self, r: &ModelRequest) -> Result<ModelResponse, EvalError> {
        self.knobs.forwards.fetch_add(1, Ordering::Relaxed);
        if let Some(n) = self.knobs.forwards_on.get(self.thread) {
            n.fetch_add(1, Ordering::Relaxed);
        }
        if r.states().contains(&PANIC_VALUE) {
            panic!("fake model: panic trigger in the request");
        }
        let d = self.knobs.delay_us.load(Ordering::Relaxed);
        if d > 0 {
            std::thread::sleep(Duration::from_micros(d));
        }
        self.inner.calls.clear();
        self.inner.evaluate(r)
    }
}

pub fn fake_backend(knobs: Arc<Knobs>) -> Backend {
    Backend {
        spec: SPEC,
        identity: ModelIdentity {
            env_id: "fake/random-world".into(),
            name: "fake".into(),
            digest: "sha256:fake".into(),
            precision: "f32".into(),
            precision_reason: "fake: configured".into(),
            decoder_heads: 1,
        },
        normalizer: None,
        factory: Arc::new(move |thread| {
            while knobs.hold.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(1));
            }
            knobs.builds.fetch_add(1, Ordering::Relaxed);
            Ok(Box::new(Fake {
                inner: WorldEvaluator::new(RandomWorld::new(SPEC, 11)),
                knobs: knobs.clone(),
                thread,
            }) as Box<dyn Evaluator>)
        }),
        planner_defaults: Default::default(),
    }
}

pub fn test_config() -> ServerConfig {
    let mut c = ServerConfig {
        checkpoint: Some("unused".into()),
        listen: "127.0.0.1:0".parse().unwrap(),
        ..ServerConfig::default()
    };
    c.executor.max_batch_rows = 64;
    // A pool of two whatever the machine: the tests run the pool, not one thread.
    c.executor.planner_threads = 2;
    c.executor.warmup = true;
    c.planner.iterations = 20;
    c.limits.default_budget_ms = 2000;
    c
}

pub struct TestServer {
    pub running: Running,
    pub client: PlannerClient<Channel>,
    pub knobs: Arc<Knobs>,
}

pub async fn start(cfg: ServerConfig) -> TestServer {
    let t = start_held(cfg).await;
    t.knobs.hold.store(false, Ordering::SeqCst);
    t.running.ready().await;
    t
}

/// A server whose planner thread waits for `knobs.hold` to be cleared before it builds the
/// evaluator (and so before it takes any Act from its queue).
pub async fn start_held(cfg: ServerConfig) -> TestServer {
    let _ = lmap_server::metrics::install();
    let knobs = Arc::new(Knobs::default());
    knobs.hold.store(true, Ordering::SeqCst);
    let running = server::spawn(cfg, fake_backend(knobs.clone()))
        .await
        .unwrap();
    let client = connect(running.addr).await;
    TestServer {
        running,
        client,
        knobs,
    }
}

/// Waits until `cond` holds, polling; panics after a minute (a hang, not a slow machine).
pub async fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = std::time::Instant::now();
    while !cond() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "never happened: {what}"
        );
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

/// Waits until the fake model has run `n` forward passes in all.
pub async fn wait_for_forwards(knobs: &Knobs, n: u64) {
    wait_until(&format!("{n} forward passes"), || {
        knobs.forwards.load(Ordering::SeqCst) >= n
    })
    .await
}

pub async fn connect(addr: std::net::SocketAddr) -> PlannerClient<Channel> {
    let ch = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    PlannerClient::new(ch).max_decoding_message_size(64 << 20)
}

/// Asserts the code, that the message starts with the field, and the trailers.
pub fn assert_status(s: &tonic::Status, code: Code, field: &str, reason: Option<&str>) {
    assert_eq!(s.code(), code, "status {s:?}");
    assert!(
        s.message().starts_with(&format!("{field}:")),
        "message {:?} does not name {field}",
        s.message()
    );
    let f = s.metadata().get(FIELD_KEY).and_then(|v| v.to_str().ok());
    assert_eq!(f, Some(field), "lmap-error-field of {s:?}");
    let r = s.metadata().get(REASON_KEY).and_then(|v| v.to_str().ok());
    assert_eq!(r, reason, "lmap-error-reason of {s:?}");
}

pub fn start_req(id: &str, seed: u64) -> proto::StartEpisodeRequest {
    proto::StartEpisodeRequest {
        episode_id: id.into(),
        seed: Some(seed),
        default_budget_ms: None,
        overrides: None,
        model: String::new(),
    }
}

pub fn act_req(id: &str, obs: Vec<f32>) -> proto::ActRequest {
    proto::ActRequest {
        episode_id: id.into(),
        observation: obs,
        budget_ms: None,
        max_iterations: None,
        execute_actions: None,
    }
}

pub fn obs(x: f32) -> Vec<f32> {
    vec![x, 0.25, -0.5, 0.0]
}

/// Value of `name{labels...}` in Prometheus text (summing every series that has all labels).
pub fn metric_sum(text: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter(|l| l.starts_with(name) && l[name.len()..].starts_with(['{', ' ']))
        .filter(|l| {
            labels
                .iter()
                .all(|(k, v)| l.contains(&format!("{k}=\"{v}\"")))
        })
        .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
        .sum()
}

pub fn render() -> String {
    lmap_server::metrics::install()
        .map(|h| h.render())
        .unwrap_or_default()
}
