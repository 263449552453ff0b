#!/usr/bin/env bash
# Installs what gsreloc needs on a fresh Debian 12 machine, idempotently: the Vulkan loader,
# lavapipe and the validation layers, shaderc/glslang (static archives), OpenCV, clang for
# the opencv bindings, and the ONNX Runtime wheel and evo. Prints the ORT_DYLIB_PATH to export.
set -euo pipefail

APT_PACKAGES=(
  mesa-vulkan-drivers libvulkan-dev vulkan-tools vulkan-validationlayers
  libshaderc-dev glslang-dev glslc
  libopencv-dev clang libclang-dev
)
ORT_VERSION=1.31.1

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2
fi

if ! python3 -c "import onnxruntime, sys; sys.exit(onnxruntime.__version__ != '$ORT_VERSION')" 2>/dev/null; then
  echo "setup: installing onnxruntime==$ORT_VERSION" >&2
  python3 -m pip install -q --disable-pip-version-check "onnxruntime==$ORT_VERSION" >&2
fi
# evo: the reference APE/RPE that tests/trajectory_evo.rs checks `gsreloc eval live` against.
if ! command -v evo_ape >/dev/null 2>&1; then
  echo "setup: installing evo" >&2
  python3 -m pip install -q --disable-pip-version-check "evo==1.38.1" >&2
fi
python3 - <<'PY'
import glob, os, onnxruntime
libs = sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so.*")))
if not libs:
    raise SystemExit("setup: the onnxruntime wheel has no capi/libonnxruntime.so.*")
print(libs[-1])
PY
