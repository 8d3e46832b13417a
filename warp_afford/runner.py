"""rsl-rl's OnPolicyRunner with the affordance loop between PPO iterations and full checkpoints.

The PPO algorithm and storage are rsl-rl's own, except that ``warp_afford.ppo.AffordPPO`` keeps
the transitions of broken envs out of the update; the policy is plugged in through the
``class_name`` of the runner cfg. This runner only adds, per iteration: the per-object episode
bookkeeping and the Contact Predictor update of ``AffordanceLoop``; atomic checkpoints holding
policy, optimiser, CP, its optimiser, contact buffers, env state, iteration and every RNG state,
so that a resumed CPU run reproduces the uninterrupted one exactly; and a progress bar.
"""

from __future__ import annotations

import os
import random
import time

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner

from .timing import IterationProfile, StageTimer


def _rng_state(device: torch.device) -> dict:
    d = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        d["cuda"] = torch.cuda.get_rng_state(device)
    return d


def _set_rng_state(d: dict, device: torch.device):
    torch.set_rng_state(d["torch"].cpu())
    np.random.set_state(d["numpy"])
    random.setstate(d["python"])
    if device.type == "cuda" and "cuda" in d:
        torch.cuda.set_rng_state(d["cuda"].cpu(), device)


def _to_cpu(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: _to_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_to_cpu(v) for v in x)
    return x


def _to_device(x, device):
    if isinstance(x, torch.Tensor):
        # RNG states (uint8 ByteTensors) stay on the CPU.
        return x.cpu() if x.dtype == torch.uint8 else x.to(device)
    if isinstance(x, dict):
        return {k: _to_device(v, device) for k, v in x.items()}
    return x


class _NoTimer:
    """A StageTimer that records nothing (profiling off)."""

    def mark(self, name: str) -> None:
        pass


def _nan_flags(obs, rewards: torch.Tensor, flags: torch.Tensor | None) -> torch.Tensor:
    """bool [G + 1]: OR-accumulated 'has NaN' of every observation group and the rewards (device only)."""
    f = torch.stack([torch.isnan(t).any() for t in obs.values()] + [torch.isnan(rewards).any()])
    return f if flags is None else flags | f


def atomic_save(obj, path: str):
    """torch.save through a temporary file and an atomic rename: a crash never leaves half a checkpoint."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def randomize_episode_phase(env) -> None:
    """Start every env at a random point of its current episode (torch's seeded global RNG), so
    that episodes end out of phase: every rollout holds all phases instead of the same steps."""
    buf = env.episode_length_buf
    buf.copy_(torch.randint(0, int(env.max_episode_length), tuple(buf.shape), device=buf.device))


def _step_lr(alg) -> float:
    """The rate the optimiser steps with (AffordPPO's ``step_learning_rate``; rsl-rl's otherwise)."""
    return float(getattr(alg, "step_learning_rate", alg.learning_rate))


def _finished(dones: torch.Tensor, extras: dict) -> torch.Tensor:
    """bool [E]: episodes that ended this step, without those cut short by broken physics."""
    d = dones.bool()
    broken = extras.get("broken")
    return d if broken is None else d & ~broken.to(d.device)


class AffordRunner(OnPolicyRunner):
    """OnPolicyRunner + AffordanceLoop + resumable checkpoints.

    Args:
        env: an ``AffordEnv``.
        train_cfg: rsl-rl runner cfg (``warp_afford.models.default_train_cfg``).
        loop: the env's ``AffordanceLoop`` (None for plain PPO).
        log_dir: TensorBoard logs and checkpoints (None: no logs, no checkpoints).
        checkpoint_every: iterations between checkpoints (``train_cfg['save_interval']`` if None).
        run_info: JSON-serialisable description of the run (task, variant, seed, ...) kept in checkpoints.
    """

    def __init__(self, env, train_cfg: dict, loop=None, log_dir: str | None = None, device: str = "cpu",
                 checkpoint_every: int | None = None, run_info: dict | None = None, progress: bool = True,
                 max_seconds: float | None = None):
        self.save_dir = log_dir
        """Where checkpoints go (every rank knows it; only rank 0 writes)."""
        self.max_seconds = max_seconds
        """Wall-clock budget of one learn() call (rank 0's clock decides under torch.distributed)."""
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.loop = loop
        self.checkpoint_every = checkpoint_every or int(train_cfg.get("save_interval", 50))
        self.run_info = dict(run_info or {})
        self.progress = progress
        self.completed_iterations = 0
        self.last_stats: dict = {}
        self.profile = False
        """Time the stages of each iteration (CUDA events: one sync per iteration) into ``perf``."""
        self.torch_profile_iteration: int | None = None
        """Record this iteration of a ``learn()`` call (0: its first, which holds the captures and module
        loads) with ``torch.profiler`` into ``LOG_DIR/torch_profile.txt`` (:class:`IterationProfile`); None: none."""
        self.perf: dict = {}
        self._ep_pending: list = []
        """Per step of the current rollout: float32 [3, E] (done, episode return, episode length) on device."""

    # ------------------------------------------------------------------------------------------
    def _configure_multi_gpu(self) -> None:
        """rsl-rl's multi-GPU setup, plus gloo on CPU (tests) and NVLink multicast off for NCCL.

        One process per device (``torchrun``: WORLD_SIZE, RANK, LOCAL_RANK); each owns the envs and
        contact buffers of its shard of the objects; PPO and CP gradients are averaged across ranks.
        """
        self.gpu_world_size = int(os.getenv("WORLD_SIZE", "1"))
        self.is_distributed = self.gpu_world_size > 1
        if not self.is_distributed:
            self.gpu_local_rank = self.gpu_global_rank = 0
            self.cfg["multi_gpu"] = None
            return
        self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
        self.gpu_global_rank = int(os.getenv("RANK", "0"))
        self.cfg["multi_gpu"] = {"global_rank": self.gpu_global_rank, "local_rank": self.gpu_local_rank,
                                 "world_size": self.gpu_world_size}
        cuda = str(self.device).startswith("cuda")
        if cuda and str(self.device) != f"cuda:{self.gpu_local_rank}":
            raise ValueError(f"device {self.device!r} does not match local rank {self.gpu_local_rank}: "
                             f"use cuda:{self.gpu_local_rank} (train/run.py picks it under torchrun)")
        if not torch.distributed.is_initialized():
            if cuda:
                os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
            torch.distributed.init_process_group(backend="nccl" if cuda else "gloo", rank=self.gpu_global_rank,
                                                 world_size=self.gpu_world_size)
        if cuda:
            torch.cuda.set_device(self.gpu_local_rank)

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """``init_at_random_ep_len``: start every env at a random point of its first episode (torch's
        seeded global RNG), so that the envs' episodes are out of phase and each rollout holds all
        phases of an episode instead of the same 16 steps of every env (train/run.py sets it for a
        fresh run, never on resume)."""
        env, cfg = self.env, self.cfg
        if init_at_random_ep_len:
            randomize_episode_phase(env)
        obs = env.get_observations().to(self.device)
        self.alg.train_mode()
        if self.is_distributed:
            self.alg.broadcast_parameters()
            if self.loop is not None and self.loop.predictor is not None:
                for t in self.loop.predictor.state_dict().values():
                    torch.distributed.broadcast(t, src=0)
                self.loop._refresh_scores()
                self.loop._update_env_maps()
                obs = env.get_observations().to(self.device)
        self.logger.init_logging_writer()
        start_it = self.completed_iterations
        total_it = start_it + num_learning_iterations
        t_start = time.time()
        bar = None
        if self.progress:
            try:
                from tqdm import tqdm

                bar = tqdm(total=num_learning_iterations, desc="train", unit="it", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                bar = None
        for it in range(start_it, total_it):
            t0 = time.time()
            if hasattr(env, "reset_log_window"):
                env.reset_log_window()
            timer = StageTimer(self.device) if self.profile else _NoTimer()
            prof = (IterationProfile(self.device) if it - start_it == self.torch_profile_iteration
                    and self.save_dir is not None and self.gpu_global_rank == 0 else None)
            stage = IterationProfile.stage
            with torch.inference_mode():
                nan_seen = None
                for _ in range(cfg["num_steps_per_env"]):
                    timer.mark("storage")
                    with stage(prof, "act"):
                        actions = self.alg.act(obs)
                    timer.mark("act")
                    with stage(prof, "env_step"):
                        obs, rewards, dones, extras = env.step(actions.to(env.device))
                    timer.mark("env_step")
                    if cfg.get("check_for_nan", True):
                        nan_seen = _nan_flags(obs, rewards, nan_seen)  # on device: no per-step host sync
                    finished = _finished(dones, extras)  # episodes cut short by broken physics are not counted
                    if self.loop is not None:
                        self.loop.on_episode_end(finished, extras["success"])
                    obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                    self.alg.process_env_step(obs, rewards, dones, extras)
                    self._episode_stats_step(rewards, dones, finished.to(self.device), extras)
                if nan_seen is not None and bool(nan_seen.any()):  # one sync per iteration
                    bad = [k for k, f in zip([*obs.keys(), "rewards"], nan_seen.tolist()) if f]
                    raise ValueError(f"NaN in the env outputs {bad} during iteration {it}: a bug in the env's step() "
                                     "(non-finite physics is made finite and reset on device, and AffordPPO keeps "
                                     "its transitions out of the update)")
                timer.mark("storage")
                self._episode_stats_flush()
                collect_time = time.time() - t0
                t1 = time.time()
                with stage(prof, "returns"):
                    self.alg.compute_returns(obs)
            timer.mark("returns")
            if self.loop is not None:  # success rates, DGT snapshot; overlapped: the CP starts training beside PPO
                with stage(prof, "cp_update"):
                    self.loop.begin_update(it)
                timer.mark("cp_update")  # stages of one name add up: the CP's two halves are one stage
            with stage(prof, "ppo_update"):
                loss_dict = self.alg.update()
            timer.mark("ppo_update")
            stats = {}
            if self.loop is not None:
                with stage(prof, "cp_update"):
                    stats = self.loop.finish_update()  # overlapped: "cp_update" is the part PPO did not hide
                timer.mark("cp_update")
                # The CP update changed the affordance maps: the next rollout starts from fresh observations.
                with torch.inference_mode():
                    obs = env.get_observations().to(self.device)
            learn_time = time.time() - t1
            if prof is not None:
                prof.write(os.path.join(self.save_dir, "torch_profile.txt"),
                           header=f"iteration {it} ({env.num_envs} envs x {cfg['num_steps_per_env']} steps, "
                                  f"device {self.device}): torch.profiler over the whole iteration; the stage "
                                  "labels (act, env_step, returns, cp_update, ppo_update) total what ran inside them")
            if self.profile:
                self._add_perf(timer.totals(), env.num_envs * cfg["num_steps_per_env"], collect_time + learn_time)
            self.current_learning_iteration = it
            self.completed_iterations = it + 1
            self.last_stats = dict(stats)
            self.logger.log(it=it, start_it=start_it, total_it=total_it, collect_time=collect_time,
                            learn_time=learn_time, loss_dict=loss_dict, learning_rate=_step_lr(self.alg),
                            action_std=self.alg.get_policy().output_std, rnd_weight=None, print_minimal=bar is not None)
            if self.logger.writer is not None:
                for k, v in stats.items():
                    self.logger.writer.add_scalar(k, v, it)
            if bar is not None:
                bar.update(1)
                sps = env.num_envs * cfg["num_steps_per_env"] / max(collect_time + learn_time, 1e-9)
                bar.set_postfix({"succ": f"{stats.get('Affordance/mean_success', float('nan')):.2f}",
                                 "steps/s": f"{sps:.0f}"})
            out_of_time = self._out_of_time(t_start)
            if self.save_dir is not None and (self.completed_iterations % self.checkpoint_every == 0
                                              or it == total_it - 1 or out_of_time):
                self.save(os.path.join(self.save_dir, f"model_{self.completed_iterations}.pt"))
            if out_of_time:
                break
        if bar is not None:
            bar.close()
        if self.profile and self.save_dir is not None and self.gpu_global_rank == 0 and self.perf:
            import json

            with open(os.path.join(self.save_dir, "perf.json"), "w") as f:
                json.dump(self.perf_summary(), f, indent=1)
        if self.logger.writer is not None:
            self.logger.stop_logging_writer()

    def _add_perf(self, ms: dict, steps: int, seconds: float) -> None:
        it = self.perf.setdefault("iterations", 0)
        # The first iteration holds the captures and module loads: kept apart from the means.
        key = "first" if it == 0 else "sum"
        acc = self.perf.setdefault(key, {})
        for k, v in ms.items():
            acc[k] = acc.get(k, 0.0) + v
        acc["wall_s"] = acc.get("wall_s", 0.0) + seconds
        acc["env_steps"] = acc.get("env_steps", 0) + steps
        self.perf["iterations"] = it + 1

    def perf_summary(self) -> dict:
        """Mean milliseconds per iteration of each stage (after the first iteration) and env-steps/s."""
        n = self.perf.get("iterations", 0) - 1
        out = {"iterations_timed": max(n, 0), "num_envs": self.env.num_envs,
               "steps_per_env": self.cfg["num_steps_per_env"], "device": str(self.device)}
        if n > 0:
            acc = self.perf["sum"]
            out["ms_per_iteration"] = {k: v / n for k, v in acc.items() if k not in ("wall_s", "env_steps")}
            out["env_steps_per_s"] = acc["env_steps"] / acc["wall_s"]
        else:
            out["note"] = "the first iteration (captures, module loads) is not timed: run 2 or more iterations"
        if "first" in self.perf:
            out["first_iteration_s"] = self.perf["first"]["wall_s"]
        return out

    # ------------------------------------------------------------------------------------------
    def _episode_stats_step(self, rewards: torch.Tensor, dones: torch.Tensor, finished: torch.Tensor,
                            extras: dict) -> None:
        """rsl-rl's Logger.process_env_step without its per-step host sync (``nonzero`` + ``.cpu()``):
        the returns and lengths of finished episodes are kept on device and handed to the logger's
        buffers once per iteration by ``_episode_stats_flush``. ``finished``: the done envs whose
        episode counts (not cut short by broken physics)."""
        lg = self.logger
        if lg.writer is None:
            return
        if "episode" in extras:
            lg.ep_extras.append(extras["episode"])
        elif "log" in extras:
            lg.ep_extras.append(extras["log"])
        lg.cur_reward_sum += rewards
        lg.cur_episode_length += 1
        d = dones > 0  # a broken env's episode is reset but not recorded
        self._ep_pending.append(torch.stack([finished.float(), lg.cur_reward_sum, lg.cur_episode_length]))  # copies
        lg.cur_reward_sum.masked_fill_(d, 0.0)
        lg.cur_episode_length.masked_fill_(d, 0.0)

    def _episode_stats_flush(self) -> None:
        if not self._ep_pending:
            return
        rec = torch.stack(self._ep_pending).cpu()  # [T, 3, E]: one transfer per iteration
        self._ep_pending = []
        for t in range(rec.shape[0]):
            done = rec[t, 0] > 0
            self.logger.rewbuffer.extend(rec[t, 1][done].tolist())
            self.logger.lenbuffer.extend(rec[t, 2][done].tolist())

    def _rank_state(self) -> dict:
        """What differs per process: env state, contact buffers / CP state, RNG."""
        return {
            "env": self.env.state_dict(),
            "rng": _rng_state(torch.device(self.device)),
            "affordance": self.loop.state_dict() if self.loop is not None else None,
        }

    def _out_of_time(self, t_start: float) -> bool:
        if self.max_seconds is None:
            return False
        flag = torch.tensor([float(time.time() - t_start > self.max_seconds)])
        if self.is_distributed:  # every rank stops at the same iteration
            if str(self.device).startswith("cuda"):
                flag = flag.to(self.device)
            torch.distributed.broadcast(flag, src=0)
        return bool(flag.item())

    def checkpoint(self) -> dict | None:
        """Everything needed to resume (collective under torch.distributed: rank 0 gets every rank's state)."""
        rank_state = self._rank_state()
        ranks = [rank_state]
        if self.is_distributed:
            cpu_state = _to_cpu(rank_state)
            ranks = [None] * self.gpu_world_size
            torch.distributed.all_gather_object(ranks, cpu_state)
        d = self.alg.save()
        d.update(
            iter=self.completed_iterations,
            learning_rate=_step_lr(self.alg),  # the rate of the optimiser's steps (AffordPPO's floor applied)
            world_size=self.gpu_world_size,
            ranks=ranks,
            train_cfg=self.cfg,
            run_info=self.run_info,
            infos=None,
        )
        # Single-process layout kept at the top level too (eval, maps and export read these).
        d.update(ranks[0])
        return d

    def save(self, path: str, infos: dict | None = None) -> None:
        d = self.checkpoint()
        if self.gpu_global_rank != 0:
            return
        atomic_save(d, path)
        latest = os.path.join(os.path.dirname(os.path.abspath(path)), "latest.pt")
        if os.path.abspath(path) != latest:
            atomic_save(d, latest)  # a stable name for the newest checkpoint

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"checkpoint not found: {path}")
        d = torch.load(path, weights_only=False, map_location=map_location or self.device)
        self.alg.load(d, load_cfg, strict)
        lr = d.get("learning_rate", _step_lr(self.alg))
        if hasattr(self.alg, "set_step_learning_rate"):  # the schedule continues from the run's step rate
            self.alg.set_step_learning_rate(lr)
        else:
            self.alg.learning_rate = lr
            for g in self.alg.optimizer.param_groups:
                g["lr"] = lr
        self.completed_iterations = int(d["iter"])
        self.current_learning_iteration = self.completed_iterations
        ranks = d.get("ranks") or [{"env": d.get("env"), "rng": d.get("rng"), "affordance": d.get("affordance")}]
        if len(ranks) != self.gpu_world_size:
            raise ValueError(f"checkpoint {path} was written by {len(ranks)} processes; resume it with the same "
                             f"world size (this run has {self.gpu_world_size})")
        mine = ranks[self.gpu_global_rank]
        if mine.get("env") is not None:
            self.env.load_state_dict(_to_device(mine["env"], self.env.device))
        if self.loop is not None and mine.get("affordance") is not None:
            self.loop.load_state_dict(_to_device(mine["affordance"], self.env.device))
        if mine.get("rng") is not None:
            _set_rng_state(mine["rng"], torch.device(self.device))
        return d.get("run_info")
