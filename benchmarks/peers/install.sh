#!/usr/bin/env bash
# Install the peer renderers the speed benchmark compares Brass with.
#
#   bash benchmarks/peers/install.sh
#
# These are optional extras for benchmarks/speed.py, never runtime
# dependencies of Brass:
#   * POV-Ray 3.7 from Debian (`povray`), via apt-get;
#   * Mitsuba 3 from PyPI (`mitsuba`, which pulls `drjit`) into its own venv,
#     benchmarks/.peers-venv, so that it stays out of the project's
#     environment; its `llvm_ad_rgb` variant needs a shared libLLVM, from
#     Debian's `libllvm19`: with LLVM 15 (the one PoCL pulls in) Dr.Jit 1.5's
#     kernels fail to compile ("LLVM ERROR: Cannot select ... fminimum").
#     benchmarks/peers/mitsuba.py points DRJIT_LIBLLVM_PATH at it.
# Re-running it is cheap: each step is skipped when already done.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$(dirname "$here")/.peers-venv"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive

need=(povray libllvm19)
missing=()
for p in "${need[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q mitsuba numpy

# Dr.Jit finds LLVM 15 first on its own; give it Debian's LLVM 19 by path
llvm="$(ls /usr/lib/*-linux-gnu/libLLVM.so.19* /usr/lib/*-linux-gnu/libLLVM-19.so 2>/dev/null | head -n1 || true)"
echo "povray: $(command -v povray)"
echo "mitsuba venv: $venv"
echo "libLLVM: ${llvm:-not found}"
# A tiny render, so that a libLLVM Dr.Jit cannot compile for fails here
DRJIT_LIBLLVM_PATH="$llvm" "$venv/bin/python" - <<'PY'
import drjit as dr
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
scene = mi.load_dict({"type": "scene", "s": {"type": "sphere"}, "i": {"type": "direct"},
                      "l": {"type": "point", "position": [0, 0, 5]},
                      "c": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}}})
img = mi.render(scene, spp=1)
dr.eval(img)
print("mitsuba", mi.__version__, "variant", mi.variant(), "renders")
PY
