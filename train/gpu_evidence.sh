#!/usr/bin/env bash
# GPU evidence in stages that each fit one 10-minute device call (see docs/results/README.md).
#   bash train/gpu_evidence.sh bench   OUT_DIR   # env vs physics at 1024/4096/16384, memory, kernels
#   bash train/gpu_evidence.sh train   OUT_DIR VARIANT MINUTES [TASK] [SEED]   # e.g. ours 8
#   bash train/gpu_evidence.sh eval    OUT_DIR CKPT...
# Figures land in OUT_DIR as JSON lines / logs; the card is recorded in every bench row.
set -u
stage=$1; out=$2; shift 2
mkdir -p "$out"
case "$stage" in
  bench)
    nvidia-smi --query-gpu=name,memory.total --format=csv > "$out/gpu.txt" 2>&1
    for n in 1024 4096 16384; do
      timeout 150 python train/bench_env.py --task pull_drawer --num-envs $n --steps 100 --out "$out/bench_env.jsonl" \
        > "$out/bench_env_$n.log" 2>&1
    done
    timeout 120 python train/bench_env.py --task open_door --distinct 1024 --num-envs 4096 --steps 20 \
      --out "$out/bench_env.jsonl" > "$out/bench_mem.log" 2>&1
    timeout 90 python train/bench_kernels.py --out "$out/bench_kernels.json" > "$out/bench_kernels.log" 2>&1
    ;;
  train)
    variant=$1; minutes=$2; task=${3:-pull_drawer}; seed=${4:-0}
    timeout $(( ${minutes%.*} * 60 + 90 )) python train/run.py --task "$task" --variant "$variant" --seed "$seed" \
      --max-minutes "$minutes" --max-iterations 100000 --no-progress --checkpoint-every 20 \
      --log-dir "$out/${task}_${variant}_s${seed}" > "$out/train_${task}_${variant}_s${seed}.log" 2>&1
    ;;
  eval)
    timeout 540 python train/eval.py --checkpoint "$@" --out "$out/eval" > "$out/eval.log" 2>&1
    ;;
  *) echo "unknown stage $stage (bench | train | eval)"; exit 2 ;;
esac
