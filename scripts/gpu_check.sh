#!/usr/bin/env bash
# One command for a GPU machine with PyTorch and nvcc but no network. Builds the CUDA (and CPU)
# rasterizer extensions, runs the CUDA-vs-CPU/reference equivalence tests (forward and every
# gradient), times forward+backward at 100k/1M Gaussians x 800x600/1600x1200, runs one training
# of a synthetic DTU-like scene, and writes the table to $OUT/gpu_check.md (logs beside it).
# Designed to finish in under 8 minutes; every phase has its own time limit and a failed phase
# is recorded, not fatal.
#
#   OUT=/tmp/gpu bash scripts/gpu_check.sh
#   python scripts/gpu_check.py bench|train --out DIR --device cpu   # CPU dry run of a phase
#
# Needs besides torch: pytest (the tests), g++ and ninja (the builds), nvcc (a toolkit or pip's
# nvidia-cuda-nvcc/nvvm/crt of torch's CUDA version), and for the training row the package's
# dependencies (numpy, scipy, open3d, pycolmap, plyfile, imageio, scikit-image, tqdm, pillow).
# Without network bring them as wheels (pip download -d wheels/ ...) and set TRIAGS_WHEELS.
# Environment: OUT (default out/gpu_check); PYTHON (python3); TRIAGS_WHEELS, a folder of wheels
# to install missing Python packages from (pip --no-index); TRAIN_STEPS (3000), TRAIN_W/TRAIN_H
# (800x600), TRAIN_TIMEOUT (240 s); BENCH_REPS (10); SKIP_TRAIN=1.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/gpu_check}
PY=${PYTHON:-python3}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export TRIAGS_CACHE=${TRIAGS_CACHE:-$PWD/.triags_cache}
export TRIAGS_EXT_DIR=${TRIAGS_EXT_DIR:-$PWD/.triags_cache/ext}
START=$(date +%s)
log() { echo "[gpu_check $(( $(date +%s) - START ))s] $*" | tee -a "$OUT/progress.txt"; }

# --- environment ---------------------------------------------------------------------------
{
  date -u
  nvidia-smi -L 2>/dev/null || echo "nvidia-smi: not available"
  "$PY" -c 'import torch, sys; print("python", sys.version.split()[0], "| torch", torch.__version__,
"| cuda", torch.version.cuda, "| gpu", torch.cuda.get_device_name() if torch.cuda.is_available() else None)'
  "$PY" -c 'from triags.native import cuda_build as b; t = b.find_toolchain(); print("nvcc", t.version if t else None, t.nvcc if t else "")'
  echo "cpus $(nproc)"
} > "$OUT/env.txt" 2>&1
cat "$OUT/env.txt"

# Missing Python packages: install them from $TRIAGS_WHEELS when given (no network needed).
missing=()
for mod in numpy scipy pytest open3d pycolmap plyfile imageio skimage tqdm PIL ninja; do
  "$PY" -c "import $mod" >/dev/null 2>&1 || missing+=("$mod")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "missing python modules: ${missing[*]}"
  if [ -n "${TRIAGS_WHEELS:-}" ]; then
    pkgs=()
    for m in "${missing[@]}"; do
      case $m in skimage) pkgs+=(scikit-image);; PIL) pkgs+=(pillow);; *) pkgs+=("$m");; esac
    done
    "$PY" -m pip install -q --no-index --find-links "$TRIAGS_WHEELS" "${pkgs[@]}" 2>&1 | tail -3
  fi
fi
# nvcc from wheels when no toolkit is present.
if ! "$PY" -c 'from triags.native import cuda_build as b; raise SystemExit(b.find_toolchain() is None)'; then
  if [ -n "${TRIAGS_WHEELS:-}" ]; then
    log "no nvcc: installing nvidia-cuda-nvcc/nvvm/crt from $TRIAGS_WHEELS"
    "$PY" -m pip install -q --no-index --find-links "$TRIAGS_WHEELS" nvidia-cuda-nvcc \
      nvidia-nvvm nvidia-cuda-crt 2>&1 | tail -3
  fi
fi

# --- build (CUDA and CPU extensions in parallel) --------------------------------------------
log "building extensions"
( timeout 200 "$PY" -m triags.native.build > "$OUT/build_cpu.txt" 2>&1; echo "exit $?" >> "$OUT/build_cpu.txt" ) &
cpu_pid=$!
t0=$(date +%s)
timeout 300 "$PY" -m triags.native.cuda_build > "$OUT/build_cuda.txt" 2>&1
cuda_rc=$?
wait "$cpu_pid"
{
  echo "CUDA extension: exit $cuda_rc in $(( $(date +%s) - t0 )) s"
  tail -3 "$OUT/build_cuda.txt"
  echo "CPU extension: $(tail -2 "$OUT/build_cpu.txt" | tr '\n' ' ')"
} > "$OUT/build.txt"
cat "$OUT/build.txt"

# --- equivalence tests ----------------------------------------------------------------------
if [ "$cuda_rc" -eq 0 ]; then
  log "equivalence tests"
  timeout 240 "$PY" -m pytest -q -rs -p no:cacheprovider tests/render/test_cuda_equivalence.py \
    > "$OUT/tests.txt" 2>&1
  echo "exit $?" >> "$OUT/tests.txt"
  tail -5 "$OUT/tests.txt"

  # --- timings ------------------------------------------------------------------------------
  log "timings"
  timeout 180 "$PY" scripts/gpu_check.py bench --out "$OUT" --reps "${BENCH_REPS:-10}" \
    > "$OUT/bench.txt" 2>&1 || log "bench failed: $(tail -3 "$OUT/bench.txt")"

  # --- one training run ---------------------------------------------------------------------
  if [ "${SKIP_TRAIN:-0}" != 1 ]; then
    log "training run (${TRAIN_STEPS:-3000} steps)"
    timeout "${TRAIN_TIMEOUT:-240}" "$PY" scripts/gpu_check.py train --out "$OUT" \
      --steps "${TRAIN_STEPS:-3000}" --width "${TRAIN_W:-800}" --height "${TRAIN_H:-600}" \
      > "$OUT/train.txt" 2>&1 || log "train phase ended with $? (timeout 124): $(tail -2 "$OUT/train.txt")"
    rm -rf "$OUT/train_scene" "$OUT/train_run/checkpoints" "$OUT"/train_run/*.ply
  fi
else
  log "CUDA build failed: skipping tests and timings (see build_cuda.txt)"
fi

"$PY" scripts/gpu_check.py report --out "$OUT" > /dev/null 2>&1 || true
log "done; table in $OUT/gpu_check.md"
cat "$OUT/gpu_check.md" 2>/dev/null
