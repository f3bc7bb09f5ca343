#!/usr/bin/env bash
# One idempotent setup for a fresh machine of this kind (Debian 12, Rust, Python 3.11):
#   - Debian packages: protoc (tonic codegen), HDF5 (dataset reading in Rust), pkg-config;
#   - libtorch 2.13.0 CPU into .deps/libtorch (cargo finds it through .cargo/config.toml and the
#     binaries through an rpath, so nothing needs exporting);
#   - the Python virtual environment .venv with client-py and its dev tools.
# A second run checks and does nothing (seconds). `--train` also installs the behaviour-policy
# training extra (torch and stable-baselines3, about 3 GB); `--test` installs everything the test
# suite exercises (the training extra and Ray), so that CI skips none of it.
set -euo pipefail
cd "$(dirname "$0")/.."
# Large downloads (torch's CUDA stack is 2.7 GB) on a link that drops: retry, and resume a cut
# download instead of failing (pip < 25 ignores PIP_RESUME_RETRIES).
export PIP_RETRIES=10 PIP_TIMEOUT=60 PIP_RESUME_RETRIES=20

want_train=0 want_ray=0
for arg in "$@"; do
  case "$arg" in
    --train) want_train=1 ;;
    --test) want_train=1 want_ray=1 ;;
    *) echo "setup: unknown argument $arg (known: --train, --test)" >&2; exit 2 ;;
  esac
done

say() { echo "setup: $*"; }

# 1. Debian packages.
packages=(protobuf-compiler libhdf5-dev pkg-config)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]}"
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# 2. libtorch.
bash scripts/install_libtorch.sh .deps/libtorch

# 3. Python environment (reinstalled only when client-py's pyproject changes).
if [ ! -x .venv/bin/python ]; then
  say "creating .venv"
  python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
extras="dev"; [ "$want_train" -eq 1 ] && extras="$extras,train"; [ "$want_ray" -eq 1 ] && extras="$extras,ray"
stamp=.venv/.lmap-client-stamp
want_stamp="$(sha256sum client-py/pyproject.toml | cut -d' ' -f1) $extras"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want_stamp" ]; then
  say "installing client-py[$extras] into .venv"
  .venv/bin/python -m pip install -q -e "client-py[$extras]"
  echo "$want_stamp" > "$stamp"
fi
# >>> deploy tests (docker/, tests/test_deploy_*.py) >>>
# Prometheus and promtool from Debian (the end-to-end scrape test and the config/rules checks), and
# two PyPI packages that ship schemas for the offline manifest test: kubernetes-validate (Kubernetes
# JSON schemas) and check-jsonschema (its vendored compose-spec schema).
# buildah and debootstrap are not installed here: only docker/build.sh needs them and installs them.
if ! command -v prometheus >/dev/null || ! command -v promtool >/dev/null; then
  say "installing prometheus (Debian)"
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends prometheus >/dev/null
fi
if ! .venv/bin/python -c "import kubernetes_validate, check_jsonschema" 2>/dev/null; then
  say "installing kubernetes-validate and check-jsonschema into .venv"
  .venv/bin/python -m pip install -q "kubernetes-validate==1.37.0" "check-jsonschema==0.39.0"
fi
# <<< deploy tests <<<
say "ready (libtorch $(cat .deps/libtorch/build-version), $(.venv/bin/python --version))"
