//! lmap-soak: a long-running soak of the real `lmap-server` binary (docs/soak.md). Starts the
//! server as a child process (or attaches to a running one), drives `--episodes` concurrent
//! episodes for `--duration` (StartEpisode, `--steps` Acts, EndEpisode, a new episode), with a
//! seeded `--bad-fraction` of the calls replaced by bad requests of known expected status, and
//! reports:
//!
//! - the server's RSS (`VmRSS` of `/proc/<pid>/status`) after the warm-up and at the end, and
//!   whether it is flat within `--rss-tolerance-pct`;
//! - per `--window`: decisions/s and the p50/p99 latency of the good Acts;
//! - errors by rpc and gRPC code: those of bad requests against their expected code, and every
//!   error of a good request (a failure);
//! - whether the server's `lmap_requests_total{rpc,code}` moved by exactly the client's own
//!   counts per rpc and code between a scrape before the first call and one after the last.
//!
//! Exits 1 when a check fails, 2 when the soak could not run.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Parser;
use lmap_server::error::code_label;
use lmap_server::proto::planner_client::PlannerClient;
use lmap_server::proto::{self};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tonic::transport::Channel;
use tonic::Status;

#[derive(Parser, Debug, Clone)]
#[command(
    name = "lmap-soak",
    about = "Soak of the lmap-server binary: RSS, latency windows, error codes, metrics accounting"
)]
struct Args {
    /// Checkpoint directory: served by the spawned server, and its manifest's observation mean
    /// and std shape the observations (also when attaching).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The server binary to start (ignored with --addr).
    #[arg(long, default_value = "target/release/lmap-server")]
    server_bin: PathBuf,
    /// An extra argument for the spawned server (repeatable), e.g. --server-arg=--max-batch-rows=128.
    #[arg(long = "server-arg", allow_hyphen_values = true)]
    server_args: Vec<String>,
    /// Attach to a running server at this gRPC address (host:port) instead of starting one.
    /// The server must serve nobody else during the soak, or the accounting cannot match.
    #[arg(long, requires_all = ["metrics_url", "server_pid"])]
    addr: Option<String>,
    /// With --addr: the server's metrics page (http://host:port/metrics).
    #[arg(long, requires = "addr")]
    metrics_url: Option<String>,
    /// With --addr: the server's process id (its RSS is read from /proc).
    #[arg(long, requires = "addr")]
    server_pid: Option<u32>,
    /// Concurrent episodes.
    #[arg(long, default_value_t = 64)]
    episodes: usize,
    /// Measured duration (e.g. 30m, 90s, 1h, 1m30s).
    #[arg(long, default_value = "30m", value_parser = parse_duration)]
    duration: Duration,
    /// Report window (decisions/s, latency percentiles, RSS per window).
    #[arg(long, default_value = "5m", value_parser = parse_duration)]
    window: Duration,
    /// Warm-up with the same traffic before the start RSS is read (0s: none).
    #[arg(long, default_value = "1m", value_parser = parse_duration)]
    warmup: Duration,
    /// Fraction of calls that are bad requests.
    #[arg(long, default_value_t = 0.05)]
    bad_fraction: f64,
    /// Acts per episode before EndEpisode and a new episode.
    #[arg(long, default_value_t = 200)]
    steps: u32,
    /// Budget of every good Act, milliseconds.
    #[arg(long, default_value_t = 100)]
    budget_ms: u32,
    /// Iteration cap of every good Act (0: none; the budget alone stops the search).
    #[arg(long, default_value_t = 50)]
    iterations: u32,
    /// RNG seed (observations, bad-request choice, episode seeds).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest accepted change of RSS from the start (after warm-up) to the end, percent.
    #[arg(long, default_value_t = 5.0)]
    rss_tolerance_pct: f64,
    /// Seconds the spawned server may take to report ready.
    #[arg(long, default_value_t = 300)]
    ready_timeout_s: u64,
    /// Directory for report.json, report.md (and server.log when the server is spawned).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `90`, `90s`, `500ms`, `5m`, `1h`, `1m30s`.
fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    if s.is_empty() {
        return Err("empty duration".into());
    }
    if let Ok(secs) = s.parse::<f64>() {
        return Ok(Duration::from_secs_f64(secs.max(0.0)));
    }
    let mut total = 0.0;
    let mut rest = s;
    while !rest.is_empty() {
        let n = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .ok_or_else(|| format!("{s:?}: a number needs a unit (ms, s, m, h)"))?;
        let v: f64 = rest[..n]
            .parse()
            .map_err(|_| format!("{s:?}: bad number {:?}", &rest[..n]))?;
        rest = &rest[n..];
        let u = rest
            .find(|c: char| c.is_ascii_digit())
            .unwrap_or(rest.len());
        let unit = match &rest[..u] {
            "ms" => 1e-3,
            "s" => 1.0,
            "m" => 60.0,
            "h" => 3600.0,
            other => return Err(format!("{s:?}: unknown unit {other:?} (ms, s, m, h)")),
        };
        total += v * unit;
        rest = &rest[u..];
    }
    Ok(Duration::from_secs_f64(total))
}

// ---------------------------------------------------------------------------------------------
// Bad requests

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Bad {
    ActNan,
    ActInf,
    ActShortObs,
    ActLongObs,
    ActOversizedMessage,
    ActBudgetLow,
    ActBudgetHigh,
    ActBadIterations,
    ActBadExecute,
    ActUnknownId,
    ActEndedId,
    ActLongId,
    ActEmptyId,
    ActBadCharId,
    StartBadSettings,
    StartBadBudget,
    StartLongId,
    StartOpenId,
    EndUnknownId,
    EndEndedId,
    EndEmptyId,
}

impl Bad {
    const ALL: [Bad; 21] = [
        Bad::ActNan,
        Bad::ActInf,
        Bad::ActShortObs,
        Bad::ActLongObs,
        Bad::ActOversizedMessage,
        Bad::ActBudgetLow,
        Bad::ActBudgetHigh,
        Bad::ActBadIterations,
        Bad::ActBadExecute,
        Bad::ActUnknownId,
        Bad::ActEndedId,
        Bad::ActLongId,
        Bad::ActEmptyId,
        Bad::ActBadCharId,
        Bad::StartBadSettings,
        Bad::StartBadBudget,
        Bad::StartLongId,
        Bad::StartOpenId,
        Bad::EndUnknownId,
        Bad::EndEndedId,
        Bad::EndEmptyId,
    ];

    fn name(self) -> &'static str {
        match self {
            Bad::ActNan => "act: NaN in observation",
            Bad::ActInf => "act: Inf in observation",
            Bad::ActShortObs => "act: observation too short (or empty)",
            Bad::ActLongObs => "act: observation too long",
            Bad::ActOversizedMessage => "act: message over max_message_bytes",
            Bad::ActBudgetLow => "act: budget_ms below min",
            Bad::ActBudgetHigh => "act: budget_ms above max",
            Bad::ActBadIterations => "act: max_iterations 0 or above max",
            Bad::ActBadExecute => "act: execute_actions 0 or above macro_len",
            Bad::ActUnknownId => "act: unknown episode id",
            Bad::ActEndedId => "act: ended episode id",
            Bad::ActLongId => "act: episode id too long",
            Bad::ActEmptyId => "act: empty episode id",
            Bad::ActBadCharId => "act: episode id with a bad character",
            Bad::StartBadSettings => "start: bad PlannerSettings",
            Bad::StartBadBudget => "start: default_budget_ms out of range",
            Bad::StartLongId => "start: episode id too long",
            Bad::StartOpenId => "start: id of an open episode",
            Bad::EndUnknownId => "end: unknown episode id",
            Bad::EndEndedId => "end: ended episode id",
            Bad::EndEmptyId => "end: empty episode id",
        }
    }

    fn rpc(self) -> &'static str {
        match self {
            Bad::StartBadSettings | Bad::StartBadBudget | Bad::StartLongId | Bad::StartOpenId => {
                "StartEpisode"
            }
            Bad::EndUnknownId | Bad::EndEndedId | Bad::EndEmptyId => "EndEpisode",
            _ => "Act",
        }
    }

    /// The expected code, and for NOT_FOUND the expected `lmap-error-reason`.
    fn expected(self) -> (&'static str, Option<&'static str>) {
        match self {
            Bad::ActOversizedMessage => ("OUT_OF_RANGE", None),
            Bad::ActUnknownId | Bad::EndUnknownId => ("NOT_FOUND", Some("unknown")),
            Bad::ActEndedId | Bad::EndEndedId => ("NOT_FOUND", Some("ended")),
            Bad::StartOpenId => ("ALREADY_EXISTS", None),
            _ => ("INVALID_ARGUMENT", None),
        }
    }

    fn expected_label(self) -> String {
        match self.expected() {
            (c, Some(r)) => format!("{c} ({r})"),
            (c, None) => c.to_string(),
        }
    }

    /// Whether the kind needs an open episode of the task (bad fields on a real episode), or an
    /// id the task has ended.
    fn needs(self) -> (bool, bool) {
        match self {
            Bad::ActNan
            | Bad::ActInf
            | Bad::ActShortObs
            | Bad::ActLongObs
            | Bad::ActBudgetLow
            | Bad::ActBudgetHigh
            | Bad::ActBadIterations
            | Bad::ActBadExecute
            | Bad::StartOpenId => (true, false),
            Bad::ActEndedId | Bad::EndEndedId => (false, true),
            _ => (false, false),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Tallies

#[derive(Debug, Default, Clone)]
struct Window {
    decisions: u64,
    lat: Vec<f64>,
    budget_cut: u64,
    good: u64,
    bad: u64,
    good_errors: u64,
    bad_unexpected: u64,
    rss_kb: Option<u64>,
}

#[derive(Debug, Default, Clone)]
struct BadTally {
    sent: u64,
    as_expected: u64,
    got: BTreeMap<String, u64>,
}

#[derive(Debug, Default)]
struct Tally {
    /// Every call sent since the first scrape, by (rpc, code as the client saw it).
    sent: BTreeMap<(String, String), u64>,
    good: u64,
    bad: u64,
    good_errors: BTreeMap<(String, String), u64>,
    good_error_samples: Vec<String>,
    bad_kinds: BTreeMap<Bad, BadTally>,
    bad_unexpected_samples: Vec<String>,
    /// Good Acts answered OK (decisions), both phases.
    decisions: u64,
    windows: Vec<Window>,
}

/// The measured phase's clock: window `k` is [t0 + k·len, t0 + (k+1)·len).
#[derive(Debug, Clone, Copy)]
struct Clock {
    t0: Instant,
    len: Duration,
    n: usize,
}

impl Clock {
    fn index(&self, t: Instant) -> usize {
        let k =
            (t.saturating_duration_since(self.t0).as_secs_f64() / self.len.as_secs_f64()) as usize;
        k.min(self.n - 1)
    }
}

enum Class {
    Good,
    Bad(Bad),
}

const SAMPLES: usize = 20;

impl Tally {
    fn record(
        &mut self,
        clock: Option<Clock>,
        rpc: &'static str,
        r: &Result<(), Status>,
        class: Class,
        decision: Option<(f64, bool)>,
    ) {
        let code = match r {
            Ok(()) => "OK",
            Err(s) => code_label(s.code()),
        };
        *self.sent.entry((rpc.into(), code.into())).or_default() += 1;
        // The warm-up has no windows: its calls count in a scratch one.
        let mut scratch = Window::default();
        let w = match clock {
            Some(c) => &mut self.windows[c.index(Instant::now())],
            None => &mut scratch,
        };
        match class {
            Class::Good => {
                self.good += 1;
                w.good += 1;
                if let Err(s) = r {
                    *self
                        .good_errors
                        .entry((rpc.into(), code.into()))
                        .or_default() += 1;
                    if self.good_error_samples.len() < SAMPLES {
                        self.good_error_samples
                            .push(format!("{rpc} {code}: {}", s.message()));
                    }
                    w.good_errors += 1;
                } else if let Some((lat, cut)) = decision {
                    self.decisions += 1;
                    w.decisions += 1;
                    w.lat.push(lat);
                    w.budget_cut += cut as u64;
                }
            }
            Class::Bad(kind) => {
                self.bad += 1;
                w.bad += 1;
                let reason = match r {
                    Err(s) => s
                        .metadata()
                        .get("lmap-error-reason")
                        .and_then(|v| v.to_str().ok())
                        .map(str::to_string),
                    Ok(()) => None,
                };
                let got = match &reason {
                    Some(reason) if code == "NOT_FOUND" => format!("{code} ({reason})"),
                    _ => code.to_string(),
                };
                let (want, want_reason) = kind.expected();
                let ok =
                    code == want && (want_reason.is_none() || reason.as_deref() == want_reason);
                let t = self.bad_kinds.entry(kind).or_default();
                t.sent += 1;
                *t.got.entry(got.clone()).or_default() += 1;
                if ok {
                    t.as_expected += 1;
                } else {
                    if self.bad_unexpected_samples.len() < SAMPLES {
                        let msg = r.as_ref().err().map(|s| s.message()).unwrap_or("");
                        self.bad_unexpected_samples.push(format!(
                            "{}: expected {}, got {got}: {msg}",
                            kind.name(),
                            kind.expected_label()
                        ));
                    }
                    w.bad_unexpected += 1;
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The driver

struct Shared {
    client: PlannerClient<Channel>,
    obs_dim: usize,
    macro_len: u32,
    limits: proto::Limits,
    mean: Vec<f32>,
    std: Vec<f32>,
    args: Args,
    tally: Mutex<Tally>,
    /// Set when the spawned server exited: the tasks stop.
    abort: AtomicBool,
}

struct Phase {
    tag: &'static str,
    until: Instant,
    clock: Option<Clock>,
}

struct Task {
    idx: usize,
    rng: ChaCha8Rng,
    open: Option<String>,
    ended: Option<String>,
    obs: Vec<f32>,
    serial: u64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    /// A per-call limit far above any budget: a call the server never answers is a failure
    /// (recorded as CANCELLED, which is what the server counts when the client goes away).
    fn call_limit(&self) -> Duration {
        Duration::from_millis(self.args.budget_ms as u64) + Duration::from_secs(30)
    }

    async fn timed<T>(
        &self,
        f: impl std::future::Future<Output = Result<tonic::Response<T>, Status>>,
    ) -> (Result<T, Status>, f64) {
        let t = Instant::now();
        let r = match tokio::time::timeout(self.call_limit(), f).await {
            Ok(r) => r.map(|r| r.into_inner()),
            Err(_) => Err(Status::cancelled(
                "lmap-soak: no answer within the call limit",
            )),
        };
        (r, t.elapsed().as_secs_f64())
    }

    fn record(
        &self,
        phase: &Phase,
        rpc: &'static str,
        r: &Result<(), Status>,
        class: Class,
        decision: Option<(f64, bool)>,
    ) {
        lock(&self.tally).record(phase.clock, rpc, r, class, decision);
    }

    fn fresh_obs(&self, rng: &mut ChaCha8Rng) -> Vec<f32> {
        self.mean
            .iter()
            .zip(&self.std)
            .map(|(m, s)| m + s * (rng.random::<f32>() * 2.0 - 1.0))
            .collect()
    }

    /// The next observation of an episode: a random walk around the checkpoint's mean (steps of
    /// 0.2 std, kept within 3 std).
    fn next_obs(&self, t: &mut Task) {
        for ((x, m), s) in t.obs.iter_mut().zip(&self.mean).zip(&self.std) {
            let step = 0.2 * s * (t.rng.random::<f32>() * 2.0 - 1.0);
            *x = (*x + step).clamp(m - 3.0 * s, m + 3.0 * s);
        }
    }

    fn act_request(&self, id: &str, obs: Vec<f32>) -> proto::ActRequest {
        proto::ActRequest {
            episode_id: id.to_string(),
            observation: obs,
            budget_ms: Some(self.args.budget_ms),
            max_iterations: (self.args.iterations > 0).then_some(self.args.iterations),
            execute_actions: Some(1),
        }
    }

    fn stopping(&self, phase: &Phase) -> bool {
        self.abort.load(Ordering::Relaxed) || Instant::now() >= phase.until
    }

    /// Before each good call: with probability p a bad call takes the slot, again and again,
    /// so that the fraction of bad calls is p.
    async fn bad_slots(&self, t: &mut Task, phase: &Phase) {
        let p = self.args.bad_fraction.clamp(0.0, 0.95);
        while t.rng.random::<f64>() < p && !self.abort.load(Ordering::Relaxed) {
            let kinds: Vec<Bad> = Bad::ALL
                .iter()
                .copied()
                .filter(|k| {
                    let (open, ended) = k.needs();
                    (!open || t.open.is_some()) && (!ended || t.ended.is_some())
                })
                .collect();
            let kind = kinds[t.rng.random_range(0..kinds.len())];
            self.bad_call(t, kind, phase).await;
        }
    }

    async fn bad_call(&self, t: &mut Task, kind: Bad, phase: &Phase) {
        let lim = &self.limits;
        let mut c = self.client.clone();
        let open = t.open.clone().unwrap_or_default();
        let ended = t.ended.clone().unwrap_or_default();
        t.serial += 1;
        let fresh = format!("soak-{}-bad-{}-{}", phase.tag, t.idx, t.serial);
        let unknown = format!("soak-unknown-{:016x}", t.rng.random::<u64>());
        let long_id = "x".repeat(lim.max_episode_id_len as usize + 1 + t.rng.random_range(0..64));
        let mut obs = t.obs.clone();
        let rpc = kind.rpc();
        let r: Result<(), Status> = match kind.rpc() {
            "Act" => {
                let id = match kind {
                    Bad::ActUnknownId | Bad::ActOversizedMessage => unknown,
                    Bad::ActEndedId => ended,
                    Bad::ActLongId => long_id,
                    Bad::ActEmptyId => String::new(),
                    Bad::ActBadCharId => "soak bad/id!".into(),
                    _ => open,
                };
                let i = t.rng.random_range(0..self.obs_dim);
                match kind {
                    Bad::ActNan => obs[i] = f32::NAN,
                    Bad::ActInf => {
                        obs[i] = if t.rng.random() {
                            f32::INFINITY
                        } else {
                            f32::NEG_INFINITY
                        }
                    }
                    Bad::ActShortObs => obs.truncate(t.rng.random_range(0..self.obs_dim)),
                    Bad::ActLongObs => obs.extend((0..t.rng.random_range(1..=8)).map(|_| 0.0)),
                    Bad::ActOversizedMessage => {
                        obs = vec![0.5; lim.max_message_bytes as usize / 4 + 1024]
                    }
                    _ => {}
                }
                let mut req = self.act_request(&id, obs);
                match kind {
                    Bad::ActBudgetLow if lim.min_budget_ms > 0 => {
                        req.budget_ms = Some(lim.min_budget_ms - 1)
                    }
                    Bad::ActBudgetLow | Bad::ActBudgetHigh => {
                        req.budget_ms = Some(if t.rng.random() {
                            lim.max_budget_ms.saturating_add(1)
                        } else {
                            u32::MAX
                        })
                    }
                    Bad::ActBadIterations => {
                        req.max_iterations = Some(if t.rng.random() {
                            0
                        } else {
                            lim.max_iterations.saturating_add(1)
                        })
                    }
                    Bad::ActBadExecute => {
                        req.execute_actions = Some(if t.rng.random() {
                            0
                        } else {
                            self.macro_len + 1
                        })
                    }
                    _ => {}
                }
                self.timed(c.act(req)).await.0.map(|_| ())
            }
            "StartEpisode" => {
                let mut req = proto::StartEpisodeRequest {
                    episode_id: fresh,
                    seed: Some(t.rng.random()),
                    default_budget_ms: None,
                    overrides: None,
                    model: String::new(),
                };
                match kind {
                    Bad::StartBadSettings => req.overrides = Some(bad_settings(&mut t.rng, lim)),
                    Bad::StartBadBudget => {
                        req.default_budget_ms = Some(if t.rng.random() && lim.min_budget_ms > 0 {
                            lim.min_budget_ms - 1
                        } else {
                            lim.max_budget_ms.saturating_add(1)
                        })
                    }
                    Bad::StartLongId => req.episode_id = long_id,
                    Bad::StartOpenId => req.episode_id = open,
                    _ => {}
                }
                let id = req.episode_id.clone();
                let r = self.timed(c.start_episode(req)).await.0;
                // A bad StartEpisode the server accepted opened an episode: close it again.
                if let Ok(resp) = &r {
                    if kind != Bad::StartOpenId {
                        let id = if resp.episode_id.is_empty() {
                            id
                        } else {
                            resp.episode_id.clone()
                        };
                        let e = self
                            .timed(c.end_episode(proto::EndEpisodeRequest { episode_id: id }))
                            .await
                            .0
                            .map(|_| ());
                        self.record(phase, "StartEpisode", &Ok(()), Class::Bad(kind), None);
                        self.record(phase, "EndEpisode", &e, Class::Good, None);
                        return;
                    }
                }
                r.map(|_| ())
            }
            _ => {
                let id = match kind {
                    Bad::EndEndedId => ended,
                    Bad::EndEmptyId => String::new(),
                    _ => unknown,
                };
                self.timed(c.end_episode(proto::EndEpisodeRequest { episode_id: id }))
                    .await
                    .0
                    .map(|_| ())
            }
        };
        self.record(phase, rpc, &r, Class::Bad(kind), None);
    }

    async fn run_task(self: Arc<Self>, mut t: Task, phase: Arc<Phase>) {
        let mut c = self.client.clone();
        let pause = Duration::from_millis(50);
        while !self.stopping(&phase) {
            self.bad_slots(&mut t, &phase).await;
            t.serial += 1;
            let id = format!("soak-{}-{}-{}", phase.tag, t.idx, t.serial);
            let req = proto::StartEpisodeRequest {
                episode_id: id.clone(),
                seed: Some(t.rng.random()),
                default_budget_ms: None,
                overrides: None,
                model: String::new(),
            };
            let r = self.timed(c.start_episode(req)).await.0.map(|_| ());
            let failed = r.is_err();
            self.record(&phase, "StartEpisode", &r, Class::Good, None);
            if failed {
                tokio::time::sleep(pause).await;
                continue;
            }
            t.open = Some(id.clone());
            t.obs = self.fresh_obs(&mut t.rng);
            let mut gone = false;
            for _ in 0..self.args.steps {
                if self.stopping(&phase) {
                    break;
                }
                self.bad_slots(&mut t, &phase).await;
                let req = self.act_request(&id, t.obs.clone());
                let (r, lat) = self.timed(c.act(req)).await;
                let cut = r
                    .as_ref()
                    .is_ok_and(|a| a.stats.as_ref().is_some_and(|s| s.budget_cut));
                let r = r.map(|_| ());
                let err = r.as_ref().err().map(|s| s.code());
                self.record(&phase, "Act", &r, Class::Good, Some((lat, cut)));
                match err {
                    None => self.next_obs(&mut t),
                    Some(tonic::Code::NotFound) => {
                        gone = true;
                        break;
                    }
                    Some(_) => tokio::time::sleep(pause).await,
                }
            }
            t.open = None;
            if gone {
                continue;
            }
            self.bad_slots(&mut t, &phase).await;
            let r = self
                .timed(c.end_episode(proto::EndEpisodeRequest {
                    episode_id: id.clone(),
                }))
                .await
                .0
                .map(|_| ());
            if r.is_ok() {
                t.ended = Some(id);
            }
            self.record(&phase, "EndEpisode", &r, Class::Good, None);
        }
    }

    async fn run_phase(self: &Arc<Self>, phase: Phase, seed: u64) -> anyhow::Result<()> {
        let phase = Arc::new(phase);
        let mut tasks = Vec::new();
        for idx in 0..self.args.episodes {
            let t = Task {
                idx,
                rng: ChaCha8Rng::seed_from_u64(seed ^ (idx as u64).wrapping_mul(0x9e37_79b9)),
                open: None,
                ended: None,
                obs: Vec::new(),
                serial: 0,
            };
            tasks.push(tokio::spawn(self.clone().run_task(t, phase.clone())));
        }
        for t in tasks {
            t.await.context("a driver task panicked")?;
        }
        Ok(())
    }
}

fn bad_settings(rng: &mut ChaCha8Rng, lim: &proto::Limits) -> proto::PlannerSettings {
    let mut s = proto::PlannerSettings::default();
    match rng.random_range(0..9) {
        0 => s.depth = Some(0),
        1 => s.depth = Some(lim.max_depth + 1),
        2 => s.root_candidates = Some(0),
        3 => s.root_candidates = Some(lim.max_root_candidates + 1),
        4 => s.selection = Some("best".into()),
        5 => s.compat = Some("neither".into()),
        6 => s.exploration = Some(f32::NAN),
        7 => s.iterations = Some(0),
        _ => s.keep_ratio = Some(f32::INFINITY),
    }
    s
}

// ---------------------------------------------------------------------------------------------
// The server: spawned or attached; /metrics; RSS

struct Spawned {
    child: Child,
    log: PathBuf,
}

impl Spawned {
    /// SIGTERM (the server drains and exits), SIGKILL after 30 s; the exit status.
    fn stop(&mut self) -> String {
        if let Ok(Some(st)) = self.child.try_wait() {
            return format!("had already exited: {st}");
        }
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(30) {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st.to_string();
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        match self.child.wait() {
            Ok(st) => format!("killed after 30 s without exiting on SIGTERM: {st}"),
            Err(e) => format!("killed; wait failed: {e}"),
        }
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// A plain HTTP/1.1 GET (Connection: close); the body of a 200 answer.
fn http_get(url: &str) -> anyhow::Result<String> {
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("{url}: only http:// is supported"))?;
    let (host, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/metrics"),
    };
    let mut s = std::net::TcpStream::connect(host).with_context(|| format!("connect {host}"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    s.set_write_timeout(Some(Duration::from_secs(10)))?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
    )?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw)?;
    let text = String::from_utf8(raw).context("metrics page is not UTF-8")?;
    let (head, body) = text
        .split_once("\r\n\r\n")
        .context("malformed HTTP answer")?;
    let status = head.lines().next().unwrap_or("");
    if !status.contains(" 200 ") {
        bail!("GET {url}: {status}");
    }
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        return dechunk(body);
    }
    Ok(body.to_string())
}

fn dechunk(mut body: &str) -> anyhow::Result<String> {
    let mut out = String::new();
    loop {
        let (size, rest) = body.split_once("\r\n").context("bad chunk")?;
        let n = usize::from_str_radix(size.split(';').next().unwrap_or("").trim(), 16)
            .context("bad chunk size")?;
        if n == 0 {
            return Ok(out);
        }
        out.push_str(rest.get(..n).context("short chunk")?);
        body = rest.get(n + 2..).context("short chunk")?;
    }
}

async fn scrape(url: &str) -> anyhow::Result<String> {
    let url = url.to_string();
    tokio::task::spawn_blocking(move || http_get(&url)).await?
}

/// Samples of one metric: (labels, value).
fn samples(text: &str, name: &str) -> Vec<(BTreeMap<String, String>, f64)> {
    let mut out = Vec::new();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix(name) else {
            continue;
        };
        let (labels, value) = if let Some(r) = rest.strip_prefix('{') {
            let Some((l, v)) = r.split_once('}') else {
                continue;
            };
            (l, v)
        } else if rest.starts_with(' ') {
            ("", rest)
        } else {
            continue;
        };
        let Ok(v) = value.trim().parse::<f64>() else {
            continue;
        };
        let mut map = BTreeMap::new();
        for kv in labels.split("\",") {
            if let Some((k, v)) = kv.split_once('=') {
                map.insert(k.trim().to_string(), v.trim_matches('"').to_string());
            }
        }
        out.push((map, v));
    }
    out
}

fn requests_by_rpc_code(text: &str) -> BTreeMap<(String, String), f64> {
    let mut m = BTreeMap::new();
    for (l, v) in samples(text, "lmap_requests_total") {
        let key = (
            l.get("rpc").cloned().unwrap_or_default(),
            l.get("code").cloned().unwrap_or_default(),
        );
        *m.entry(key).or_default() += v;
    }
    m
}

fn metric_sum(text: &str, name: &str) -> f64 {
    samples(text, name).iter().fold(0.0, |a, (_, v)| a + v)
}

fn rss_kb(pid: u32) -> anyhow::Result<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("/proc/{pid}/status"))?;
    let line = s
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .context("no VmRSS line")?;
    line.split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .context("bad VmRSS line")
}

// ---------------------------------------------------------------------------------------------
// The report

#[derive(Debug, Serialize)]
struct Report {
    config: ConfigRow,
    model: ModelRow,
    elapsed_s: f64,
    rss: RssRow,
    windows: Vec<WindowRow>,
    totals: Totals,
    good_errors: Vec<CountRow>,
    good_error_samples: Vec<String>,
    bad_requests: Vec<BadRow>,
    bad_unexpected_samples: Vec<String>,
    accounting: Vec<AccountRow>,
    end_state: EndState,
    checks: Vec<Check>,
    pass: bool,
}

#[derive(Debug, Serialize)]
struct ConfigRow {
    server: String,
    server_pid: u32,
    checkpoint: String,
    episodes: usize,
    duration_s: f64,
    window_s: f64,
    warmup_s: f64,
    bad_fraction: f64,
    steps: u32,
    budget_ms: u32,
    iterations: u32,
    seed: u64,
    rss_tolerance_pct: f64,
}

#[derive(Debug, Serialize)]
struct ModelRow {
    env_id: String,
    model_digest: String,
    obs_dim: usize,
    server_version: String,
}

#[derive(Debug, Serialize)]
struct RssRow {
    start_kb: u64,
    end_kb: u64,
    peak_sampled_kb: u64,
    change_pct: f64,
    flat: bool,
}

#[derive(Debug, Serialize)]
struct WindowRow {
    index: usize,
    start_s: f64,
    end_s: f64,
    decisions: u64,
    decisions_per_s: f64,
    act_p50_ms: Option<f64>,
    act_p99_ms: Option<f64>,
    budget_cut_pct: f64,
    good_calls: u64,
    bad_calls: u64,
    good_errors: u64,
    bad_unexpected: u64,
    rss_kb: Option<u64>,
}

#[derive(Debug, Serialize)]
struct Totals {
    calls: u64,
    good_calls: u64,
    bad_calls: u64,
    bad_fraction: f64,
    decisions: u64,
    measured_decisions: u64,
    measured_decisions_per_s: f64,
    measured_act_p50_ms: Option<f64>,
    measured_act_p99_ms: Option<f64>,
}

#[derive(Debug, Serialize)]
struct CountRow {
    rpc: String,
    code: String,
    count: u64,
}

#[derive(Debug, Serialize)]
struct BadRow {
    kind: String,
    rpc: String,
    expected: String,
    sent: u64,
    as_expected: u64,
    got: BTreeMap<String, u64>,
}

#[derive(Debug, Serialize)]
struct AccountRow {
    rpc: String,
    code: String,
    client: u64,
    server: f64,
    matches: bool,
}

#[derive(Debug, Serialize)]
struct EndState {
    sessions_active_before: f64,
    sessions_active_after: f64,
    tree_nodes_after: f64,
    server_decisions_delta: f64,
    client_decisions: u64,
    /// Decisions answered from the prior, their tree too late (`lmap_search_fallbacks_total`).
    server_fallbacks_delta: f64,
    server_exit: Option<String>,
}

#[derive(Debug, Serialize)]
struct Check {
    name: String,
    pass: bool,
    detail: String,
}

fn pct(v: &[f64], p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    Some(s[((s.len() - 1) as f64 * p).round() as usize])
}

fn ms(v: Option<f64>) -> Option<f64> {
    v.map(|s| (s * 1e6).round() / 1e3)
}

fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.1}"))
}

fn mib(kb: u64) -> String {
    format!("{:.1} MiB", kb as f64 / 1024.0)
}

fn markdown(r: &Report) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let c = &r.config;
    let _ = writeln!(s, "# lmap-soak report\n");
    let _ = writeln!(
        s,
        "server {} (pid {}), checkpoint {} ({}, {}), {}",
        c.server,
        c.server_pid,
        c.checkpoint,
        r.model.env_id,
        r.model
            .model_digest
            .get(..19)
            .unwrap_or(&r.model.model_digest),
        r.model.server_version
    );
    let _ = writeln!(
        s,
        "{} episodes, {:.0} s measured after {:.0} s warm-up, {:.0} s windows, {} steps per episode, \
         budget {} ms, iteration cap {}, bad fraction {}, seed {}; elapsed {:.0} s\n",
        c.episodes,
        c.duration_s,
        c.warmup_s,
        c.window_s,
        c.steps,
        c.budget_ms,
        c.iterations,
        c.bad_fraction,
        c.seed,
        r.elapsed_s
    );
    let _ = writeln!(s, "## Checks\n\n| check | result | detail |\n|---|---|---|");
    for ch in &r.checks {
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            ch.name,
            if ch.pass { "PASS" } else { "FAIL" },
            ch.detail
        );
    }
    let _ = writeln!(s, "\n**{}**\n", if r.pass { "PASS" } else { "FAIL" });
    let _ = writeln!(
        s,
        "## RSS\n\nstart (after warm-up) {}, end {}, change {:+.2}% (tolerance ±{}%), highest sampled {}\n",
        mib(r.rss.start_kb),
        mib(r.rss.end_kb),
        r.rss.change_pct,
        c.rss_tolerance_pct,
        mib(r.rss.peak_sampled_kb)
    );
    let _ = writeln!(
        s,
        "## Windows\n\n| window | s | decisions/s | Act p50 ms | Act p99 ms | budget-cut | good calls | bad calls | good errors | bad, unexpected | RSS at end |\n|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for w in &r.windows {
        let _ = writeln!(
            s,
            "| {} | {:.0}–{:.0} | {:.1} | {} | {} | {:.0}% | {} | {} | {} | {} | {} |",
            w.index,
            w.start_s,
            w.end_s,
            w.decisions_per_s,
            opt(w.act_p50_ms),
            opt(w.act_p99_ms),
            w.budget_cut_pct,
            w.good_calls,
            w.bad_calls,
            w.good_errors,
            w.bad_unexpected,
            w.rss_kb.map_or("-".into(), mib)
        );
    }
    let t = &r.totals;
    let _ = writeln!(
        s,
        "| all | {:.0} | {:.1} | {} | {} | | | | | | |\n",
        c.duration_s,
        t.measured_decisions_per_s,
        opt(t.measured_act_p50_ms),
        opt(t.measured_act_p99_ms)
    );
    let _ = writeln!(
        s,
        "Calls (warm-up included): {} ({} good, {} bad = {:.2}%), {} decisions.\n",
        t.calls,
        t.good_calls,
        t.bad_calls,
        100.0 * t.bad_fraction,
        t.decisions
    );
    let _ = writeln!(s, "## Errors of good requests\n");
    if r.good_errors.is_empty() {
        let _ = writeln!(s, "none\n");
    } else {
        let _ = writeln!(s, "| rpc | code | count |\n|---|---|---|");
        for e in &r.good_errors {
            let _ = writeln!(s, "| {} | {} | {} |", e.rpc, e.code, e.count);
        }
        let _ = writeln!(s);
        for m in &r.good_error_samples {
            let _ = writeln!(s, "- {m}");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "## Bad requests\n\n| kind | rpc | expected | sent | as expected | answers |\n|---|---|---|---|---|---|"
    );
    for b in &r.bad_requests {
        let got: Vec<String> = b.got.iter().map(|(k, v)| format!("{k} ×{v}")).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            b.kind,
            b.rpc,
            b.expected,
            b.sent,
            b.as_expected,
            got.join(", ")
        );
    }
    let _ = writeln!(s);
    for m in &r.bad_unexpected_samples {
        let _ = writeln!(s, "- {m}");
    }
    if !r.bad_unexpected_samples.is_empty() {
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "## Accounting: lmap_requests_total delta against the client's counts\n\n| rpc | code | client | server | |\n|---|---|---|---|---|"
    );
    for a in &r.accounting {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} |",
            a.rpc,
            a.code,
            a.client,
            a.server,
            if a.matches { "ok" } else { "MISMATCH" }
        );
    }
    let e = &r.end_state;
    let _ = writeln!(
        s,
        "\n## End state\n\nopen sessions {} before, {} after; tree nodes after {}; \
         lmap_decisions_total delta {} against {} decisions the client received, {} of them \
         answered from the prior (lmap_search_fallbacks_total); server exit: {}",
        e.sessions_active_before,
        e.sessions_active_after,
        e.tree_nodes_after,
        e.server_decisions_delta,
        e.client_decisions,
        e.server_fallbacks_delta,
        e.server_exit
            .as_deref()
            .unwrap_or("(attached; not stopped)")
    );
    s
}

// ---------------------------------------------------------------------------------------------

async fn wait_ready(url: &str, spawned: &mut Spawned, timeout: Duration) -> anyhow::Result<()> {
    let t = Instant::now();
    loop {
        if let Some(st) = spawned.child.try_wait()? {
            bail!(
                "the server exited during start-up ({st}); its log: {}",
                spawned.log.display()
            );
        }
        if let Ok(page) = scrape(url).await {
            if metric_sum(&page, "lmap_ready") >= 1.0 {
                return Ok(());
            }
        }
        if t.elapsed() > timeout {
            bail!(
                "the server was not ready after {} s; its log: {}",
                timeout.as_secs(),
                spawned.log.display()
            );
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

async fn soak(args: Args) -> anyhow::Result<Report> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.window.is_zero() || args.duration.is_zero() {
        bail!("--duration and --window must be positive");
    }
    let manifest = lmap_models::checkpoint::read_manifest(&args.checkpoint)
        .with_context(|| format!("checkpoint {}", args.checkpoint.display()))?;
    let (mean, std) = (
        manifest.normalization.obs_mean.clone(),
        manifest.normalization.obs_std.clone(),
    );
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("--out {}", dir.display()))?;
    }

    // The server.
    let mut spawned = None;
    let (addr, metrics_url, pid, server_desc) = match &args.addr {
        Some(addr) => (
            addr.clone(),
            args.metrics_url.clone().context("--metrics-url")?,
            args.server_pid.context("--server-pid")?,
            format!("attached at {addr}"),
        ),
        None => {
            let (port, mport) = (free_port()?, free_port()?);
            let addr = format!("127.0.0.1:{port}");
            let maddr = format!("127.0.0.1:{mport}");
            let log = match &args.out {
                Some(d) => d.join("server.log"),
                None => std::env::temp_dir().join(format!("lmap-soak-server-{port}.log")),
            };
            let f = std::fs::File::create(&log).with_context(|| log.display().to_string())?;
            let child = Command::new(&args.server_bin)
                .arg("--checkpoint")
                .arg(&args.checkpoint)
                .args(["--listen", &addr, "--metrics-listen", &maddr])
                .args(&args.server_args)
                .stdin(Stdio::null())
                .stdout(f.try_clone()?)
                .stderr(f)
                .spawn()
                .with_context(|| format!("starting {}", args.server_bin.display()))?;
            let pid = child.id();
            eprintln!(
                "lmap-soak: started {} (pid {pid}) on {addr}, metrics {maddr}, log {}",
                args.server_bin.display(),
                log.display()
            );
            let mut s = Spawned { child, log };
            let url = format!("http://{maddr}/metrics");
            wait_ready(&url, &mut s, Duration::from_secs(args.ready_timeout_s)).await?;
            spawned = Some(s);
            (addr, url, pid, format!("{}", args.server_bin.display()))
        }
    };
    rss_kb(pid).context("reading the server's RSS")?;

    let ch = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    let mut client = PlannerClient::new(ch).max_decoding_message_size(64 << 20);
    let info = client
        .get_model_info(proto::GetModelInfoRequest::default())
        .await?
        .into_inner();
    let limits = info.limits.context("ModelInfo without limits")?;
    if info.obs_dim as usize != mean.len() {
        bail!(
            "the server's obs_dim {} is not the checkpoint's {}",
            info.obs_dim,
            mean.len()
        );
    }
    let shared = Arc::new(Shared {
        client,
        obs_dim: info.obs_dim as usize,
        macro_len: info.macro_len,
        limits,
        mean,
        std,
        args: args.clone(),
        tally: Mutex::new(Tally::default()),
        abort: AtomicBool::new(false),
    });

    // A watchdog: a spawned server that dies ends the soak.
    let child_gone = Arc::new(AtomicBool::new(false));
    let watchdog = {
        let shared = shared.clone();
        let gone = child_gone.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(500)).await;
                if !Path::new(&format!("/proc/{pid}")).exists() || rss_kb(pid).is_err() {
                    gone.store(true, Ordering::Relaxed);
                    shared.abort.store(true, Ordering::Relaxed);
                    return;
                }
            }
        })
    };

    let started = Instant::now();
    let page0 = scrape(&metrics_url).await.context("first scrape")?;

    // Warm-up.
    if !args.warmup.is_zero() {
        eprintln!(
            "lmap-soak: warm-up {:.0} s with {} episodes",
            args.warmup.as_secs_f64(),
            args.episodes
        );
        let phase = Phase {
            tag: "w",
            until: Instant::now() + args.warmup,
            clock: None,
        };
        shared.run_phase(phase, args.seed ^ 0x5741_524d).await?;
    }
    let rss_start = rss_kb(pid).context("RSS after warm-up")?;
    eprintln!("lmap-soak: RSS after warm-up {}", mib(rss_start));

    // The measured phase, with an RSS sample at the end of every window.
    let n = (args.duration.as_secs_f64() / args.window.as_secs_f64()).ceil() as usize;
    let clock = Clock {
        t0: Instant::now(),
        len: args.window,
        n,
    };
    lock(&shared.tally).windows = vec![Window::default(); n];
    let sampler = {
        let shared = shared.clone();
        let duration = args.duration;
        tokio::spawn(async move {
            for k in 0..n {
                let end = (clock.len * (k as u32 + 1)).min(duration);
                tokio::time::sleep_until((clock.t0 + end).into()).await;
                let rss = rss_kb(pid).ok();
                let w = {
                    let mut t = lock(&shared.tally);
                    t.windows[k].rss_kb = rss;
                    t.windows[k].clone()
                };
                let len = (end - clock.len * k as u32).as_secs_f64();
                eprintln!(
                    "lmap-soak: window {k}: {:.1} decisions/s, Act p50 {} ms, p99 {} ms, {} good errors, {} unexpected answers to bad calls, RSS {}",
                    w.decisions as f64 / len,
                    opt(ms(pct(&w.lat, 0.5))),
                    opt(ms(pct(&w.lat, 0.99))),
                    w.good_errors,
                    w.bad_unexpected,
                    rss.map_or("-".into(), mib)
                );
                if shared.abort.load(Ordering::Relaxed) {
                    return;
                }
            }
        })
    };
    eprintln!(
        "lmap-soak: measuring {:.0} s in {n} windows of {:.0} s",
        args.duration.as_secs_f64(),
        args.window.as_secs_f64()
    );
    let phase = Phase {
        tag: "m",
        until: clock.t0 + args.duration,
        clock: Some(clock),
    };
    shared.run_phase(phase, args.seed).await?;
    let measured_s = clock.t0.elapsed().as_secs_f64();
    let _ = sampler.await;
    let died = child_gone.load(Ordering::Relaxed);
    watchdog.abort();
    let rss_end = if died { 0 } else { rss_kb(pid).unwrap_or(0) };

    // The last scrape: counters are recorded as a response's trailers go by, so they may trail
    // the client by a moment; retry a few times before calling a difference a mismatch.
    let client_sent = lock(&shared.tally).sent.clone();
    let before = requests_by_rpc_code(&page0);
    let mut page1 = String::new();
    let mut rows = Vec::new();
    for attempt in 0..10 {
        if died {
            break;
        }
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        page1 = scrape(&metrics_url).await.context("last scrape")?;
        let after = requests_by_rpc_code(&page1);
        let mut keys: Vec<(String, String)> = client_sent.keys().cloned().collect();
        keys.extend(after.keys().cloned());
        keys.sort();
        keys.dedup();
        rows = keys
            .into_iter()
            .filter_map(|k| {
                let client = client_sent.get(&k).copied().unwrap_or(0);
                let server =
                    after.get(&k).copied().unwrap_or(0.0) - before.get(&k).copied().unwrap_or(0.0);
                (client > 0 || server != 0.0).then_some(AccountRow {
                    rpc: k.0,
                    code: k.1,
                    client,
                    server,
                    matches: server == client as f64,
                })
            })
            .collect();
        if rows.iter().all(|r| r.matches) {
            break;
        }
    }
    // Let go of the connection before stopping the server (a graceful HTTP/2 shutdown waits
    // for the client's answer to its GOAWAY ping), and wait for the exit off the runtime.
    let _ = watchdog.await;
    let tally = std::mem::take(&mut *lock(&shared.tally));
    drop(shared);
    let server_exit = match spawned.take() {
        Some(mut s) => Some(tokio::task::spawn_blocking(move || s.stop()).await?),
        None => None,
    };

    // The report.
    let win_rows: Vec<WindowRow> = tally
        .windows
        .iter()
        .enumerate()
        .map(|(k, w)| {
            let start = (args.window * k as u32).as_secs_f64();
            let end = (args.window * (k as u32 + 1))
                .min(args.duration)
                .as_secs_f64();
            WindowRow {
                index: k,
                start_s: start,
                end_s: end,
                decisions: w.decisions,
                decisions_per_s: w.decisions as f64 / (end - start).max(1e-9),
                act_p50_ms: ms(pct(&w.lat, 0.5)),
                act_p99_ms: ms(pct(&w.lat, 0.99)),
                budget_cut_pct: 100.0 * w.budget_cut as f64 / w.decisions.max(1) as f64,
                good_calls: w.good,
                bad_calls: w.bad,
                good_errors: w.good_errors,
                bad_unexpected: w.bad_unexpected,
                rss_kb: w.rss_kb,
            }
        })
        .collect();
    let all_lat: Vec<f64> = tally
        .windows
        .iter()
        .flat_map(|w| w.lat.iter().copied())
        .collect();
    let measured_decisions: u64 = tally.windows.iter().map(|w| w.decisions).sum();
    let calls = tally.good + tally.bad;
    let change_pct = if rss_start > 0 {
        100.0 * (rss_end as f64 - rss_start as f64) / rss_start as f64
    } else {
        f64::NAN
    };
    let peak = tally
        .windows
        .iter()
        .filter_map(|w| w.rss_kb)
        .chain([rss_start, rss_end])
        .max()
        .unwrap_or(0);
    let rss = RssRow {
        start_kb: rss_start,
        end_kb: rss_end,
        peak_sampled_kb: peak,
        change_pct,
        flat: !died && change_pct.abs() <= args.rss_tolerance_pct,
    };
    let good_errors: Vec<CountRow> = tally
        .good_errors
        .iter()
        .map(|((rpc, code), n)| CountRow {
            rpc: rpc.clone(),
            code: code.clone(),
            count: *n,
        })
        .collect();
    let bad_rows: Vec<BadRow> = tally
        .bad_kinds
        .iter()
        .map(|(k, t)| BadRow {
            kind: k.name().into(),
            rpc: k.rpc().into(),
            expected: k.expected_label(),
            sent: t.sent,
            as_expected: t.as_expected,
            got: t.got.clone(),
        })
        .collect();
    let bad_unexpected: u64 = bad_rows.iter().map(|b| b.sent - b.as_expected).sum();
    let end_state = EndState {
        sessions_active_before: metric_sum(&page0, "lmap_sessions_active"),
        sessions_active_after: metric_sum(&page1, "lmap_sessions_active"),
        tree_nodes_after: metric_sum(&page1, "lmap_tree_nodes_total"),
        server_decisions_delta: metric_sum(&page1, "lmap_decisions_total")
            - metric_sum(&page0, "lmap_decisions_total"),
        client_decisions: tally.decisions,
        server_fallbacks_delta: metric_sum(&page1, "lmap_search_fallbacks_total")
            - metric_sum(&page0, "lmap_search_fallbacks_total"),
        server_exit: server_exit.clone(),
    };
    let good_error_total: u64 = good_errors.iter().map(|e| e.count).sum();
    let mismatches = rows.iter().filter(|r| !r.matches).count();
    let mut checks = vec![
        Check {
            name: "server alive to the end".into(),
            pass: !died,
            detail: if died {
                "the server process went away during the soak".into()
            } else {
                format!("pid {pid}")
            },
        },
        Check {
            name: format!("RSS flat within {}%", args.rss_tolerance_pct),
            pass: rss.flat,
            detail: format!(
                "{} → {} ({:+.2}%)",
                mib(rss_start),
                mib(rss_end),
                change_pct
            ),
        },
        Check {
            name: "good requests without error".into(),
            pass: good_error_total == 0 && measured_decisions > 0,
            detail: format!(
                "{good_error_total} errors in {} good calls; {measured_decisions} decisions measured",
                tally.good
            ),
        },
        Check {
            name: "bad requests answered with the expected code".into(),
            pass: bad_unexpected == 0,
            detail: format!("{bad_unexpected} of {} unexpected", tally.bad),
        },
        Check {
            name: "metrics account for every request".into(),
            pass: !died && mismatches == 0,
            detail: if died {
                "no last scrape".into()
            } else {
                format!(
                    "{mismatches} of {} (rpc, code) rows differ; {calls} calls sent",
                    rows.len()
                )
            },
        },
        Check {
            name: "no session left open".into(),
            pass: !died && end_state.sessions_active_after == end_state.sessions_active_before,
            detail: format!(
                "lmap_sessions_active {} before, {} after",
                end_state.sessions_active_before, end_state.sessions_active_after
            ),
        },
    ];
    if let Some(exit) = &server_exit {
        checks.push(Check {
            name: "server exits 0 on SIGTERM".into(),
            pass: exit == "exit status: 0",
            detail: exit.clone(),
        });
    }
    let pass = checks.iter().all(|c| c.pass);
    Ok(Report {
        config: ConfigRow {
            server: server_desc,
            server_pid: pid,
            checkpoint: args.checkpoint.display().to_string(),
            episodes: args.episodes,
            duration_s: args.duration.as_secs_f64(),
            window_s: args.window.as_secs_f64(),
            warmup_s: args.warmup.as_secs_f64(),
            bad_fraction: args.bad_fraction,
            steps: args.steps,
            budget_ms: args.budget_ms,
            iterations: args.iterations,
            seed: args.seed,
            rss_tolerance_pct: args.rss_tolerance_pct,
        },
        model: ModelRow {
            env_id: info.env_id,
            model_digest: info.model_digest,
            obs_dim: info.obs_dim as usize,
            server_version: info.server_version,
        },
        elapsed_s: started.elapsed().as_secs_f64(),
        rss,
        windows: win_rows,
        totals: Totals {
            calls,
            good_calls: tally.good,
            bad_calls: tally.bad,
            bad_fraction: tally.bad as f64 / calls.max(1) as f64,
            decisions: tally.decisions,
            measured_decisions,
            measured_decisions_per_s: measured_decisions as f64 / measured_s,
            measured_act_p50_ms: ms(pct(&all_lat, 0.5)),
            measured_act_p99_ms: ms(pct(&all_lat, 0.99)),
        },
        good_errors,
        good_error_samples: tally.good_error_samples.clone(),
        bad_requests: bad_rows,
        bad_unexpected_samples: tally.bad_unexpected_samples.clone(),
        accounting: rows,
        end_state,
        checks,
        pass,
    })
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let args = Args::parse();
    let out = args.out.clone();
    let report = match soak(args).await {
        Ok(r) => r,
        Err(e) => {
            eprintln!("lmap-soak: {e:#}");
            return ExitCode::from(2);
        }
    };
    let md = markdown(&report);
    println!("{md}");
    if let Some(dir) = out {
        let json = serde_json::to_string_pretty(&report).unwrap_or_default();
        for (name, text) in [("report.json", json + "\n"), ("report.md", md)] {
            let path = dir.join(name);
            if let Err(e) = std::fs::write(&path, text) {
                eprintln!("lmap-soak: writing {}: {e}", path.display());
                return ExitCode::from(2);
            }
        }
        eprintln!("lmap-soak: report in {}", dir.display());
    }
    if report.pass {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse() {
        let d = |s| parse_duration(s).unwrap().as_secs_f64();
        assert_eq!(d("90"), 90.0);
        assert_eq!(d("90s"), 90.0);
        assert_eq!(d("30m"), 1800.0);
        assert_eq!(d("1h"), 3600.0);
        assert_eq!(d("1m30s"), 90.0);
        assert_eq!(d("500ms"), 0.5);
        assert!(parse_duration("5x").is_err());
        assert!(parse_duration("").is_err());
    }

    #[test]
    fn request_counters_parse_by_labels() {
        let page = "# TYPE lmap_requests_total counter\n\
                    lmap_requests_total{rpc=\"Act\",code=\"OK\"} 12\n\
                    lmap_requests_total{code=\"NOT_FOUND\",rpc=\"Act\"} 3\n\
                    lmap_requests_total_other 5\n\
                    lmap_sessions_active 2\n";
        let m = requests_by_rpc_code(page);
        assert_eq!(m[&("Act".to_string(), "OK".to_string())], 12.0);
        assert_eq!(m[&("Act".to_string(), "NOT_FOUND".to_string())], 3.0);
        assert_eq!(m.len(), 2);
        assert_eq!(metric_sum(page, "lmap_sessions_active"), 2.0);
    }

    #[test]
    fn chunked_bodies_decode() {
        assert_eq!(
            dechunk("3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n").unwrap(),
            "abcde"
        );
    }
}
