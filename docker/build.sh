#!/usr/bin/env bash
# Builds the lmap-server image with buildah on a machine without a Docker engine or registry access,
# then runs it and checks it from the host: grpc.health.v1 SERVING (host probe and the image's own
# HEALTHCHECK command), one episode of Acts from the Python client, SIGTERM drain, exit status 0.
#
#   docker/build.sh                 # base image + server image + run check
#   docker/build.sh --no-run        # build only
#   docker/build.sh --worker        # also build the worker image (pip from PyPI inside the build)
#   docker/build.sh --checkpoint D  # run check with checkpoint D (default: a tiny synthetic one)
#
# Steps (times measured on the 2-core development machine, see docker/README.md):
#   1. buildah + debootstrap from Debian if missing;
#   2. the host's release binary (cargo build --release -p lmap-server if missing) and libtorch's
#      libraries copied to docker/.prebuilt (the Dockerfile's `prebuilt` stage; why: docker/README.md);
#   3. a local debian:bookworm-slim made with debootstrap --variant=minbase (cached in
#      $LMAP_BUILD_DIR/rootfs and in buildah's storage; an existing image of that name is reused);
#   4. buildah bud docker/server.Dockerfile --build-arg BINARY_FROM=prebuilt -> lmap-server:dev;
#   5. buildah run of that image on loopback ports with the checkpoint mounted read-only, checks, cleanup.
# Everything runs with --storage-driver vfs --isolation chroot (no daemon, no overlay, no user namespaces).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

run_check=1; want_worker=0; checkpoint=""
while [ $# -gt 0 ]; do
  case "$1" in
    --no-run) run_check=0 ;;
    --worker) want_worker=1 ;;
    --checkpoint) checkpoint=$(realpath "$2"); shift ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "build.sh: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done

# Plain image names: buildah keeps local images under its own default prefix and finds them by these names.
IMAGE=${LMAP_IMAGE:-lmap-server:dev}
WORKER_IMAGE=${LMAP_WORKER_IMAGE:-lmap-worker:dev}
BASE=${LMAP_BASE_IMAGE:-debian:bookworm-slim}
BUILD_DIR=${LMAP_BUILD_DIR:-$ROOT/docker/.build}   # git-ignored, outside both build contexts
PY=${PYTHON:-$ROOT/.venv/bin/python}
B=(buildah --storage-driver vfs)
mkdir -p "$BUILD_DIR"

t_all=$SECONDS
step() { echo; echo "== build.sh [$((SECONDS - t_all)) s] $*"; }

# 1. Tools.
step "1. buildah, debootstrap"
need=()
command -v buildah >/dev/null || need+=(buildah)
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
buildah --version

# 2. Host binary and libtorch libraries for the `prebuilt` stage.
step "2. host binary -> docker/.prebuilt"
if [ ! -x target/release/lmap-server ]; then
  cargo build --release -p lmap-server --bin lmap-server
fi
rm -rf docker/.prebuilt
mkdir -p docker/.prebuilt/bin docker/.prebuilt/lib
cp target/release/lmap-server docker/.prebuilt/bin/
strip --strip-debug docker/.prebuilt/bin/lmap-server
for lib in libc10.so libtorch_cpu.so libtorch.so libgomp.so.1 libcudart.so.13 libcupti.so.13; do
  cp -L ".deps/libtorch/lib/$lib" docker/.prebuilt/lib/
done
cp .deps/libtorch/build-version docker/.prebuilt/lib/libtorch-build-version
du -sh docker/.prebuilt/bin docker/.prebuilt/lib

# 3. Base image.
step "3. base image $BASE"
if "${B[@]}" inspect --type image "$BASE" >/dev/null 2>&1; then
  echo "using the existing $BASE"
else
  # The host's own Debian mirror (its apt sources) if it names one, else debootstrap's default.
  mirror=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
  [ -n "$mirror" ] || mirror=$(awk '/^deb /{print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
  if [ ! -x "$BUILD_DIR/rootfs/bin/bash" ]; then
    rm -rf "$BUILD_DIR/rootfs.partial"
    echo "debootstrap --variant=minbase bookworm ${mirror:-(default mirror)}"
    debootstrap --variant=minbase bookworm "$BUILD_DIR/rootfs.partial" ${mirror:+"$mirror"} > "$BUILD_DIR/debootstrap.log"
    mv "$BUILD_DIR/rootfs.partial" "$BUILD_DIR/rootfs"
  fi
  ctr=$("${B[@]}" from scratch)
  mnt=$("${B[@]}" mount "$ctr")
  cp -a "$BUILD_DIR/rootfs/." "$mnt/"
  # What debian:bookworm-slim leaves out, roughly: docs, man pages, apt lists and caches.
  rm -rf "$mnt"/usr/share/doc/* "$mnt"/usr/share/man/* "$mnt"/var/lib/apt/lists/* "$mnt"/var/cache/apt/*.bin
  "${B[@]}" config --cmd /bin/bash --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$ctr"
  "${B[@]}" commit -q "$ctr" "$BASE" >/dev/null
  "${B[@]}" rm "$ctr" >/dev/null
fi

# 4. Server image.
step "4. buildah bud docker/server.Dockerfile -> $IMAGE"
"${B[@]}" bud --isolation chroot --pull=never --format docker --layers=false \
  --ignorefile docker/server.Dockerfile.dockerignore \
  --build-arg BINARY_FROM=prebuilt --build-arg BASE_IMAGE="$BASE" \
  -f docker/server.Dockerfile -t "$IMAGE" .
"${B[@]}" rmi --prune >/dev/null 2>&1 || true   # the untagged intermediate stage
"${B[@]}" images "$IMAGE"

if [ "$want_worker" -eq 1 ]; then
  step "4b. buildah bud docker/worker.Dockerfile -> $WORKER_IMAGE"
  "${B[@]}" bud --isolation chroot --pull=never --format docker --layers=false \
    --ignorefile docker/worker.Dockerfile.dockerignore --build-arg BASE_IMAGE="$BASE" \
    -f docker/worker.Dockerfile -t "$WORKER_IMAGE" .
  "${B[@]}" images "$WORKER_IMAGE"
fi

[ "$run_check" -eq 1 ] || { step "done (no run check)"; exit 0; }

# 5. Run the image and check it from the host.
step "5. run $IMAGE"
if [ -z "$checkpoint" ]; then
  checkpoint="$BUILD_DIR/ckpt/pointmass"
  if [ ! -f "$BUILD_DIR/ckpt/.ready" ]; then
    train=target/release/lmap-train
    [ -x "$train" ] || cargo build --release -p lmap-models --bin lmap-train
    mkdir -p "$BUILD_DIR/ckpt"
    rm -rf "$checkpoint"
    "$train" synth --out "$BUILD_DIR/ckpt/data.hdf5" --steps 3000 >/dev/null
    "$train" vqvae --data "$BUILD_DIR/ckpt/data.hdf5" --env synthetic/pointmass --out "$checkpoint" \
      --steps 30 --batch-size 64 --quiet
    "$train" prior --ckpt "$checkpoint" --data "$BUILD_DIR/ckpt/data.hdf5" --steps 30 --batch-size 64 --quiet
    touch "$BUILD_DIR/ckpt/.ready"
  fi
fi
chmod -R a+rX "$checkpoint"
free_port() { "$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
port=$(free_port); mport=$(free_port)
rundir=$(mktemp -d "$BUILD_DIR/run.XXXXXX")
chmod 0777 "$rundir"
ctr=$("${B[@]}" from --pull=never "$IMAGE")
server_pid=""
cleanup() {
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then kill -KILL "$server_pid" 2>/dev/null || true; fi
  if [ -n "${run_pid:-}" ] && kill -0 "$run_pid" 2>/dev/null; then kill -KILL "$run_pid" 2>/dev/null || true; fi
  "${B[@]}" rm "$ctr" >/dev/null 2>&1 || true
}
trap cleanup EXIT
# chroot isolation shares the host's network: the server listens on loopback ports only. The shell
# writes its pid (the host pid: chroot isolation makes no pid namespace) and execs the server, so that
# SIGTERM goes to lmap-server itself. The image's entrypoint and user apply as in `docker run`.
"${B[@]}" run --isolation chroot -v "$checkpoint:/models/default:ro" -v "$rundir:/run/lmap" \
  -e LMAP_LISTEN="127.0.0.1:$port" -e LMAP_METRICS_LISTEN="127.0.0.1:$mport" "$ctr" -- \
  /bin/sh -c 'echo $$ > /run/lmap/pid; exec /usr/local/bin/lmap-server --planner iterations=30' \
  > "$rundir/server.log" 2>&1 &
run_pid=$!
for _ in $(seq 100); do [ -s "$rundir/pid" ] && break; sleep 0.1; done
server_pid=$(cat "$rundir/pid")
echo "lmap-server in the image: pid $server_pid, gRPC 127.0.0.1:$port, metrics 127.0.0.1:$mport"
uid=$(stat -c %u "/proc/$server_pid")
echo "runs as uid $uid"
[ "$uid" = 10001 ] || { echo "build.sh: the server runs as uid $uid, not the image's user 10001" >&2; exit 1; }
t0=$SECONDS
"$PY" docker/healthcheck.py --wait 120 "127.0.0.1:$port" || { cat "$rundir/server.log"; exit 1; }
echo "SERVING after $((SECONDS - t0)) s (host probe)"
# The image's own HEALTHCHECK command, run in a second container of the same image.
probe=$("${B[@]}" from --pull=never "$IMAGE")
"${B[@]}" run --isolation chroot -e LMAP_LISTEN="0.0.0.0:$port" "$probe" -- /usr/local/bin/lmap-healthcheck
"${B[@]}" rm "$probe" >/dev/null
"$PY" - "127.0.0.1:$port" "http://127.0.0.1:$mport/metrics" <<'PY'
import sys, urllib.request
import numpy as np
sys.path.insert(0, "client-py")
from lmap_client.client import PlannerClient
addr, metrics = sys.argv[1], sys.argv[2]
with PlannerClient(addr) as client:
    info = client.get_model_info()
    print(f"model {info.env_id} obs {info.obs_dim} act {info.act_dim} digest {info.model_digest[:19]}")
    obs = np.zeros(info.obs_dim, dtype=np.float32)
    with client.episode(seed=1, budget_ms=500) as ep:
        for _ in range(5):
            action = ep.act(obs)
            assert action.shape == (info.act_dim,) and np.all(np.isfinite(action)), action
        print(f"5 Acts: last action {np.round(action, 3).tolist()}, iterations {ep.last.stats.iterations}")
text = urllib.request.urlopen(metrics, timeout=5).read().decode()
n = sum(float(l.rsplit(" ", 1)[1]) for l in text.splitlines() if l.startswith('lmap_act_duration_seconds_count'))
assert n >= 5, n
print(f"/metrics: lmap_act_duration_seconds_count {n:g}")
PY
kill -TERM "$server_pid"
rc=0; wait "$run_pid" || rc=$?
server_pid=""
echo "after SIGTERM: buildah run exited $rc"
tail -n 3 "$rundir/server.log"
[ "$rc" -eq 0 ] || { echo "build.sh: the server did not drain cleanly" >&2; exit 1; }
rm -rf "$rundir"
step "done: $IMAGE built and checked"
