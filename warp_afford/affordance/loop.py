"""The end-to-end affordance loop of RLAfford (Algorithm 1) wired into an ``AffordEnv``.

Per env step (a step hook of the env, on device):
  contacts of the step (part frame) -> ContactBuffer.insert (one launch for all envs);
  per-env affordance map gathered from the per-object CP scores; max-affordance point (MPO) in the
  robot frame -> MPR = weight * (1/(1+d^2))^2 (doubled within 0.1 m) -> reward; after the resets
  (a points hook) the MPO again, from the reset poses -> observation.
Between PPO iterations (``update``, or ``begin_update`` before the PPO update and ``finish_update``
after it):
  DGT = dynamic_ground_truth(canonical clouds, buffers) per object; the Contact Predictor is trained
  with the success-weighted loss (gated until mean success passes the threshold); CP scores are
  recomputed once per object (k objects, not k*n envs). With ``overlap_update`` the CP trains in a
  second thread on its own CUDA stream while PPO updates the policy (they share no data).

Frames: the CP sees each object's canonical cloud in the object frame at the closed pose
(``points_obj0``); contact records are stored in the moving-part frame and mapped to
``points_obj0`` through the part's closed pose before the radius count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..clouds import CH_AFFORDANCE, CH_MOVING

VARIANTS = ("ours", "rl", "no_mpo", "no_mpr", "two_stage", "multitask")
RAYCAST_SCORES = ("canonical", "per_step")


def trained_raycast_scores(run_info: dict) -> str:
    """The affordance maps a run's policy trained with (``AffordanceCfg.raycast_scores``): its
    recorded value; a ray-cast run from before that setting existed scored every step with the CP
    ("per_step"); a pre-sampled run's maps are the canonical ones."""
    if "raycast_scores" in run_info:
        return run_info["raycast_scores"]
    return "per_step" if run_info.get("cloud_mode") == "raycast" else "canonical"


@dataclass
class AffordanceCfg:
    variant: str = "ours"
    buffer_capacity: int = 512
    """Contact records per object (RLAfford: 512)."""
    dgt_radius: float = 0.1
    """Radius of the DGT count [m] (RLAfford: 0.1)."""
    dgt_moving_only: bool = True
    """DGT counts only on moving-part points (contacts are recorded on the moving part)."""
    cp_lr: float | None = None
    """Adam lr; None picks the reference (1e-4 doors, 1e-3 drawers)."""
    cp_rounds: int | None = None
    """Rounds per update; None picks the reference (6 doors, 2 drawers)."""
    cp_every: int = 1
    """Update the CP every k PPO iterations."""
    overlap_update: bool = False
    """Train the CP in a second thread on its own CUDA stream while the PPO update runs (the runner's
    ``begin_update`` / ``finish_update``): the two share no data, so the results are those of the
    sequential order; only the wall-clock changes (``affordance/overlap.py``). One process only: with
    several, the CP's gradient all-reduce would race PPO's. ``train/run.py`` turns it on for one
    process on CUDA unless ``--no-overlap-cp-update`` is given (H100, session 41: 1.08x env-steps/s
    at 4092 envs); it stays off on the CPU, where the two threads share the cores."""
    success_gate: float = 0.1
    objects_per_batch: int = 22
    cp_small: bool = False
    """Use the narrow CP (CPU tests)."""
    cp_precision: str = "fp32"
    """CP forward passes in "fp32" or "bf16" (autocast, CUDA only); see ``train/bench_cp.py --variants``."""
    mpr_near: float = 0.1
    mpo_delta: float = 0.1
    success_ema: float = 0.9
    """EMA factor of the per-object success rate used to weight the CP loss."""
    raycast_scores: str = "canonical"
    """Ray-cast clouds: where each step's affordance scores come from. "canonical": the CP's
    per-object scores of the canonical cloud (computed once per update, as in the pre-sampled mode),
    carried onto the observed points by part-aware 3-NN interpolation (``kernels.transfer_scores``):
    the policy sees the same maps in both cloud modes. "per_step": the CP is run on every env's
    current partial cloud every step (a PointNet++ forward pass per env and step)."""
    transfer_points: int = 512
    """"canonical" ray-cast maps: canonical points each observed point's neighbours are searched
    among, the first ones of each object's canonical cloud (its farthest-point order: an evenly
    spread subset, ~3 cm apart on a 1 m cabinet at 512; the cost per step is proportional)."""
    object_vocab: tuple | None = None
    """multitask: the object names the one-hot id indexes, in order (every object of the run, all
    processes: the same object gets the same code in training and evaluation); None: this env's objects."""

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"Unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.raycast_scores not in RAYCAST_SCORES:
            raise ValueError(f"Unknown raycast_scores {self.raycast_scores!r}; choose one of {', '.join(RAYCAST_SCORES)}")
        if int(self.cp_every) < 1:
            raise ValueError(f"cp_every must be at least 1 (train the CP every k PPO iterations), got {self.cp_every}")
        if int(self.transfer_points) < 1:
            raise ValueError(f"transfer_points must be at least 1, got {self.transfer_points}")

    @property
    def uses_affordance(self) -> bool:
        return self.variant in ("ours", "no_mpo", "no_mpr", "two_stage")

    @property
    def uses_mpo(self) -> bool:
        return self.variant in ("ours", "no_mpr", "two_stage")

    @property
    def uses_mpr(self) -> bool:
        return self.variant in ("ours", "no_mpo", "two_stage")


class AffordanceLoop:
    """Owns the contact buffers, the Contact Predictor and its trainer for one env."""

    def __init__(self, env, cfg: AffordanceCfg | None = None, seed: int = 0):
        from ..kernels import ContactBuffer
        from . import ContactPredictor, ContactPredictorTrainer

        self.env = env
        self.cfg = cfg or AffordanceCfg()
        c = self.cfg
        dev = env.device
        K = env.num_objects
        self.num_objects = K
        drawers = env.task.category == "drawer"
        self.buffer = ContactBuffer(K, c.buffer_capacity, device=dev, seed=seed)
        # Canonical clouds in the object frame at the closed pose, and the part's closed pose.
        pts = env.clouds.object_points  # base: object frame, part: part frame
        mask = env.clouds.object_part_mask
        T0 = torch.as_tensor(np.stack([o.part_pose_at(o.joint_limits[0]) for o in env.scene.objects]),
                             dtype=torch.float32, device=dev)  # [K, 4, 4]
        self.part_closed_obj = T0
        p_obj0 = torch.einsum("kij,knj->kni", T0[:, :3, :3], pts) + T0[:, None, :3, 3]
        self.points_obj0 = torch.where(mask[..., None], p_obj0, pts).contiguous()
        """float32 [K, N, 3]: canonical clouds, object frame, closed pose (CP input)."""
        self.dgt_mask = mask if c.dgt_moving_only else None
        T0_inv = torch.linalg.inv(T0)
        p_part0 = torch.einsum("kij,knj->kni", T0_inv[:, :3, :3], pts) + T0_inv[:, None, :3, 3]
        self.points_part0 = torch.where(mask[..., None], pts, p_part0).contiguous()
        """float32 [K, N, 3]: canonical clouds in the moving part's frame at the closed pose (the
        frame of the handle annotation)."""
        handles = [(o.handle_center_p, o.handle_half_extents) if o.handle_center_p is not None
                   else (o.moving.surface_mesh().bounds.mean(0), None) for o in env.scene.objects]
        self.handle_center_p = torch.as_tensor(np.stack([c for c, _ in handles]), dtype=torch.float32, device=dev)
        """float32 [K, 3]: the handle box centre, part frame (no handle: the part's bounding-box centre)."""
        self.handle_half_extents_p = torch.as_tensor(
            np.stack([np.zeros(3) if h is None else h for _, h in handles]), dtype=torch.float32, device=dev)
        """float32 [K, 3]: the handle box half extents, part frame axes (0 without a box)."""
        self.scores = torch.zeros(K, pts.shape[1], device=dev)
        """float32 [K, N]: current CP scores per object point (updated in place: a captured step
        graph of the ray-cast transfer path reads this very tensor)."""
        self._mpo_sums = torch.zeros(K, 2, 3, device=dev)
        """float32 [K, 2, 3]: sums of the max-affordance-selected canonical points of each object, base
        (object frame) and moving part (part frame) apart (updated in place with the scores)."""
        self._mpo_counts = torch.zeros(K, 2, device=dev)
        """float32 [K, 2]: how many points each of those sums holds."""
        self.success_rate = torch.zeros(K, device=dev)
        """float32 [K]: EMA of each object's episode success."""
        self.predictor = None
        self.trainer = None
        self.frozen = False
        if c.uses_affordance:
            self.predictor = (ContactPredictor.small() if c.cp_small else ContactPredictor()).to(dev)
            lr = c.cp_lr if c.cp_lr is not None else (1e-3 if drawers else 1e-4)
            rounds = c.cp_rounds if c.cp_rounds is not None else (2 if drawers else 6)
            self.trainer = ContactPredictorTrainer(self.predictor, lr=lr, rounds=rounds,
                                                   objects_per_batch=c.objects_per_batch,
                                                   success_gate=c.success_gate, seed=seed,
                                                   precision=c.cp_precision)
            self._refresh_scores()
        self.last_stats: dict = {}
        self._ep_success = torch.zeros(K, device=dev)
        self._ep_count = torch.zeros(K, device=dev)
        self._cum_success = self._cum_count = None  # float32 [K] each, once update(cumulative_success=True) ran
        self.num_cp_updates = 0
        """CP updates made (gate passed) by this loop since it was built or loaded."""
        self._pending = None
        """(stats, the CP training to run or wait for, or None) between ``begin_update`` and ``finish_update``."""
        self._side_stream = None
        """The CUDA stream of overlapped CP updates (made at the first one)."""
        env.use_mpo = c.uses_mpo
        if c.variant == "multitask":
            env.extra_obs = self._object_one_hot(env, c.object_vocab)
        if c.uses_mpr:
            env.extra_reward = self.mpr
        env.step_hooks.append(self.on_step)
        env.graph_state_objects.append(self.buffer)  # the step graph's verification restores it
        raycast = c.uses_affordance and env.clouds.raycast is not None
        self._maps_per_step = raycast
        """Ray-cast clouds: the maps and the MPO come from each observation's cloud (a points hook),
        not from the per-object gather and sums of the pre-sampled mode."""
        self.per_step_inference = raycast and c.raycast_scores == "per_step"
        """Ray-cast clouds, ``raycast_scores="per_step"``: the CP scores each env's current cloud per step."""
        self.transfers_scores = raycast and c.raycast_scores == "canonical"
        """Ray-cast clouds, ``raycast_scores="canonical"``: the per-object scores are carried onto each
        env's current cloud per step (``kernels.transfer_scores``)."""
        if self.per_step_inference:
            env.points_hooks.append(self.on_points)
        elif self.transfers_scores:
            m = min(int(c.transfer_points), env.clouds.num_object_points)
            self._transfer_ref = env.clouds.object_points[:, :m].contiguous()
            """float32 [K, M, 3]: the canonical points the ray-cast maps are interpolated from."""
            self._transfer_ref_part = env.clouds.object_part_mask[:, :m].contiguous()
            """bool [K, M]: which of them lie on the moving part."""
            K = self._transfer_ref.shape[0]
            if env.num_envs and not (0 <= int(env.object_id32.min()) and int(env.object_id32.max()) < K):
                raise ValueError(f"env object ids outside [0, {K}): the scene's world -> object map does not "
                                 "match its canonical clouds")
            env.points_hooks.append(self.on_points_transfer)
        elif c.uses_affordance and c.uses_mpo:
            env.points_hooks.append(self.on_points_presampled)
        self._update_env_maps()

    @staticmethod
    def _object_one_hot(env, vocab) -> torch.Tensor:
        """float32 [E, V]: each env's object as a one-hot over ``vocab`` (names; None: the env's objects)."""
        names = [o.name for o in env.scene.objects]
        vocab = list(vocab) if vocab is not None else names
        unknown = [n for n in names if n not in vocab]
        if unknown:
            raise ValueError(f"multitask: object(s) {unknown} are not among the {len(vocab)} objects the one-hot id "
                             "was trained on (an oracle baseline: it trains on every object it is evaluated on)")
        code = torch.tensor([vocab.index(n) for n in names], dtype=torch.long, device=env.device)
        return torch.nn.functional.one_hot(code[env.object_id], len(vocab)).float()

    # ---------------------------------------------------------------- per step (device only)
    def on_step(self, env):
        c = env.contacts_part
        if c is not None and self.cfg.uses_affordance and not self.frozen:
            self.buffer.insert(c["object_ids"], c["points"], c["valid"])
        self._update_mpo()  # the points moved; the per-object scores only change at CP updates

    def on_episode_end(self, dones: torch.Tensor, success: torch.Tensor):
        """Accumulate per-object episode outcomes (device tensors, no sync)."""
        d = dones.bool()
        self._ep_success.index_add_(0, self.env.object_id, (success & d).float())
        self._ep_count.index_add_(0, self.env.object_id, d.float())

    @torch.no_grad()
    def on_points(self, env, points: torch.Tensor):
        """Ray-cast mode, ``raycast_scores="per_step"``: CP scores of every env's current object
        points -> affordance channel and MPO."""
        p_world = self._object_points_world(env, points)
        env.affordance.copy_(self.trainer.predict(p_world))
        self._observe_maps(env, points, p_world)

    @torch.no_grad()
    def on_points_transfer(self, env, points: torch.Tensor):
        """Ray-cast mode, ``raycast_scores="canonical"``: the per-object CP scores carried onto every
        env's current object points (part-aware 3-NN in each part's frame) -> affordance channel and MPO.
        As with ``per_step``, the MPO comes from the observed cloud, so the MPR of step t uses the MPO
        the policy observed before it (the pre-sampled mode recomputes it from step t's poses)."""
        from ..kernels import transfer_scores

        N = env.clouds.num_object_points
        p_world = self._object_points_world(env, points)
        poses = env.object_poses_world  # [E, >=2, 7]: base, moving part -> world
        transfer_scores(p_world, points[:, :N, CH_MOVING] > 0.5, env.object_id32, poses[:, 0], poses[:, 1],
                        self._transfer_ref, self._transfer_ref_part, self.scores[:, : self._transfer_ref.shape[1]],
                        out=env.affordance, check_ids=False)  # ids checked at set-up
        self._observe_maps(env, points, p_world)

    @staticmethod
    def _object_points_world(env, points: torch.Tensor) -> torch.Tensor:
        """float32 [E, N, 3] (contiguous): the object points of ``points`` (robot frame) in the world frame."""
        return (points[:, : env.clouds.num_object_points, :3] + env.mount_world[:, None, :]).contiguous()

    def _observe_maps(self, env, points: torch.Tensor, p_world: torch.Tensor):
        """``env.affordance`` into the cloud's affordance channel; the MPO (robot frame) from it."""
        from ..kernels import max_affordance_point

        points[:, : env.clouds.num_object_points, CH_AFFORDANCE] = env.affordance
        if self.cfg.uses_mpo or self.cfg.uses_mpr:
            mpo_world = max_affordance_point(p_world, env.affordance, delta=self.cfg.mpo_delta)
            env.mpo_robot.copy_(mpo_world - env.mount_world)

    def on_points_presampled(self, env, points: torch.Tensor):
        """Pre-sampled mode, at the observation (after the step's resets): the MPO again, from the
        poses the cloud was moved with (``on_step`` computed it before the resets, for the MPR)."""
        self._update_mpo()

    def _update_env_maps(self):
        """Gather the per-object scores into every env's affordance map, then refresh the MPO."""
        if not self.cfg.uses_affordance or self._maps_per_step:
            return
        self.env.affordance.copy_(self.scores[self.env.object_id])
        # The max-affordance selection (score >= max - delta) depends only on the per-object scores:
        # sum the selected canonical points once per object here, per part (each moves rigidly).
        sel = self.scores >= self.scores.amax(1, keepdim=True) - self.cfg.mpo_delta  # [K, N]
        part = self.env.clouds.object_part_mask
        w = torch.stack([sel & ~part, sel & part], 1).float()  # [K, 2, N]
        self._mpo_sums.copy_(torch.einsum("kpn,knc->kpc", w, self.env.clouds.object_points))
        self._mpo_counts.copy_(w.sum(-1))
        self._update_mpo()

    def _update_mpo(self):
        """Max-affordance point of every env's current cloud, robot frame (pre-sampled mode): the mean
        of the selected points, from the per-object sums moved with the base and part poses (O(E) per
        step; the same as ``max_affordance_point`` over the moved cloud up to rounding)."""
        from ..tmath import inverse_transform_point, quat_rotate

        env = self.env
        if not self.cfg.uses_affordance or self._maps_per_step or not (self.cfg.uses_mpo or self.cfg.uses_mpr):
            return
        poses = env.object_poses_world[:, :2]  # [E, 2, 7]: base, moving part -> world
        s, c = self._mpo_sums[env.object_id], self._mpo_counts[env.object_id]  # [E, 2, 3], [E, 2]
        total_world = (quat_rotate(poses[..., 3:7], s) + c[..., None] * poses[..., :3]).sum(1)
        mean_world = total_world / c.sum(1, keepdim=True).clamp(min=1.0)
        env.mpo_robot.copy_(inverse_transform_point(env.mount_pose_world, mean_world))

    def mpr(self, env) -> torch.Tensor:
        """float32 [E]: max-affordance point reward, weighted by the task's MPR weight."""
        from ..kernels import mpr_reward

        tip_robot = env.hand_tip_world - env.mount_world
        return env.task.mpr_weight * mpr_reward(tip_robot, env.mpo_robot, near=self.cfg.mpr_near)

    # ---------------------------------------------------------------- between iterations
    def _refresh_scores(self):
        if self.trainer is not None:
            self.scores.copy_(self.trainer.predict(self.points_obj0))  # in place: step graphs read this tensor

    def concentration(self) -> torch.Tensor:
        """float32 [K]: each object's share of affordance mass within 5 cm of its handle box."""
        from . import affordance_concentration

        return affordance_concentration(self.points_part0, self.scores, self.handle_center_p, self.handle_half_extents_p)

    def mpo_handle_distance(self) -> torch.Tensor:
        """float32 [K]: each object's max-affordance point (canonical cloud, closed pose) to its handle box [m]."""
        from . import mpo_handle_distance

        return mpo_handle_distance(self.points_part0, self.scores, self.handle_center_p, self.handle_half_extents_p,
                                   delta=self.cfg.mpo_delta)

    def dgt(self) -> torch.Tensor:
        """float32 [K, N]: the dynamic ground truth of every object from its buffer."""
        from ..kernels import dynamic_ground_truth

        rec = self.buffer.records  # part frame
        T = self.part_closed_obj
        rec_obj0 = torch.einsum("kij,klj->kli", T[:, :3, :3], rec) + T[:, None, :3, 3]
        return dynamic_ground_truth(self.points_obj0, rec_obj0.contiguous(), self.buffer.counts, self.cfg.dgt_radius,
                                    mask=self.dgt_mask)

    def update(self, iteration: int, cumulative_success: bool = False) -> dict:
        """Per-object success EMA, then (every cp_every iterations) a gated CP update: ``begin_update``
        and ``finish_update`` at once.

        ``cumulative_success``: the success rate is the mean over every episode since the first such
        call instead of the EMA (a fixed policy's rate is stationary: the two-stage variant's stage 1).
        """
        self.begin_update(iteration, cumulative_success)
        return self.finish_update()

    def begin_update(self, iteration: int, cumulative_success: bool = False) -> None:
        """The first half of :meth:`update`, after a rollout: the success rates and this iteration's DGT
        snapshot. With ``cfg.overlap_update`` it also starts the CP training in a second thread on a side
        stream, so the caller can run the PPO update meanwhile; :meth:`finish_update` completes it."""
        if self._pending is not None:
            raise RuntimeError("begin_update called twice without finish_update in between")
        if cumulative_success:
            if self._cum_count is None:
                self._cum_success, self._cum_count = torch.zeros_like(self._ep_success), torch.zeros_like(self._ep_count)
            self._cum_success += self._ep_success
            self._cum_count += self._ep_count
            rate = self._cum_success / self._cum_count.clamp(min=1.0)
            self.success_rate = torch.where(self._cum_count > 0, rate, self.success_rate)
        else:
            a = self.cfg.success_ema
            seen = self._ep_count > 0
            rate = self._ep_success / self._ep_count.clamp(min=1.0)
            self.success_rate = torch.where(seen, a * self.success_rate + (1 - a) * rate, self.success_rate)
        self._ep_success.zero_()
        self._ep_count.zero_()
        stats = {"Affordance/mean_success": float(self.success_rate.mean()),
                 "Affordance/buffer_fill": float(self.buffer.counts.float().mean() / self.buffer.capacity)}
        job = None
        if self.trainer is not None and not self.frozen and iteration % self.cfg.cp_every == 0:
            points_obj0, dgt, success_rate = self.points_obj0, self.dgt(), self.success_rate  # the job holds them
            job = lambda: self._train_cp(points_obj0, dgt, success_rate)  # noqa: E731
            if self.cfg.overlap_update:
                from .overlap import SideStreamJob
                from .trainer import _world

                if _world() > 1:
                    raise ValueError("overlap_update (--overlap-cp-update) runs the CP update in a second thread; "
                                     f"with {_world()} processes its gradient all-reduce would race PPO's: "
                                     "train in one process or leave the option off")
                if self._side_stream is None and torch.device(self.env.device).type == "cuda":
                    self._side_stream = torch.cuda.Stream(torch.device(self.env.device))
                job = SideStreamJob(job, torch.device(self.env.device), self._side_stream).result
        elif self.trainer is not None and not self.frozen:
            stats["Affordance/cp_updated"] = 0.0  # not this iteration (cp_every)
        self._pending = (stats, job)

    def _train_cp(self, points_obj0: torch.Tensor, dgt: torch.Tensor, success_rate: torch.Tensor) -> dict:
        """The CP's training on one DGT snapshot and, if it trained, the fresh per-object scores
        (everything here touches only the CP, its optimiser and ``scores``)."""
        out = self.trainer.update(points_obj0, dgt, success_rate)
        if out.get("updated"):
            self._refresh_scores()
        return out

    def finish_update(self) -> dict:
        """The second half of :meth:`update`: runs (or, overlapped, waits for) the CP training, then
        gathers the new scores into the envs' maps. Returns the iteration's affordance stats."""
        if self._pending is None:
            raise RuntimeError("finish_update called without begin_update")
        stats, job = self._pending
        self._pending = None
        if job is not None:
            out = job()  # overlapped: waits for the CP thread and its stream
            if out.get("updated"):
                self.num_cp_updates += 1
                self._update_env_maps()
            stats["Affordance/cp_loss"] = float(out.get("loss") or 0.0)
            stats["Affordance/cp_updated"] = float(bool(out.get("updated")))
        if self.predictor is not None:
            conc = self.concentration()
            stats["Affordance/concentration"] = float(conc.mean())
            stats["Affordance/mpo_handle_distance"] = float(self.mpo_handle_distance().mean())
        self.last_stats = stats
        return stats

    def freeze(self):
        """Stop buffer inserts and CP updates (two-stage variant, second stage)."""
        self.frozen = True
        self.env.invalidate_step_graph()  # on_step's branch changed: recapture

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        d = {"buffer": self.buffer.state_dict(), "scores": self.scores, "success_rate": self.success_rate,
             "ep_success": self._ep_success, "ep_count": self._ep_count, "frozen": self.frozen,
             "variant": self.cfg.variant}
        if self.trainer is not None:
            d["predictor"] = self.predictor.state_dict()
            d["trainer"] = self.trainer.state_dict()
        return d

    def load_state_dict(self, d: dict):
        if d.get("variant") != self.cfg.variant:
            raise ValueError(f"checkpoint variant {d.get('variant')!r} differs from this run's {self.cfg.variant!r}")
        self.buffer.load_state_dict(d["buffer"])
        if tuple(d["scores"].shape) != tuple(self.scores.shape):
            raise ValueError(f"checkpoint scores have shape {list(d['scores'].shape)}, this run's objects "
                             f"{list(self.scores.shape)} (objects x points): not a checkpoint of these objects")
        self.scores.copy_(d["scores"])
        self.success_rate = d["success_rate"].to(self.env.device)
        self._ep_success = d["ep_success"].to(self.env.device)
        self._ep_count = d["ep_count"].to(self.env.device)
        if bool(d["frozen"]) != self.frozen:
            self.env.invalidate_step_graph()
        self.frozen = bool(d["frozen"])
        if self.trainer is not None:
            self.predictor.load_state_dict(d["predictor"])
            self.trainer.load_state_dict(d["trainer"])
        self._update_env_maps()
