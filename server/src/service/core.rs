//! What the service does, apart from gRPC: validation of every request field, the planner
//! overrides (checked through [`super::settings`]), episodes, and the Act path from a
//! validated request to the planner thread and back to a response. Every error is a
//! [`ServeError`] that names the request field at fault.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use subtle::ConstantTimeEq;
use tokio::sync::oneshot;

use super::settings::{apply_overrides, settings_of};
use crate::config::ServerConfig;
use crate::error::{code_label, ServeError};
use crate::executor::{ActJob, ActOutcome};
use crate::metrics as m;
use crate::proto;
use crate::repository::{Models, ServedModel};
use crate::sessions::{NewSession, SearchSlot, Sessions};
use lmap_planner::{EpisodeSearch, ModelSpec, SupportMeasure};

/// What is served, for `GetModelInfo`.
#[derive(Debug, Clone)]
pub struct ModelIdentity {
    /// Environment id of the checkpoint.
    pub env_id: String,
    /// Model name.
    pub name: String,
    /// sha256 of manifest and weights.
    pub digest: String,
    /// "f32" or "bf16": what inference runs at.
    pub precision: String,
    /// Why that precision (`auto: CPU has no AMX-BF16/AVX512-BF16`, `configured: precision = f32`).
    pub precision_reason: String,
    /// Decoders predicting each (s, z): 1, or more with a decoder ensemble
    /// (`support_measure = ensemble` needs one).
    pub decoder_heads: usize,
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
    /// The models taking new episodes (an episode keeps its own to its end).
    pub(crate) models: Arc<Models>,
    pub(crate) sessions: Sessions,
    pub(crate) draining: AtomicBool,
    token: Option<Vec<u8>>,
}

impl Core {
    pub(crate) fn new(cfg: ServerConfig, models: Arc<Models>, sessions: Sessions) -> Core {
        let token = cfg
            .auth_token
            .as_ref()
            .map(|t| format!("Bearer {}", t.expose()).into_bytes());
        Core {
            cfg,
            models,
            sessions,
            draining: AtomicBool::new(false),
            token,
        }
    }

    pub(super) fn check_auth(&self, md: &tonic::metadata::MetadataMap) -> Result<(), ServeError> {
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

impl Core {
    /// `GetModelInfo`: the named model, or the only one; with no name while several are
    /// served, the server's own fields and every model in `models`.
    pub(super) fn model_info(
        &self,
        req: proto::GetModelInfoRequest,
    ) -> Result<proto::ModelInfo, ServeError> {
        let all = self.models.all();
        if req.model.is_empty() && all.len() != 1 {
            let mut info = self.server_info(None);
            info.models = all.iter().map(|m| self.server_info(Some(m))).collect();
            return Ok(info);
        }
        let model = self.models.get(&req.model)?;
        let mut info = self.server_info(Some(&model));
        if req.model.is_empty() {
            info.models = vec![info.clone()];
        }
        Ok(info)
    }

    /// The server's limits and defaults, with a model's identity and sizes where one is given.
    fn server_info(&self, model: Option<&ServedModel>) -> proto::ModelInfo {
        let l = &self.cfg.limits;
        let spec = model.map(|m| m.spec);
        let id = model.map(|m| &m.identity);
        let text = |f: fn(&ModelIdentity) -> &String| id.map(|i| f(i).clone()).unwrap_or_default();
        let size = |f: fn(&ModelSpec) -> usize| spec.map_or(0, |s| f(&s) as u32);
        proto::ModelInfo {
            env_id: text(|i| &i.env_id),
            obs_dim: size(|s| s.obs_dim),
            act_dim: size(|s| s.act_dim),
            macro_len: size(|s| s.macro_len),
            codebook_size: size(|s| s.codebook_size),
            model_digest: text(|i| &i.digest),
            model_name: model.map(|m| m.name.clone()).unwrap_or_default(),
            model_version: model.map(|m| m.version.clone()).unwrap_or_default(),
            models: Vec::new(),
            planner_defaults: Some(settings_of(&model.map_or_else(
                || self.cfg.planner.clone(),
                |m| m.planner(&self.cfg.planner),
            ))),
            limits: Some(proto::Limits {
                min_budget_ms: l.min_budget_ms,
                max_budget_ms: l.max_budget_ms,
                default_budget_ms: l.default_budget_ms,
                max_iterations: l.max_iterations,
                max_depth: l.max_depth,
                // The planner also bounds candidates by the codebook: advertise what is accepted.
                max_root_candidates: spec.map_or(l.max_root_candidates, |s| {
                    l.max_root_candidates.min(s.codebook_size as u32)
                }),
                max_sessions: l.max_sessions,
                max_tree_nodes: l.max_tree_nodes,
                max_episode_id_len: l.max_episode_id_len,
                max_message_bytes: l.max_message_bytes,
                session_idle_ttl_s: l.session_idle_ttl_s,
                max_metadata_bytes: l.max_metadata_bytes,
            }),
            server_version: format!("lmap-server/{}", env!("CARGO_PKG_VERSION")),
            precision: text(|i| &i.precision),
            precision_reason: text(|i| &i.precision_reason),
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

    pub(super) fn start_episode(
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
        let model = self.models.get(&req.model)?;
        let budget = match req.default_budget_ms {
            Some(v) => self.check_budget("default_budget_ms", v)?,
            None => self.cfg.limits.default_budget_ms,
        };
        let settings = apply_overrides(
            &model.planner(&self.cfg.planner),
            &req.overrides.unwrap_or_default(),
            &self.cfg,
            &model.spec,
        )?;
        if settings.support_measure == SupportMeasure::Ensemble && model.identity.decoder_heads < 2
        {
            return Err(ServeError::invalid(
                "overrides.support_measure",
                format!(
                    "ensemble needs a model with a decoder ensemble (lmap-train ensemble); model \
                     {:?} has none",
                    model.name
                ),
            ));
        }
        let seed = req.seed.unwrap_or_else(rand::random::<u64>);
        let search = EpisodeSearch::new(model.spec, settings.clone(), seed)?;
        let wire = settings_of(&settings);
        let s = self.sessions.open(NewSession {
            id: id.clone(),
            seed,
            default_budget_ms: budget,
            settings,
            search,
            placement: model.executor.place(),
            model: model.clone(),
        })?;
        tracing::Span::current().record("episode_id", s.id.as_str());
        Ok(proto::StartEpisodeResponse {
            episode_id: id,
            seed,
            default_budget_ms: budget,
            settings: Some(wire),
            model: model.name.clone(),
            model_version: model.version.clone(),
        })
    }

    pub(super) fn end_episode(
        &self,
        req: proto::EndEpisodeRequest,
    ) -> Result<proto::EndEpisodeResponse, ServeError> {
        validate_episode_id(&req.episode_id, self.cfg.limits.max_episode_id_len as usize)?;
        let decisions = self.sessions.end(&req.episode_id)?;
        Ok(proto::EndEpisodeResponse { decisions })
    }

    /// One Act. A client deadline (`grpc-timeout`) is also raced here, a little before tonic's
    /// own timer would drop the call as CANCELLED: a deadline the server lets pass is answered
    /// DEADLINE_EXCEEDED.
    pub(super) async fn act(
        &self,
        req: proto::ActRequest,
        timeout: Option<Duration>,
        arrived: Instant,
    ) -> Result<proto::ActResponse, ServeError> {
        let mut timer = ActTimer {
            start: Instant::now(),
            outcome: None,
        };
        let inner = self.act_inner(req, timeout, arrived);
        let r = match timeout {
            Some(t) => {
                // One timer tick (1 ms) ahead of tonic's, which started just before `arrived`.
                let answer_by = arrived + t.saturating_sub((t / 2).min(Duration::from_millis(1)));
                tokio::time::timeout_at(answer_by.into(), inner)
                    .await
                    .unwrap_or(Err(ServeError::Deadline(t.as_secs_f64() * 1e3)))
            }
            None => inner.await,
        };
        timer.outcome = Some(if r.is_ok() { "ok" } else { "error" });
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
        let session = self.sessions.get(&req.episode_id)?;
        let model = session.model.clone();
        let o = model.spec.obs_dim;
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
        let ml = model.spec.macro_len as u32;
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
        let obs = match &model.normalizer {
            Some(n) => n.apply(&req.observation),
            None => req.observation,
        };
        if let Some(i) = obs.iter().position(|x| !x.is_finite()) {
            return Err(ServeError::invalid(
                "observation",
                format!("value {i} is not finite after normalization"),
            ));
        }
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
        if let Err((job, e)) = model.executor.submit(&session.placement, job) {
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
                node_budget_hit: s.node_budget_hit,
                prior_fallback: s.prior_fallback,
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

    pub(super) async fn stream_message(&self, msg: proto::StreamRequest) -> proto::StreamResponse {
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

/// Records an Act's latency when it ends, also when its client cancelled it (the future is
/// dropped): outcome `ok`, `error` or `cancelled`.
struct ActTimer {
    start: Instant,
    outcome: Option<&'static str>,
}

impl Drop for ActTimer {
    fn drop(&mut self) {
        metrics::histogram!(m::ACT_SECONDS, "outcome" => self.outcome.unwrap_or("cancelled"))
            .record(self.start.elapsed().as_secs_f64());
    }
}

/// The episode a stream message is about.
pub(super) fn stream_episode(msg: &proto::StreamRequest) -> Option<&str> {
    use proto::stream_request::Request as Rq;
    match &msg.request {
        Some(Rq::Start(s)) if !s.episode_id.is_empty() => Some(&s.episode_id),
        Some(Rq::Act(a)) => Some(&a.episode_id),
        Some(Rq::End(e)) => Some(&e.episode_id),
        _ => None,
    }
}
