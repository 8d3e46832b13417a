#!/usr/bin/env bash
# GPU evidence in stages that each fit one 10-minute device call (see docs/results/README.md).
#   bash train/gpu_evidence.sh bench   OUT_DIR            # env vs physics at 1k/4k/16k envs, with the affordance loop, ray cast at 4k, cloud kernel
#   bash train/gpu_evidence.sh bench2  OUT_DIR            # policy encoder, Contact Predictor update (fp32 vs bf16), kernels, env at 1k envs
#   bash train/gpu_evidence.sh ab      OUT_DIR            # session-7 A/Bs: env compiled stages, step-graph test, CP bf16, three-NN
#   bash train/gpu_evidence.sh ratio   OUT_DIR            # env vs physics at 4k (+kernels, stage A/B), 1k, 16k, 4k with the loop, in alternating rounds; cloud layouts
#   bash train/gpu_evidence.sh memory  OUT_DIR            # 1024 distinct objects x 4
#   bash train/gpu_evidence.sh raycast OUT_DIR            # ray-cast maps: score transfer vs per-env CP forward; env vs physics with the loop
#   bash train/gpu_evidence.sh fused   OUT_DIR            # fused policy-PointNet kernels vs torch (needs only torch + triton: no staging)
#   bash train/gpu_evidence.sh smoke   OUT_DIR            # SMOKE_ITERS (3) profiled iterations of SMOKE_VARIANTS ("ours rl") at 4092 envs (FLAGS: extra run.py flags; SMOKE_TIMEOUT: s per run; SMOKE_EVAL=0: no eval)
#   bash train/gpu_evidence.sh train   OUT_DIR MINUTES [TASK] [SEED] [RUNS_DIR]   # ours and rl, same budget, side by side
#        (NUM_ENVS=352 for the reference's 44 objects x 8: ~10x more PPO iterations per minute than 4092;
#         SEEDS="0 1 2" runs every seed of both variants side by side (VARIANTS="ours": only those variants); EVAL=1 evaluates them in the same call
#         (the eval-runs stage: one process per checkpoint, EVAL_TIMEOUT each, default 300 s; TRAIN_TIMEOUT bounds each run);
#         MPS=1 shares the card through an MPS daemon instead of time slices;
#         TRAIN_FLAGS: more run.py flags for every run, e.g. "--kl-schedule update")
#   bash train/gpu_evidence.sh share   OUT_DIR [MINUTES]  # RUNS=6 runs at 352 envs sharing the card: time-sliced vs MPS (share.json)
#   bash train/gpu_evidence.sh eval    OUT_DIR CKPT...
#   bash train/gpu_evidence.sh eval-runs OUT_DIR TASK RUNS_DIR   # SEEDS="0 1 2": ours + rl latest.pt of each seed, in parallel, joined
#        (EVAL_ACTIONS="mean sample": the stochastic policy as well, into eval_*_sample;
#         EVAL_SELECT_EVERY=N: also each run's best checkpoint on train ASR, the paper's protocol, into eval_*_best)
#   bash train/gpu_evidence.sh runs-out OUT_DIR RUNS_DIR BATCH   # BATCH 0 packs RUNS_DIR's runs (pack_runs.py) into RUNS_PACK; each BATCH returns 4 parts
#   bash train/gpu_evidence.sh cache-save OUT_DIR         # this machine's Warp + Inductor kernel caches as <= 15 MB parts
#   bash train/gpu_evidence.sh cache-load DIR             # restore them on a fresh machine (DIR: the carried parts)
#   bash train/gpu_evidence.sh bg      BG_DIR STAGE ARGS...  # STAGE (into BG_DIR) in a process session of its own: it outlives this call
#   bash train/gpu_evidence.sh bg-wait OUT_DIR BG_DIR SECONDS  # wait for it up to SECONDS, then a snapshot of BG_DIR in OUT_DIR
#        (a machine stays warm 30 s after a call: one long `train` runs through back-to-back calls of
#         `bg-wait`, without the env build and resume of a second `train` call, and its eval follows at once)
# Figures land in OUT_DIR as JSON lines / logs; the card is recorded in every bench row. PACK=1 leaves
# one OUT_DIR.tgz instead (the device returns only a few files per call). `train` also copies every
# run's TensorBoard logs to OUT_DIR/runs/ and writes OUT_DIR/curves_TASK.csv (train/curves.py).
set -u
stage=$1; out=$2; shift 2
mkdir -p "$out"
export PYTHONUNBUFFERED=1
# An MPS control daemon (a user process, quit by mps_stop): the processes that start while it runs
# share the SMs instead of taking time slices of the card one context after another.
mps_start() {
  command -v nvidia-cuda-mps-control > /dev/null || { echo "no nvidia-cuda-mps-control" >> "$out/failures.txt"; return 1; }
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps_log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  nvidia-cuda-mps-control -d || { echo "mps daemon failed" >> "$out/failures.txt"; return 1; }
  # a client must get through the daemon, or the runs would fail or hang: else quit it (time slices)
  timeout 90 python -c "import torch; assert torch.ones(8, device='cuda').sum().item() == 8" > "$out/mps_probe.txt" 2>&1 \
    || { echo "mps client probe failed: time slices instead" >> "$out/failures.txt"; mps_stop
         unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY; return 1; }
}
mps_stop() { echo quit | nvidia-cuda-mps-control; cat "$CUDA_MPS_LOG_DIRECTORY"/control.log >> "$out/mps_control.log" 2>/dev/null; }
# VARIANTS (train, eval-runs): the run.py variants to run per seed, default "ours rl"
# variants_ok checks them and sets $variants, which the stages' loops read.
variants_ok() {
  variants=${VARIANTS:-ours rl}
  set -- $variants
  [ $# -gt 0 ] || { echo "$stage: VARIANTS is empty: name one or more of ours rl no_mpo no_mpr two_stage multitask"; exit 2; }
  for v in $variants; do
    case "$v" in ours|rl|no_mpo|no_mpr|two_stage|multitask) ;;
      *) echo "$stage: VARIANTS holds '$v': use ours, rl, no_mpo, no_mpr, two_stage or multitask"; exit 2 ;; esac
  done
}
case "$stage" in
  bench)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
    # 1012 envs first: on a fresh machine it also pays the first CUDA compile of every module (~3 min)
    for n in 1024 4096 16384; do
      timeout $([ $n = 1024 ] && echo 300 || echo 150) python train/bench_env.py --task pull_drawer --num-envs $n \
        --steps 60 $([ $n = 4096 ] && echo --kernels) --out "$out/bench_env.jsonl" > "$out/bench_env_$n.log" 2>&1 || echo "bench_env $n failed: $?" >> "$out/failures.txt"
    done
    timeout 120 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 40 --loop ours \
      --out "$out/bench_env.jsonl" > "$out/bench_loop.log" 2>&1 || echo "loop failed: $?" >> "$out/failures.txt"
    timeout 100 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 30 --cloud-mode raycast \
      --out "$out/bench_env.jsonl" > "$out/bench_raycast.log" 2>&1 || echo "raycast failed: $?" >> "$out/failures.txt"
    timeout 60 python train/bench_kernels.py --only cloud --out "$out/bench_cloud.json" > "$out/bench_cloud.log" 2>&1 \
      || echo "cloud failed: $?" >> "$out/failures.txt"
    ;;
  bench2)
    timeout 120 python train/bench_policy.py --out "$out/bench_policy.json" > "$out/bench_policy.log" 2>&1 \
      || echo "policy failed: $?" >> "$out/failures.txt"
    timeout 200 python train/bench_cp.py --profile --variants fp32,bf16 --out "$out/bench_cp.json" > "$out/bench_cp.log" 2>&1 \
      || echo "cp failed: $?" >> "$out/failures.txt"
    timeout 90 python train/bench_kernels.py --out "$out/bench_kernels.json" > "$out/bench_kernels.log" 2>&1 \
      || echo "kernels failed: $?" >> "$out/failures.txt"
    timeout 100 python train/bench_env.py --task pull_drawer --num-envs 1024 --steps 100 --out "$out/bench_env.jsonl" \
      > "$out/bench_env_1024.log" 2>&1 || echo "bench_env 1024 failed: $?" >> "$out/failures.txt"
    ;;
  fused)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
    timeout 200 python train/bench_fused.py --iters 5 --out "$out/bench_fused.json" > "$out/bench_fused.log" 2>&1 \
      || echo "fused failed: $?" >> "$out/failures.txt"
    ;;
  ab)
    # The A/B checks of the session-7 CPU changes in one call (~8 min on a fresh machine): env step
    # with compiled stages + double-buffered graph vs uncompiled (same run), the CUDA-only step-graph
    # test, CP update fp32 vs bf16, the three-NN and cloud kernels.
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
    timeout 330 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 60 --kernels \
      --out "$out/bench_env.jsonl" > "$out/bench_env_4096.log" 2>&1 || echo "bench_env 4096 failed: $?" >> "$out/failures.txt"
    timeout 100 python -m pytest -q -p no:cacheprovider tests/test_env.py -k step_graph_outputs > "$out/pytest_step_graph.log" 2>&1 \
      || echo "step-graph test failed: $?" >> "$out/failures.txt"
    timeout 100 python train/bench_cp.py --variants fp32,bf16 --out "$out/bench_cp.json" > "$out/bench_cp.log" 2>&1 \
      || echo "cp failed: $?" >> "$out/failures.txt"
    timeout 60 python train/bench_kernels.py --only three_nn,cloud --out "$out/bench_kernels.json" > "$out/bench_kernels.log" 2>&1 \
      || echo "kernels failed: $?" >> "$out/failures.txt"
    ;;
  ratio)
    # The env-step ratio at the three sizes of the goal, each from 3 alternating rounds of physics /
    # graph / eager steps (medians), with the A/Bs of compiled stages and one vs two graph buffers;
    # first the cloud kernel's thread layouts (the fastest drives the env runs). To split it over two
    # calls, use a folder that outlives a call (/tmp/ratio on the warm machine, not $OUT): SIZES=4096
    # LOOP=0, then SIZES="1024 16384"; the layouts are timed once per folder. Then tar it into $OUT.
    # Shorter: STAGE_AB=0 drops the per-stage compile A/B at 4096, CLOUD_TPP=1|2|tile the layout timing.
    # CAPACITY_AB=N adds the old fixed contact capacities at N envs (the scene-sized ones are the default).
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
    if [ -z "${CLOUD_TPP:-}" ] && [ ! -s "$out/bench_cloud.json" ]; then  # CLOUD_TPP=1|2|tile skips the layout timing
      timeout 90 python train/bench_kernels.py --only cloud --out "$out/bench_cloud.json" > "$out/bench_cloud.log" 2>&1 \
        || echo "cloud failed: $?" >> "$out/failures.txt"
    fi
    # (only a layout whose values equal the composite's may be picked)
    [ -n "${CLOUD_TPP:-}" ] && tpp=$CLOUD_TPP || tpp=$(python -c "import json,sys; r=[x for x in json.load(open(sys.argv[1]))['results'] if x['case'].startswith('policy_cloud_tpp') and x['max_abs_err'] <= 1e-5]; print(min(r, key=lambda x: x['kernel_ms'] or x['ms'])['case'].removeprefix('policy_cloud_tpp'))" "$out/bench_cloud.json" 2>/dev/null || echo 1)
    echo "cloud threads per point: $tpp" > "$out/cloud_tpp.txt"
    for n in ${SIZES:-4096 1024 16384}; do
      timeout $([ $n = 4096 ] && echo 420 || echo 150) python train/bench_env.py --task pull_drawer --num-envs $n \
        --steps 100 --rounds 3 --cloud-threads $tpp $([ $n = 4096 ] && echo --kernels $([ "${STAGE_AB:-1}" = 1 ] && echo --stage-ab)) --out "$out/bench_env.jsonl" > "$out/bench_env_$n.log" 2>&1 \
        || echo "bench_env $n failed: $?" >> "$out/failures.txt"
    done
    # CAPACITY_AB=N: the capacities of sessions 1-14 (96 contacts, 640 rows) at N envs, against the N-env row
    # above (N must be in SIZES). Two processes back to back: compare their physics ms/step as indicative.
    if [ -n "${CAPACITY_AB:-}" ]; then
      timeout 200 python train/bench_env.py --task pull_drawer --num-envs $CAPACITY_AB --steps 100 --rounds 3 \
        --cloud-threads $tpp --set scene__nconmax=96 --set scene__njmax=640 --out "$out/bench_env.jsonl" \
        > "$out/bench_capacity_$CAPACITY_AB.log" 2>&1 || echo "capacity A/B failed: $?" >> "$out/failures.txt"
    fi
    if [ "${LOOP:-1}" = 1 ]; then  # graph vs eager with the training's affordance loop (contact buffer, MPO hooks)
      timeout 200 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 100 --rounds 3 --loop ours \
        --cloud-threads $tpp --out "$out/bench_env.jsonl" > "$out/bench_loop.log" 2>&1 || echo "loop failed: $?" >> "$out/failures.txt"
    fi
    ;;
  raycast)
    # Ray-cast clouds with the training's loop: the transferred per-object maps (the default) against
    # the CP forward per env they replace (kernel bench), then the env step with the loop attached.
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
    timeout 150 python train/bench_kernels.py --only transfer --out "$out/bench_transfer.json" > "$out/bench_transfer.log" 2>&1 \
      || echo "transfer failed: $?" >> "$out/failures.txt"
    timeout 300 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 60 --cloud-mode raycast --loop ours \
      --out "$out/bench_env.jsonl" > "$out/bench_raycast.log" 2>&1 || echo "raycast env failed: $?" >> "$out/failures.txt"
    if [ "${FRAMING_AB:-1}" = 1 ]; then  # the cameras at the fixed 2.5 m of earlier versions: fewer hits, same rays
      timeout 200 python train/bench_env.py --task pull_drawer --num-envs 4096 --steps 60 --cloud-mode raycast --loop ours \
        --set cloud__raycast_framing=fixed --out "$out/bench_env.jsonl" > "$out/bench_raycast_fixed.log" 2>&1 \
        || echo "raycast fixed-framing env failed: $?" >> "$out/failures.txt"
    fi
    ;;
  memory)
    timeout 200 python train/bench_env.py --task open_door --distinct 1024 --num-envs 4096 --steps 20 \
      --out "$out/bench_env.jsonl" > "$out/bench_mem.log" 2>&1 || echo "memory failed: $?" >> "$out/failures.txt"
    ;;
  smoke)
    # SMOKE_VARIANTS="ours" (default "ours rl") fits a smaller device budget; SMOKE_ITERS (default 3);
    # SMOKE_TIMEOUT (s per run; default 210 for ours, 120 otherwise) for more iterations or another CP
    variants=${SMOKE_VARIANTS:-ours rl}
    for v in $variants; do
      timeout ${SMOKE_TIMEOUT:-$([ $v = ours ] && echo 210 || echo 120)} python train/run.py --task pull_drawer --variant $v --seed 0 --num-envs 4092 --max-iterations ${SMOKE_ITERS:-3} \
        --no-progress --profile --checkpoint-every 100 ${FLAGS:-} --overwrite --log-dir /tmp/smoke_$v > "$out/smoke_$v.log" 2>&1 \
        || echo "smoke $v failed: $?" >> "$out/failures.txt"
      cp /tmp/smoke_$v/perf.json "$out/smoke_perf_$v.json" 2>/dev/null
      cp /tmp/smoke_$v/torch_profile.txt "$out/smoke_torch_profile_$v.txt" 2>/dev/null  # FLAGS="... --torch-profile N"
    done
    # the eval scores the first variant's checkpoint (SMOKE_EVAL=0 skips it: a throughput A/B)
    [ "${SMOKE_EVAL:-1}" = 1 ] && { timeout 60 python train/eval.py --checkpoint /tmp/smoke_${variants%% *}/latest.pt --num-objects 4 --episodes 1 --splits test \
      --out "$out/smoke_eval" > "$out/smoke_eval.log" 2>&1 || echo "smoke eval failed: $?" >> "$out/failures.txt"; }
    ;;
  train)
    minutes=$1; task=${2:-pull_drawer}; seed=${3:-0}; runs=${4:-/tmp/runs}
    seeds=${SEEDS:-$seed}  # SEEDS="0 1 2": every variant x seed side by side on the one card
    variants_ok
    # about one checkpoint a minute of a run sharing the card (session 7: ~48 iterations a minute at 352
    # envs, 6 runs): a run cut off by its timeout loses at most that
    nenv=${NUM_ENVS:-4092}; ckpt=$([ "$nenv" -lt 1000 ] && echo 50 || echo 25)
    # A run whose checkpoint is already in RUNS_DIR (carried over from an earlier device call or
    # session) continues from it: long budgets accumulate over several calls. At 352 envs one run
    # leaves most of the card idle (small kernels), so several seeds cost little more than one.
    # MPS=1: the runs share the SMs through an MPS control daemon (started here as a user process,
    # quit after the runs) instead of time-slicing one context after another; small 352-env kernels
    # of several processes then run side by side. mps.txt records whether it was on, mps_control.log the daemon's log.
    mps_on=0
    [ "${MPS:-0}" = 1 ] && mps_start && mps_on=1
    echo "mps=$mps_on (asked: ${MPS:-0})" > "$out/mps.txt"
    for s in $seeds; do for v in $variants; do
      dir="$runs/${task}_${v}_s${s}"
      resume=(); [ -f "$dir/latest.pt" ] && resume=(--resume "$dir/latest.pt")
      # TRAIN_TIMEOUT (s): a bound on each run's process, its env build and first compile included
      timeout ${TRAIN_TIMEOUT:-$(( ${minutes%.*} * 60 + 150 ))} python train/run.py --task "$task" --variant "$v" --seed "$s" \
        --num-envs "$nenv" --max-minutes "$minutes" --max-iterations 1000000 --no-progress --profile \
        --checkpoint-every "$ckpt" --log-dir "$dir" "${resume[@]}" ${TRAIN_FLAGS:-} >> "$out/train_${task}_${v}_s${s}.log" 2>&1 &
    done; done
    wait
    [ "$mps_on" = 1 ] && mps_stop
    dirs=()
    for s in $seeds; do for v in $variants; do
      name="${task}_${v}_s${s}"; dirs+=("$runs/$name")
      cp "$runs/$name/perf.json" "$out/perf_$name.json" 2>/dev/null
      # the TensorBoard logs (every resumed part) and run info: learning curves without the checkpoints
      mkdir -p "$out/runs/$name" && cp "$runs/$name"/events.out.tfevents.* "$runs/$name/run_info.json" "$out/runs/$name/" 2>/dev/null
    done; done
    python train/curves.py "${dirs[@]}" --out "$out/curves_${task}.csv" > "$out/curves_${task}.log" 2>&1 \
      || echo "curves failed: $?" >> "$out/failures.txt"
    # EVAL=1: evaluate right away (pre-sampled clouds as trained), then one table of both variants
    # with mean +- std over the seeds and ours vs rl (permutation test over the seeds).
    if [ "${EVAL:-0}" = 1 ]; then
      SEEDS="$seeds" PACK=0 bash "$0" eval-runs "$out" "$task" "$runs"
    fi
    ;;
  share)
    # How runs share one card: RUNS processes (ours / rl alternating, NUM_ENVS=352) train for MINUTES
    # each, first time-sliced (no MPS), then through an MPS daemon; share.json has every run's
    # iterations and env-steps/s per mode. Decides whether `train` should run with MPS=1. Run it on a
    # warm machine (after the ratio stage): a cold first CUDA compile takes about 3 minutes.
    minutes=${1:-1}; nrun=${RUNS:-6}
    for mode in 0 1; do
      [ $mode = 1 ] && { mps_start || break; }
      for i in $(seq 0 $((nrun - 1))); do
        v=$([ $((i % 2)) = 0 ] && echo ours || echo rl)
        timeout $(( ${minutes%.*} * 60 + 240 )) python train/run.py --task pull_drawer --variant $v --seed $((i / 2)) \
          --num-envs ${NUM_ENVS:-352} --max-minutes "$minutes" --max-iterations 1000000 --no-progress --profile \
          --checkpoint-every 100000 --overwrite --log-dir /tmp/share_${mode}_$i > "$out/share_${mode}_$i.log" 2>&1 &
      done
      wait
      [ $mode = 1 ] && mps_stop
    done
    python - "$out" "$nrun" > "$out/share.json" <<'PY'
import json, sys
out, n = sys.argv[1], int(sys.argv[2])
res = {}
for mode in (0, 1):
    rows = []
    for i in range(n):
        try:
            rows.append(json.load(open(f"/tmp/share_{mode}_{i}/perf.json")))
        except OSError:
            pass
    res["mps" if mode else "time_sliced"] = dict(
        runs=len(rows), iterations=[r["iterations_timed"] + 1 for r in rows],
        env_steps_per_s=[round(r.get("env_steps_per_s", 0)) for r in rows],  # 0: one iteration only
        total_env_steps_per_s=round(sum(r.get("env_steps_per_s", 0) for r in rows)),
        ms_per_iteration=[r.get("ms_per_iteration") for r in rows])
print(json.dumps(res, indent=1))
PY
    ;;
  eval-runs)
    # eval-runs OUT_DIR TASK RUNS_DIR (SEEDS="0 1 2"): every seed's latest.pt of ours and rl, one
    # process per checkpoint side by side (the card is mostly idle under one small eval), each
    # object in EVAL_REPLICAS envs of EVAL_EPISODES episodes (default 4 x 4: the 16 episodes per
    # object of train/eval.py's default in a quarter of the steps); then the per-object tables are
    # joined. EVAL_FLAGS: more eval.py flags (e.g. --num-objects 2 --device cpu for a trial run).
    # EVAL_ACTIONS="mean sample": also the stochastic policy (eval.py --actions sample), all processes at
    # once, into eval_*_sample (the deterministic "mean", the paper's protocol, keeps the plain names).
    # EVAL_SELECT_EVERY=N: also the paper's protocol over each run's own checkpoints (eval.py
    # --select-best --select-every N on the run directory: every N-th model_<iteration>.pt of this
    # machine's rounds and latest.pt, each on the train objects, the best then on the test ones too),
    # mean actions, one process per run, EVAL_SELECT_TIMEOUT s each (default 900), into eval_*_best.
    task=$1; runs=$2; seeds=${SEEDS:-0}
    variants_ok
    suffix() { [ "$1" = mean ] || echo "_$1"; }  # the folder suffix of an action kind
    for a in ${EVAL_ACTIONS:-mean}; do
      case "$a" in mean|sample) ;; *) echo "eval-runs: EVAL_ACTIONS holds '$a': use mean and/or sample"; exit 2 ;; esac
    done
    sel=${EVAL_SELECT_EVERY:-}
    case "$sel" in ''|*[!0-9]*|0) [ -z "$sel" ] || { echo "eval-runs: EVAL_SELECT_EVERY must be a whole number >= 1 (got '$sel')"; exit 2; } ;; esac
    for a in ${EVAL_ACTIONS:-mean}; do
      sfx=$(suffix "$a")
      for s in $seeds; do for v in $variants; do
        name="${task}_${v}_s${s}"
        timeout ${EVAL_TIMEOUT:-300} python train/eval.py --checkpoint "$runs/$name/latest.pt" --cloud-mode train \
          --replicas ${EVAL_REPLICAS:-4} --episodes ${EVAL_EPISODES:-4} --actions "$a" ${EVAL_FLAGS:-} \
          --out "$out/eval_$name$sfx" > "$out/eval_$name$sfx.log" 2>&1 || echo "eval $name$sfx failed: $?" >> "$out/failures.txt" &
      done; done
    done
    if [ -n "$sel" ]; then
      for s in $seeds; do for v in $variants; do
        name="${task}_${v}_s${s}"
        timeout ${EVAL_SELECT_TIMEOUT:-900} python train/eval.py --checkpoint "$runs/$name" --select-best \
          --select-every "$sel" --cloud-mode train --replicas ${EVAL_REPLICAS:-4} --episodes ${EVAL_EPISODES:-4} \
          ${EVAL_FLAGS:-} --out "$out/eval_${name}_best" > "$out/eval_${name}_best.log" 2>&1 \
          || echo "eval ${name}_best failed: $?" >> "$out/failures.txt" &
      done; done
    fi
    wait
    for a in ${EVAL_ACTIONS:-mean} ${sel:+best}; do
      sfx=$(suffix "$a"); tables=()
      for s in $seeds; do for v in $variants; do tables+=("$out/eval_${task}_${v}_s${s}$sfx/per_object.csv"); done; done
      python train/eval.py --from-tables "${tables[@]}" --out "$out/eval_${task}$sfx" > "$out/eval_${task}$sfx.log" 2>&1 \
        || echo "eval join$sfx failed: $?" >> "$out/failures.txt"
    done
    ;;
  eval)
    for ck in "$@"; do
      name=$(basename "$(dirname "$ck")")
      timeout 400 python train/eval.py --checkpoint "$ck" --out "$out/eval_$name" > "$out/eval_$name.log" 2>&1 &
    done
    wait
    ;;
  runs-out)
    # runs-out OUT_DIR RUNS_DIR BATCH: every run's latest.pt + logs back to the developer in calls of
    # at most 4 parts (<= 15.5 MiB each; a call returns about 64 MiB). BATCH 0 packs RUNS_DIR once into
    # RUNS_PACK (default /tmp/runs_pack: not under OUT_DIR, whose leftovers a later call does not keep,
    # session 33) and returns parts 00-03; BATCH 1 returns 04-07 of the same packing, and so on, so the
    # parts of all batches form one archive. OUT_DIR/parts.txt: every part's md5 and the batch count.
    runs=${1:?runs-out OUT_DIR RUNS_DIR BATCH}; batch=${2:?runs-out OUT_DIR RUNS_DIR BATCH}
    pack=${RUNS_PACK:-/tmp/runs_pack}
    case "$batch" in *[!0-9]*) echo "runs-out: BATCH must be 0, 1, 2, ... (got '$batch')"; exit 2 ;; esac
    if [ "$batch" = 0 ]; then
      rm -rf "$pack" && python train/pack_runs.py save "$runs" "$pack" --part-mib "${RUNS_PART_MIB:-15.5}" || exit 1
    elif [ ! -d "$pack" ]; then
      echo "runs-out: no packing in $pack: BATCH 0 packs the runs first"; exit 2
    fi
    n=$(ls "$pack" | grep -c '^runs\.part[0-9][0-9]*$'); nb=$(( (n + 3) / 4 ))
    [ "$batch" -lt "$nb" ] || { echo "runs-out: BATCH $batch is past the last one: $n part(s) in $pack make $nb batch(es)"; exit 2; }
    for i in $(seq $((batch * 4)) $((batch * 4 + 3))); do
      f=$(printf "%s/runs.part%02d" "$pack" "$i"); [ -f "$f" ] && cp "$f" "$out/"
    done
    (cd "$pack" && md5sum runs.part*) > "$out/parts.txt"
    echo "batch $batch of $nb (0 to $((nb - 1))), $n part(s) in all" | tee -a "$out/parts.txt"
    PACK=0  # the parts are the files to return
    ;;
  cache-save)
    # The compiled-kernel caches of this machine (Warp's CUDA modules, Inductor's Triton kernels), as
    # parts of <= 15 MB in OUT_DIR: a fresh machine spends minutes compiling them. A later session
    # copies the parts into an ignored folder of the checkout, carries it in one call and runs
    # `bash train/gpu_evidence.sh cache-load DIR` before its first measurement. Warp's cache is keyed
    # by its version and each module's source hash, so a stale part only costs a recompile.
    wdir=$(python -c "import warp as wp; wp.init(); print(wp.config.kernel_cache_dir)" 2>/dev/null | tail -n1)
    idir=${TORCHINDUCTOR_CACHE_DIR:-/tmp/torchinductor_$(whoami)}
    echo "warp cache: $wdir ($(du -sh "$wdir" 2>/dev/null | cut -f1)); inductor cache: $idir ($(du -sh "$idir" 2>/dev/null | cut -f1))" | tee "$out/cache.txt"
    # Warp's generated .cu/.cpp sources are not needed to load a module (.cubin/.ptx + .meta are)
    tar czf /tmp/kcache.tgz --exclude='*.cu' --exclude='*.cpp' -C / "${wdir#/}" $([ "${INDUCTOR:-1}" = 1 ] && [ -d "$idir" ] && echo "${idir#/}")
    ls -la /tmp/kcache.tgz | tee -a "$out/cache.txt"
    split -b 15M -d /tmp/kcache.tgz "$out/kcache.part"
    ;;
  cache-load)
    # cache-load DIR: unpack the parts cache-save wrote (copied into DIR of the checkout, carried)
    cat "$out"/kcache.part* | tar xzf - -C / && echo "kernel caches restored from $out"
    ;;
  bg)
    # bg BG_DIR STAGE ARGS...: run `STAGE BG_DIR ARGS...` under setsid, detached from this call, so the
    # device keeps it running after the call returns, for as long as the machine stays held (30 s
    # idle after each call, 30 minutes at most). BG_DIR gets bg.pid, bg.log (the stage's own
    # output), and bg.rc (its exit status) when it ends. PACK is off for both (bg-wait archives).
    command -v setsid > /dev/null || { echo "bg needs setsid (util-linux), not found on PATH"; exit 2; }
    [ $# -ge 1 ] || { echo "bg BG_DIR STAGE ARGS...: no STAGE given"; exit 2; }
    case "$1" in bg|bg-wait) echo "bg: stage $1 cannot run in the background"; exit 2 ;; esac
    # A device machine can be reused by other sessions: session 48's BG_DIR (/tmp/t1) already held another
    # session's eval folders, and bg-wait packed them with its own. A BG_DIR with anything but bg.* / src
    # of an earlier bg is refused; pick a fresh one (e.g. named after the session).
    stale=$(ls -A "$out" 2>/dev/null | grep -v -e '^src$' -e '^bg\.' | head -3 | tr '\n' ' ')
    [ -z "$stale" ] || [ "${BG_REUSE:-0}" = 1 ] || { echo "bg: $out already holds files of an earlier run ($stale...): give a fresh BG_DIR (or BG_REUSE=1 to add to it)"; exit 2; }
    rm -f "$out/bg.rc" "$out/bg.pid"
    # The stage runs from a copy of the project in BG_DIR/src (the device copies the working tree over
    # at every call; a script or module read mid-run must not change or vanish under it).
    root=$(cd "$(dirname "$0")/.." && pwd); out=$(cd "$out" && pwd); src="$out/src"
    rm -rf "$src" && mkdir -p "$src"
    for d in warp_afford kernels train assets_usd pyproject.toml; do cp -r "$root/$d" "$src/"; done
    (cd "$src" && exec env PACK=0 PYTHONPATH="$src${PYTHONPATH:+:$PYTHONPATH}" setsid bash -c \
      'echo $$ > "$2/bg.pid"; bash "$0" "$@"; echo $? > "$2/bg.rc"' \
      "$src/train/gpu_evidence.sh" "$1" "$out" "${@:2}" > "$out/bg.log" 2>&1 < /dev/null) &
    for _ in $(seq 50); do [ -s "$out/bg.pid" ] && break; sleep 0.2; done  # the session leader's pid
    [ -s "$out/bg.pid" ] || { echo "bg: the background stage did not start (see $out/bg.log)"; exit 1; }
    echo "started $1 in the background (pid $(cat "$out/bg.pid")): bash $0 bg-wait OUT $out SECONDS"
    PACK=0  # the stage packs nothing here; bg-wait returns its snapshot
    ;;
  bg-wait)
    # bg-wait OUT_DIR BG_DIR SECONDS: wait until BG_DIR/bg.rc exists (the stage ended) or SECONDS have
    # passed, then put a snapshot of BG_DIR (the stage's logs and results so far, without src/; a train
    # stage's checkpoints stay in its RUNS_DIR) into OUT_DIR as BG_NAME.tgz, and the state into
    # bg_status.txt: "done rc=N" or "running after S s".
    bgdir=${1:?bg-wait OUT_DIR BG_DIR SECONDS}; secs=${2:?bg-wait OUT_DIR BG_DIR SECONDS}
    [ -f "$bgdir/bg.pid" ] || { echo "bg-wait: no background stage in $bgdir (no bg.pid: start one with bg)"; exit 2; }
    t0=$SECONDS
    while [ ! -f "$bgdir/bg.rc" ] && [ $((SECONDS - t0)) -lt "$secs" ]; do sleep 2; done
    if [ -f "$bgdir/bg.rc" ]; then st="done rc=$(cat "$bgdir/bg.rc")"; else st="running after $((SECONDS - t0)) s"; fi
    echo "$st" | tee "$out/bg_status.txt"
    tar czf "$out/$(basename "$bgdir").tgz" --exclude="$(basename "$bgdir")/src" -C "$(dirname "$bgdir")" \
      "$(basename "$bgdir")" 2>> "$out/bg_status.txt"
    PACK=0  # already one archive (PACK would move OUT_DIR itself into an archive beside it)
    ;;
  *) echo "unknown stage $stage (bench | bench2 | ab | ratio | memory | raycast | fused | smoke | train | share | eval | eval-runs | runs-out | cache-save | cache-load | bg | bg-wait)"; exit 2 ;;
esac
# PACK=1: one archive OUT_DIR.tgz instead of the folder (the device returns a limited number of files
# per call: session 7 lost four of six training logs to that limit).
if [ "${PACK:-0}" = 1 ]; then
  parent=$(dirname "$out"); base=$(basename "$out")
  tar czf "$parent/$base.tgz" -C "$parent" "$base" && rm -rf "$out" && echo "packed $parent/$base.tgz"
fi
