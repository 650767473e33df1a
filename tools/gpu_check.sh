#!/usr/bin/env bash
# The CUDA checks of issue 17, for a machine with a CUDA GPU:
#   1. the golden checks: the CPU test files (tests/test_*golden*.py), then rpg's modules against the
#      same golden outputs on the GPU in fp32 and fp16 (tools/gpu_golden.py, fused attention kernels);
#   2. the full-size benchmark on CUDA in fp16 (tools/bench_fullsize.py: the pipeline run with peak
#      RSS and per-stage seconds, DiT evaluations at 4,096 tokens in fp32 and fp16, VGGT-1B on 4 views).
#
#   bash tools/gpu_check.sh DIR          DIR: written by `python tools/make_fullsize_checkpoints.py DIR`
#   bash tools/gpu_check.sh --dry-run    the same steps on the CPU at the tiny sizes (checkpoints made in a
#                                        temporary folder; the golden test files are listed, not run)
#
# Environment: PYTHON (default: python), OUT (default: runs/gpu_check), OMP_NUM_THREADS as set.
# Exit status: that of the first failing step.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PYTHON=${PYTHON:-python}
OUT=${OUT:-runs/gpu_check}
DRY=0
DIR=""
for arg in "$@"; do
  case "$arg" in
    --dry-run) DRY=1 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) DIR=$arg ;;
  esac
done

step() { printf '\n== %s\n' "$*"; }

if [ "$DRY" = 1 ]; then
  DEVICE=cpu
  TMP=$(mktemp -d)
  trap 'rm -rf "$TMP"' EXIT
  DIR=$TMP/ckpt
  OUT=$TMP/out
  step "dry run: CPU, tiny checkpoints in $DIR"
  "$PYTHON" tools/make_fullsize_checkpoints.py --tiny "$DIR"
  GOLDEN_DTYPES=fp32
  BENCH=(--tiny --device cpu --dtype fp32 --dit-dtypes fp32 --steps 1 --octree-resolution 32)
else
  if [ -z "$DIR" ]; then
    echo "usage: bash tools/gpu_check.sh DIR | --dry-run   (DIR from tools/make_fullsize_checkpoints.py)" >&2
    exit 2
  fi
  if [ ! -d "$DIR/hunyuan3d-2.1" ] || [ ! -d "$DIR/VGGT-1B" ]; then
    echo "$DIR: expected hunyuan3d-2.1/ and VGGT-1B/ (run tools/make_fullsize_checkpoints.py $DIR)" >&2
    exit 2
  fi
  DEVICE=cuda
  "$PYTHON" -c 'import sys, torch; ok = torch.cuda.is_available(); print("torch", torch.__version__, "CUDA", torch.version.cuda, torch.cuda.get_device_name(0) if ok else "none"); sys.exit(0 if ok else 3)' \
    || { echo "no CUDA GPU visible to torch" >&2; exit 3; }
  GOLDEN_DTYPES=fp32,fp16
  BENCH=(--device cuda --dtype fp16 --dit-dtypes fp32,fp16 --dit-evals 3)
fi

step "1a. golden test files (CPU reference)"
if [ "$DRY" = 1 ]; then
  echo "would run: $PYTHON -m pytest -q tests/test_*golden*.py"
  ls tests/test_*golden*.py
else
  OMP_NUM_THREADS=${OMP_NUM_THREADS:-4} "$PYTHON" -m pytest -q tests/test_*golden*.py
fi

step "1b. golden outputs on $DEVICE ($GOLDEN_DTYPES)"
"$PYTHON" tools/gpu_golden.py --device "$DEVICE" --dtypes "$GOLDEN_DTYPES"

step "2. full-size benchmark on $DEVICE"
"$PYTHON" tools/bench_fullsize.py "$DIR" "${BENCH[@]}" --out "$OUT"

step "gpu_check: all steps passed"
