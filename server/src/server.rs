//! Assembles and runs the server: the planner thread, sessions, the gRPC services (planner,
//! `grpc.health.v1`, reflection) behind the request-counting layer, the TTL reaper, and
//! graceful shutdown (health NOT_SERVING, no new episodes, in-flight calls finish within
//! `drain_timeout_s`).

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::config::ServerConfig;
use crate::connections::ConnectionLimits;
use crate::executor::{EvaluatorFactory, ExecState};
use crate::layer::CountLayer;
use crate::metrics as m;
use crate::proto::{self, planner_server::PlannerServer};
use crate::repository::{Models, ServedModel};
use crate::service::{Core, ModelIdentity, ObsNormalizer, PlannerService};
use crate::sessions::{SessionLimits, Sessions};
use lmap_planner::{Evaluator, ModelSpec};

/// What the server serves: model sizes, identity, normalizer, and how to build the evaluator
/// (on the planner thread).
pub struct Backend {
    /// Model sizes.
    pub spec: ModelSpec,
    /// For `GetModelInfo`.
    pub identity: ModelIdentity,
    /// Raw → normalized observations (None: observations are used as they are).
    pub normalizer: Option<ObsNormalizer>,
    /// Builds the evaluator on the planner thread.
    pub factory: EvaluatorFactory,
    /// The planner settings the checkpoint asks for by default, over the server's (its
    /// manifest's `planner` section: e.g. an imported official checkpoint's `compat = official`,
    /// a support penalty the model was validated with); empty: the server's.
    pub planner_defaults: PlannerDefaults,
}

/// A model's default planner settings: serialized `PlannerConfig` names and values (see
/// [`lmap_planner::PlannerConfig::overlay`]).
pub type PlannerDefaults = serde_json::Map<String, serde_json::Value>;

/// Failure to start or run the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The checkpoint could not be loaded.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// Its directory.
        path: String,
        /// What failed.
        message: String,
    },
    /// TLS files could not be read.
    #[error("tls: {0}")]
    Tls(String),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Socket setup failed.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

impl Backend {
    /// Loads a checkpoint directory (validated against its manifest) for CPU inference with one
    /// intra-op thread at the default precision (`auto`).
    pub fn from_checkpoint(dir: &Path) -> Result<Backend, ServerError> {
        Self::from_checkpoint_with(dir, &crate::config::ExecutorConfig::default())
    }

    /// As [`Backend::from_checkpoint`], with the executor's threads and precision. The precision
    /// is resolved here ([`lmap_models::precision::resolve`]; `auto` may time a few forward passes
    /// of each precision), on a thread with the planner thread's libtorch settings, so that
    /// `GetModelInfo` can report it before the planner thread starts.
    pub fn from_checkpoint_with(
        dir: &Path,
        exec: &crate::config::ExecutorConfig,
    ) -> Result<Backend, ServerError> {
        let name = dir
            .canonicalize()
            .unwrap_or_else(|_| dir.to_path_buf())
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "default".into());
        Self::load(dir, &name, exec)
    }

    /// As [`Backend::from_checkpoint_with`], served under `name`.
    pub fn load(
        dir: &Path,
        name: &str,
        exec: &crate::config::ExecutorConfig,
    ) -> Result<Backend, ServerError> {
        use lmap_models::inference::InferenceOptions;
        use lmap_models::precision::{self, CpuBf16, PrecisionSetting};
        use lmap_models::Checkpoint;
        let err = |e: lmap_models::ModelError| ServerError::Checkpoint {
            path: dir.display().to_string(),
            message: e.to_string(),
        };
        let setting = PrecisionSetting::parse(&exec.precision).map_err(err)?;
        let ckpt = Checkpoint::load(dir, tch::Device::Cpu).map_err(err)?;
        let digest = ckpt.digest().map_err(err)?;
        let man = ckpt.manifest.clone();
        let n = &man.normalization;
        if n.obs_mean.len() != man.shape.obs_dim || n.obs_std.len() != man.shape.obs_dim {
            return Err(ServerError::Checkpoint {
                path: dir.display().to_string(),
                message: "normalization.obs_mean/obs_std do not have obs_dim values".into(),
            });
        }
        let normalizer = ObsNormalizer {
            mean: n.obs_mean.clone(),
            std: n
                .obs_std
                .iter()
                .map(|s| if *s > 0.0 { *s } else { 1.0 })
                .collect(),
        };
        let spec = ModelSpec {
            obs_dim: man.shape.obs_dim,
            act_dim: man.shape.act_dim,
            macro_len: man.shape.macro_len,
            codebook_size: man.model.codebook_size,
        };
        let name = name.to_string();
        // Checked with the manifest (`Manifest::planner_defaults`), so the overlay in
        // `ServedModel::planner` cannot fail.
        let planner_defaults = man.planner.clone();
        let threads = exec.intra_op_threads.max(1) as usize;
        let options = InferenceOptions::default();
        // libtorch's thread count is a per-thread setting: measure where it is the planner's.
        let (model, resolved) = std::thread::scope(|s| {
            s.spawn(move || {
                lmap_models::set_threads(threads);
                let _guard = tch::no_grad_guard();
                precision::resolve(setting, CpuBf16::detect(), ckpt, options)
            })
            .join()
        })
        .map_err(|_| ServerError::Checkpoint {
            path: dir.display().to_string(),
            message: "the precision measurement panicked".into(),
        })?
        .map_err(err)?;
        if let Some(t) = resolved.timings {
            tracing::info!(
                f32_ms = t.f32_ms,
                bf16_ms = t.bf16_ms,
                "precision warm-up measured"
            );
        }
        if let Some(w) = &resolved.warning {
            tracing::warn!(precision = resolved.precision.name(), "{w}");
        }
        let identity = ModelIdentity {
            env_id: man.env.env_id.clone(),
            name,
            digest,
            precision: resolved.precision.name().into(),
            precision_reason: resolved.reason,
            decoder_heads: model.decoder_heads(),
        };
        // The checkpoint's tensors are dropped: every planner thread reads the one packed copy.
        let packed = model.into_inference().packed().clone();
        let factory: EvaluatorFactory = Arc::new(move |_thread| {
            // A per-thread setting of libtorch, so it is made on the planner thread.
            lmap_models::set_threads(threads);
            // A rebuild after a panic needs no reload: the packed weights are immutable, and a
            // new evaluator has fresh counters.
            let model = lmap_models::Inference::new(packed.clone());
            Ok(Box::new(crate::model::ModelEvaluator::new(model)) as Box<dyn Evaluator>)
        });
        Ok(Backend {
            spec,
            identity,
            normalizer: Some(normalizer),
            factory,
            planner_defaults,
        })
    }
}

/// A running server (for tests and the binary).
pub struct Running {
    /// gRPC address.
    pub addr: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<Result<(), ServerError>>,
    core: Arc<Core>,
}

impl Running {
    /// Starts graceful shutdown and waits for it.
    pub async fn stop(mut self) -> Result<(), ServerError> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        match self.join.await {
            Ok(r) => r,
            Err(e) => Err(ServerError::Io(std::io::Error::other(e.to_string()))),
        }
    }

    /// Open episodes.
    pub fn sessions(&self) -> usize {
        self.core.sessions.len()
    }

    /// Open episodes with an Act in flight (taken from its session; queued or searching).
    pub fn acts_in_flight(&self) -> usize {
        self.core.sessions.in_flight()
    }

    /// Nodes of all trees.
    pub fn total_nodes(&self) -> i64 {
        self.core.sessions.total_nodes()
    }

    /// Expires idle episodes now (the reaper does it every second).
    pub fn expire_now(&self) -> usize {
        self.core.sessions.expire_idle()
    }

    /// Waits until every served model's planner threads are warm (or one failed).
    pub async fn ready(&self) -> ExecState {
        all_ready(self.core.models.all()).await
    }

    /// The models taking new episodes.
    pub fn models(&self) -> Vec<Arc<ServedModel>> {
        self.core.models.all()
    }
}

/// Ready once every model is, else the first failure.
async fn all_ready(models: Vec<Arc<ServedModel>>) -> ExecState {
    for m in models {
        let s = m.ready().await;
        if s != ExecState::Ready {
            return s;
        }
    }
    ExecState::Ready
}

/// Binds `cfg.listen` and spawns the server on the current runtime; it stops on
/// [`Running::stop`].
pub async fn spawn(cfg: ServerConfig, backend: Backend) -> Result<Running, ServerError> {
    let listener = TcpListener::bind(cfg.listen).await?;
    spawn_on(cfg, backend, listener).await
}

/// As [`spawn`], on a bound listener.
pub async fn spawn_on(
    cfg: ServerConfig,
    backend: Backend,
    listener: TcpListener,
) -> Result<Running, ServerError> {
    let name = backend.identity.name.clone();
    let model = ServedModel::start(&name, "1", backend, &cfg.executor);
    spawn_models(cfg, vec![model], listener).await
}

/// Serves several models (each by its name; see [`crate::repository`]) on a bound listener.
/// With `cfg.model_repository` set, the repository is watched for new versions.
pub async fn spawn_models(
    cfg: ServerConfig,
    models: Vec<Arc<ServedModel>>,
    listener: TcpListener,
) -> Result<Running, ServerError> {
    let addr = listener.local_addr()?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let core = build_core(cfg, models);
    let c = core.clone();
    let join = tokio::spawn(async move {
        run(c, listener, async {
            let _ = rx.await;
        })
        .await
    });
    Ok(Running {
        addr,
        shutdown: Some(tx),
        join,
        core,
    })
}

fn build_core(cfg: ServerConfig, models: Vec<Arc<ServedModel>>) -> Arc<Core> {
    let l = &cfg.limits;
    let sessions = Sessions::new(SessionLimits {
        max_sessions: l.max_sessions as usize,
        idle_ttl: Duration::from_secs(l.session_idle_ttl_s as u64),
        global_max_nodes: l.global_max_nodes,
        remembered: l.remembered_ids as usize,
    });
    let mut planner = cfg.planner.clone();
    planner.max_nodes = planner.max_nodes.min(l.max_tree_nodes);
    let mut cfg = cfg;
    cfg.planner = planner;
    // Limits as gauges, so that alerts compare usage with them instead of copies of the flags.
    metrics::gauge!(m::SESSIONS_MAX).set(cfg.limits.max_sessions as f64);
    metrics::gauge!(m::TREE_NODES_MAX).set(cfg.limits.global_max_nodes as f64);
    metrics::gauge!(m::READY).set(0.0);
    Arc::new(Core::new(cfg, Arc::new(Models::new(models)), sessions))
}

/// Serves on `listener` until `shutdown` resolves, then drains and returns.
pub async fn run(
    core: Arc<Core>,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let cfg = core.cfg.clone();
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status(proto::SERVICE_NAME, tonic_health::ServingStatus::NotServing)
        .await;
    reporter
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    {
        let reporter = reporter.clone();
        let models = core.models.all();
        tokio::spawn(async move {
            match all_ready(models).await {
                ExecState::Ready => {
                    reporter
                        .set_service_status(
                            proto::SERVICE_NAME,
                            tonic_health::ServingStatus::Serving,
                        )
                        .await;
                    reporter
                        .set_service_status("", tonic_health::ServingStatus::Serving)
                        .await;
                    metrics::gauge!(m::READY).set(1.0);
                    tracing::info!("planner ready: health SERVING");
                }
                ExecState::Failed(e) => {
                    tracing::error!(error = %e, "planner failed; health stays NOT_SERVING");
                }
                // A model's planner threads went away before they were warm (shutdown).
                ExecState::Starting => {}
            }
        });
    }
    let reaper = {
        let core = core.clone();
        let every = Duration::from_secs((cfg.limits.session_idle_ttl_s as u64 / 4).clamp(1, 60));
        tokio::spawn(async move {
            let mut t = tokio::time::interval(every);
            loop {
                t.tick().await;
                core.sessions.expire_idle();
            }
        })
    };
    let watcher = match &cfg.model_repository {
        Some(root) if cfg.repository_poll_s > 0.0 => {
            let every = Duration::from_secs_f64(cfg.repository_poll_s);
            Some(tokio::spawn(crate::repository::watch(
                core.models.clone(),
                root.clone(),
                every,
                cfg.executor.clone(),
            )))
        }
        _ => None,
    };
    let limit = cfg.limits.max_message_bytes as usize;
    let planner = PlannerServer::new(PlannerService::new(core.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(16 * limit);
    let mut builder = Server::builder();
    if let Some(tls) = &cfg.tls {
        let cert = std::fs::read(&tls.cert)
            .map_err(|e| ServerError::Tls(format!("{}: {e}", tls.cert.display())))?;
        let key = std::fs::read(&tls.key)
            .map_err(|e| ServerError::Tls(format!("{}: {e}", tls.key.display())))?;
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
            .map_err(|e| ServerError::Tls(e.to_string()))?;
    }
    // Reflection v1 and v1alpha (older grpcurl, Postman and many tools ask for v1alpha).
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
    };
    let (reflection_v1, reflection_v1alpha) = if cfg.reflection {
        (
            reflection().build_v1().ok(),
            reflection().build_v1alpha().ok(),
        )
    } else {
        (None, None)
    };
    let l = &cfg.limits;
    let keepalive =
        (l.keepalive_interval_s > 0).then(|| Duration::from_secs(l.keepalive_interval_s as u64));
    let router = builder
        // Dead peers are found by pings; headers up to the transport's limit reach the
        // counting layer, which answers those over `max_metadata_bytes` itself.
        .http2_keepalive_interval(keepalive)
        .http2_keepalive_timeout(keepalive)
        .http2_max_header_list_size(crate::config::MAX_HEADER_LIST_BYTES)
        .layer(CountLayer::new(l.max_metadata_bytes as usize))
        .add_service(health)
        .add_optional_service(reflection_v1)
        .add_optional_service(reflection_v1alpha)
        .add_service(planner);
    let (drain_tx, drain_rx) = tokio::sync::oneshot::channel::<()>();
    let draining = {
        let core = core.clone();
        let reporter = reporter.clone();
        async move {
            shutdown.await;
            core.draining.store(true, Ordering::Relaxed);
            reporter
                .set_service_status(proto::SERVICE_NAME, tonic_health::ServingStatus::NotServing)
                .await;
            metrics::gauge!(m::READY).set(0.0);
            reporter
                .set_service_status("", tonic_health::ServingStatus::NotServing)
                .await;
            tracing::info!("shutting down: health NOT_SERVING, draining in-flight calls");
            let _ = drain_tx.send(());
        }
    };
    let incoming = crate::connections::incoming(
        listener,
        ConnectionLimits {
            max_connections: cfg.limits.max_connections as usize,
            handshake_timeout: Duration::from_millis(cfg.limits.handshake_timeout_ms as u64),
        }
        .within_fd_limit(),
    );
    let serve = router.serve_with_incoming_shutdown(incoming, draining);
    tokio::pin!(serve);
    let drain_timeout = Duration::from_secs(cfg.drain_timeout_s);
    let result = tokio::select! {
        r = &mut serve => r.map_err(ServerError::from),
        _ = async {
            let _ = drain_rx.await;
            tokio::time::sleep(drain_timeout).await;
        } => {
            tracing::warn!(
                seconds = drain_timeout.as_secs(),
                acts_in_flight = core.sessions.in_flight(),
                "drain timeout: exiting with calls or connections still open"
            );
            Ok(())
        }
    };
    reaper.abort();
    if let Some(w) = watcher {
        w.abort();
    }
    let c = core.clone();
    let _ = tokio::task::spawn_blocking(move || c.models.shutdown()).await;
    tracing::info!(open_episodes = core.sessions.len(), "server stopped");
    result
}
