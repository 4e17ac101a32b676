#!/usr/bin/env bash
# The main job, end to end on a CPU: collect scripted demos in the MuJoCo tactile env, train caat_act
# briefly with the real `lerobot-train`, evaluate with the real `lerobot-eval`, print the success rate.
# Small by default (minutes on a laptop); scale with environment variables:
#   TASK=LiftBottle-v0 EPISODES=20 STEPS=400 BATCH=16 EVAL_EPISODES=5 FUSION=caat OUT=outputs/main_job
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/examples/setup_env.sh" "sim"
cd "$ROOT"

TASK="${TASK:-LiftBottle-v0}"
EPISODES="${EPISODES:-20}"
STEPS="${STEPS:-400}"
BATCH="${BATCH:-16}"
EVAL_EPISODES="${EVAL_EPISODES:-5}"
FUSION="${FUSION:-caat}"
OUT="${OUT:-$ROOT/outputs/main_job}"
DATA="$OUT/data/$TASK"
TRAIN="$OUT/train/caat_act_${FUSION}_$TASK"
EVAL="$OUT/eval/caat_act_${FUSION}_$TASK"

run() { echo; echo "+ $*"; "$@"; }

# 1. Demonstrations (resumes if interrupted; a finished dataset with the same settings is reused; only
#    successful expert episodes are kept).
run lerobot-caat-collect --env.task="$TASK" --num_episodes="$EPISODES" --seed=0 \
    --dataset.repo_id="local/${TASK,,}" --dataset.root="$DATA"

# 2. Train caat_act (CPU preset: configs/caat_act_cpu.json). A fresh run each time: old outputs move aside.
[ -d "$TRAIN" ] && mv "$TRAIN" "$TRAIN.$(date +%Y%m%d-%H%M%S)"
run lerobot-train --config_path=configs/caat_act_cpu.json \
    --dataset.repo_id="local/${TASK,,}" --dataset.root="$DATA" \
    --policy.fusion="$FUSION" --steps="$STEPS" --batch_size="$BATCH" --save_freq="$STEPS" \
    --log_freq=50 --output_dir="$TRAIN" --wandb.enable=false

# 3. Evaluate in the env with the real lerobot-eval.
[ -d "$EVAL" ] && rm -rf "$EVAL"
run lerobot-eval --policy.path="$TRAIN/checkpoints/last/pretrained_model" \
    --env.type=caat_tactile --env.task="$TASK" \
    --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size=1 --policy.device=cpu --output_dir="$EVAL"

# 4. Report.
python - "$EVAL" "$EPISODES" "$STEPS" <<'PY'
import json, sys
from pathlib import Path
out, episodes, steps = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
info = json.loads((out / "eval_info.json").read_text())
overall = info.get("overall", info.get("aggregated", info))
rate = overall.get("pc_success")
videos = sorted(str(p) for p in out.rglob("*.mp4"))
print("\n=== main job done ===")
print(f"caat_act trained {steps} steps on {episodes} demos; eval success rate: {rate}% over {overall.get('n_episodes', '?')} episodes")
print(f"eval info: {out / 'eval_info.json'}")
print("videos:", videos[0] if videos else "none written", f"(+{len(videos) - 1} more)" if len(videos) > 1 else "")
PY
