"""The GPU benchmark scripts run end to end on the CPU at tiny sizes (their figures mean nothing
here; what is checked is that they run, write what the docs say, and that the kernel variants
they time agree with each other)."""

import json
import math
import os
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _run(script, *args, timeout=600):
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "train", script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


def test_bench_env_runs_and_reports_rounds(tmp_path):
    out = tmp_path / "env.jsonl"
    proc = _run("bench_env.py", "--num-envs", "4", "--objects", "2", "--steps", "2", "--rounds", "2",
                "--cloud-threads", "2", "--set", "scene__nconmax=64", "--out", str(out))
    assert "[bench_env] round 1:" in proc.stdout  # progress lines, one per round
    (row,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert row["num_envs"] == 4 and row["rounds"] == 2 and row["cloud_threads_per_point"] == 2
    assert len(row["round_ms_per_step"]["physics"]) == len(row["round_ms_per_step"]["env"]) == 2
    assert row["round_ms_per_step"]["eager"] == []  # eager vs graph is a CUDA A/B
    assert math.isfinite(row["ratio"]) and row["ratio"] > 0
    # CUDA-only diagnostics are absent on the CPU, not made up
    assert row["physics_torch_graph_sps"] is None and row["leave_one_out_ratio"] is None
    assert row["nonfinite_resets"] == 0
    assert row["overrides"] == {"scene__nconmax": 64}


def test_bench_env_overrides_parse_and_bad_ones_are_named(capsys):
    import argparse
    import importlib.util

    import pytest

    spec = importlib.util.spec_from_file_location("bench_env", os.path.join(ROOT, "train", "bench_env.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    p = argparse.ArgumentParser()
    assert mod.parse_overrides(["cloud__raycast_framing=fixed", "scene__nconmax=64", "full_obs=True"], p) == {
        "cloud__raycast_framing": "fixed", "scene__nconmax": 64, "full_obs": True}
    for bad, want in (("nconmax", "--set 'nconmax': expected KEY=VALUE"), ("=3", "--set '=3': expected KEY=VALUE"),
                      ("cloud__mode=raycast", "--set cloud__mode: use --cloud-mode")):
        with pytest.raises(SystemExit):
            mod.parse_overrides([bad], p)
        assert want in capsys.readouterr().err


def test_bench_compile_sizes_reuses_a_compiled_size(tmp_path):
    """A batch a few rows short runs at the size already compiled; one more than 1/16 smaller opens
    a new graph (Dynamo's own count, backend 'eager' to keep it fast); outputs match eager."""
    out = tmp_path / "cs.json"
    _run("bench_compile_sizes.py", "--device", "cpu", "--backend", "eager", "--sizes", "130,128,100",
         "--points", "16", "--reps", "1", "--gemm-bound", "--out", str(out))
    rows = json.loads(out.read_text())
    assert [r["ran_at"] for r in rows] == [130, 130, 100]
    assert rows[0]["unique_graphs"] == rows[1]["unique_graphs"] < rows[2]["unique_graphs"]
    assert all(r["rel_err_vs_eager"] < 1e-5 and r["gemm_bound_ms"] > 0 and r["card"] == "cpu" for r in rows)


def test_bench_compile_sizes_compiles_every_row_past_dynamos_recompile_limit(tmp_path):
    """Ten rows of one function (more than Dynamo's default recompile_limit of 8, after which it runs
    eagerly with only a warning, as session 48's 16-row GPU sweep did): each row opens its own graph."""
    out = tmp_path / "cs.json"
    sizes = [3, 5, 7, 9, 11, 13, 15, 17, 19, 21]
    _run("bench_compile_sizes.py", "--device", "cpu", "--backend", "eager", "--sizes", ",".join(map(str, sizes)),
         "--points", "8", "--reps", "1", "--out", str(out))
    rows = json.loads(out.read_text())
    assert [r["ran_at"] for r in rows] == sizes
    graphs = [r["unique_graphs"] for r in rows]
    assert all(b > a for a, b in zip(graphs, graphs[1:])), graphs


def test_bench_compile_sizes_times_both_max_backwards(tmp_path):
    """``--max-backward dense,critical``: one row per mode and size, and the critical path's weight
    gradients checked against the dense path's (they agree to float32 rounding); ``--compile-mode``
    repeats the rows per torch.compile mode; a bad mode of either is refused by name."""
    out = tmp_path / "cs.json"
    _run("bench_compile_sizes.py", "--device", "cpu", "--backend", "eager", "--sizes", "6", "--points", "16",
         "--reps", "1", "--max-backward", "dense,critical", "--compile-mode", "default,max-autotune-no-cudagraphs",
         "--profile", "--out", str(out))
    got = json.loads(out.read_text())
    assert [(r["compile_mode"], r["max_backward"], r["batch"]) for r in got["rows"]] == [
        ("default", "dense", 6), ("default", "critical", 6),
        ("max-autotune-no-cudagraphs", "dense", 6), ("max-autotune-no-cudagraphs", "critical", 6)]
    assert all(r["rel_err_vs_eager"] < 1e-5 for r in got["rows"])
    assert len(list(tmp_path.glob("cs.prof_*_off_*_6.txt"))) == 4  # one kernel table per row
    check = got["grad_check"]
    assert check["cosine"] > 1 - 1e-6 and check["rel_err"] < 1e-5 and check["out_rel_err"] < 1e-5
    for flag, bad, msg in (("--max-backward", "dense,sparse", "--max-backward 'dense,sparse': give modes from"),
                           ("--compile-mode", "fastest", "--compile-mode 'fastest': give modes from"),
                           ("--first-layer-kernel", "maybe", "--first-layer-kernel 'maybe': give off, on or off,on"),
                           ("--first-layer-configs", "BM=48", "--first-layer-configs 'BM=48': BM=48: give a power of two")):
        res = subprocess.run([sys.executable, os.path.join(ROOT, "train", "bench_compile_sizes.py"), "--device", "cpu",
                              flag, bad], cwd=ROOT, capture_output=True, text=True)
        assert res.returncode != 0 and msg in res.stderr, (flag, res.stderr[-500:])


def test_bench_compile_sizes_sweeps_first_layer_configs(tmp_path):
    """``--first-layer-configs``: one row per setting on the kernel rows (each names its setting), one
    row without the kernels."""
    out = tmp_path / "cs.json"
    _run("bench_compile_sizes.py", "--device", "cpu", "--backend", "eager", "--sizes", "4", "--points", "16",
         "--reps", "1", "--first-layer-kernel", "off,on", "--first-layer-configs",
         "WGRAD_MASK=saved;WGRAD_WARPS=8,MAX_ROW_PROGRAMS=4096", "--out", str(out))
    rows = json.loads(out.read_text())
    assert [r["first_layer_kernel"] for r in rows] == ["off", "on", "on"]
    assert rows[0]["first_layer_config"] is None
    assert rows[1]["first_layer_config"]["WGRAD_MASK"] == "saved" and rows[1]["first_layer_config"]["WGRAD_WARPS"] == 4
    assert rows[2]["first_layer_config"]["WGRAD_MASK"] == "recompute"  # the default again: each row from the defaults
    assert (rows[2]["first_layer_config"]["WGRAD_WARPS"], rows[2]["first_layer_config"]["MAX_ROW_PROGRAMS"]) == (8, 4096)


def test_bench_share_torch_counts_every_worker(tmp_path):
    """Two workers meet at the start line and both report; the card's total is their sum; MPS and
    unknown modes are refused by name on the CPU."""
    out = tmp_path / "share.json"
    _run("bench_share_torch.py", "--device", "cpu", "--modes", "time_sliced", "--procs", "1,2", "--batch", "3",
         "--points", "32", "--seconds", "0.5", "--out", str(out))
    rows = json.loads(out.read_text())
    assert [(r["mode"], r["procs"], r["ran"]) for r in rows] == [("time_sliced", 1, 1), ("time_sliced", 2, 2)]
    for r in rows:
        assert r["errors"] == [] and r["started_together"] and r["card"] == "cpu"
        assert all(v > 0 for v in r["steps_per_s"])
        assert math.isclose(r["total_samples_per_s"], 3 * sum(r["steps_per_s"]), rel_tol=1e-6, abs_tol=1e-3)
    for args, want in ((["--modes", "mps"], "--modes mps needs --device cuda (got --device cpu)"),
                       (["--modes", "slices"], "--modes: unknown mode 'slices'"),
                       (["--modes", "time_sliced", "--procs", "0"], "--procs: every count must be >= 1")):
        proc = subprocess.run([sys.executable, os.path.join(ROOT, "train", "bench_share_torch.py"), "--device", "cpu",
                               *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and want in proc.stderr


def test_bench_kernels_cloud_layouts_agree(tmp_path):
    out = tmp_path / "kernels.json"
    _run("bench_kernels.py", "--small", "--only", "cloud,three_nn", "--out", str(out))
    rows = json.loads(out.read_text())["results"]
    cloud = {r["case"]: r for r in rows if r["case"].startswith("policy_cloud_tpp")}
    assert sorted(cloud) == [f"policy_cloud_tpp{t}" for t in (1, 2, "tile")]
    assert all(r["max_abs_err"] <= 1e-6 for r in cloud.values())  # every layout equals the composite
    assert sum(r["default"] for r in cloud.values()) == 1
    (nn,) = [r for r in rows if r["case"] == "three_nn"]
    assert nn["same_neighbour_sets"] == 1.0 and nn["d2_max_abs_diff"] < 1e-5


def test_gpu_evidence_script_parses_and_names_its_stages(tmp_path):
    """train/gpu_evidence.sh (run only on the GPU machine) is valid bash, and an unknown stage is
    refused with the list of its stages, which matches the stages it has."""
    import re

    script = os.path.join(ROOT, "train", "gpu_evidence.sh")
    assert subprocess.run(["bash", "-n", script], capture_output=True).returncode == 0
    proc = subprocess.run(["bash", script, "no_such_stage", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown stage no_such_stage" in proc.stdout
    listed = set(re.search(r"\(([^)]*)\)", proc.stdout.split("unknown stage no_such_stage", 1)[1]).group(1).split(" | "))
    text = open(script).read()
    cases = set(re.findall(r"^  ([a-z0-9-]+)\)$", text, flags=re.M))
    assert listed == cases and {"ratio", "train", "eval-runs", "cache-save", "cache-load"} <= cases
    usage = set(re.findall(r"^#   bash train/gpu_evidence.sh ([a-z0-9-]+)", text, flags=re.M))
    assert usage == cases  # every stage is in the header's usage lines


def test_gpu_evidence_background_stage_outlives_its_call_and_is_waited_for(tmp_path):
    """`bg` starts a stage in a process session of its own and returns at once; `bg-wait` waits for
    its exit status and returns a snapshot of its folder; a folder still running is reported as such;
    misuse is refused with the reason."""
    import signal
    import tarfile

    script = os.path.join(ROOT, "train", "gpu_evidence.sh")
    bg, snap = tmp_path / "bg", tmp_path / "snap"
    env = dict(os.environ, SEEDS="0", PACK="1")  # PACK must not pack the running stage's folder away
    # eval-runs on a runs folder with no checkpoints: both evals fail fast, the stage itself ends with 0.
    # The caller is a process group of its own that is killed once `bg` has returned, as the device
    # ends what a call leaves running.
    caller = subprocess.Popen(["bash", "-c", 'bash "$0" bg "$1" eval-runs pull_drawer "$2" > "$3" 2>&1; sleep 60',
                               script, str(bg), str(tmp_path / "no_runs"), str(tmp_path / "bg_call.txt")],
                              env=env, cwd=ROOT, start_new_session=True)
    call_log = tmp_path / "bg_call.txt"
    for _ in range(300):  # until `bg` has returned (its line is printed after the stage has started)
        if call_log.exists() and "started eval-runs in the background" in call_log.read_text():
            break
        time.sleep(0.1)
    os.killpg(caller.pid, signal.SIGKILL)
    caller.wait(timeout=30)
    out = call_log.read_text()
    assert "started eval-runs in the background" in out, out
    pid = int((bg / "bg.pid").read_text())
    assert bg.is_dir() and not (tmp_path / "bg.tgz").exists()
    try:
        assert os.getsid(pid) == pid != os.getsid(0)  # a session leader of its own, not this test's session
    except ProcessLookupError:
        pass  # already ended: the exit status below still tells
    proc = subprocess.run(["bash", script, "bg-wait", str(snap), str(bg), "240"], capture_output=True, text=True,
                          env=dict(env, PACK="0"), cwd=ROOT, timeout=300)
    assert proc.returncode == 0 and (snap / "bg_status.txt").read_text().startswith("done rc=0")
    assert "eval join failed" in (bg / "failures.txt").read_text()
    with tarfile.open(snap / "bg.tgz") as tar:
        names = set(tar.getnames())
    assert {"bg/bg.rc", "bg/bg.log", "bg/failures.txt", "bg/eval_pull_drawer_ours_s0.log"} <= names

    running = tmp_path / "running"
    running.mkdir()
    (running / "bg.pid").write_text("1\n")
    proc = subprocess.run(["bash", script, "bg-wait", str(tmp_path / "s2"), str(running), "0"], capture_output=True,
                          text=True, cwd=ROOT, timeout=30)
    assert proc.returncode == 0 and (tmp_path / "s2" / "bg_status.txt").read_text().startswith("running after 0 s")

    (tmp_path / "b4").mkdir()
    (tmp_path / "b4" / "eval_open_door_ours_s5").mkdir()  # left on a reused machine by another session
    for args, why in ((["bg-wait", str(tmp_path / "s3"), str(tmp_path / "none"), "5"], "no bg.pid"),
                      (["bg", str(tmp_path / "b4"), "eval-runs", "pull_drawer", str(tmp_path / "no_runs")],
                       "already holds files of an earlier run (eval_open_door_ours_s5"),
                      (["bg", str(tmp_path / "b2")], "no STAGE given"),
                      (["bg", str(tmp_path / "b3"), "bg-wait"], "cannot run in the background")):
        proc = subprocess.run(["bash", script, *args], capture_output=True, text=True, cwd=ROOT, timeout=30)
        assert proc.returncode == 2 and why in proc.stdout, (args, proc.stdout)


def _evidence(stage, out, *args, timeout=300, **env):
    """``bash train/gpu_evidence.sh STAGE OUT ARGS...`` with ``env`` added to the environment."""
    script = os.path.join(ROOT, "train", "gpu_evidence.sh")
    return subprocess.run(["bash", script, stage, str(out), *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=dict(os.environ, **env), timeout=timeout)


def test_gpu_evidence_eval_runs_evaluates_each_kind_of_actions_asked(tmp_path):
    """`eval-runs` with EVAL_ACTIONS="mean sample" starts an eval.py per checkpoint and kind, the
    sampled ones with --actions sample into eval_*_sample, and joins each kind on its own (here no
    checkpoint exists: every eval and both joins fail by name); an unknown kind is refused."""
    out = tmp_path / "o"
    env = dict(SEEDS="0", EVAL_ACTIONS="mean sample", EVAL_TIMEOUT="200")
    proc = _evidence("eval-runs", out, "pull_drawer", tmp_path / "none", **env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    failures = (out / "failures.txt").read_text()
    for name in ("ours_s0", "rl_s0", "ours_s0_sample", "rl_s0_sample"):
        assert f"eval pull_drawer_{name} failed" in failures
        assert "checkpoint not found" in (out / f"eval_pull_drawer_{name}.log").read_text()
    assert "eval join failed" in failures and "eval join_sample failed" in failures
    proc = _evidence("eval-runs", tmp_path / "o2", "pull_drawer", tmp_path / "none", timeout=60,
                     **dict(env, EVAL_ACTIONS="mean mode"))
    assert proc.returncode == 2 and "EVAL_ACTIONS holds 'mode': use mean and/or sample" in proc.stdout
    assert "_best" not in failures  # no selection unless EVAL_SELECT_EVERY is given


def test_gpu_evidence_variants_picks_the_runs_and_is_checked(tmp_path):
    """VARIANTS="ours" makes `eval-runs` (and `train`) take only ours' runs of each seed; VARIANTS must
    name the env's variants (the same list as the affordance loop's), else nothing starts."""
    from warp_afford.affordance.loop import VARIANTS

    out = tmp_path / "o"
    env = dict(SEEDS="0 1", VARIANTS="ours", EVAL_TIMEOUT="200")
    proc = _evidence("eval-runs", out, "pull_drawer", tmp_path / "none", **env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    failures = (out / "failures.txt").read_text()
    assert "eval pull_drawer_ours_s0 failed" in failures and "eval pull_drawer_ours_s1 failed" in failures
    assert "rl_s" not in failures and not list(out.glob("eval_pull_drawer_rl_*"))
    for stage, args in (("eval-runs", ["pull_drawer", str(tmp_path)]), ("train", ["1", "pull_drawer"])):
        for bad, why in (("ours e2e", "VARIANTS holds 'e2e'"), (" ", "VARIANTS is empty")):
            proc = _evidence(stage, tmp_path / "b", *args, timeout=60, **dict(env, VARIANTS=bad))
            assert proc.returncode == 2 and why in proc.stdout, (stage, bad, proc.stdout)
    text = open(os.path.join(ROOT, "train", "gpu_evidence.sh")).read()
    assert all(f"{v}|" in text or f"|{v})" in text for v in VARIANTS)  # the script's list is the loop's


def test_gpu_evidence_eval_runs_selects_the_best_checkpoint_when_asked(tmp_path):
    """EVAL_SELECT_EVERY=N adds one `eval.py --select-best --select-every N` per run directory (mean
    actions) into eval_*_best, joined on its own into eval_TASK_best (here no run exists: each fails by
    name); a bad N is refused before anything starts."""
    out = tmp_path / "o"
    env = dict(SEEDS="0", EVAL_SELECT_EVERY="2", EVAL_TIMEOUT="200", EVAL_SELECT_TIMEOUT="200")
    proc = _evidence("eval-runs", out, "pull_drawer", tmp_path / "none", **env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    failures = (out / "failures.txt").read_text()
    for name in ("ours_s0_best", "rl_s0_best"):
        assert f"eval pull_drawer_{name} failed" in failures
        log = (out / f"eval_pull_drawer_{name}.log").read_text()
        assert "checkpoint or run directory not found" in log and str(tmp_path / "none" / f"pull_drawer_{name[:-5]}") in log
    assert "eval join_best failed" in failures and "eval join failed" in failures
    for bad in ("0", "x", "1.5"):
        proc = _evidence("eval-runs", tmp_path / f"b{bad}", "pull_drawer", tmp_path, timeout=60,
                         **dict(env, EVAL_SELECT_EVERY=bad))
        assert proc.returncode == 2 and f"EVAL_SELECT_EVERY must be a whole number >= 1 (got '{bad}')" in proc.stdout


def test_gpu_evidence_runs_out_returns_one_packing_in_batches_of_four_parts(tmp_path):
    """`runs-out` packs the runs once (batch 0) outside OUT_DIR and returns four parts per call; the
    parts of every batch join into the runs again (`pack_runs.py load`); a batch past the last, one
    before any packing and a non-numeric batch are refused with the reason."""
    import torch

    script = os.path.join(ROOT, "train", "gpu_evidence.sh")
    runs, pack = tmp_path / "runs", tmp_path / "pack"
    g = torch.Generator().manual_seed(0)
    for name, it in (("pull_drawer_ours_s0", 7), ("pull_drawer_rl_s0", 9)):
        (runs / name).mkdir(parents=True)  # random weights do not compress: several 16 KiB parts
        torch.save({"iter": it, "ranks": None, "w": torch.rand(12000, generator=g)}, runs / name / "latest.pt")
        (runs / name / "run_info.json").write_text("{}")
    env = dict(os.environ, RUNS_PACK=str(pack), RUNS_PART_MIB=str(16 / 1024))

    def call(out, batch):
        return subprocess.run(["bash", script, "runs-out", str(out), str(runs), str(batch)], capture_output=True,
                              text=True, cwd=ROOT, env=env, timeout=300)

    proc = call(tmp_path / "early", 1)
    assert proc.returncode == 2 and "BATCH 0 packs the runs first" in proc.stdout, proc.stdout
    proc = call(tmp_path / "o0", 0)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    n = len([p for p in os.listdir(pack) if p.startswith("runs.part")])
    assert n > 4  # more than one batch at this part size
    nb = (n + 3) // 4
    got = []
    for b in range(nb):
        out = tmp_path / f"o{b}"
        if b:
            assert call(out, b).returncode == 0
        parts = sorted(p for p in os.listdir(out) if p.startswith("runs.part"))
        assert parts == [f"runs.part{i:02d}" for i in range(4 * b, min(4 * b + 4, n))]
        assert f"batch {b} of {nb} (0 to {nb - 1}), {n} part(s) in all" in (out / "parts.txt").read_text()
        got += [out / p for p in parts]
    proc = call(tmp_path / "late", nb)
    assert proc.returncode == 2 and "past the last one" in proc.stdout, proc.stdout
    proc = call(tmp_path / "bad", "x")
    assert proc.returncode == 2 and "BATCH must be 0, 1, 2" in proc.stdout, proc.stdout
    joined = tmp_path / "joined"
    joined.mkdir()
    for p in got:
        (joined / p.name).write_bytes(p.read_bytes())
    back = tmp_path / "back"
    _run("pack_runs.py", "load", str(joined), str(back))
    for name, it in (("pull_drawer_ours_s0", 7), ("pull_drawer_rl_s0", 9)):
        a = torch.load(back / name / "latest.pt", weights_only=False)
        b = torch.load(runs / name / "latest.pt", weights_only=False)
        assert a["iter"] == it and torch.equal(a["w"], b["w"])


def test_gpu_evidence_train_passes_train_flags_to_every_run(tmp_path):
    """The `train` stage hands TRAIN_FLAGS to every run.py it starts (here a one-iteration CPU run of
    ours and rl with --kl-schedule update): both runs record the flag in their run_info."""
    import json

    script = os.path.join(ROOT, "train", "gpu_evidence.sh")
    flags = ("--device cpu --num-objects 2 --num-points 64 --steps-per-env 2 --max-iterations 1 "
             "--kl-schedule update --success-gate 0")
    env = dict(os.environ, SEEDS="0", NUM_ENVS="2", TRAIN_FLAGS=flags, TRAIN_TIMEOUT="500")
    proc = subprocess.run(["bash", script, "train", str(tmp_path / "o"), "0.5", "pull_drawer", "0", str(tmp_path / "runs")],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for v in ("ours", "rl"):
        log = (tmp_path / "o" / f"train_pull_drawer_{v}_s0.log").read_text()
        assert "done: 1 iterations" in log, log[-2000:]
        info = json.loads((tmp_path / "runs" / f"pull_drawer_{v}_s0" / "run_info.json").read_text())
        assert info["kl_schedule"] == "update"


def test_bench_overlap_times_every_mode_and_trains_the_cp_in_each(tmp_path):
    out = tmp_path / "overlap.json"
    proc = _run("bench_overlap.py", "--device", "cpu", "--task", "pull_drawer", "--rounds", "1", "--out", str(out))
    assert "[bench_overlap] round 1:" in proc.stdout
    row = json.loads(out.read_text())
    assert row["card"] == "cpu" and row["cp_rounds"] == 2 and row["num_objects"] == 2
    for k in ("ppo_ms", "cp_ms", "sequential_ms", "overlapped_ms"):
        assert len(row["all_ms"][k]) == 1 and row[k] > 0
    assert math.isclose(row["overlap_speedup"], row["sequential_ms"] / row["overlapped_ms"])
    # one warm-up update and one timed one per mode that trains the CP (cp, sequential, overlapped)
    assert row["cp_updates"] == 6
