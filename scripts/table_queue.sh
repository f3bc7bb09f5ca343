#!/usr/bin/env bash
# What is left of the quality table (issue #19), in the order it runs: start it once per core, e.g.
#   setsid nohup bash scripts/table_queue.sh >> runs/logs/table-A.log 2>&1 < /dev/null &
#   sleep 30; setsid nohup bash scripts/table_queue.sh >> runs/logs/table-B.log 2>&1 < /dev/null &
# The two workers share each row's items by their locks (scripts/row_queue.sh, baselines/run_queue.sh), and
# every item resumes or is skipped when done, here or in the repository (a fresh machine trains nothing that is
# committed: models/evaluations/DATASET for lmap's seeds, baselines/committed.py for the baselines). A dataset
# missing from data/ is built first by its rebuild command (docs/results.md), by one worker while the other waits.
# Its last rows wait on SAC runs going on: hopper-mod's and walker2d-high's medium-expert are trained only where a
# checkpoint reaches 2x the run's medium return (issue #19's rule).
set -euo pipefail
. "$(dirname "$0")/lowest_priority.sh"
cd "$(dirname "$0")/.."
mkdir -p data runs/logs

data() { # DATASET, then `python -m lmap_client.collect` arguments that build it; fails as the build does
  local ds=$1 rc=0; shift
  exec 8>"data/.$ds.lock"; flock 8
  if [ ! -f "data/$ds.hdf5" ]; then
    echo "$(date -u +%T) build data/$ds.hdf5: collect $*"
    .venv/bin/python -m lmap_client.collect "$@" --out "data/$ds.hdf5" || rc=$?
  fi
  exec 8>&-
  return "$rc"
}

expert_at_twice_medium() { # DATASET: its expert checkpoint's return is >= 2x its medium one's (issue #19's rule)
  .venv/bin/python - "data/$1.hdf5" <<'PY'
import sys
import h5py
with h5py.File(sys.argv[1], "r") as f:
    m = f["metadata"]
    medium, expert = float(m["medium_checkpoint_return"][()]), float(m["expert_checkpoint_return"][()])
ok = expert >= 2 * medium
print(f"{sys.argv[1]}: expert checkpoint {expert:.1f}, medium {medium:.1f} ({expert / medium:.2f}x): "
      + ("the row is trained" if ok else "under 2x, the row waits for a longer SAC run"))
sys.exit(0 if ok else 1)
PY
}

frontier() { # DATASET: issue #14's quality-per-millisecond points of the row's three lmap seeds,
  # by one worker, each seed's as soon as its row_queue.sh lock is free; the baseline line is added when the docs
  # take the table (scripts/frontier.py re-plots from the kept points).
  local ds=$1 cks="" seed ck
  local seeds_done
  seeds_done=$(tail -n +2 "docs/frontier/$ds.csv" 2>/dev/null | cut -d, -f1 | sort -u | wc -l)
  if [ "$seeds_done" -ge 3 ]; then echo "$(date -u +%T) frontier $ds: docs/frontier/$ds.csv has 3 seeds"; return 0; fi
  exec 7>"runs/.frontier-$ds.lock"
  if ! flock -n 7; then echo "$(date -u +%T) skip frontier $ds: another worker holds it"; exec 7>&-; return 0; fi
  for seed in 0 1 2; do
    mkdir -p "runs/lmap/$ds-s$seed"
    exec 6>"runs/lmap/$ds-s$seed/.row.lock"; flock 6; exec 6>&-
    # The checkpoint trained here, else the committed one (models/seeds/: a fresh machine does not retrain it).
    ck=runs/lmap/$ds-s$seed
    [ -f "$ck/manifest.json" ] || ck=models/seeds/$ds-s$seed
    if [ ! -f "$ck/manifest.json" ]; then
      echo "$(date -u +%T) frontier $ds: seed $seed is neither in runs/lmap nor in models/seeds"; break
    fi
    cks="$cks --checkpoint $ck"
    echo "$(date -u +%T) frontier $ds: seeds 0-$seed"
    # shellcheck disable=SC2086
    normal_priority .venv/bin/python scripts/frontier.py --name "$ds" $cks --budgets 100,20,5,10,50,200 \
      --out "runs/frontier/$ds" >> "runs/logs/frontier-$ds.log" 2>&1 ||
      { echo "$(date -u +%T) frontier $ds failed: runs/logs/frontier-$ds.log (the rest of the queue goes on)"; break; }
  done
  exec 7>&-
}

# HIV (rebuilt data, committed beside its SAC run): 3 lmap seeds done, the baselines at seed 0's 1,290 CPU s.
[ -f data/hiv-medium-replay.hdf5 ] || cp client-py/policies/sac-hiv-s0-rerun/hiv-medium-replay.hdf5 data/
bash scripts/row_queue.sh hiv-medium-replay 6000 4000 1290cpu

# Currency: every run is committed (lmap's three seeds, and the nine baselines at >= 90 % of 1,350 CPU s).
data currency-random random --env lmap/CurrencyExchange-v0 --steps 200000 --seed 0
bash scripts/row_queue.sh currency-random 6000 4000 1350cpu

# hopper-mod-medium restarts on its pinned build. Its three lmap seeds come first, on both workers: they are also
# issue #14's frontier, which one worker then measures seed by seed as each seed is trained and evaluated.
data hopper-mod-medium build --run-dir client-py/policies/sac-hopper-mod-s0 --kind medium --steps 300000 --seed 0
bash scripts/row_queue.sh hopper-mod-medium 12000 8000 none
frontier hopper-mod-medium

# Its equal-compute baselines next: they are the frontier's baseline line, and each run is committed when it ends,
# while a SAC rerun lives in runs/ only (about 8 core-hours in all) and is lost with the machine.
bash scripts/row_queue.sh hopper-mod-medium 12000 8000 auto

# One worker redoes the SAC runs whose replay buffers were lost, from step 0 on this machine, each only until its
# saved buffer holds its own medium checkpoint (":medium": all a medium-replay row needs; about 5.6 core-hours
# for the four instead of 9 to their full lengths), then builds their medium-replay datasets, since the buffers
# live in runs/ only. The rows follow at the end of the plan.
reruns="lmap/HopperModNoise-v0:sac-hopper-mod-s0-rerun:300000:medium lmap/HopperHighNoise-v0:sac-hopper-high-s0-rerun:300000:medium"
reruns="$reruns lmap/Walker2dModNoise-v0:sac-walker2d-mod-s0-rerun:600000:medium lmap/Walker2dHighNoise-v0:sac-walker2d-high-s0-rerun:700000:medium"
# The same worker then goes on with the two runs the medium-expert rows wait on (760k steps, about 3.5 core-hours), while the
# other trains rows: at the end of the plan they would leave a core idle. hopper-mod's rerun goes on to 300k (its
# medium-replay data is built by then from its buffer up to its medium step); the committed walker2d-high run
# (stopped at 370k; best sampled since its 330k medium: 1,678.5) goes on to 1M from its resume point, each for a
# checkpoint at >= 2x its medium return (issue #19's rule).
tails="lmap/HopperModNoise-v0:sac-hopper-mod-s0-rerun:300000 lmap/Walker2dHighNoise-v0:sac-walker2d-high-s0:1000000"
exec 5>runs/.sac-rerun.lock
if flock -n 5; then
  if bash scripts/sac_queue.sh "$reruns"; then
    for run in hopper-mod hopper-high walker2d-mod walker2d-high; do
      # A rerun that reached its STEPS without a medium checkpoint leaves its error in the log; the queue goes on.
      data "$run-medium-replay" build --run-dir "runs/sac-$run-s0-rerun" --kind medium-replay || true
    done
  else
    echo "$(date -u +%T) SAC reruns failed (the rest of the queue goes on)"
  fi
  exec 5>&- # the medium-replay rows may start on the other worker
  flock runs/.sac-tails.lock bash scripts/sac_queue.sh "$tails" ||
    echo "$(date -u +%T) SAC runs for the medium-expert rows failed (the rest of the queue goes on)"
fi
exec 5>&-

# walker2d-mod-medium: lmap's seeds are committed; its two runs short of 3,000 CPU s are trained again.
data walker2d-mod-medium build --run-dir client-py/policies/sac-walker2d-mod-s0 --kind medium --steps 300000 --seed 0
bash scripts/row_queue.sh walker2d-mod-medium 12000 8000 3000cpu

data walker2d-mod-medium-expert build --run-dir client-py/policies/sac-walker2d-mod-s0 --kind medium-expert --steps 150000 --seed 0
bash scripts/row_queue.sh walker2d-mod-medium-expert 12000 8000 auto

# The high-noise Hopper rows restart on their pinned builds.
data hopper-high-medium build --run-dir client-py/policies/sac-hopper-high-s0 --kind medium --steps 300000 --seed 0
bash scripts/row_queue.sh hopper-high-medium 12000 8000 auto
data hopper-high-medium-expert build --run-dir client-py/policies/sac-hopper-high-s0 --kind medium-expert --steps 150000 --seed 0
bash scripts/row_queue.sh hopper-high-medium-expert 12000 8000 auto

# The rows the SAC reruns give, once all four have stopped (a worker that did not run them waits on their lock).
# A medium-replay row is its rerun's replay buffer up to the rerun's own medium checkpoint: the buffer lives in
# runs/ only, so on a machine that lost it the build fails with the missing file's name and the queue goes on to
# the next row (the rows after these do not need the buffers).
exec 8>runs/.sac-rerun.lock; flock 8; exec 8>&-
for run in hopper-mod hopper-high walker2d-mod walker2d-high; do
  if ! data "$run-medium-replay" build --run-dir "runs/sac-$run-s0-rerun" --kind medium-replay; then
    echo "$(date -u +%T) $run-medium-replay: not built (above), its row skipped"
    continue
  fi
  bash scripts/row_queue.sh "$run-medium-replay" 12000 8000 auto
done
# The medium-expert rows: the SAC runs above must have stopped (on a machine where no worker ran them, the first
# worker here runs them; every item resumes or is skipped).
flock runs/.sac-tails.lock bash scripts/sac_queue.sh "$tails"
# hopper-mod-medium-expert: the rerun's medium and best checkpoints, the best at >= 2x the medium's return.
data hopper-mod-medium-expert build --run-dir runs/sac-hopper-mod-s0-rerun --kind medium-expert --steps 150000 --seed 0
if expert_at_twice_medium hopper-mod-medium-expert; then
  bash scripts/row_queue.sh hopper-mod-medium-expert 12000 8000 auto
fi
data walker2d-high-medium-expert build --run-dir runs/sac-walker2d-high-s0 --kind medium-expert --steps 150000 --seed 0
if expert_at_twice_medium walker2d-high-medium-expert; then
  bash scripts/row_queue.sh walker2d-high-medium-expert 12000 8000 auto
fi
echo "$(date -u +%T) table queue done"
