#!/usr/bin/env bash
# caat_pi0 at pi0 size (PaliGemma gemma_2b + gemma_300m expert + SigLIP So400m, random init: no Hub) on one GPU.
# A few minutes on an H100: correctness in float32, then timings in bfloat16 vs stock pi0 (same weights).
#   bash benchmarks/gpu_caat_pi0.sh [batch]      # from the repository root, venv with the `pi` extra
set -euo pipefail
BATCH="${1:-8}"
PY="${PYTHON:-.venv/bin/python}"
export HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
date -u
echo "== correctness, float32: warm start == stock pi0, joint path == KV-cached path =="
"$PY" benchmarks/bench_caat_pi0.py --full --device cuda --dtype float32 --check
echo "== timings, bfloat16, batch ${BATCH} (train_expert_only: VLM frozen, CAAT + expert trained) =="
"$PY" benchmarks/bench_caat_pi0.py --full --device cuda --dtype bfloat16 --batch "${BATCH}" --rounds 5 --warmup 2
