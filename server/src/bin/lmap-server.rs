//! lmap-server: serves an L-MAP checkpoint, or a repository of them, over gRPC (`lmap.v1.Planner`, `grpc.health.v1`,
//! reflection) with Prometheus metrics on a separate port. `lmap-server --help` lists every
//! option; config = TOML file < `LMAP_*` environment < flags.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use lmap_server::config::{Args, LogFormat, ServerConfig};
use lmap_server::repository::{self, ServedModel};
use lmap_server::server::{self, Backend};
use tracing_subscriber::EnvFilter;

fn init_logging(cfg: &ServerConfig) {
    let filter = EnvFilter::try_new(&cfg.log_level).unwrap_or_else(|_| EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match cfg.log_format {
        LogFormat::Json => b
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .init(),
        LogFormat::Pretty => b.init(),
    }
}

/// SIGTERM or SIGINT. Registered before the checkpoint loads, so that a signal during loading
/// or warm-up is logged and stops the server like one that arrives later.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    Ok(async move {
        tokio::select! {
            _ = int.recv() => tracing::info!(signal = "SIGINT", "signal received"),
            _ = term.recv() => tracing::info!(signal = "SIGTERM", "signal received"),
        }
    })
}

async fn run(cfg: ServerConfig) -> anyhow::Result<()> {
    let shutdown = shutdown_signal()?;
    tokio::pin!(shutdown);
    tracing::info!(config = ?cfg, "effective configuration");
    tracing::info!("{}", lmap_models::sgemm::describe());
    // The recorder first: a model's planner threads start its series when they start.
    if cfg.metrics {
        let handle = lmap_server::metrics::install().context("installing the metrics recorder")?;
        let l = lmap_server::metrics::bind(cfg.metrics_listen)
            .await
            .with_context(|| format!("binding metrics on {}", cfg.metrics_listen))?;
        tracing::info!(addr = %l.local_addr()?, "metrics on http://{}/metrics", l.local_addr()?);
        tokio::spawn(lmap_server::metrics::serve_metrics(l, handle));
    }
    let models = match (&cfg.checkpoint, &cfg.model_repository) {
        (Some(dir), _) => {
            let backend = Backend::from_checkpoint_with(dir, &cfg.executor)?;
            tracing::info!(
                model = %backend.identity.name,
                env_id = %backend.identity.env_id,
                digest = %backend.identity.digest,
                obs_dim = backend.spec.obs_dim,
                act_dim = backend.spec.act_dim,
                macro_len = backend.spec.macro_len,
                codebook_size = backend.spec.codebook_size,
                precision = %backend.identity.precision,
                precision_reason = backend.identity.precision_reason.as_str(),
                "checkpoint loaded"
            );
            let name = backend.identity.name.clone();
            vec![ServedModel::start(&name, "1", backend, &cfg.executor)]
        }
        (None, Some(root)) => {
            tokio::select! {
                r = repository::load_all(root, &cfg.executor) => r?,
                () = &mut shutdown => {
                    tracing::info!("stopping while loading the model repository");
                    return Ok(());
                }
            }
        }
        (None, None) => anyhow::bail!("checkpoint or model_repository is required"),
    };
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("binding gRPC on {}", cfg.listen))?;
    tracing::info!(
        addr = %listener.local_addr()?,
        tls = cfg.tls.is_some(),
        auth = cfg.auth_token.is_some(),
        "gRPC listening"
    );
    let running = server::spawn_models(cfg, models, listener).await?;
    tokio::select! {
        state = running.ready() => {
            tracing::info!(state = ?state, "planner thread");
            shutdown.await;
        }
        () = &mut shutdown => tracing::info!("stopping during warm-up"),
    }
    running.stop().await?;
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = lmap_models::sgemm::init() {
        eprintln!("lmap-server: {e}");
        return ExitCode::from(2);
    }
    let cfg = match ServerConfig::load(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("lmap-server: {e}");
            return ExitCode::from(2);
        }
    };
    if args.print_config {
        match toml::to_string_pretty(&cfg) {
            Ok(s) => {
                print!("{s}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("lmap-server: {e}");
                return ExitCode::from(2);
            }
        }
    }
    init_logging(&cfg);
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("lmap-server: tokio runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = rt.block_on(run(cfg));
    // Tasks still spawned on the runtime (the health watcher of a start-up cut short by a
    // signal) would go on logging after the exit line: stop them first.
    rt.shutdown_timeout(std::time::Duration::from_secs(5));
    match result {
        Ok(()) => {
            tracing::info!("exit 0");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "fatal");
            eprintln!("lmap-server: {e:#}");
            ExitCode::FAILURE
        }
    }
}
