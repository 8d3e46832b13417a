"""rsl-rl's OnPolicyRunner with the affordance loop between PPO iterations and full checkpoints.

The PPO algorithm, storage and models are rsl-rl's own (the policy is plugged in through the
``class_name`` of the runner cfg). This runner only adds, per iteration: the per-object episode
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
from rsl_rl.utils import check_nan


def _rng_state(device: torch.device) -> dict:
    d = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        d["cuda"] = torch.cuda.get_rng_state(device)
    return d


def _set_rng_state(d: dict, device: torch.device):
    torch.set_rng_state(d["torch"])
    np.random.set_state(d["numpy"])
    random.setstate(d["python"])
    if device.type == "cuda" and "cuda" in d:
        torch.cuda.set_rng_state(d["cuda"], device)


def atomic_save(obj, path: str):
    """torch.save through a temporary file and an atomic rename: a crash never leaves half a checkpoint."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(obj, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
                 checkpoint_every: int | None = None, run_info: dict | None = None, progress: bool = True):
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.loop = loop
        self.checkpoint_every = checkpoint_every or int(train_cfg.get("save_interval", 50))
        self.run_info = dict(run_info or {})
        self.progress = progress
        self.completed_iterations = 0
        self.last_stats: dict = {}

    # ------------------------------------------------------------------------------------------
    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        env, cfg = self.env, self.cfg
        obs = env.get_observations().to(self.device)
        self.alg.train_mode()
        self.logger.init_logging_writer()
        start_it = self.completed_iterations
        total_it = start_it + num_learning_iterations
        bar = None
        if self.progress:
            try:
                from tqdm import tqdm

                bar = tqdm(total=num_learning_iterations, desc="train", unit="it", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                bar = None
        for it in range(start_it, total_it):
            t0 = time.time()
            with torch.inference_mode():
                for _ in range(cfg["num_steps_per_env"]):
                    actions = self.alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions.to(env.device))
                    if cfg.get("check_for_nan", True):
                        check_nan(obs, rewards, dones)
                    if self.loop is not None:
                        self.loop.on_episode_end(dones, extras["success"])
                    obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                    self.alg.process_env_step(obs, rewards, dones, extras)
                    self.logger.process_env_step(rewards, dones, extras, None)
                collect_time = time.time() - t0
                t1 = time.time()
                self.alg.compute_returns(obs)
            loss_dict = self.alg.update()
            stats = {}
            if self.loop is not None:
                stats = self.loop.update(it)
                # The CP update changed the affordance maps: the next rollout starts from fresh observations.
                with torch.inference_mode():
                    obs = env.get_observations().to(self.device)
            learn_time = time.time() - t1
            self.current_learning_iteration = it
            self.completed_iterations = it + 1
            self.last_stats = dict(stats)
            self.logger.log(it=it, start_it=start_it, total_it=total_it, collect_time=collect_time,
                            learn_time=learn_time, loss_dict=loss_dict, learning_rate=self.alg.learning_rate,
                            action_std=self.alg.get_policy().output_std, rnd_weight=None, print_minimal=bar is not None)
            if self.logger.writer is not None:
                for k, v in stats.items():
                    self.logger.writer.add_scalar(k, v, it)
            if bar is not None:
                bar.update(1)
                sps = env.num_envs * cfg["num_steps_per_env"] / max(collect_time + learn_time, 1e-9)
                bar.set_postfix({"succ": f"{stats.get('Affordance/mean_success', float('nan')):.2f}",
                                 "steps/s": f"{sps:.0f}"})
            if self.logger.log_dir is not None and (self.completed_iterations % self.checkpoint_every == 0
                                                     or it == total_it - 1):
                self.save(os.path.join(self.logger.log_dir, f"model_{self.completed_iterations}.pt"))
        if bar is not None:
            bar.close()
        if self.logger.writer is not None:
            self.logger.stop_logging_writer()

    # ------------------------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        """Everything needed to resume."""
        d = self.alg.save()
        d.update(
            iter=self.completed_iterations,
            learning_rate=self.alg.learning_rate,
            env=self.env.state_dict(),
            rng=_rng_state(torch.device(self.device)),
            affordance=self.loop.state_dict() if self.loop is not None else None,
            train_cfg=self.cfg,
            run_info=self.run_info,
            infos=None,
        )
        return d

    def save(self, path: str, infos: dict | None = None) -> None:
        atomic_save(self.checkpoint(), path)
        # Also keep a stable name for the newest checkpoint.
        if self.logger.log_dir is not None and os.path.dirname(os.path.abspath(path)) == os.path.abspath(self.logger.log_dir):
            latest = os.path.join(self.logger.log_dir, "latest.pt")
            if os.path.abspath(path) != os.path.abspath(latest):
                atomic_save(self.checkpoint(), latest)

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"checkpoint not found: {path}")
        d = torch.load(path, weights_only=False, map_location=map_location or self.device)
        self.alg.load(d, load_cfg, strict)
        self.alg.learning_rate = d.get("learning_rate", self.alg.learning_rate)
        for g in self.alg.optimizer.param_groups:
            g["lr"] = self.alg.learning_rate
        self.completed_iterations = int(d["iter"])
        self.current_learning_iteration = self.completed_iterations
        if d.get("env") is not None:
            self.env.load_state_dict(d["env"])
        if self.loop is not None and d.get("affordance") is not None:
            self.loop.load_state_dict(d["affordance"])
        if d.get("rng") is not None:
            _set_rng_state(d["rng"], torch.device(self.device))
        return d.get("run_info")
