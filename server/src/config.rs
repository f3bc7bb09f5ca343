//! Server configuration: a TOML file, then `LMAP_*` environment variables, then command-line
//! flags (each later source overrides the earlier ones, field by field). [`Args`] is the clap
//! definition (its doc comments are `--help`); [`ServerConfig`] is the merged, validated result.
//! Secrets (the bearer token) are wrapped in [`Secret`], whose `Debug` and `Serialize` redact
//! them, so the effective config can be logged whole.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use clap::{Parser, ValueEnum};
use serde::{Deserialize, Serialize};

use lmap_models::precision::PrecisionSetting;
use lmap_planner::PlannerConfig;

/// A secret string: `Debug` and `Serialize` print `<redacted>`.
#[derive(Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(transparent)]
pub struct Secret(String);

impl Secret {
    /// Wraps a secret.
    pub fn new(s: impl Into<String>) -> Self {
        Secret(s.into())
    }
    /// The secret itself (compare it in constant time).
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

impl Serialize for Secret {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str("<redacted>")
    }
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Pretty,
    /// One JSON object per event (with the span fields).
    Json,
}

/// TLS identity of the gRPC listener (PEM files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// Certificate chain (PEM).
    pub cert: PathBuf,
    /// Private key (PEM).
    pub key: PathBuf,
}

/// The HTTP/2 header list the transport accepts before it answers on its own (431 or GOAWAY,
/// uncounted); `limits.max_metadata_bytes` below it is answered and counted by the service.
pub const MAX_HEADER_LIST_BYTES: u32 = 1 << 20;

/// Request and resource limits (reported by `GetModelInfo`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Smallest accepted `budget_ms`.
    pub min_budget_ms: u32,
    /// Largest accepted `budget_ms` (also the server maximum of every deadline).
    pub max_budget_ms: u32,
    /// Budget of an Act that sets none in an episode that set none.
    pub default_budget_ms: u32,
    /// Largest iteration cap (`max_iterations`, `overrides.iterations`).
    pub max_iterations: u32,
    /// Largest `overrides.depth`.
    pub max_depth: u32,
    /// Largest `overrides.root_candidates` (and `codes_per_state`).
    pub max_root_candidates: u32,
    /// Largest `overrides.outcome_samples`.
    pub max_outcome_samples: u32,
    /// Largest `overrides.leaf_parallelism`.
    pub max_leaf_parallelism: u32,
    /// Open episodes at most; StartEpisode beyond it is RESOURCE_EXHAUSTED.
    pub max_sessions: u32,
    /// Nodes of one tree at most (the planner's `max_nodes` of every episode).
    pub max_tree_nodes: u32,
    /// Nodes of all trees together; beyond it the least recently used idle episodes are evicted.
    pub global_max_nodes: u64,
    /// Longest client-chosen episode id.
    pub max_episode_id_len: u32,
    /// Largest request message, bytes (OUT_OF_RANGE beyond).
    pub max_message_bytes: u32,
    /// Seconds an episode may stay idle before it expires.
    pub session_idle_ttl_s: u32,
    /// How many ended/expired/evicted ids are remembered (to tell them from unknown ones).
    pub remembered_ids: u32,
    /// Open gRPC connections at most (also kept below the descriptor limit); a connection
    /// beyond it is closed at once.
    pub max_connections: u32,
    /// A connection that has not sent its HTTP/2 (or TLS) handshake by then is closed,
    /// milliseconds.
    pub handshake_timeout_ms: u32,
    /// HTTP/2 keepalive: seconds between the server's pings on an idle connection (0 = off); a
    /// connection whose peer does not answer within the same time is closed.
    pub keepalive_interval_s: u32,
    /// Request headers (metadata) of one call at most, bytes as HTTP/2 counts them
    /// (name + value + 32 per entry); RESOURCE_EXHAUSTED beyond.
    pub max_metadata_bytes: u32,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            min_budget_ms: 1,
            max_budget_ms: 10_000,
            default_budget_ms: 100,
            max_iterations: 100_000,
            max_depth: 8,
            max_root_candidates: 256,
            max_outcome_samples: 64,
            max_leaf_parallelism: 64,
            max_sessions: 1024,
            max_tree_nodes: 200_000,
            global_max_nodes: 20_000_000,
            max_episode_id_len: 64,
            max_message_bytes: 1 << 20,
            session_idle_ttl_s: 600,
            remembered_ids: 4096,
            max_connections: 4096,
            handshake_timeout_ms: 10_000,
            keepalive_interval_s: 60,
            max_metadata_bytes: 16 << 10,
        }
    }
}

/// Planner threads at most (`executor.planner_threads`).
pub const MAX_PLANNER_THREADS: u32 = 64;

/// One planner thread per CPU the process may run on, at most [`MAX_PLANNER_THREADS`].
pub fn default_planner_threads() -> u32 {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get() as u32)
        .min(MAX_PLANNER_THREADS)
}

/// The model executor (the planner threads).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExecutorConfig {
    /// Planner threads, each with its own episodes (placed at StartEpisode on the one with the
    /// fewest), their searches and their forward passes; the weights are shared.
    pub planner_threads: u32,
    /// Rows of one forward pass at most, merged across episodes. 0 = no cross-episode batching
    /// (every search's request is its own forward pass, no waiting).
    pub max_batch_rows: u32,
    /// How long the planner thread waits for more requests before running a batch that is not
    /// full, microseconds.
    pub max_wait_us: u64,
    /// Acts queued for one planner thread at most (RESOURCE_EXHAUSTED beyond).
    pub queue_capacity: u32,
    /// Smallest deadline safety margin, milliseconds (the learned margin is never below it).
    pub min_margin_ms: f64,
    /// Run one forward pass per request kind and batch-size bucket before reporting SERVING.
    pub warmup: bool,
    /// libtorch intra-op threads of each planner thread. One: two spinning OpenMP threads on
    /// two shared cores are many times slower than one.
    pub intra_op_threads: u32,
    /// Inference precision: "auto" (bf16 where the CPU has AMX-BF16 or AVX512-BF16 and a warm-up
    /// measurement on the model finds it faster, else f32), "f32" or "bf16". The manifest's
    /// `precision` only says what the model was validated at.
    pub precision: String,
}

impl Default for ExecutorConfig {
    fn default() -> Self {
        ExecutorConfig {
            planner_threads: default_planner_threads(),
            max_batch_rows: 256,
            max_wait_us: 200,
            queue_capacity: 4096,
            min_margin_ms: 0.5,
            warmup: true,
            intra_op_threads: 1,
            precision: "auto".into(),
        }
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Checkpoint directory (manifest.json + weights), served as one model. This or
    /// `model_repository` is required.
    pub checkpoint: Option<PathBuf>,
    /// Model repository: a folder per model, each a checkpoint or numbered version folders
    /// (see `lmap_server::repository`), every model served under its folder's name.
    pub model_repository: Option<PathBuf>,
    /// Seconds between scans of the model repository for new versions (0: never rescan).
    pub repository_poll_s: f64,
    /// gRPC listen address.
    pub listen: SocketAddr,
    /// Prometheus `/metrics` listen address.
    pub metrics_listen: SocketAddr,
    /// Serve `/metrics` at all.
    pub metrics: bool,
    /// Log format.
    pub log_format: LogFormat,
    /// Log filter (`info`, `lmap_server=debug`, ...; RUST_LOG syntax).
    pub log_level: String,
    /// Serve gRPC reflection (it reveals the schema).
    pub reflection: bool,
    /// TLS identity; None = plaintext.
    pub tls: Option<TlsConfig>,
    /// Bearer token required on the planner service (health and reflection stay open).
    pub auth_token: Option<Secret>,
    /// File holding the bearer token (one line).
    pub auth_token_file: Option<PathBuf>,
    /// Seconds to wait for in-flight calls after SIGTERM/SIGINT before exiting anyway.
    pub drain_timeout_s: u64,
    /// Limits.
    pub limits: LimitsConfig,
    /// Executor.
    pub executor: ExecutorConfig,
    /// Planner defaults of every episode: the paper's settings, expanded budget-aware unless set
    /// (see [`ServerConfig::default_planner`]).
    pub planner: PlannerConfig,
}

impl ServerConfig {
    /// The paper's planner (M=16, N=4, B=4, λ=μ=0.5, D=3, 100 iterations) with budget-aware
    /// expansion: pre-construct two levels, let 32-leaf rounds of the search expand the rest.
    /// Measured against full pre-construction on the default model (docs/performance.md):
    /// the same decision quality at a third of the model work. `prebuild_depth = 0` restores
    /// full pre-construction; `compat = official` always uses it.
    pub fn default_planner() -> PlannerConfig {
        PlannerConfig {
            prebuild_depth: 2,
            leaf_batch: 32,
            ..PlannerConfig::default()
        }
    }
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            checkpoint: None,
            model_repository: None,
            repository_poll_s: 2.0,
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: SocketAddr::from(([127, 0, 0, 1], 9090)),
            metrics: true,
            log_format: LogFormat::Pretty,
            log_level: "info".into(),
            reflection: true,
            tls: None,
            auth_token: None,
            auth_token_file: None,
            drain_timeout_s: 10,
            limits: LimitsConfig::default(),
            executor: ExecutorConfig::default(),
            planner: Self::default_planner(),
        }
    }
}

/// A configuration problem; the message names the option.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read or parsed.
    #[error("config file {path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// An option is out of range.
    #[error("config {field}: {message}")]
    Invalid {
        /// The option (`limits.max_budget_ms`).
        field: String,
        /// Why.
        message: String,
    },
}

fn invalid(field: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

/// lmap-server: the L-MAP planning service (gRPC).
///
/// Every option can also be set in the TOML file given by --config and by an environment
/// variable (shown as [env: ...]); flags override the environment, which overrides the file.
/// The bearer token is read from LMAP_AUTH_TOKEN, --auth-token-file or the file's `auth_token`
/// (never from a flag, so that it does not show in the process list).
#[derive(Debug, Clone, Parser, Default)]
#[command(name = "lmap-server", version, about, long_about)]
pub struct Args {
    /// TOML config file (sections: top level, [limits], [executor], [planner], [tls]).
    #[arg(long, env = "LMAP_CONFIG")]
    pub config: Option<PathBuf>,
    /// Checkpoint directory to serve as one model (this or --model-repository is required,
    /// here or in the file).
    #[arg(long, env = "LMAP_CHECKPOINT", conflicts_with = "model_repository")]
    pub checkpoint: Option<PathBuf>,
    /// Model repository to serve: a folder per model (a checkpoint, or numbered version
    /// folders of which the highest is served), each under its folder's name; new versions are
    /// loaded without a restart.
    #[arg(long, env = "LMAP_MODEL_REPOSITORY")]
    pub model_repository: Option<PathBuf>,
    /// Seconds between scans of the model repository for new versions; 0: never [default: 2].
    #[arg(long, env = "LMAP_REPOSITORY_POLL_S")]
    pub repository_poll_s: Option<f64>,
    /// gRPC listen address [default: 127.0.0.1:50051].
    #[arg(long, env = "LMAP_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Prometheus /metrics listen address [default: 127.0.0.1:9090].
    #[arg(long, env = "LMAP_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
    /// Do not serve /metrics.
    #[arg(long, env = "LMAP_NO_METRICS")]
    pub no_metrics: bool,
    /// Log format [default: pretty].
    #[arg(long, env = "LMAP_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,
    /// Log filter, RUST_LOG syntax [default: info].
    #[arg(long, env = "LMAP_LOG_LEVEL")]
    pub log_level: Option<String>,
    /// Do not serve gRPC reflection.
    #[arg(long, env = "LMAP_NO_REFLECTION")]
    pub no_reflection: bool,
    /// TLS certificate chain (PEM); with --tls-key enables TLS.
    #[arg(long, env = "LMAP_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, env = "LMAP_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// File holding the bearer token required on the planner service.
    #[arg(long, env = "LMAP_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Seconds to wait for in-flight calls after SIGTERM/SIGINT [default: 10].
    #[arg(long, env = "LMAP_DRAIN_TIMEOUT_S")]
    pub drain_timeout_s: Option<u64>,
    /// Smallest accepted budget_ms [default: 1].
    #[arg(long, env = "LMAP_MIN_BUDGET_MS")]
    pub min_budget_ms: Option<u32>,
    /// Largest accepted budget_ms, also the server maximum of every deadline [default: 10000].
    #[arg(long, env = "LMAP_MAX_BUDGET_MS")]
    pub max_budget_ms: Option<u32>,
    /// Budget of an Act that sets none [default: 100].
    #[arg(long, env = "LMAP_DEFAULT_BUDGET_MS")]
    pub default_budget_ms: Option<u32>,
    /// Largest iteration cap [default: 100000].
    #[arg(long, env = "LMAP_MAX_ITERATIONS")]
    pub max_iterations: Option<u32>,
    /// Largest planner depth override [default: 8].
    #[arg(long, env = "LMAP_MAX_DEPTH")]
    pub max_depth: Option<u32>,
    /// Largest root_candidates / codes_per_state override [default: 256].
    #[arg(long, env = "LMAP_MAX_ROOT_CANDIDATES")]
    pub max_root_candidates: Option<u32>,
    /// Largest leaf_parallelism override [default: 64].
    #[arg(long, env = "LMAP_MAX_LEAF_PARALLELISM")]
    pub max_leaf_parallelism: Option<u32>,
    /// Open episodes at most [default: 1024].
    #[arg(long, env = "LMAP_MAX_SESSIONS")]
    pub max_sessions: Option<u32>,
    /// Nodes of one tree at most [default: 200000].
    #[arg(long, env = "LMAP_MAX_TREE_NODES")]
    pub max_tree_nodes: Option<u32>,
    /// Nodes of all trees at most; LRU idle episodes are evicted beyond [default: 20000000].
    #[arg(long, env = "LMAP_GLOBAL_MAX_NODES")]
    pub global_max_nodes: Option<u64>,
    /// Largest request message in bytes [default: 1048576].
    #[arg(long, env = "LMAP_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<u32>,
    /// Idle seconds before an episode expires [default: 600].
    /// Open gRPC connections at most (also kept below `ulimit -n`).
    #[arg(long, env = "LMAP_MAX_CONNECTIONS")]
    pub max_connections: Option<u32>,
    /// Milliseconds a new connection may take to send its handshake.
    #[arg(long, env = "LMAP_HANDSHAKE_TIMEOUT_MS")]
    pub handshake_timeout_ms: Option<u32>,
    /// Request metadata (headers) of one call at most, bytes.
    #[arg(long, env = "LMAP_MAX_METADATA_BYTES")]
    pub max_metadata_bytes: Option<u32>,
    #[arg(long, env = "LMAP_SESSION_TTL_S")]
    pub session_ttl_s: Option<u32>,
    /// Rows per forward pass, merged across episodes; 0 = no cross-episode batching [default: 256].
    #[arg(long, env = "LMAP_MAX_BATCH_ROWS")]
    pub max_batch_rows: Option<u32>,
    /// Microseconds to wait for more requests before running a partial batch [default: 200].
    #[arg(long, env = "LMAP_MAX_WAIT_US")]
    pub max_wait_us: Option<u64>,
    /// Acts queued for one planner thread at most [default: 4096].
    #[arg(long, env = "LMAP_QUEUE_CAPACITY")]
    pub queue_capacity: Option<u32>,
    /// Planner threads (each its own episodes and forward passes, the weights shared)
    /// [default: the CPUs available, at most 64].
    #[arg(long, env = "LMAP_PLANNER_THREADS")]
    pub planner_threads: Option<u32>,
    /// libtorch intra-op threads of each planner thread [default: 1].
    #[arg(long, env = "LMAP_INTRA_OP_THREADS")]
    pub intra_op_threads: Option<u32>,
    /// Inference precision: auto (bf16 only where the CPU has AMX-BF16/AVX512-BF16 and it
    /// measures at least 1.25× faster on the model), f32 or bf16 [default: auto].
    #[arg(long, env = "LMAP_PRECISION")]
    pub precision: Option<String>,
    /// Skip the warm-up forward passes.
    #[arg(long, env = "LMAP_NO_WARMUP")]
    pub no_warmup: bool,
    /// Planner default, KEY=VALUE with a [planner] key (iterations=200, selection=puct, ...);
    /// repeatable; LMAP_PLANNER takes a comma-separated list.
    #[arg(long = "planner", env = "LMAP_PLANNER", value_delimiter = ',')]
    pub planner: Vec<String>,
    /// Print the effective configuration (TOML, secrets redacted) and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl ServerConfig {
    /// Reads the file (if any), applies the environment and flags (already merged by clap into
    /// `args`), reads the token, and validates.
    pub fn load(args: &Args) -> Result<ServerConfig, ConfigError> {
        let mut cfg = match &args.config {
            Some(p) => Self::from_file(p)?,
            None => ServerConfig::default(),
        };
        cfg.apply(args)?;
        if let Ok(tok) = std::env::var("LMAP_AUTH_TOKEN") {
            if !tok.is_empty() {
                cfg.auth_token = Some(Secret::new(tok));
            }
        }
        if let Some(p) = cfg.auth_token_file.clone() {
            let tok = std::fs::read_to_string(&p).map_err(|e| ConfigError::File {
                path: p.clone(),
                message: e.to_string(),
            })?;
            cfg.auth_token = Some(Secret::new(tok.trim()));
        }
        // The tree budget is a limit, the planner's own a default: the limit wins.
        cfg.planner.max_nodes = cfg.planner.max_nodes.min(cfg.limits.max_tree_nodes);
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a TOML file.
    pub fn from_file(path: &Path) -> Result<ServerConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
            path: path.into(),
            message: e.to_string(),
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::File {
            path: path.into(),
            message: e.to_string(),
        })
    }

    /// Overrides fields with the options set in `args`.
    pub fn apply(&mut self, a: &Args) -> Result<(), ConfigError> {
        macro_rules! set {
            ($($src:ident => $($dst:ident).+),* $(,)?) => {
                $(if let Some(v) = a.$src.clone() { self.$($dst).+ = v; })*
            };
        }
        set!(
            listen => listen,
            metrics_listen => metrics_listen,
            log_format => log_format,
            log_level => log_level,
            drain_timeout_s => drain_timeout_s,
            min_budget_ms => limits.min_budget_ms,
            max_budget_ms => limits.max_budget_ms,
            default_budget_ms => limits.default_budget_ms,
            max_iterations => limits.max_iterations,
            max_depth => limits.max_depth,
            max_root_candidates => limits.max_root_candidates,
            max_leaf_parallelism => limits.max_leaf_parallelism,
            max_sessions => limits.max_sessions,
            max_tree_nodes => limits.max_tree_nodes,
            global_max_nodes => limits.global_max_nodes,
            max_message_bytes => limits.max_message_bytes,
            session_ttl_s => limits.session_idle_ttl_s,
            max_connections => limits.max_connections,
            handshake_timeout_ms => limits.handshake_timeout_ms,
            max_metadata_bytes => limits.max_metadata_bytes,
            max_batch_rows => executor.max_batch_rows,
            max_wait_us => executor.max_wait_us,
            queue_capacity => executor.queue_capacity,
            planner_threads => executor.planner_threads,
            intra_op_threads => executor.intra_op_threads,
        );
        if let Some(p) = &a.precision {
            self.executor.precision = p.clone();
        }
        // A flag or variable naming one source replaces the other one of the file.
        if a.checkpoint.is_some() {
            self.checkpoint = a.checkpoint.clone();
            self.model_repository = None;
        }
        if a.model_repository.is_some() {
            self.model_repository = a.model_repository.clone();
            self.checkpoint = None;
        }
        if let Some(p) = a.repository_poll_s {
            self.repository_poll_s = p;
        }
        if a.auth_token_file.is_some() {
            self.auth_token_file = a.auth_token_file.clone();
        }
        if let (Some(cert), Some(key)) = (&a.tls_cert, &a.tls_key) {
            self.tls = Some(TlsConfig {
                cert: cert.clone(),
                key: key.clone(),
            });
        }
        if a.no_metrics {
            self.metrics = false;
        }
        if a.no_reflection {
            self.reflection = false;
        }
        if a.no_warmup {
            self.executor.warmup = false;
        }
        if !a.planner.is_empty() {
            self.planner = apply_planner_sets(&self.planner, &a.planner)?;
        }
        Ok(())
    }

    /// Range checks of every option that the planner does not check itself.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let x = &self.executor;
        if !(1..=MAX_PLANNER_THREADS).contains(&x.planner_threads) {
            return Err(invalid(
                "executor.planner_threads",
                format!("must lie in 1..={MAX_PLANNER_THREADS}"),
            ));
        }
        if !(1..=64).contains(&x.intra_op_threads) {
            return Err(invalid("executor.intra_op_threads", "must lie in 1..=64"));
        }
        if PrecisionSetting::parse(&x.precision).is_err() {
            return Err(invalid(
                "executor.precision",
                format!("must be {}", PrecisionSetting::EXPECTED),
            ));
        }
        let l = &self.limits;
        if l.min_budget_ms == 0 {
            return Err(invalid("limits.min_budget_ms", "must be at least 1"));
        }
        if l.max_budget_ms < l.min_budget_ms {
            return Err(invalid("limits.max_budget_ms", "must be >= min_budget_ms"));
        }
        if !(l.min_budget_ms..=l.max_budget_ms).contains(&l.default_budget_ms) {
            return Err(invalid(
                "limits.default_budget_ms",
                "must be within [min_budget_ms, max_budget_ms]",
            ));
        }
        let pos = [
            ("limits.max_iterations", l.max_iterations),
            ("limits.max_depth", l.max_depth),
            ("limits.max_root_candidates", l.max_root_candidates),
            ("limits.max_outcome_samples", l.max_outcome_samples),
            ("limits.max_leaf_parallelism", l.max_leaf_parallelism),
            ("limits.max_sessions", l.max_sessions),
            ("limits.max_tree_nodes", l.max_tree_nodes),
            ("limits.max_episode_id_len", l.max_episode_id_len),
            ("limits.max_message_bytes", l.max_message_bytes),
            ("limits.session_idle_ttl_s", l.session_idle_ttl_s),
            ("limits.max_connections", l.max_connections),
            ("limits.handshake_timeout_ms", l.handshake_timeout_ms),
            ("executor.queue_capacity", self.executor.queue_capacity),
        ];
        for (field, v) in pos {
            if v == 0 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if l.max_message_bytes < 1024 {
            return Err(invalid("limits.max_message_bytes", "must be at least 1024"));
        }
        if !(1024..=MAX_HEADER_LIST_BYTES).contains(&l.max_metadata_bytes) {
            return Err(invalid(
                "limits.max_metadata_bytes",
                format!("must lie in 1024..={MAX_HEADER_LIST_BYTES}"),
            ));
        }
        if l.global_max_nodes < l.max_tree_nodes as u64 {
            return Err(invalid(
                "limits.global_max_nodes",
                "must be >= max_tree_nodes",
            ));
        }
        if !(self.executor.min_margin_ms.is_finite() && self.executor.min_margin_ms >= 0.0) {
            return Err(invalid("executor.min_margin_ms", "must be finite and >= 0"));
        }
        if self.executor.max_wait_us > 1_000_000 {
            return Err(invalid("executor.max_wait_us", "must be at most 1000000"));
        }
        let p = &self.planner;
        let bounded = [
            ("planner.iterations", p.iterations, l.max_iterations),
            ("planner.depth", p.depth, l.max_depth),
            (
                "planner.root_candidates",
                p.root_candidates,
                l.max_root_candidates,
            ),
            (
                "planner.codes_per_state",
                p.codes_per_state,
                l.max_root_candidates,
            ),
            (
                "planner.outcome_samples",
                p.outcome_samples,
                l.max_outcome_samples,
            ),
            ("planner.leaf_batch", p.leaf_batch, l.max_leaf_parallelism),
        ];
        for (field, v, max) in bounded {
            if v > max {
                return Err(invalid(field, format!("{v} exceeds the limit {max}")));
            }
        }
        match (&self.checkpoint, &self.model_repository) {
            (None, None) => {
                return Err(invalid(
                    "checkpoint",
                    "is required (--checkpoint DIR, or --model-repository DIR)",
                ))
            }
            (Some(_), Some(_)) => {
                return Err(invalid(
                    "model_repository",
                    "conflicts with checkpoint: serve one checkpoint or a repository",
                ))
            }
            _ => {}
        }
        if !(self.repository_poll_s.is_finite()
            && (0.0..=86_400.0).contains(&self.repository_poll_s))
        {
            return Err(invalid(
                "repository_poll_s",
                format!("{} is not in [0, 86400] seconds", self.repository_poll_s),
            ));
        }
        Ok(())
    }
}

/// Applies `key=value` settings to a planner config (values are JSON, or bare strings).
pub fn apply_planner_sets(
    base: &PlannerConfig,
    sets: &[String],
) -> Result<PlannerConfig, ConfigError> {
    lmap_planner::parse_sets(sets)
        .and_then(|map| base.overlay(&map))
        .map_err(|e| invalid(&format!("planner.{}", e.key), e.reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tree_limit_below_the_planner_default_lowers_the_default() {
        let args = Args {
            checkpoint: Some("ckpt".into()),
            max_tree_nodes: Some(3000),
            ..Args::default()
        };
        let cfg = ServerConfig::load(&args).expect("--max-tree-nodes 3000 alone is valid");
        assert_eq!(cfg.planner.max_nodes, 3000);
    }

    #[test]
    fn precision_defaults_to_auto_and_a_bad_value_names_the_field() {
        let args = Args {
            checkpoint: Some("ckpt".into()),
            ..Args::default()
        };
        let cfg = ServerConfig::load(&args).unwrap();
        assert_eq!(cfg.executor.precision, "auto");
        for p in ["auto", "f32", "bf16"] {
            let args = Args {
                precision: Some(p.into()),
                ..args.clone()
            };
            assert_eq!(ServerConfig::load(&args).unwrap().executor.precision, p);
        }
        let args = Args {
            precision: Some("fp16".into()),
            ..args
        };
        let e = ServerConfig::load(&args).unwrap_err().to_string();
        assert!(
            e.contains("executor.precision") && e.contains("must be auto, f32 or bf16"),
            "{e}"
        );
    }

    #[test]
    fn planner_threads_default_to_the_cpus_and_out_of_range_values_name_the_field() {
        let args = Args {
            checkpoint: Some("ckpt".into()),
            ..Args::default()
        };
        let cfg = ServerConfig::load(&args).unwrap();
        let cpus = std::thread::available_parallelism().unwrap().get() as u32;
        assert_eq!(cfg.executor.planner_threads, cpus.min(MAX_PLANNER_THREADS));
        let with = |n| Args {
            planner_threads: Some(n),
            ..args.clone()
        };
        assert_eq!(
            ServerConfig::load(&with(3))
                .unwrap()
                .executor
                .planner_threads,
            3
        );
        for bad in [0, MAX_PLANNER_THREADS + 1] {
            let e = ServerConfig::load(&with(bad)).unwrap_err().to_string();
            assert!(
                e.contains("executor.planner_threads") && e.contains("must lie in 1..=64"),
                "{e}"
            );
        }
        let file: ServerConfig = toml::from_str("[executor]\nplanner_threads = 2\n").unwrap();
        assert_eq!(file.executor.planner_threads, 2);
    }

    #[test]
    fn a_config_file_without_precision_is_auto_and_an_old_one_keeps_its_value() {
        let cfg: ServerConfig = toml::from_str("[executor]\nwarmup = false\n").unwrap();
        assert_eq!(cfg.executor.precision, "auto");
        let cfg: ServerConfig = toml::from_str("[executor]\nprecision = \"bf16\"\n").unwrap();
        assert_eq!(cfg.executor.precision, "bf16");
    }
}
