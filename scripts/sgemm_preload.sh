# Sourced by the queues that train with torch in Python (SAC behaviour policies, the d3rlpy baselines), after
# lowest_priority.sh and from the repository root. `with_lmap_sgemm COMMAND...` runs COMMAND with lmap's sgemm_
# preloaded (sgemm/src/lib.rs), so that torch's fp32 products run on the kernels lmap's own training runs on this
# CPU: the gemm crate's AVX-512 ones on a CPU that is not Intel's and has AVX-512F (where MKL runs AVX2 kernels),
# MKL's elsewhere, as without it. Equal compute then means the same matrix products on both sides. Not for the
# pinned dataset builds: their actors' rows are compared by digest across machines.
lmap_sgemm_lib="$PWD/target/release/liblmap_sgemm.so"
if ! cargo build -q --release -p lmap-sgemm; then
  echo "warning: building lmap-sgemm failed; torch keeps MKL's kernels" >&2
  lmap_sgemm_lib=
fi
with_lmap_sgemm() { LD_PRELOAD="$lmap_sgemm_lib${LD_PRELOAD:+:$LD_PRELOAD}" "$@"; }
