//! `lmap-train`: train the L-MAP VQ-VAE and prior from a D4RL-format HDF5 file, inspect
//! checkpoints and plot their training curves. Runs resume from the checkpoint directory they
//! write, also after a kill at any point (every file is written atomically, the manifest last).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use lmap_models::checkpoint::{partial_files, read_manifest, ValidationRecord, METRICS_FILE};
use lmap_models::dataset::file_digest;
use lmap_models::train::{
    read_metrics, state_step, train_prior, train_vqvae, MetricsLine, TrainConfig,
};
use lmap_models::vqvae::{Alignment, VqLossConfig};
use lmap_models::{EnvConfig, Manifest, ModelConfig, RawDataset, TokenDataset};

#[derive(Parser)]
#[command(
    name = "lmap-train",
    version,
    about = "Train and inspect L-MAP checkpoints"
)]
struct Cli {
    /// libtorch intra-op threads (one is fastest on a shared 2-core machine).
    #[arg(long, global = true, env = "LMAP_THREADS", default_value_t = 1)]
    threads: usize,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train the VQ-VAE; writes (or resumes) the checkpoint directory --out.
    Vqvae(VqvaeArgs),
    /// Train the prior of a checkpoint whose VQ-VAE is trained, on the same dataset.
    Prior(PriorArgs),
    /// Train a decoder ensemble on a trained checkpoint: extra decoders on its frozen encoder and
    /// codebook, each on a bootstrap resample of the training windows (for the planner's
    /// `support_measure = ensemble`). Resumes after the last finished head.
    Ensemble(EnsembleArgs),
    /// Refit a trained checkpoint's decoder returns to an in-sample value (IQL on macros:
    /// bootstrapped targets r + γ^L·V(s′), V the τ-expectile of the returns over the data's codes),
    /// encoder, codebook and prior unchanged; writes a new checkpoint to --out.
    FitReturns(FitReturnsArgs),
    /// Print a checkpoint's manifest summary (validates it, its tensors and their digests).
    Inspect { dir: PathBuf },
    /// Draw a checkpoint's training and validation curves (from its metrics.jsonl) as a PNG.
    Plot {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1200)]
        width: u32,
        #[arg(long, default_value_t = 800)]
        height: u32,
    },
    /// Write the synthetic point-mass dataset (D4RL layout) for smoke runs and tests.
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 50_000)]
        steps: usize,
        #[arg(long, default_value_t = 60)]
        episode_len: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Import a checkpoint of the official L-MAP code (its `state_*.pt` VQ-VAE and
    /// `prior_state_*.pt` prior) as an lmap checkpoint directory, served with compat = official by default.
    ImportOfficial(ImportArgs),
    /// Set the planner settings a checkpoint's episodes get by default (its manifest's
    /// `planner` section, over the server's `[planner]`; a request's overrides still win), e.g.
    /// `support_penalty=3 support_measure=prior`. KEY=VALUE as `lmap-server --planner`; KEY= removes
    /// a key. Prints the section it wrote.
    PlannerDefaults {
        /// The checkpoint directory.
        #[arg(long)]
        ckpt: PathBuf,
        /// KEY=VALUE settings (PlannerConfig names); none: print the section.
        sets: Vec<String>,
        /// Remove every key first.
        #[arg(long)]
        clear: bool,
    },
    /// Internal: the child of [`check_dataset_in_child`]; reads a dataset file as `vqvae` or
    /// `prior` would, prints the error on stdout and exits 1 when it is refused.
    #[command(hide = true)]
    CheckDataset {
        path: PathBuf,
        /// The environment (`vqvae --env`); without it and --every, the file's metadata/env_id.
        #[arg(long)]
        env: Option<String>,
        /// The reader's synthesize_timeouts_every (the environment's max_path_length).
        #[arg(long)]
        every: Option<usize>,
    },
}

#[derive(Args)]
struct ImportArgs {
    /// The official VQ-VAE file (`state_{epoch}.pt`, written by the official scripts/train.py).
    #[arg(long, required_unless_present = "from")]
    vqvae: Option<PathBuf>,
    /// The official prior file (`prior_state_{epoch}.pt`, written by scripts/trainprior.py).
    #[arg(long, required_unless_present = "from")]
    prior: Option<PathBuf>,
    /// An official run directory instead: its latest (largest-numbered) `state_*.pt` and
    /// `prior_state_*.pt`.
    #[arg(long, conflicts_with_all = ["vqvae", "prior"])]
    from: Option<PathBuf>,
    /// The environment id recorded in the manifest (a D4RL name such as hopper-medium-replay-v2);
    /// without it, the dataset's metadata/env_id.
    #[arg(long)]
    env: Option<String>,
    /// The official config family (base, adroit, antmaze); without it, chosen from --env as the
    /// official config/vqvae.py does.
    #[arg(long)]
    family: Option<String>,
    /// The D4RL-format dataset the official models were trained on: the normalisation statistics
    /// are computed from it as the official code does.
    #[arg(long, required_unless_present = "stats", conflicts_with = "stats")]
    dataset: Option<PathBuf>,
    /// Explicit normalisation statistics instead: a JSON object with obs_mean, obs_std, act_mean,
    /// act_std (normalized = (x - mean) / std), return_mean, return_std.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Attention heads (n_head; the tensors cannot show it) [default: the family's, 4].
    #[arg(long)]
    heads: Option<usize>,
    /// Accept network sizes other than the family's (width, layers, K, code dimension).
    #[arg(long)]
    any_size: bool,
    /// The checkpoint directory to write (must not hold a checkpoint yet).
    #[arg(long)]
    out: PathBuf,
}

/// The latest `{prefix}{N}.pt` of an official run directory (the largest N).
fn latest_state(dir: &Path, prefix: &str) -> Result<PathBuf> {
    let mut best: Option<(u64, PathBuf)> = None;
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("--from: reading {}", dir.display()))?;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(n) = name
            .strip_prefix(prefix)
            .and_then(|r| r.strip_suffix(".pt"))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if best.as_ref().is_none_or(|(m, _)| n > *m) {
            best = Some((n, e.path()));
        }
    }
    match best {
        Some((_, p)) => Ok(p),
        None => bail!("--from: {} has no {prefix}N.pt", dir.display()),
    }
}

fn import_official(a: ImportArgs) -> Result<()> {
    use lmap_models::official::{
        import_official, Family, FamilyConfig, ImportOptions, StateDict, Statistics,
        OFFICIAL_TIMEOUT_EVERY,
    };
    if a.out.join(lmap_models::checkpoint::MANIFEST_FILE).exists() {
        bail!("--out: {} already holds a checkpoint", a.out.display());
    }
    let (vqvae, prior) = match &a.from {
        Some(dir) => (
            latest_state(dir, "state_")?,
            latest_state(dir, "prior_state_")?,
        ),
        None => (
            a.vqvae.clone().context("--vqvae: required")?,
            a.prior.clone().context("--prior: required")?,
        ),
    };
    if let Some(path) = &a.dataset {
        check_dataset_in_child(path, None, Some(OFFICIAL_TIMEOUT_EVERY))?;
    }
    let env_id = match a
        .env
        .clone()
        .or_else(|| a.dataset.as_deref().and_then(metadata_env_id))
    {
        Some(id) => id,
        None => bail!("--env: name the environment (the dataset has no metadata/env_id)"),
    };
    let family = match &a.family {
        Some(f) => Family::parse(f)?,
        None => Family::for_env(&env_id)?,
    };
    let opts = ImportOptions {
        env_id: env_id.clone(),
        family: Some(family),
        heads: a.heads,
        any_size: a.any_size,
    };
    let vqvae = StateDict::read(&vqvae).context("--vqvae")?;
    let prior = StateDict::read(&prior).context("--prior")?;
    let data;
    let statistics = match (&a.dataset, &a.stats) {
        (Some(path), _) => {
            data = RawDataset::read_hdf5(path, OFFICIAL_TIMEOUT_EVERY)?;
            let cfg = FamilyConfig::of(family, &env_id);
            eprintln!(
                "dataset {}: {} steps; statistics as the official code computes them \
                 (normalize = {})",
                path.display(),
                data.len(),
                cfg.normalize
            );
            Statistics::Dataset {
                data: &data,
                name: format!("{} ({})", path.display(), file_digest(path)?),
            }
        }
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--stats: reading {}", path.display()))?;
            let stats = serde_json::from_str(&text)
                .with_context(|| format!("--stats: {}", path.display()))?;
            Statistics::Explicit {
                stats,
                name: format!("{} ({})", path.display(), file_digest(path)?),
            }
        }
        (None, None) => bail!("--dataset or --stats: one is required"),
    };
    let ckpt = import_official(vqvae, prior, statistics, &opts)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("--out: creating {}", a.out.display()))?;
    ckpt.save(&a.out)?;
    // What the server does with it.
    let loaded = lmap_models::Checkpoint::load(&a.out, tch::Device::Cpu)
        .with_context(|| format!("reloading {}", a.out.display()))?;
    let m = &loaded.manifest;
    println!(
        "imported {} ({:?} family): O = {}, A = {}, T = {}, width {} × {} heads, layers {}/{}/{}, \
         K = {}, code dim {}\nwrote {}; the server serves it with compat = official by default",
        m.env.env_id,
        family,
        m.shape.obs_dim,
        m.shape.act_dim,
        m.shape.tokens_per_window,
        m.model.width,
        m.model.heads,
        m.model.encoder_layers,
        m.model.decoder_layers,
        m.model.prior_layers,
        m.model.codebook_size,
        m.model.code_dim,
        a.out.display()
    );
    Ok(())
}

#[derive(Args)]
struct Loop {
    /// Total optimizer steps (a resumed run continues up to this many).
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    #[arg(long, default_value_t = 512)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 1_000)]
    checkpoint_every: u64,
    /// Fraction of the trajectories held out for validation, whole trajectories picked by a
    /// shuffle seeded by --seed; 0 holds out none [vqvae default: 0.05; prior default: the
    /// VQ-VAE's split, else 0.05]. Training batches never contain a held-out window.
    #[arg(long)]
    val_fraction: Option<f64>,
    /// Steps between validation evaluations (the last step is always evaluated); the weights of
    /// the lowest validation loss are the checkpoint's served weights.
    #[arg(long, default_value_t = 500)]
    eval_every: u64,
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

impl Loop {
    fn config(&self, default_val_fraction: f64) -> Result<TrainConfig> {
        let val_fraction = self.val_fraction.unwrap_or(default_val_fraction);
        if !(val_fraction.is_finite() && (0.0..1.0).contains(&val_fraction)) {
            bail!("--val-fraction: {val_fraction}, expected a number in [0, 1)");
        }
        if self.eval_every == 0 {
            bail!("--eval-every: must be at least 1");
        }
        if self.batch_size == 0 {
            bail!("--batch-size: must be at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            bail!("--lr: must be a positive number");
        }
        if self.checkpoint_every == 0 {
            bail!("--checkpoint-every: must be at least 1");
        }
        Ok(TrainConfig {
            steps: self.steps,
            batch_size: self.batch_size,
            learning_rate: self.lr,
            seed: self.seed,
            checkpoint_every: self.checkpoint_every,
            progress: !self.quiet,
            val_fraction,
            eval_every: self.eval_every,
            ..Default::default()
        })
    }
}

#[derive(Args)]
struct VqvaeArgs {
    /// D4RL-format HDF5 file.
    #[arg(long)]
    data: PathBuf,
    /// Environment id; chooses the token configuration. Default: the file's metadata/env_id.
    #[arg(long)]
    env: Option<String>,
    /// Model size: paper (width 512) or cpu.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Norm of the alignment term: l2 (paper) or l1 (official code).
    #[arg(long, default_value = "l2")]
    alignment: String,
    /// Expectile the decoder's returns are fitted to: 0.5 (the default) their mean, as the paper;
    /// above 0.5 an upper expectile (what a macro earns when the data's better continuations
    /// follow it).
    #[arg(long, default_value_t = 0.5)]
    return_expectile: f64,
    /// Override the preset's width (for small experiments and tests).
    #[arg(long)]
    width: Option<usize>,
    /// Override the preset's attention heads.
    #[arg(long)]
    heads: Option<usize>,
    /// Override the preset's layer count (encoder, decoder and prior alike).
    #[arg(long)]
    layers: Option<usize>,
    /// Override the preset's codebook size K.
    #[arg(long)]
    codebook_size: Option<usize>,
    /// Override the preset's code dimension.
    #[arg(long)]
    code_dim: Option<usize>,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    train: Loop,
}

#[derive(Args)]
struct PriorArgs {
    /// The checkpoint directory (from `lmap-train vqvae`).
    #[arg(long)]
    ckpt: PathBuf,
    /// The dataset the VQ-VAE was trained on.
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    train: Loop,
}

#[derive(Args)]
struct EnsembleArgs {
    /// The checkpoint directory (VQ-VAE and prior trained).
    #[arg(long)]
    ckpt: PathBuf,
    /// The dataset the VQ-VAE was trained on.
    #[arg(long)]
    data: PathBuf,
    /// Decoders in all, the VQ-VAE's own included (so 4 trains 3 extra heads).
    #[arg(long, default_value_t = 4)]
    heads: usize,
    /// --steps is per head; the split is the VQ-VAE's (--val-fraction and --eval-every are not
    /// used: each head is evaluated once on the VQ-VAE's validation windows).
    #[command(flatten)]
    train: Loop,
}

#[derive(Args)]
struct FitReturnsArgs {
    /// The checkpoint directory (VQ-VAE and prior trained).
    #[arg(long)]
    ckpt: PathBuf,
    /// The dataset the VQ-VAE was trained on.
    #[arg(long)]
    data: PathBuf,
    /// The new checkpoint directory (must not hold one).
    #[arg(long)]
    out: PathBuf,
    /// τ of the value's expectile over the data's codes: 0.5 evaluates the behaviour, above 0.5
    /// continues with the data's better macros.
    #[arg(long, default_value_t = 0.7)]
    expectile: f64,
    /// Steps at the start that fit only the value network.
    #[arg(long, default_value_t = 500)]
    warmup_steps: u64,
    /// Polyak rate of the target value network.
    #[arg(long, default_value_t = 0.005)]
    target_rate: f64,
    /// The split is the VQ-VAE's (--val-fraction and --eval-every are not used).
    #[command(flatten)]
    train: Loop,
}

/// The manifest of the checkpoint `ckpt` and the dataset `data` read for it (checked in a child
/// first), with its digest and file name; a warning when it is not the file the VQ-VAE was
/// trained on.
fn checkpoint_data(ckpt: &Path, data: &Path) -> Result<(Manifest, TokenDataset, String, String)> {
    let manifest = read_manifest(ckpt)?;
    check_dataset_in_child(data, None, Some(manifest.env.max_path_length))?;
    let (tokens, digest) = load_tokens(data, &manifest.env)?;
    if let Some(v) = manifest
        .vqvae
        .as_ref()
        .filter(|v| v.dataset_digest != digest)
    {
        eprintln!(
            "warning: {} is not the file the VQ-VAE was trained on ({})",
            data.display(),
            v.dataset
        );
    }
    let name = data
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok((manifest, tokens, digest, name))
}

fn metadata_env_id(path: &Path) -> Option<String> {
    let file = hdf5::File::open(path).ok()?;
    let ds = file.dataset("metadata/env_id").ok()?;
    ds.read_scalar::<hdf5::types::VarLenUnicode>()
        .ok()
        .map(|s| s.as_str().to_string())
}

/// Reads the dataset file `path` in a child process (this binary's hidden `check-dataset`)
/// before this process lets libhdf5 touch it: a corrupt file can make libhdf5 itself fault
/// (docs/fuzzing.md, crash 6: a corrupt symbol table or local heap segfaults `H5Dopen2`), and no
/// check through the hdf5 crate can come first. The child does exactly the libhdf5 reads of
/// `vqvae` and `prior` (`metadata_env_id`, `RawDataset::read_hdf5`); a refused file's error is
/// reported as the in-process read would report it, a signal death as a corrupt file.
fn check_dataset_in_child(path: &Path, env: Option<&str>, every: Option<usize>) -> Result<()> {
    use std::os::unix::process::ExitStatusExt;
    let exe = std::env::current_exe().context("locating lmap-train to check the dataset")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("check-dataset").arg(path);
    if let Some(env) = env {
        cmd.arg("--env").arg(env);
    }
    if let Some(n) = every {
        cmd.arg("--every").arg(n.to_string());
    }
    let out = cmd
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .output()
        .context("starting lmap-train to check the dataset")?;
    let status = out.status;
    if status.success() {
        return Ok(());
    }
    if let Some(sig) = status.signal() {
        bail!(
            "{}: libhdf5 crashed reading it (signal {sig}); the file is corrupt",
            path.display()
        );
    }
    let message = String::from_utf8_lossy(&out.stdout).trim().to_string();
    match status.code() {
        Some(1) if !message.is_empty() => bail!("{message}"),
        _ => bail!(
            "{}: checking the dataset failed ({status}){}",
            path.display(),
            if message.is_empty() {
                String::new()
            } else {
                format!(": {message}")
            }
        ),
    }
}

/// The child's side of [`check_dataset_in_child`].
fn check_dataset(path: &Path, env: Option<String>, every: Option<usize>) -> ! {
    let result = (|| -> Result<()> {
        let meta = metadata_env_id(path);
        let every = match every {
            Some(n) => n,
            // What `vqvae` resolves; a file it cannot resolve an environment for is refused
            // before it reads the arrays, with its own message.
            None => match env.or(meta).and_then(|id| EnvConfig::for_env(&id).ok()) {
                Some(env) => env.max_path_length,
                None => return Ok(()),
            },
        };
        RawDataset::read_hdf5(path, every)?;
        Ok(())
    })();
    match result {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            println!("{e:#}");
            std::process::exit(1)
        }
    }
}

fn load_tokens(path: &Path, env: &EnvConfig) -> Result<(TokenDataset, String)> {
    let raw = RawDataset::read_hdf5(path, env.max_path_length)?;
    let tokens = TokenDataset::new(&raw, env)?;
    eprintln!(
        "dataset {}: {} steps, {} trajectories, {} windows of {} tokens",
        path.display(),
        raw.len(),
        raw.trajectories().len(),
        tokens.len(),
        env.tokens_per_window
    );
    eprintln!("{}", lmap_models::sgemm::describe());
    Ok((tokens, file_digest(path)?))
}

fn validation_summary(v: &ValidationRecord) -> String {
    let s = &v.split;
    let held = format!(
        "held out {} of {} trajectories ({} windows, seed {})",
        s.trajectories, s.total_trajectories, s.windows, s.seed
    );
    match &v.best {
        Some(b) => format!(
            "best {} {:.4} at step {} (served), {held}",
            v.metric,
            b.losses.get(&v.metric).copied().unwrap_or(f64::NAN),
            b.step
        ),
        None => format!("not evaluated yet, {held}"),
    }
}

fn main() -> Result<()> {
    // A reader that goes away (`lmap-train inspect DIR | head`) ends the process quietly, as it ends
    // other Unix tools; Rust's default (SIGPIPE ignored) makes the next println! panic instead.
    // SAFETY: restoring a signal's default disposition before any thread exists.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = Cli::parse();
    lmap_models::sgemm::init().map_err(anyhow::Error::msg)?;
    lmap_models::set_threads(cli.threads);
    lmap_models::retain_freed_memory();
    match cli.command {
        Command::CheckDataset { path, env, every } => check_dataset(&path, env, every),
        Command::ImportOfficial(a) => import_official(a)?,
        Command::Vqvae(a) => {
            check_dataset_in_child(&a.data, a.env.as_deref(), None)?;
            let env_id = match a.env.clone().or_else(|| metadata_env_id(&a.data)) {
                Some(id) => id,
                None => bail!(
                    "--env: {} has no metadata/env_id; name the environment",
                    a.data.display()
                ),
            };
            let env = EnvConfig::for_env(&env_id)?;
            let mut model = ModelConfig::preset(&a.preset)?;
            model.width = a.width.unwrap_or(model.width);
            model.heads = a.heads.unwrap_or(model.heads);
            if let Some(n) = a.layers {
                model.encoder_layers = n;
                model.decoder_layers = n;
                model.prior_layers = n;
            }
            model.codebook_size = a.codebook_size.unwrap_or(model.codebook_size);
            model.code_dim = a.code_dim.unwrap_or(model.code_dim);
            model
                .validate()
                .context("the model's sizes (--preset and its overrides)")?;
            let alignment = match a.alignment.as_str() {
                "l2" => Alignment::L2,
                "l1" => Alignment::L1,
                other => bail!("--alignment: {other:?}, expected l2 or l1"),
            };
            if !(a.return_expectile > 0.0 && a.return_expectile < 1.0) {
                bail!(
                    "--return-expectile: {}, expected a number between 0 and 1 (0.5: the mean)",
                    a.return_expectile
                );
            }
            let (tokens, digest) = load_tokens(&a.data, &env)?;
            let loss = VqLossConfig {
                alignment,
                return_expectile: a.return_expectile,
                ..Default::default()
            };
            let manifest = Manifest::new(env, tokens.shape, model, loss, tokens.normalizer.clone());
            let name = a
                .data
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let m = train_vqvae(
                &tokens,
                &name,
                &digest,
                manifest,
                &a.train.config(0.05)?,
                &a.out,
            )?;
            println!("{}", serde_json::to_string_pretty(&m.vqvae)?);
        }
        Command::Prior(a) => {
            let (manifest, tokens, digest, name) = checkpoint_data(&a.ckpt, &a.data)?;
            // The prior holds out the trajectories the VQ-VAE held out.
            let default_val = manifest
                .vqvae_validation
                .as_ref()
                .map_or(0.05, |v| v.split.fraction);
            let m = train_prior(
                &tokens,
                &name,
                &digest,
                &a.train.config(default_val)?,
                &a.ckpt,
            )?;
            println!("{}", serde_json::to_string_pretty(&m.prior)?);
        }
        Command::Ensemble(a) => {
            let (_, tokens, digest, name) = checkpoint_data(&a.ckpt, &a.data)?;
            let m = lmap_models::ensemble::train_ensemble(
                &tokens,
                &name,
                &digest,
                &a.train.config(0.0)?,
                a.heads,
                &a.ckpt,
            )?;
            println!("{}", serde_json::to_string_pretty(&m.ensemble)?);
        }
        Command::FitReturns(a) => {
            let (_, tokens, digest, name) = checkpoint_data(&a.ckpt, &a.data)?;
            let fit = lmap_models::fitted_returns::FitConfig {
                expectile: a.expectile,
                warmup_steps: a.warmup_steps,
                target_rate: a.target_rate,
            };
            let m = lmap_models::fitted_returns::fit_returns(
                &tokens,
                &name,
                &digest,
                &a.train.config(0.0)?,
                &fit,
                &a.ckpt,
                &a.out,
            )?;
            println!("{}", serde_json::to_string_pretty(&m.fitted_returns)?);
        }
        Command::PlannerDefaults { ckpt, sets, clear } => {
            let mut m = lmap_models::checkpoint::read_manifest(&ckpt)
                .with_context(|| format!("--ckpt {}", ckpt.display()))?;
            let before = m.planner.clone();
            if clear {
                m.planner.clear();
            }
            let (removed, set): (Vec<String>, Vec<String>) =
                sets.into_iter().partition(|s| s.ends_with('='));
            for key in &removed {
                m.planner.remove(key.trim_end_matches('=').trim());
            }
            let set = lmap_planner::parse_sets(&set)?;
            m.planner.extend(set);
            m.validate().context("the new planner defaults")?;
            // Printing them (or setting what is there) leaves the file as it is.
            if m.planner != before {
                lmap_models::checkpoint::write_manifest(&ckpt, &m)?;
            }
            println!("{}", serde_json::to_string_pretty(&m.planner)?);
        }
        Command::Inspect { dir } => {
            let ckpt = lmap_models::Checkpoint::load(&dir, tch::Device::Cpu)
                .with_context(|| format!("loading {}", dir.display()))?;
            let m = &ckpt.manifest;
            let count = |vs: &tch::nn::VarStore| {
                vs.trainable_variables()
                    .iter()
                    .map(|t| t.numel())
                    .sum::<usize>()
            };
            println!("checkpoint {}", dir.display());
            println!("  digest      {}", ckpt.digest()?);
            if !m.planner.is_empty() {
                println!(
                    "  planner     {}",
                    serde_json::Value::Object(m.planner.clone())
                );
            }
            println!(
                "  env         {} (L = {}, T = {}, γ = {})",
                m.env.env_id, m.env.macro_len, m.env.tokens_per_window, m.env.discount
            );
            println!(
                "  shape       obs {} act {} token {}",
                m.shape.obs_dim,
                m.shape.act_dim,
                m.shape.token_dim()
            );
            println!(
                "  model       width {} heads {} layers {}/{}/{} K {} code {}",
                m.model.width,
                m.model.heads,
                m.model.encoder_layers,
                m.model.decoder_layers,
                m.model.prior_layers,
                m.model.codebook_size,
                m.model.code_dim
            );
            println!(
                "  parameters  vqvae {} prior {}",
                count(&ckpt.vqvae_vs),
                count(&ckpt.prior_vs)
            );
            for (name, rec) in [("vqvae", &m.vqvae), ("prior", &m.prior)] {
                if let Some(r) = rec {
                    let losses: Vec<String> = r
                        .final_losses
                        .iter()
                        .map(|(k, v)| format!("{k} {v:.4}"))
                        .collect();
                    println!(
                        "  {name:<11} {} steps on {} (seed {}, {:.0} tok/s, {:.0} s wall, {:.0} s CPU): {}",
                        r.steps,
                        r.dataset,
                        r.seed,
                        r.tokens_per_second,
                        r.wall_seconds,
                        r.cpu_seconds,
                        losses.join(", ")
                    );
                }
            }
            if let Some(e) = &m.ensemble {
                let t = &e.training;
                let total = |v: &std::collections::BTreeMap<String, f64>| {
                    v.get("total")
                        .map_or("-".to_string(), |x| format!("{x:.4}"))
                };
                let val = if e.validation_head0.is_empty() {
                    "no validation split".to_string()
                } else {
                    let heads: Vec<String> = e.validation.iter().map(total).collect();
                    format!(
                        "val total {} (head 0: {})",
                        heads.join(", "),
                        total(&e.validation_head0)
                    )
                };
                println!(
                    "  ensemble    {} extra decoders, {} steps each (seed {}, {:.0} s wall, {:.0} s CPU); {val}",
                    e.extra_heads, t.steps, t.seed, t.wall_seconds, t.cpu_seconds
                );
            }
            if let Some(f) = &m.fitted_returns {
                let t = &f.training;
                let returns = |v: &std::collections::BTreeMap<String, f64>| {
                    v.get("returns")
                        .map_or("-".to_string(), |x| format!("{x:.4}"))
                };
                println!(
                    "  fitted      returns refitted from {} (expectile {}, {} steps, {:.0} s CPU); \
                     mean target lift {:.3}; val returns vs Monte Carlo {} -> {}",
                    f.source,
                    f.fit.expectile,
                    t.steps,
                    t.cpu_seconds,
                    f.mean_target_lift,
                    returns(&f.validation_before),
                    returns(&f.validation_after)
                );
            }
            for (name, v) in [
                ("vqvae val", &m.vqvae_validation),
                ("prior val", &m.prior_validation),
            ] {
                if let Some(v) = v {
                    println!("  {name:<11} {}", validation_summary(v));
                }
            }
            let trained = [("vqvae", &m.vqvae), ("prior", &m.prior)];
            for (phase, rec) in trained {
                match state_step(&dir, phase) {
                    Ok(Some(step)) => {
                        let committed = rec.as_ref().map_or(0, |r| r.steps);
                        let note = if step > committed {
                            " (newer than the manifest: an interrupted checkpoint; run the same \
                             training command again to commit it)"
                        } else {
                            ""
                        };
                        println!("  train-state {phase} resumable from step {step}{note}");
                    }
                    Ok(None) => {}
                    Err(e) => println!("  train-state {phase}: {e}"),
                }
            }
            for p in partial_files(&dir) {
                println!(
                    "  note        {} is an interrupted write (never read; removed when training resumes)",
                    p.display()
                );
            }
            if !m.notes.is_empty() {
                println!("  notes       {}", m.notes);
            }
        }
        Command::Plot {
            dir,
            out,
            width,
            height,
        } => {
            if !(300..=8000).contains(&width) || !(200..=8000).contains(&height) {
                bail!("--width/--height: {width}×{height}, expected 300–8000 × 200–8000 pixels");
            }
            let lines = read_metrics(&dir)?;
            if lines.is_empty() {
                bail!(
                    "{}: no logged steps to plot",
                    dir.join(METRICS_FILE).display()
                );
            }
            let title = format!("lmap-train  {}", dir.display());
            let canvas = plot::render(&title, &lines, width as usize, height as usize);
            canvas.write_png(&out)?;
            let count = |phase: &str| lines.iter().filter(|l| l.phase == phase).count();
            println!(
                "wrote {} ({} vqvae and {} prior logged steps)",
                out.display(),
                count("vqvae"),
                count("prior")
            );
        }
        Command::Synth {
            out,
            steps,
            episode_len,
            seed,
        } => {
            let d = lmap_models::synthetic::point_mass(steps, episode_len, seed);
            d.write_hdf5(&out)?;
            println!(
                "wrote {} ({} steps, {} trajectories)",
                out.display(),
                d.len(),
                d.trajectories().len()
            );
        }
    }
    Ok(())
}

/// Training curves as a PNG: a small raster (lines, markers, an 8×8 bitmap font), so that no
/// system font or graphics library is needed.
mod plot {
    use std::path::Path;

    use anyhow::{Context, Result};
    use font8x8::UnicodeFonts;

    use super::MetricsLine;

    type Rgb = [u8; 3];
    const WHITE: Rgb = [255, 255, 255];
    const BLACK: Rgb = [20, 20, 20];
    const GRID: Rgb = [225, 225, 225];
    const AXIS: Rgb = [90, 90, 90];
    const BLUE: Rgb = [31, 119, 180];
    const ORANGE: Rgb = [255, 127, 14];
    const GREEN: Rgb = [44, 160, 44];
    const RED: Rgb = [214, 39, 40];
    const GRAY: Rgb = [127, 127, 127];

    pub struct Canvas {
        width: usize,
        height: usize,
        /// RGB, row-major.
        pixels: Vec<u8>,
        /// Drawing is clipped to (x0, y0, x1, y1), exclusive ends.
        clip: (i64, i64, i64, i64),
    }

    impl Canvas {
        fn new(width: usize, height: usize) -> Self {
            Self {
                width,
                height,
                pixels: vec![255; width * height * 3],
                clip: (0, 0, width as i64, height as i64),
            }
        }

        fn unclip(&mut self) {
            self.clip = (0, 0, self.width as i64, self.height as i64);
        }

        fn put(&mut self, x: i64, y: i64, c: Rgb) {
            let (x0, y0, x1, y1) = self.clip;
            if x >= x0 && x < x1 && y >= y0 && y < y1 {
                let i = (y as usize * self.width + x as usize) * 3;
                self.pixels[i..i + 3].copy_from_slice(&c);
            }
        }

        fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
            for y in y0..y1 {
                for x in x0..x1 {
                    self.put(x, y, c);
                }
            }
        }

        fn frame(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
            self.fill(x0, y0, x1, y0 + 1, c);
            self.fill(x0, y1 - 1, x1, y1, c);
            self.fill(x0, y0, x0 + 1, y1, c);
            self.fill(x1 - 1, y0, x1, y1, c);
        }

        /// A line of `thick` pixels, stepped one pixel at a time along its longer extent.
        fn line(&mut self, a: (f64, f64), b: (f64, f64), c: Rgb, thick: i64) {
            let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as i64;
            let lo = -(thick - 1) / 2;
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let x = (a.0 + (b.0 - a.0) * t).round() as i64;
                let y = (a.1 + (b.1 - a.1) * t).round() as i64;
                self.fill(x + lo, y + lo, x + lo + thick, y + lo + thick, c);
            }
        }

        fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
            for (i, ch) in s.chars().enumerate() {
                let glyph = font8x8::BASIC_FONTS
                    .get(ch)
                    .or_else(|| font8x8::BASIC_FONTS.get('?'))
                    .unwrap_or([0; 8]);
                let gx = x + i as i64 * 8 * scale;
                for (row, bits) in glyph.iter().enumerate() {
                    for col in 0..8 {
                        if bits & (1 << col) != 0 {
                            let (px, py) = (gx + col * scale, y + row as i64 * scale);
                            self.fill(px, py, px + scale, py + scale, c);
                        }
                    }
                }
            }
        }

        pub fn write_png(&self, path: &Path) -> Result<()> {
            lmap_models::checkpoint::write_atomic(path, |tmp| {
                let encode = || -> Result<(), png::EncodingError> {
                    let file = std::fs::File::create(tmp)?;
                    let mut enc = png::Encoder::new(
                        std::io::BufWriter::new(file),
                        self.width as u32,
                        self.height as u32,
                    );
                    enc.set_color(png::ColorType::Rgb);
                    enc.set_depth(png::BitDepth::Eight);
                    let mut writer = enc.write_header()?;
                    writer.write_image_data(&self.pixels)?;
                    writer.finish()
                };
                encode().map_err(|e| {
                    lmap_models::ModelError::Io(format!(
                        "{}: cannot write PNG: {e}",
                        path.display()
                    ))
                })
            })
            .with_context(|| format!("writing {}", path.display()))
        }
    }

    fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 8 * scale
    }

    struct Series {
        label: &'static str,
        color: Rgb,
        points: Vec<(f64, f64)>,
        /// Sparse points (validation): drawn with a square at each.
        markers: bool,
    }

    struct Panel {
        title: &'static str,
        log_y: bool,
        series: Vec<Series>,
    }

    /// About `target` round ticks (1, 2 or 5 × 10^k apart) over [lo, hi].
    fn linear_ticks(lo: f64, hi: f64, target: f64) -> Vec<f64> {
        let raw = (hi - lo) / target;
        let mag = 10f64.powf(raw.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * mag)
            .find(|s| *s >= raw)
            .unwrap_or(10.0 * mag);
        let mut out = Vec::new();
        let mut v = (lo / step).ceil() * step;
        while v <= hi + step * 1e-9 {
            out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
            v += step;
        }
        out
    }

    /// Ticks of a log axis over [lo, hi] (values, not logs): decades, else 1-2-5, else linear.
    fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
        let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        for mults in [&[1.0][..], &[1.0, 2.0, 5.0][..]] {
            let ticks: Vec<f64> = (a..=b)
                .flat_map(|e| mults.iter().map(move |m| m * 10f64.powi(e)))
                .filter(|v| *v >= lo && *v <= hi)
                .collect();
            if ticks.len() >= 3 {
                return ticks;
            }
        }
        linear_ticks(lo, hi, 4.0)
    }

    fn label(v: f64) -> String {
        let a = v.abs();
        if a == 0.0 {
            "0".into()
        } else if !(1e-3..1e5).contains(&a) {
            format!("{v:.0e}")
        } else if a >= 100.0 {
            format!("{v:.0}")
        } else {
            let s = format!("{v:.3}");
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        }
    }

    fn step_label(v: f64) -> String {
        if v >= 1000.0 && (v / 1000.0).fract() == 0.0 {
            format!("{}k", v / 1000.0)
        } else {
            label(v)
        }
    }

    fn draw(c: &mut Canvas, (x, y, w, h): (i64, i64, i64, i64), p: &Panel) {
        c.unclip();
        c.text(x + 64, y + 6, p.title, 2, BLACK);
        let (px0, py0, px1, py1) = (x + 64, y + 30, x + w - 14, y + h - 34);
        c.frame(px0, py0, px1, py1, AXIS);
        c.text(
            px0 + (px1 - px0 - text_width("step", 1)) / 2,
            y + h - 14,
            "step",
            1,
            AXIS,
        );
        let fy = |v: f64| if p.log_y { v.log10() } else { v };
        let pts: Vec<(f64, f64)> = p
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(sx, v)| sx.is_finite() && v.is_finite() && (!p.log_y || *v > 0.0))
            .collect();
        if pts.is_empty() {
            let msg = "no data";
            c.text(
                (px0 + px1 - text_width(msg, 2)) / 2,
                (py0 + py1) / 2 - 8,
                msg,
                2,
                GRAY,
            );
            return;
        }
        let xmax = pts.iter().map(|p| p.0).fold(1.0, f64::max);
        let (mut lo, mut hi) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
                (l.min(p.1), h.max(p.1))
            });
        if p.log_y {
            if hi / lo < 1.5 {
                (lo, hi) = (lo / 1.25, hi * 1.25);
            }
            let pad = (hi / lo).powf(0.05);
            (lo, hi) = (lo / pad, hi * pad);
        } else {
            if hi - lo < 1e-9 * hi.abs().max(1.0) {
                (lo, hi) = (lo - 0.5 * lo.abs().max(1.0), hi + 0.5 * hi.abs().max(1.0));
            }
            let pad = (hi - lo) * 0.05;
            (lo, hi) = (lo - pad, hi + pad);
        }
        let (ly0, ly1) = (fy(lo), fy(hi));
        let sx = |v: f64| px0 as f64 + 1.0 + v / xmax * (px1 - px0 - 3) as f64;
        let sy = |v: f64| py1 as f64 - 2.0 - (fy(v) - ly0) / (ly1 - ly0) * (py1 - py0 - 3) as f64;
        let yticks = if p.log_y {
            log_ticks(lo, hi)
        } else {
            linear_ticks(lo, hi, 6.0)
        };
        for t in yticks {
            let ty = sy(t).round() as i64;
            c.fill(px0 + 1, ty, px1 - 1, ty + 1, GRID);
            c.fill(px0 - 4, ty, px0, ty + 1, AXIS);
            let s = label(t);
            c.text(px0 - 6 - text_width(&s, 1), ty - 4, &s, 1, BLACK);
        }
        for t in linear_ticks(0.0, xmax, 5.0) {
            let tx = sx(t).round() as i64;
            c.fill(tx, py0 + 1, tx + 1, py1 - 1, GRID);
            c.fill(tx, py1, tx + 1, py1 + 4, AXIS);
            let s = step_label(t);
            c.text(tx - text_width(&s, 1) / 2, py1 + 7, &s, 1, BLACK);
        }
        c.clip = (px0 + 1, py0 + 1, px1 - 1, py1 - 1);
        for s in &p.series {
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(_, v)| v.is_finite() && (!p.log_y || *v > 0.0))
                .map(|(a, b)| (sx(a), sy(b)))
                .collect();
            for w in pts.windows(2) {
                c.line(w[0], w[1], s.color, 2);
            }
            if s.markers || pts.len() == 1 {
                for &(mx, my) in &pts {
                    let (mx, my) = (mx.round() as i64, my.round() as i64);
                    c.fill(mx - 3, my - 3, mx + 4, my + 4, s.color);
                }
            }
        }
        // Legend, top right inside the plot.
        let shown: Vec<&Series> = p.series.iter().filter(|s| !s.points.is_empty()).collect();
        let lw = shown
            .iter()
            .map(|s| text_width(s.label, 1))
            .max()
            .unwrap_or(0)
            + 38;
        let (lx1, ly0) = (px1 - 8, py0 + 8);
        let lx0 = lx1 - lw;
        let lh = 8 + 14 * shown.len() as i64;
        c.fill(lx0, ly0, lx1, ly0 + lh, WHITE);
        c.frame(lx0, ly0, lx1, ly0 + lh, GRID);
        for (i, s) in shown.iter().enumerate() {
            let yy = ly0 + 8 + 14 * i as i64;
            let mid = (yy + 3) as f64;
            c.line(
                (lx0 as f64 + 6.0, mid),
                (lx0 as f64 + 26.0, mid),
                s.color,
                2,
            );
            if s.markers {
                c.fill(lx0 + 13, yy, lx0 + 20, yy + 7, s.color);
            }
            c.text(lx0 + 32, yy, s.label, 1, BLACK);
        }
        c.unclip();
    }

    fn series(
        lines: &[MetricsLine],
        phase: &str,
        label: &'static str,
        color: Rgb,
        val: bool,
        value: impl Fn(&std::collections::BTreeMap<String, f64>) -> Option<f64>,
    ) -> Series {
        let points = lines
            .iter()
            .filter(|l| l.phase == phase)
            .filter_map(|l| {
                let m = if val { l.val.as_ref()? } else { &l.train };
                Some((l.step as f64, value(m)?))
            })
            .collect();
        Series {
            label,
            color,
            points,
            markers: val,
        }
    }

    /// Four panels: the VQ-VAE's loss (training batch and validation, log scale), its codebook
    /// perplexity, the prior's cross-entropy (with the code marginal's) and its perplexity.
    pub fn render(title: &str, lines: &[MetricsLine], width: usize, height: usize) -> Canvas {
        let key =
            |k: &'static str| move |m: &std::collections::BTreeMap<String, f64>| m.get(k).copied();
        let exp = |k: &'static str| {
            move |m: &std::collections::BTreeMap<String, f64>| m.get(k).map(|v| v.exp())
        };
        let panels = [
            Panel {
                title: "VQ-VAE loss (log scale)",
                log_y: true,
                series: vec![
                    series(lines, "vqvae", "train total", BLUE, false, key("total")),
                    series(
                        lines,
                        "vqvae",
                        "train reconstruction",
                        ORANGE,
                        false,
                        key("reconstruction"),
                    ),
                    series(lines, "vqvae", "val total", GREEN, true, key("total")),
                    series(
                        lines,
                        "vqvae",
                        "val reconstruction",
                        RED,
                        true,
                        key("reconstruction"),
                    ),
                ],
            },
            Panel {
                title: "VQ-VAE codebook perplexity",
                log_y: false,
                series: vec![series(
                    lines,
                    "vqvae",
                    "train batch",
                    BLUE,
                    false,
                    key("perplexity"),
                )],
            },
            Panel {
                title: "prior cross-entropy (nats)",
                log_y: false,
                series: vec![
                    series(lines, "prior", "train", BLUE, false, key("cross_entropy")),
                    series(lines, "prior", "val", GREEN, true, key("cross_entropy")),
                    series(
                        lines,
                        "prior",
                        "code marginal",
                        GRAY,
                        false,
                        key("marginal_cross_entropy"),
                    ),
                ],
            },
            Panel {
                title: "prior perplexity exp(CE)",
                log_y: false,
                series: vec![
                    series(lines, "prior", "train", BLUE, false, exp("cross_entropy")),
                    series(lines, "prior", "val", GREEN, true, exp("cross_entropy")),
                ],
            },
        ];
        let mut c = Canvas::new(width, height);
        c.text(12, 8, title, 2, BLACK);
        let top = 34;
        let (pw, ph) = (width as i64 / 2, (height as i64 - top) / 2);
        for (i, p) in panels.iter().enumerate() {
            let (col, row) = (i as i64 % 2, i as i64 / 2);
            draw(&mut c, (col * pw, top + row * ph, pw, ph), p);
        }
        c
    }
}
