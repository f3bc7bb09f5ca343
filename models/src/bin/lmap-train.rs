//! `lmap-train`: train the L-MAP VQ-VAE and prior from a D4RL-format HDF5 file, and inspect
//! checkpoints. Runs resume from the checkpoint directory they write.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use lmap_models::checkpoint::read_manifest;
use lmap_models::dataset::file_digest;
use lmap_models::train::{train_prior, train_vqvae, TrainConfig};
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
    /// Print a checkpoint's manifest summary (validates it and its tensors).
    Inspect { dir: PathBuf },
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
    /// No progress bar (for logs).
    #[arg(long)]
    quiet: bool,
}

impl Loop {
    fn config(&self) -> Result<TrainConfig> {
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

fn metadata_env_id(path: &Path) -> Option<String> {
    let file = hdf5::File::open(path).ok()?;
    let ds = file.dataset("metadata/env_id").ok()?;
    ds.read_scalar::<hdf5::types::VarLenUnicode>()
        .ok()
        .map(|s| s.as_str().to_string())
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
    Ok((tokens, file_digest(path)?))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    lmap_models::set_threads(cli.threads);
    match cli.command {
        Command::Vqvae(a) => {
            let env_id = match a.env.clone().or_else(|| metadata_env_id(&a.data)) {
                Some(id) => id,
                None => bail!(
                    "--env: {} has no metadata/env_id; name the environment",
                    a.data.display()
                ),
            };
            let env = EnvConfig::for_env(&env_id)?;
            let model = ModelConfig::preset(&a.preset)?;
            let alignment = match a.alignment.as_str() {
                "l2" => Alignment::L2,
                "l1" => Alignment::L1,
                other => bail!("--alignment: {other:?}, expected l2 or l1"),
            };
            let (tokens, digest) = load_tokens(&a.data, &env)?;
            let loss = VqLossConfig {
                alignment,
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
                &a.train.config()?,
                &a.out,
            )?;
            println!("{}", serde_json::to_string_pretty(&m.vqvae)?);
        }
        Command::Prior(a) => {
            let manifest = read_manifest(&a.ckpt)?;
            let (tokens, digest) = load_tokens(&a.data, &manifest.env)?;
            if let Some(v) = &manifest.vqvae {
                if v.dataset_digest != digest {
                    eprintln!(
                        "warning: {} is not the file the VQ-VAE was trained on ({})",
                        a.data.display(),
                        v.dataset
                    );
                }
            }
            let name = a
                .data
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let m = train_prior(&tokens, &name, &digest, &a.train.config()?, &a.ckpt)?;
            println!("{}", serde_json::to_string_pretty(&m.prior)?);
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
                        "  {name:<11} {} steps on {} (seed {}, {:.0} tok/s): {}",
                        r.steps,
                        r.dataset,
                        r.seed,
                        r.tokens_per_second,
                        losses.join(", ")
                    );
                }
            }
            if !m.notes.is_empty() {
                println!("  notes       {}", m.notes);
            }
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
