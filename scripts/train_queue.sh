#!/usr/bin/env bash
# Train lmap models (VQ-VAE, then prior) one after another on one core, each resumable: a rerun
# of the same queue continues every run from its last checkpoint and skips finished ones
# (lmap-train resumes a checkpoint directory up to --steps). Runs at nice 19, as sac_queue.sh.
# Usage (from the repository root, after `cargo build --release -p lmap-models --bin lmap-train`):
#   bash scripts/train_queue.sh "DATASET:SEED:VQVAE_STEPS:PRIOR_STEPS ..."
#   e.g. bash scripts/train_queue.sh "currency-random:1:6000:4000 currency-random:2:6000:4000"
# DATASET names data/DATASET.hdf5; the checkpoint goes to runs/lmap/DATASET-sSEED, with the
# training logs beside it (vqvae.log, prior.log). The recipe is the shipped one: cpu preset,
# batch 512, lr 3e-4, the default validation split and best-validation weights.
set -euo pipefail
. "$(dirname "$0")/lowest_priority.sh"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
[ $# -eq 1 ] || { echo "usage: $0 \"DATASET:SEED:VQVAE_STEPS:PRIOR_STEPS ...\"" >&2; exit 2; }
train=target/release/lmap-train
[ -x "$train" ] || { echo "$train is missing: cargo build --release -p lmap-models --bin lmap-train" >&2; exit 2; }
for item in $1; do
  IFS=: read -r data seed vq prior <<<"$item"
  [ -n "$data" ] && [ -n "$seed" ] && [ -n "$vq" ] && [ -n "$prior" ] || { echo "bad queue item '$item'" >&2; exit 2; }
  file=data/$data.hdf5
  [ -f "$file" ] || { echo "$file is missing (its rebuild command is in its model card)" >&2; exit 2; }
  out=runs/lmap/$data-s$seed
  mkdir -p "$out"
  echo "$(date -u +%T) lmap $data seed $seed -> $out (VQ-VAE $vq steps, prior $prior)"
  start=$(date +%s)
  "$train" vqvae --data "$file" --preset cpu --steps "$vq" --batch-size 512 --lr 3e-4 \
    --seed "$seed" --out "$out" --quiet >> "$out/vqvae.log" 2>&1
  mid=$(date +%s)
  "$train" prior --ckpt "$out" --data "$file" --steps "$prior" --batch-size 512 --lr 3e-4 \
    --seed "$seed" --quiet >> "$out/prior.log" 2>&1
  end=$(date +%s)
  echo "$(date -u +%T) done $out: VQ-VAE $((mid - start)) s, prior $((end - mid)) s (this invocation)"
done
echo "$(date -u +%T) queue done"
