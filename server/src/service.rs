//! The `lmap.v1.Planner` service: validation, sessions, deadlines, and the hand-off to the
//! planner thread. Every handler runs in its own `tracing` span; every error is a
//! [`ServeError`] mapped to a status in one place ([`crate::error`]).

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use subtle::ConstantTimeEq;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::config::ServerConfig;
use crate::error::{code_label, ServeError};
use crate::executor::{ActJob, ActOutcome, Executor, SearchSlot};
use crate::metrics as m;
use crate::proto::{self, planner_server::Planner};
use crate::sessions::{NewSession, Sessions};
use lmap_planner::{Compat, EpisodeSearch, ModelSpec, PlannerConfig, PlannerMode, Selection};

/// What is served, for `GetModelInfo`.
#[derive(Debug, Clone)]
pub struct ModelIdentity {
    /// Environment id of the checkpoint.
    pub env_id: String,
    /// Model name.
    pub name: String,
    /// sha256 of manifest and weights.
    pub digest: String,
    /// "f32" or "bf16".
    pub precision: String,
}

/// Observation normalizer: z-scores raw observations (None in the backend = identity).
#[derive(Debug, Clone)]
pub struct ObsNormalizer {
    /// [obs_dim] means.
    pub mean: Vec<f32>,
    /// [obs_dim] standard deviations (> 0).
    pub std: Vec<f32>,
}

impl ObsNormalizer {
    fn apply(&self, obs: &[f32]) -> Vec<f32> {
        obs.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(x, (m, s))| (x - m) / s)
            .collect()
    }
}

/// Shared state of all handlers.
pub struct Core {
    pub(crate) cfg: ServerConfig,
    pub(crate) spec: ModelSpec,
    pub(crate) identity: ModelIdentity,
    pub(crate) normalizer: Option<ObsNormalizer>,
    pub(crate) sessions: Sessions,
    pub(crate) executor: Executor,
    pub(crate) draining: AtomicBool,
    token: Option<Vec<u8>>,
}

impl Core {
    pub(crate) fn new(
        cfg: ServerConfig,
        spec: ModelSpec,
        identity: ModelIdentity,
        normalizer: Option<ObsNormalizer>,
        sessions: Sessions,
        executor: Executor,
    ) -> Core {
        let token = cfg
            .auth_token
            .as_ref()
            .map(|t| format!("Bearer {}", t.expose()).into_bytes());
        Core {
            cfg,
            spec,
            identity,
            normalizer,
            sessions,
            executor,
            draining: AtomicBool::new(false),
            token,
        }
    }

    fn check_auth(&self, md: &tonic::metadata::MetadataMap) -> Result<(), ServeError> {
        let Some(want) = &self.token else {
            return Ok(());
        };
        let got = md
            .get("authorization")
            .map(|v| v.as_bytes())
            .unwrap_or_default();
        if got.len() == want.len() && bool::from(got.ct_eq(want)) {
            Ok(())
        } else {
            Err(ServeError::Unauthenticated)
        }
    }
}

/// The tonic service.
#[derive(Clone)]
pub struct PlannerService {
    core: Arc<Core>,
}

impl PlannerService {
    pub(crate) fn new(core: Arc<Core>) -> Self {
        PlannerService { core }
    }
}

/// Parses a `grpc-timeout` header value (`<digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn grpc_timeout(md: &tonic::metadata::MetadataMap) -> Option<Duration> {
    md.get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

/// Checks a client-chosen episode id: 1..=max chars of `[A-Za-z0-9._:-]`.
pub fn validate_episode_id(id: &str, max_len: usize) -> Result<(), ServeError> {
    if id.is_empty() || id.len() > max_len {
        return Err(ServeError::invalid(
            "episode_id",
            format!("must be 1..{max_len} characters, got {}", id.len()),
        ));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-')))
    {
        return Err(ServeError::invalid(
            "episode_id",
            format!("character {c:?} is not one of [A-Za-z0-9._:-]"),
        ));
    }
    Ok(())
}

fn mode_flag(c: &PlannerConfig) -> bool {
    c.mode == PlannerMode::PriorArgmax
}

/// The wire form of planner settings (every field set).
pub fn settings_of(c: &PlannerConfig) -> proto::PlannerSettings {
    proto::PlannerSettings {
        root_candidates: Some(c.root_candidates),
        root_keep_ratio: Some(c.root_keep_ratio),
        outcome_samples: Some(c.outcome_samples),
        codes_per_state: Some(c.codes_per_state),
        keep_ratio: Some(c.keep_ratio),
        depth: Some(c.depth),
        iterations: Some(c.iterations),
        exploration: Some(c.exploration),
        widening_alpha: Some(c.widening_alpha),
        widening_epsilon: Some(c.widening_epsilon),
        leaf_parallelism: Some(c.leaf_batch),
        selection: Some(
            match c.selection {
                Selection::Uct => "uct",
                Selection::Puct => "puct",
            }
            .into(),
        ),
        compat: Some(
            match c.compat {
                Compat::Lmap => "lmap",
                Compat::Official => "official",
            }
            .into(),
        ),
        widening: Some(c.widening),
        parallel_expansion: Some(c.parallel_expansion),
        no_search: Some(mode_flag(c)),
        tree_discount: Some(c.tree_discount),
        reroot_tolerance: Some(c.reroot_tolerance),
    }
}

/// Applies `overrides` to `base`, checking each against the server limits and then the whole
/// config against the model; errors name `overrides.<field>`.
pub fn apply_overrides(
    base: &PlannerConfig,
    o: &proto::PlannerSettings,
    cfg: &ServerConfig,
    spec: &ModelSpec,
) -> Result<PlannerConfig, ServeError> {
    let l = &cfg.limits;
    let mut c = base.clone();
    let bound = |field: &str, v: u32, max: u32| -> Result<u32, ServeError> {
        if v == 0 || v > max {
            Err(ServeError::invalid(
                format!("overrides.{field}"),
                format!("{v} is not in [1, {max}]"),
            ))
        } else {
            Ok(v)
        }
    };
    let finite = |field: &str, v: f32| -> Result<f32, ServeError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(ServeError::invalid(
                format!("overrides.{field}"),
                "must be finite",
            ))
        }
    };
    if let Some(v) = o.root_candidates {
        c.root_candidates = bound("root_candidates", v, l.max_root_candidates)?;
    }
    if let Some(v) = o.codes_per_state {
        c.codes_per_state = bound("codes_per_state", v, l.max_root_candidates)?;
    }
    if let Some(v) = o.outcome_samples {
        c.outcome_samples = bound("outcome_samples", v, l.max_outcome_samples)?;
    }
    if let Some(v) = o.depth {
        c.depth = bound("depth", v, l.max_depth)?;
    }
    if let Some(v) = o.iterations {
        c.iterations = bound("iterations", v, l.max_iterations)?;
    }
    if let Some(v) = o.leaf_parallelism {
        c.leaf_batch = bound("leaf_parallelism", v, l.max_leaf_parallelism)?;
    }
    if let Some(v) = o.root_keep_ratio {
        c.root_keep_ratio = finite("root_keep_ratio", v)?;
    }
    if let Some(v) = o.keep_ratio {
        c.keep_ratio = finite("keep_ratio", v)?;
    }
    if let Some(v) = o.exploration {
        c.exploration = finite("exploration", v)?;
    }
    if let Some(v) = o.widening_alpha {
        c.widening_alpha = finite("widening_alpha", v)?;
    }
    if let Some(v) = o.widening_epsilon {
        c.widening_epsilon = finite("widening_epsilon", v)?;
    }
    if let Some(v) = o.tree_discount {
        c.tree_discount = finite("tree_discount", v)?;
    }
    if let Some(v) = o.reroot_tolerance {
        c.reroot_tolerance = finite("reroot_tolerance", v)?;
    }
    if let Some(v) = &o.selection {
        c.selection = match v.as_str() {
            "uct" => Selection::Uct,
            "puct" => Selection::Puct,
            _ => {
                return Err(ServeError::invalid(
                    "overrides.selection",
                    format!("{v:?} is not \"uct\" or \"puct\""),
                ))
            }
        };
    }
    if let Some(v) = &o.compat {
        c.compat = match v.as_str() {
            "lmap" => Compat::Lmap,
            "official" => Compat::Official,
            _ => {
                return Err(ServeError::invalid(
                    "overrides.compat",
                    format!("{v:?} is not \"lmap\" or \"official\""),
                ))
            }
        };
    }
    if let Some(v) = o.widening {
        c.widening = v;
    }
    if let Some(v) = o.parallel_expansion {
        c.parallel_expansion = v;
    }
    if let Some(v) = o.no_search {
        c.mode = if v {
            PlannerMode::PriorArgmax
        } else {
            PlannerMode::Mcts
        };
    }
    c.max_nodes = c.max_nodes.min(l.max_tree_nodes);
    c.validate(spec).map_err(|e| match e {
        lmap_planner::PlannerError::Config { field, reason } => {
            let wire = if field == "leaf_batch" {
                "leaf_parallelism"
            } else {
                field
            };
            ServeError::invalid(format!("overrides.{wire}"), reason)
        }
        other => ServeError::invalid("overrides", other.to_string()),
    })?;
    Ok(c)
}

impl Core {
    fn model_info(&self) -> proto::ModelInfo {
        let l = &self.cfg.limits;
        proto::ModelInfo {
            env_id: self.identity.env_id.clone(),
            obs_dim: self.spec.obs_dim as u32,
            act_dim: self.spec.act_dim as u32,
            macro_len: self.spec.macro_len as u32,
            codebook_size: self.spec.codebook_size as u32,
            model_digest: self.identity.digest.clone(),
            model_name: self.identity.name.clone(),
            planner_defaults: Some(settings_of(&self.cfg.planner)),
            limits: Some(proto::Limits {
                min_budget_ms: l.min_budget_ms,
                max_budget_ms: l.max_budget_ms,
                default_budget_ms: l.default_budget_ms,
                max_iterations: l.max_iterations,
                max_depth: l.max_depth,
                max_root_candidates: l.max_root_candidates,
                max_sessions: l.max_sessions,
                max_tree_nodes: l.max_tree_nodes,
                max_episode_id_len: l.max_episode_id_len,
                max_message_bytes: l.max_message_bytes,
                session_idle_ttl_s: l.session_idle_ttl_s,
            }),
            server_version: format!("lmap-server/{}", env!("CARGO_PKG_VERSION")),
            precision: self.identity.precision.clone(),
        }
    }

    fn check_budget(&self, field: &str, v: u32) -> Result<u32, ServeError> {
        let l = &self.cfg.limits;
        if v < l.min_budget_ms || v > l.max_budget_ms {
            return Err(ServeError::invalid(
                field,
                format!("{v} is not in [{}, {}]", l.min_budget_ms, l.max_budget_ms),
            ));
        }
        Ok(v)
    }

    fn start_episode(
        &self,
        req: proto::StartEpisodeRequest,
    ) -> Result<proto::StartEpisodeResponse, ServeError> {
        if self.draining.load(Ordering::Relaxed) {
            return Err(ServeError::Unavailable("draining; no new episodes".into()));
        }
        let id = if req.episode_id.is_empty() {
            format!("ep-{:016x}", rand::random::<u64>())
        } else {
            validate_episode_id(&req.episode_id, self.cfg.limits.max_episode_id_len as usize)?;
            req.episode_id
        };
        let budget = match req.default_budget_ms {
            Some(v) => self.check_budget("default_budget_ms", v)?,
            None => self.cfg.limits.default_budget_ms,
        };
        let settings = apply_overrides(
            &self.cfg.planner,
            &req.overrides.unwrap_or_default(),
            &self.cfg,
            &self.spec,
        )?;
        let seed = req.seed.unwrap_or_else(rand::random::<u64>);
        let search = EpisodeSearch::new(self.spec, settings.clone(), seed)
            .map_err(|e| ServeError::invalid("overrides", e.to_string()))?;
        let wire = settings_of(&settings);
        let s = self.sessions.open(NewSession {
            id: id.clone(),
            seed,
            default_budget_ms: budget,
            settings,
            search,
        })?;
        tracing::Span::current().record("episode_id", s.id.as_str());
        Ok(proto::StartEpisodeResponse {
            episode_id: id,
            seed,
            default_budget_ms: budget,
            settings: Some(wire),
        })
    }

    fn end_episode(
        &self,
        req: proto::EndEpisodeRequest,
    ) -> Result<proto::EndEpisodeResponse, ServeError> {
        validate_episode_id(&req.episode_id, self.cfg.limits.max_episode_id_len as usize)?;
        let decisions = self.sessions.end(&req.episode_id)?;
        Ok(proto::EndEpisodeResponse { decisions })
    }

    async fn act(
        &self,
        req: proto::ActRequest,
        timeout: Option<Duration>,
        arrived: Instant,
    ) -> Result<proto::ActResponse, ServeError> {
        let t0 = Instant::now();
        let r = self.act_inner(req, timeout, arrived).await;
        let outcome = if r.is_ok() { "ok" } else { "error" };
        metrics::histogram!(m::ACT_SECONDS, "outcome" => outcome)
            .record(t0.elapsed().as_secs_f64());
        r
    }

    async fn act_inner(
        &self,
        req: proto::ActRequest,
        timeout: Option<Duration>,
        arrived: Instant,
    ) -> Result<proto::ActResponse, ServeError> {
        let l = &self.cfg.limits;
        validate_episode_id(&req.episode_id, l.max_episode_id_len as usize)?;
        let o = self.spec.obs_dim;
        if req.observation.len() != o {
            return Err(ServeError::invalid(
                "observation",
                format!("has {} values, expected obs_dim {o}", req.observation.len()),
            ));
        }
        if let Some(i) = req.observation.iter().position(|x| !x.is_finite()) {
            return Err(ServeError::invalid(
                "observation",
                format!("value {i} is {} (must be finite)", req.observation[i]),
            ));
        }
        if let Some(v) = req.budget_ms {
            self.check_budget("budget_ms", v)?;
        }
        if let Some(v) = req.max_iterations {
            if v == 0 || v > l.max_iterations {
                return Err(ServeError::invalid(
                    "max_iterations",
                    format!("{v} is not in [1, {}]", l.max_iterations),
                ));
            }
        }
        let ml = self.spec.macro_len as u32;
        let execute_next = match req.execute_actions {
            Some(v) if v == 0 || v > ml => {
                return Err(ServeError::invalid(
                    "execute_actions",
                    format!("{v} is not in [1, {ml}] (macro_len)"),
                ))
            }
            Some(v) => v as usize,
            None => 1,
        };
        let obs = match &self.normalizer {
            Some(n) => n.apply(&req.observation),
            None => req.observation,
        };
        if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
            return Err(ServeError::invalid(
                "observation",
                format!("value {i} is not finite after normalization"),
            ));
        }
        let session = self.sessions.get(&req.episode_id)?;
        let budget_ms = req.budget_ms.unwrap_or(session.default_budget_ms);
        let mut budget = Duration::from_millis(budget_ms as u64)
            .min(Duration::from_millis(l.max_budget_ms as u64));
        if let Some(t) = timeout {
            // The client's clock started before the request left; keep a transport allowance.
            budget = budget.min(t.saturating_sub((t / 10).min(Duration::from_millis(5))));
        }
        let taken = session.take()?;
        let span = tracing::Span::current();
        span.record("budget_ms", budget_ms);
        let (tx, rx) = oneshot::channel();
        let job = ActJob {
            slot: session.clone() as Arc<dyn SearchSlot>,
            search: taken.search,
            obs,
            arrived,
            deadline: arrived + budget,
            iteration_cap: req.max_iterations,
            executed: taken.executed,
            execute_next,
            reply: tx,
            span: span.clone(),
        };
        if let Err((job, e)) = self.executor.submit(job) {
            session.restore(job.search);
            return Err(e);
        }
        let out: ActOutcome = rx
            .await
            .map_err(|_| ServeError::Internal("the planner thread dropped the call".into()))??;
        self.sessions.enforce_node_budget();
        let d = out.decision;
        let s = &d.stats;
        span.record("iterations", s.iterations);
        span.record("nodes", s.nodes);
        tracing::debug!(
            iterations = s.iterations,
            nodes = s.nodes,
            rerooted = s.rerooted,
            budget_cut = s.budget_cut,
            queue_s = out.queue.as_secs_f64(),
            search_s = out.search.as_secs_f64(),
            "decision"
        );
        Ok(proto::ActResponse {
            action: d.action,
            macro_actions: d.macro_actions,
            code: d.code,
            expected_return: d.expected_return,
            stats: Some(proto::SearchStats {
                iterations: s.iterations,
                nodes: s.nodes,
                model_calls: s.model_calls.total_calls(),
                max_batch: out.max_batch_rows,
                mean_batch: if out.batches > 0 {
                    out.batch_rows as f64 / out.batches as f64
                } else {
                    0.0
                },
                model_seconds: s.model_time.as_secs_f64(),
                tree_seconds: s.tree_time.as_secs_f64(),
                budget_cut: s.budget_cut,
                depth: s.depth_built,
                rerooted: s.rerooted,
                reused_nodes: s.reused_nodes,
                deadline_seconds: out.soft_budget.as_secs_f64(),
            }),
            queue_seconds: out.queue.as_secs_f64(),
            search_seconds: out.search.as_secs_f64(),
            decision: out.decisions,
        })
    }

    async fn stream_message(&self, msg: proto::StreamRequest) -> proto::StreamResponse {
        use proto::stream_request::Request as Rq;
        use proto::stream_response::Response as Rs;
        let arrived = Instant::now();
        let (kind, r) = match msg.request {
            Some(Rq::Start(s)) => ("start", self.start_episode(s).map(Rs::Started)),
            Some(Rq::Act(a)) => ("act", self.act(a, None, arrived).await.map(Rs::Action)),
            Some(Rq::End(e)) => ("end", self.end_episode(e).map(Rs::Ended)),
            None => (
                "empty",
                Err(ServeError::invalid("request", "no start, act or end set")),
            ),
        };
        let code = r.as_ref().map_or_else(|e| e.code(), |_| tonic::Code::Ok);
        metrics::counter!(m::STREAM_MESSAGES, "kind" => kind, "code" => code_label(code))
            .increment(1);
        proto::StreamResponse {
            request_id: msg.request_id,
            response: Some(r.unwrap_or_else(|e| Rs::Error(e.to_stream_error()))),
        }
    }
}

/// The episode a stream message is about.
fn stream_episode(msg: &proto::StreamRequest) -> Option<&str> {
    use proto::stream_request::Request as Rq;
    match &msg.request {
        Some(Rq::Start(s)) if !s.episode_id.is_empty() => Some(&s.episode_id),
        Some(Rq::Act(a)) => Some(&a.episode_id),
        Some(Rq::End(e)) => Some(&e.episode_id),
        _ => None,
    }
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<proto::StreamResponse, Status>> + Send>>;

/// Messages of one ActStream processed concurrently (answers stay in request order).
const STREAM_IN_FLIGHT: usize = 64;

#[tonic::async_trait]
impl Planner for PlannerService {
    async fn get_model_info(
        &self,
        request: Request<proto::GetModelInfoRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let span = tracing::info_span!("GetModelInfo");
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        Ok(Response::new(self.core.model_info()))
    }

    async fn start_episode(
        &self,
        request: Request<proto::StartEpisodeRequest>,
    ) -> Result<Response<proto::StartEpisodeResponse>, Status> {
        let span = tracing::info_span!("StartEpisode", episode_id = tracing::field::Empty);
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        let r = self.core.start_episode(request.into_inner());
        if let Err(e) = &r {
            tracing::debug!(error = %e, "StartEpisode failed");
        }
        Ok(Response::new(r?))
    }

    async fn act(
        &self,
        request: Request<proto::ActRequest>,
    ) -> Result<Response<proto::ActResponse>, Status> {
        let arrived = Instant::now();
        let span = tracing::info_span!(
            "Act",
            episode_id = %request.get_ref().episode_id.chars().take(64).collect::<String>(),
            budget_ms = tracing::field::Empty,
            iterations = tracing::field::Empty,
            nodes = tracing::field::Empty,
        );
        let core = self.core.clone();
        async move {
            core.check_auth(request.metadata())?;
            let timeout = grpc_timeout(request.metadata());
            let r = core.act(request.into_inner(), timeout, arrived).await;
            if let Err(e) = &r {
                tracing::debug!(error = %e, "Act failed");
            }
            Ok(Response::new(r?))
        }
        .instrument(span)
        .await
    }

    async fn end_episode(
        &self,
        request: Request<proto::EndEpisodeRequest>,
    ) -> Result<Response<proto::EndEpisodeResponse>, Status> {
        let span = tracing::info_span!("EndEpisode", episode_id = %request.get_ref().episode_id.chars().take(64).collect::<String>());
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        Ok(Response::new(self.core.end_episode(request.into_inner())?))
    }

    type ActStreamStream = ResponseStream;

    async fn act_stream(
        &self,
        request: Request<Streaming<proto::StreamRequest>>,
    ) -> Result<Response<Self::ActStreamStream>, Status> {
        self.core.check_auth(request.metadata())?;
        let span = tracing::info_span!("ActStream");
        let mut input = request.into_inner();
        let (order_tx, mut order_rx) =
            mpsc::channel::<oneshot::Receiver<proto::StreamResponse>>(STREAM_IN_FLIGHT);
        let (out_tx, out_rx) = mpsc::channel(STREAM_IN_FLIGHT);
        let core = self.core.clone();
        let reader_out = out_tx.clone();
        tokio::spawn(
            async move {
                // Messages of one episode run one after the other (in request order); those of
                // different episodes run concurrently.
                let mut last: HashMap<String, oneshot::Receiver<()>> = HashMap::new();
                while let Some(item) = input.next().await {
                    match item {
                        Ok(msg) => {
                            let (tx, rx) = oneshot::channel();
                            if order_tx.send(rx).await.is_err() {
                                break;
                            }
                            let (done_tx, done_rx) = oneshot::channel::<()>();
                            let prev = match stream_episode(&msg) {
                                Some(id) => last.insert(id.to_string(), done_rx),
                                None => None,
                            };
                            let core = core.clone();
                            tokio::spawn(
                                async move {
                                    if let Some(p) = prev {
                                        let _ = p.await;
                                    }
                                    let _ = tx.send(core.stream_message(msg).await);
                                    let _ = done_tx.send(());
                                }
                                .in_current_span(),
                            );
                        }
                        Err(status) => {
                            // A malformed or oversized message ends the stream with its status.
                            let _ = reader_out.send(Err(status)).await;
                            break;
                        }
                    }
                }
            }
            .instrument(span),
        );
        tokio::spawn(async move {
            while let Some(rx) = order_rx.recv().await {
                let Ok(resp) = rx.await else { continue };
                if out_tx.send(Ok(resp)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(out_rx)) as ResponseStream
        ))
    }
}
