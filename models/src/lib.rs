//! lmap-models: D4RL datasets and L-MAP tokens, the VQ-VAE and prior (tch), their training,
//! checkpoints, and the batched inference API that the planner's executor calls.
//!
//! Every tensor crosses this crate's boundary as a flat row-major `Vec<f32>` with its shape
//! documented; tch types stay inside.

pub mod checkpoint;
pub mod config;
pub mod dataset;
pub mod engine;
pub mod ensemble;
pub mod fitted_returns;
pub mod fuzzing;
pub mod inference;
pub mod measure;
pub mod official;
pub mod precision;
pub mod prior;
pub mod synthetic;
pub mod torch_file;
pub mod train;
pub mod transformer;
pub mod vqvae;

pub use lmap_sgemm as sgemm;

pub use checkpoint::{Checkpoint, Manifest};
pub use config::{EnvConfig, ModelConfig, TokenShape};
pub use dataset::{Normalizer, RawDataset, TokenDataset};
pub use inference::{DecodedBatch, Inference, InferenceModel, PackedModel};

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid dataset: {0}")]
    Dataset(String),
    #[error("invalid checkpoint: {0}")]
    Checkpoint(String),
    #[error("invalid input: {0}")]
    Input(String),
    #[error("i/o: {0}")]
    Io(String),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Intra-op threads of libtorch. One is the default everywhere: two spinning OpenMP threads on two
/// shared cores are 100× slower than one (reference/toolchain.md §2).
pub fn set_threads(n: usize) {
    tch::set_num_threads(n.max(1) as i32);
}

/// Keeps freed memory in the process instead of handing it back to the kernel. A training step
/// allocates and frees about a hundred megabytes of temporaries; glibc's default trims the heap
/// top and maps large blocks afresh, so every step faulted its pages in again (page faults and
/// zeroing were about 4% of a VQ-VAE step; with this the step took 6% less time on an AMD EPYC).
/// The cost is that the process holds its peak heap. Called by the trainer and its benchmark.
pub fn retain_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets the allocator's parameters (under its own lock).
    unsafe {
        // Blocks below 32 MiB (glibc's largest threshold) come from the heap, and the heap's top
        // is trimmed only once 1 GiB lies free.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
