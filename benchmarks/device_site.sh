#!/bin/bash
# Pack the Python packages the GPU machine lacks into .whl/site.tar.xz, small enough to carry.
#
# The device tool carries at most 64 MiB of working tree. Since pyarrow 26 (a 53 MiB wheel)
# the wheels that `../shared/tools/device-wheels` gathers come to about 142 MiB, so they no
# longer travel as wheels. This installs them here for Python 3.12, drops what no driftjax
# code path on the GPU machine imports (pyarrow's Flight, S3 and C++ headers and tests,
# MuJoCo's Studio web viewer, Filament renderer, interactive viewer, C headers, test models
# and MuJoCo Warp (MJX imports it only where NVIDIA Warp is installed), Pillow's AVIF codec
# (its plugin is optional), the packages' own tests, the Google Cloud clients that only
# `gs://` paths would use, PyOpenGL for on-screen rendering), strips the libraries' symbol
# tables and packs the rest with xz: about 44 MiB, which leaves room in a call's carry for
# the compiled programs of benchmarks/carried_programs.py. Then, at the start of each
# device command:
#
#   mkdir -p /tmp/site && tar xJf .whl/site.tar.xz -C /tmp/site \
#     && export PYTHONPATH=$PWD:/tmp/site || exit
#
# usage (from the project root): bash benchmarks/device_site.sh
set -euo pipefail
cd "$(dirname "$0")/.."
py312() {
  if python3.12 --version >/dev/null 2>&1; then python3.12 "$@"; return; fi
  PYENV_VERSION=$(pyenv versions --bare | grep '^3\.12' | head -1) python3.12 "$@"
}
# device-wheels refuses a bundle over its limit only after downloading it, so lift the limit.
# pytest is not a dependency of the package, but the GPU checks (`pytest -m gpu`) run there.
LIMIT_MIB=100000 ../shared/tools/device-wheels pytest
site=$(mktemp -d); trap 'rm -rf "$site"' EXIT
py312 -m pip install -q --disable-pip-version-check --no-index --no-deps --no-compile \
  --target "$site" .whl/*.whl
(
  cd "$site"
  rm -rf pyarrow/tests pyarrow/include pyarrow/src pyarrow/*.pyx pyarrow/*.pxd pyarrow/*.pxi \
    pyarrow/libarrow_flight.so* pyarrow/_flight* pyarrow/libarrow_python_flight* \
    pyarrow/libarrow_s3.so* pyarrow/_s3fs* pyarrow/_pyarrow_cpp_tests* \
    mujoco/experimental mujoco/mjx/test_data OpenGL PyOpenGL* \
    mujoco/_render_filament* mujoco/mjrf.py mujoco/rendering/filament mujoco/_simulate* \
    mujoco/include mujoco/testdata mujoco/mjx/third_party/mujoco_warp PIL/_avif* pillow.libs/libavif* \
    cryptography* aiohttp* grpc* grpcio* gcsfs* google_* googleapis*
  # Tests that ship inside the packages (pytest's own code is in _pytest, not here).
  find . -name '*_test.py' -delete
  find . -type d -name tests -prune -exec rm -rf {} +
  # Keep google/protobuf (tensorboardX writes protobuf events); drop the cloud clients.
  find google -mindepth 1 -maxdepth 1 ! -name protobuf -exec rm -rf {} +
  # pip copies a library's symlinks as files: keep the names the extensions link against.
  for lib in pyarrow/libarrow_python*.so pyarrow/libarrow_python*.so.*.*.*; do
    [ -e "$lib" ] && rm -f "$lib"
  done
  find . -name __pycache__ -prune -exec rm -rf {} +
  # The wheels ship their libraries with symbol tables (tensorstore's 97 MB extension is 16 MB
  # of them); the loader needs only the dynamic symbols, which --strip-unneeded keeps. About
  # 6.5 MiB less to carry (needs `file` and binutils' `strip` on this machine).
  find . -type f \( -name '*.so' -o -name '*.so.*' \) -print0 | while IFS= read -r -d '' lib; do
    if file "$lib" | grep -q 'ELF.*not stripped'; then strip --strip-unneeded "$lib"; fi
  done
)
# Fail here, not on the GPU machine, if the pruning broke an import the project needs: import
# what the GPU machine runs, in a Python 3.12 environment with the jax and numpy that machine
# has (CPU jaxlib here).
venv=${DEVICE_SITE_VENV:-$HOME/.cache/driftjax/device-site-venv}
[ -x "$venv/bin/python" ] || py312 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check "jax==0.11.2" "numpy==2.5.2"
PYTHONPATH=$PWD:$site JAX_PLATFORMS=cpu "$venv/bin/python" -c "
import driftjax.train, driftjax.evaluate, driftjax.envs.generate, driftjax.checkpoint
import mujoco, mujoco.mjx, flax, optax, orbax.checkpoint, ml_collections, pyarrow.parquet, pytest
import tensorboardX, google.protobuf, PIL.Image
import io, PIL.ImageFont, numpy as np  # a PNG round trip and the label font (the videos' captions)
buf = io.BytesIO(); PIL.Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(buf, format='PNG')
assert PIL.Image.open(io.BytesIO(buf.getvalue())).size == (4, 4); PIL.ImageFont.load_default()
print('device_site: the GPU machine\'s imports work')"
rm -rf .whl && mkdir .whl
tar cf - -C "$site" . | xz -T2 -9 > .whl/site.tar.xz
echo "device_site: .whl/site.tar.xz, $(du -m .whl/site.tar.xz | cut -f1) MiB"
