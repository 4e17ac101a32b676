#!/usr/bin/env bash
# Every GPU measurement the CPU machine cannot make, in one prepared run (~5-8 min on one H100):
#   1. caat_diffusion at the paper preset's sizes (issue 3: CAAT fusion overhead, DDIM-10 vs DDPM-100 chunks);
#   2. caat_pi0 at pi0 size vs stock pi0 (issue 4: correctness in float32, timings in bfloat16).
#   bash benchmarks/gpu_benchmarks.sh            # from the repository root, venv with the `pi` extra
# Results go to stdout and to $OUT (or ./outputs/gpu_benchmarks) as JSON where the scripts write it.
set -euo pipefail
PY="${PYTHON:-.venv/bin/python}"
DEST="${OUT:-outputs/gpu_benchmarks}"
mkdir -p "$DEST"
export HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
date -u
echo "== caat_diffusion, paper sizes (width 256, 8 layers, tactile 256^2 -> 16x16), float32, train batch 64 =="
"$PY" benchmarks/bench_caat_diffusion.py --paper --device cuda --train-batch 64 --rounds 11 --warmup 3 \
    --json "$DEST/caat_diffusion_paper_cuda.json"
echo "== caat_pi0, pi0 size =="
PYTHON="$PY" bash benchmarks/gpu_caat_pi0.sh "${PI0_BATCH:-8}"
