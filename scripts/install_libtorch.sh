#!/usr/bin/env bash
# Installs a CPU-only libtorch 2.13.0 (what tch 0.26 expects) into DEST, cut from the hash-pinned
# PyPI torch wheel: include/ plus the four CPU libraries, and the two small CUDA runtime libraries
# that libtorch_cpu.so links against (it never calls them on a CPU). No Python torch is installed.
# Idempotent: a DEST whose build-version says 2.13.0 is left as it is.
set -euo pipefail

DEST=${1:?usage: install_libtorch.sh DEST}
VERSION=2.13.0
if [ -f "$DEST/build-version" ] && [ "$(cat "$DEST/build-version")" = "$VERSION" ] \
    && [ -f "$DEST/lib/libtorch_cpu.so" ]; then
  exit 0
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cat > "$tmp/req.txt" <<'REQ'
torch==2.13.0 --hash=sha256:60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7
nvidia-cuda-runtime==13.0.96 --hash=sha256:7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548
nvidia-cuda-cupti==13.0.85 --hash=sha256:4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8
REQ
echo "libtorch: downloading the torch $VERSION wheel (about 540 MB) ..."
# nvidia-cuda-runtime is tagged manylinux2014 / manylinux_2_17, so all three platforms are listed.
python3 -m pip download -q --no-deps --no-cache-dir --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 \
  --python-version 3.11 --implementation cp --abi cp311 --require-hashes -r "$tmp/req.txt" -d "$tmp/wheels"

partial="$DEST.partial"
rm -rf "$partial"
mkdir -p "$partial/lib" "$partial/include"
python3 - "$tmp/wheels" "$partial" <<'PY'
import pathlib, shutil, sys, zipfile
wheels, dest = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
torch_libs = {"libc10.so", "libtorch_cpu.so", "libtorch.so", "libgomp.so.1"}
cuda_libs = {"libcudart.so.13", "libcupti.so.13"}
for wheel in wheels.glob("*.whl"):
    with zipfile.ZipFile(wheel) as z:
        for info in z.infolist():
            name = info.filename
            if info.is_dir():
                continue
            if name.startswith("torch/include/"):
                target = dest / "include" / name[len("torch/include/"):]
            elif name.startswith("torch/lib/") and name.split("/")[-1] in torch_libs:
                target = dest / "lib" / name.split("/")[-1]
            elif name.split("/")[-1] in cuda_libs and "/lib/" in name:
                target = dest / "lib" / name.split("/")[-1]
            else:
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with z.open(info) as src, open(target, "wb") as out:
                shutil.copyfileobj(src, out)
missing = [n for n in torch_libs | cuda_libs if not (dest / "lib" / n).exists()]
if missing:
    sys.exit(f"libtorch: the wheels lacked {missing}")
PY
echo "$VERSION" > "$partial/build-version"
rm -rf "$DEST"
mv "$partial" "$DEST"
echo "libtorch: installed $VERSION (CPU) in $DEST"
