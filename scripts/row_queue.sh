#!/usr/bin/env bash
# One row of the quality table, end to end: three lmap training seeds (each trained, then evaluated),
# then BC, IQL and CQL at 3 seeds each for the equal-compute budget. Every item is resumable or
# skipped when done, and held by a lock while it runs, so two workers (one per core) share a row:
#   setsid nohup bash scripts/row_queue.sh walker2d-high-medium 12000 8000 3000cpu >> runs/logs/row-A.log 2>&1 &
#   setsid nohup bash scripts/row_queue.sh walker2d-high-medium 12000 8000 3000cpu >> runs/logs/row-B.log 2>&1 &
# Arguments: DATASET (data/DATASET.hdf5), the lmap recipe's VQ-VAE and prior steps, and the baselines'
# budget as baselines/run_queue.sh takes it (NNNcpu: the CPU seconds one lmap seed took, from its
# manifest's cpu_seconds), or `auto`: the CPU seconds the row's first seed took (VQ-VAE and prior),
# to the nearest 10, read from its manifest once it is trained, or `none`: the lmap seeds only (a
# later call with a budget trains the baselines). Optional 5th argument: the seeds (default "0 1 2").
# Training and baselines run at the lowest priority: their budgets are steps and CPU seconds, which
# other jobs do not change. An evaluation runs at normal priority: its 100 ms budget is wall-clock.
# Results: runs/lmap/DATASET-sS (checkpoints), runs/eval/DATASET-sS (scripts/eval_lmap.py's rows),
# runs/baselines/DATASET and baselines/policies/DATASET (baselines/run_queue.sh).
set -euo pipefail
. "$(dirname "$0")/lowest_priority.sh"
[ $# -ge 4 ] || { echo "usage: $0 DATASET VQVAE_STEPS PRIOR_STEPS BASELINE_BUDGET [\"SEEDS\"]" >&2; exit 2; }
ds=$1 vq=$2 prior=$3 budget=$4 seeds=${5:-0 1 2}
[ -f "data/$ds.hdf5" ] || { echo "data/$ds.hdf5 is missing (its rebuild command is in docs/results.md)" >&2; exit 2; }

done_eval() { # all three rows of scripts/eval_lmap.py are written
  for row in defaults official nosearch; do [ -f "$1/$row/results.json" ] || return 1; done
}
committed_eval() { # the repository holds seed $1's three rows (baselines/summarize.py copies them there)
  for row in defaults official nosearch; do [ -f "models/evaluations/$ds/lmap-s$1-$row.eval.json" ] || return 1; done
}

for seed in $seeds; do
  ckpt=runs/lmap/$ds-s$seed
  out=runs/eval/$ds-s$seed
  # A fresh machine has no runs/: a seed whose rows the repository holds is not trained again.
  if [ ! -f "$ckpt/manifest.json" ] && committed_eval "$seed"; then
    echo "$(date -u +%T) lmap $ds seed $seed: committed already (models/evaluations/$ds)"
    continue
  fi
  mkdir -p "$ckpt"
  exec 9>"$ckpt/.row.lock"
  if ! flock -n 9; then
    echo "$(date -u +%T) skip lmap $ds seed $seed: another worker holds it"
    continue
  fi
  bash scripts/train_queue.sh "$ds:$seed:$vq:$prior"
  if done_eval "$out"; then
    echo "$(date -u +%T) lmap $ds seed $seed: evaluated already ($out)"
  else
    echo "$(date -u +%T) eval lmap $ds seed $seed -> $out"
    normal_priority .venv/bin/python scripts/eval_lmap.py --checkpoint "$ckpt" --workers 1 --out "$out" \
      > "$ckpt/eval.log" 2>&1
    cat "$out"/*.txt
  fi
  exec 9>&-
done

if [ "$budget" = none ]; then
  echo "$(date -u +%T) lmap seeds of $ds done or held by another worker (baselines not asked for)"
  exit 0
fi
if [ "$budget" = auto ]; then
  first=${seeds%% *}
  manifest=runs/lmap/$ds-s$first/manifest.json
  if [ -d "runs/lmap/$ds-s$first" ]; then
    # The worker that trains the first seed holds its lock until it is trained and evaluated.
    exec 9>"runs/lmap/$ds-s$first/.row.lock"; flock 9; exec 9>&-
  fi
  # A fresh machine has the committed checkpoint only (models/seeds/), its manifest with it.
  [ -f "$manifest" ] || manifest=models/seeds/$ds-s$first/manifest.json
  if [ -f "$manifest" ]; then
    budget=$(.venv/bin/python -c "import json, sys; m = json.load(open(sys.argv[1]))
print(f\"{round((m['vqvae']['cpu_seconds'] + m['prior']['cpu_seconds']) / 10) * 10}cpu\")" "$manifest")
    echo "$(date -u +%T) $ds baselines' budget: $budget (lmap seed $first's CPU seconds, $manifest)"
  else
    # Seed $first's checkpoint is not here: the budget its baselines were given is in their file names.
    budget=$(ls baselines/policies/"$ds"/ 2>/dev/null | sed -n 's/^[a-z]*-s[0-9]*-\([0-9]*cpu\)\.train\.json$/\1/p' | sort -u)
    [ "$(echo "$budget" | wc -w)" = 1 ] || { echo "$ds: seed $first's manifest is neither in runs/lmap nor in models/seeds and baselines/policies/$ds names no single NNNcpu budget ($budget): pass the budget" >&2; exit 2; }
    echo "$(date -u +%T) $ds baselines' budget: $budget (the committed baselines')"
  fi
fi
items=""
for seed in $seeds; do
  for algo in bc iql cql; do items="$items $algo:$seed:$budget"; done
done
bash baselines/run_queue.sh "$ds" "$items"
echo "$(date -u +%T) row $ds done: python baselines/summarize.py $ds (files the rows; --quality $ds: its checks); the lmap rows in runs/eval/$ds-s*"
