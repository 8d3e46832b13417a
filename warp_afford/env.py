"""AffordEnv: an rsl-rl VecEnv over k objects x n replicas, all on one device.

``step()`` is the data path of one env step and reads top to bottom; it makes no host round trip
(no ``.item()``, ``.numpy()``, ``.cpu()``). Frames are in the names: ``*_world`` (the shared world
frame), ``*_robot`` (the robot mount frame, the frame the policy sees: the world frame translated
to the slider origin), ``*_part`` (the object's moving-part frame).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

try:
    from rsl_rl.env import VecEnv
except ImportError:  # pragma: no cover - rsl-rl is a dependency
    VecEnv = object

from . import tmath
from .assets.spec import quat_to_matrix
from .packed_outputs import PackedOutputs
from .robot import HAND_QUAT_IN_LINK7, HAND_TIP_IN_LINK7
from .scene import Scene, SceneCfg, build_scene
from .tasks import Task, TaskView


@dataclass
class EnvCfg:
    """Environment options (SI units). Any field can be overridden through ``make_env(**overrides)``."""

    scene: SceneCfg = field(default_factory=SceneCfg)
    dt: float = 1.0 / 60.0
    """Control period [s]."""
    substeps: int = 2
    action_scale: float = 20.0
    """Delta-target scale: target += a * dt * action_scale (RLAfford: 20)."""
    reset_noise: float = 0.02
    """Uniform noise on the arm's start joints [rad] (seeded)."""
    full_obs: bool = False
    """Add the object's joint state to the policy observation (state-based baselines)."""
    qd_obs_scale: float = 0.1
    max_joint_speed: float = 1.0e3
    """A joint speed above this [rad/s or m/s] counts as exploded physics: the env is reset."""
    use_cuda_graph: bool = True
    """Capture the physics substeps in a CUDA graph (CUDA devices only)."""
    step_graph: bool | str = "split"
    """CUDA only. ``"split"`` (the default) and ``True`` capture the step in CUDA graphs. ``True``:
    the WHOLE step (actions, physics, checks, contacts, hooks, reward, resets, observations) in one
    CUDA graph, replayed every step; the capture is verified against an eager step from the same
    state (see ``_capture_step``) and falls back to eager steps, with a warning, if it fails or differs.
    Removes the per-step host launch overhead (hundreds of small launches).
    ``"split"``: the actions stage and the physics (its own Warp graph, as in eager steps) are
    launched as they are, and everything after the physics is one verified CUDA graph (three
    launches per step; the physics graph is never nested in a torch-driven capture). Like an eager
    step (False), it orders Newton's launches (Warp's blocking stream) and torch's through the
    legacy default stream's implicit synchronization: step it on torch's default stream.
    Measured with the training's affordance loop at 4092 envs (H100, session 17): split 1.14x the
    bare physics step, whole 1.17x, eager 1.32x; without the loop eager is fastest (1.07x at 4092) and
    split is at or below whole (by 0.1-2.5 %) at 1012 / 4092 / 16368 envs (``train/bench_env.py``)."""
    step_graph_atol: float = 1.0e-3
    """Largest |graph - eager| difference of the verification step's outputs that is accepted."""
    step_graph_buffers: int = 2
    """Output buffers of the step graph (1 or 2). With 2, two graphs are captured that write
    alternate buffers, so the observation cloud of step t stays valid through step t + 1 (what
    rsl-rl needs: it stores step t's observations after step t + 1) without a copy of the
    [E, P, 6] cloud after every replay; 1 keeps one graph and copies the cloud (half the graph memory)."""
    compile_stages: bool | None | tuple = None
    """Run the step's torch stages (actions, physics checks, reward + bookkeeping + resets, policy
    observation) through ``torch.compile``, which fuses their ~170 small elementwise ops into a few
    kernels; the Warp and Newton calls between them are unchanged. None (default): on for CUDA
    devices where Triton is installed, off on the CPU. Same math: a failed compile warns and runs
    the stage eagerly. The first env of a process compiles them (seconds to tens of seconds;
    inductor caches the kernels on disk for later runs). A tuple of stage names (of
    ``AffordEnv.STAGES``) compiles only those."""
    cloud: object = None
    """Point-cloud options (``warp_afford.clouds.CloudCfg``); None gives the defaults."""
    contact_source: str = "physics"
    """Contacts for the contact buffer: 'physics' (MuJoCo's robot-part contacts with force above
    ``contact_force_threshold``), 'proxy' (the authors' hand-tip-near-moving-part proxy) or 'none'."""
    contact_capacity: int = 8
    """Contacts kept per env per step."""
    contact_force_threshold: float = 0.5
    """[N] minimum normal-force magnitude of a real contact (MuJoCo also reports zero-force margin contacts)."""


class AffordEnv(VecEnv):
    """Franka + articulated object environments (RLAfford tasks) stepped by MuJoCo Warp."""

    STAGES = ("apply_actions", "check_physics", "reward_and_reset", "policy_obs")
    """The torch stages of the step (``_stage(name)`` runs ``_<name>``; ``EnvCfg.compile_stages``)."""

    def __init__(self, task: Task, objects: list, num_envs: int, device: str, seed: int = 0, cfg: EnvCfg | None = None):
        self.cfg = cfg or EnvCfg()
        self._split_graph()  # checks EnvCfg.step_graph before the scene is built
        self.task = task
        self.device = torch.device(device)
        self.wp_device = wp.get_device(str(device))
        self.seed = seed
        self.num_envs = num_envs
        self.max_episode_length = task.episode_length
        self.scene: Scene = build_scene(objects, num_envs, self.wp_device, self.cfg.scene)
        sc = self.scene
        self.model = sc.model
        self.solver = sc.solver
        self.state = self.model.state()
        self.control = self.model.control()
        self.num_objects = len(objects)
        r = sc.robot
        self.num_actions = r.num_dof
        self.num_pd = r.num_pd
        E, dev = num_envs, self.device
        self.generator = torch.Generator(device=dev)
        self.generator.manual_seed(seed)

        # Zero-copy views of Newton's arrays, [E, per-world].
        self._q = wp.to_torch(self.state.joint_q).view(E, sc.coords_per_world)
        self._qd = wp.to_torch(self.state.joint_qd).view(E, sc.dofs_per_world)
        self._body_q = wp.to_torch(self.state.body_q).view(E, sc.bodies_per_world, 7)
        self._target_q = wp.to_torch(self.control.joint_target_q).view(E, sc.dofs_per_world)
        self._joint_f = wp.to_torch(self.control.joint_f).view(E, sc.dofs_per_world)
        import newton

        if self.cfg.contact_source not in ("physics", "proxy", "none"):
            raise ValueError(f"Unknown contact_source {self.cfg.contact_source!r}; use 'physics', 'proxy' or 'none'")
        kinds = self.solver.ObservableKind
        self.contacts = None
        if self.cfg.contact_source == "physics":
            self.contacts = newton.Contacts(self.solver.get_max_contact_count(), 0, device=self.wp_device)
        # One observables container per substep: the overflow bitmask is per step, so OR them all;
        # the last substep also exports contacts and their forces.
        self._observables = []
        for i in range(self.cfg.substeps):
            want = {kinds.OVERFLOW}
            if self.contacts is not None and i == self.cfg.substeps - 1:
                want.add(kinds.CONTACT_F)
            self._observables.append(self.solver.observables(want, contacts=self.contacts if kinds.CONTACT_F in want else None))
        self._overflows = [wp.to_torch(o.overflow) for o in self._observables]
        self._capacity_bits, self._iteration_bits = _overflow_masks()

        # Constants on device.
        f32 = dict(dtype=torch.float32, device=dev)
        self.object_id = torch.as_tensor(sc.world_object, dtype=torch.long, device=dev)
        """int64 [E]: object id of each env."""
        self.object_id32 = self.object_id.to(torch.int32)
        self.mount_world = torch.as_tensor(sc.mount_pos_world, **f32)
        """float32 [E, 3]: robot mount (origin of the robot frame) in the world frame."""
        self.mount_pose_world = torch.cat([self.mount_world, torch.tensor([0.0, 0.0, 0.0, 1.0], **f32).expand(E, 4)], 1)
        """float32 [E, 7]: robot frame pose in the world (translation only)."""
        self.dof_lower = torch.as_tensor(r.dof_lower, **f32)
        self.dof_upper = torch.as_tensor(r.dof_upper, **f32)
        self.q_robot_start = torch.as_tensor(r.q_start, **f32)
        lim = torch.as_tensor(sc.part_q_limits, **f32)[self.object_id]
        self.part_q_lower, self.part_q_upper = lim[:, 0], lim[:, 1]
        self.part_q_start = task.start_q(self.part_q_lower, self.part_q_upper)
        handles, fronts = [], []
        for o in objects:
            handles.append(o.handle_center_p if o.handle_center_p is not None else o.moving.surface_mesh().bounds.mean(0))
            R0 = quat_to_matrix(o.part_pose_o[3:7])
            fronts.append(R0.T @ np.array([-1.0, 0.0, 0.0]))
        self.handle_part = torch.as_tensor(np.array(handles), **f32)[self.object_id]
        """float32 [E, 3]: handle centre in the part frame."""
        self.front_part = torch.as_tensor(np.array(fronts), **f32)[self.object_id]
        """float32 [E, 3]: outward front normal of the part in the part frame."""
        self.hand_tip_link7 = torch.tensor(HAND_TIP_IN_LINK7, **f32)
        self.hand_quat_link7 = torch.tensor(HAND_QUAT_IN_LINK7, **f32)
        self._z_axis = torch.tensor([0.0, 0.0, 1.0], **f32).expand(E, 3)  # built once: no per-step host copy
        # Device index tensors (a Python-list index would copy host -> device every step).
        self._object_bodies = torch.tensor([sc.base_body_local, sc.part_body_local], dtype=torch.long, device=dev)
        self._finger_bodies = torch.tensor(list(r.finger_bodies), dtype=torch.long, device=dev)
        self._arts_per_world = self.model.articulation_count // E
        self._shape_role = torch.as_tensor(sc.shape_role, dtype=torch.int32, device=dev)
        self._world_part_body = (
            torch.arange(E, dtype=torch.int32, device=dev) * sc.bodies_per_world + sc.part_body_local
        )
        self.contacts_part = None
        """Contacts of the last step (see ``_extract_contacts``), or None."""

        # Buffers.
        self.targets = torch.zeros(E, self.num_pd, **f32)
        """float32 [E, num_pd]: accumulated joint-position targets of the PD joints."""
        self.prev_actions = torch.zeros(E, self.num_actions, **f32)
        self.episode_length_buf = torch.zeros(E, dtype=torch.long, device=dev)
        self.success_any = torch.zeros(E, dtype=torch.bool, device=dev)
        """bool [E]: the success criterion held at some step of the current episode."""
        self.episode_return = torch.zeros(E, **f32)
        self.num_nonfinite_resets = torch.zeros((), dtype=torch.long, device=dev)
        self.num_overflow_resets = torch.zeros((), dtype=torch.long, device=dev)
        self.num_solver_limit_steps = torch.zeros((), dtype=torch.long, device=dev)
        """Env-steps whose solver hit its (line-search) iteration limit: logged, not a reset."""
        self._world_mask = torch.zeros(E + 1, dtype=torch.bool, device=dev)
        self._world_mask_wp = wp.from_torch(self._world_mask)
        self._reset_uniform = torch.zeros(E, self.num_actions, **f32)
        """float32 [E, A]: U(0, 1) draws for the next reset's joint noise (drawn before each step)."""
        self._art_mask = torch.zeros(self.model.articulation_count, dtype=torch.bool, device=dev)
        self._art_mask_wp = wp.from_torch(self._art_mask)
        """bool [E * articulations per world]: the articulations whose world is reset this step."""
        self._stages: dict = {}
        cs = self.cfg.compile_stages
        self._compile_stages = _stage_set(cs if isinstance(cs, (tuple, list, set, frozenset)) else
                                          _want_compile(cs, self.device))
        self._graph = None
        self._capturing = False
        self._step_graph = None
        self._step_graph_key = None
        self._step_graph_io = None
        self.num_step_graph_captures = 0
        """How many times the whole-step graph was (re)captured (a hook or flag changed)."""
        self._profile = None
        self._succ_window = torch.zeros((), **f32)
        self._done_window = torch.zeros((), **f32)
        # Object families (ObjectSpec.variant, e.g. 'drawer' / 'drawer_with_door'): with more than
        # one, the success window is also kept per family, so a run that solves one family and not
        # the other shows it in its curves.
        fams = [o.family or "object" for o in objects]
        self.object_families = sorted(set(fams))
        """Names of the object families of this env's objects (sorted)."""
        fam_of_obj = torch.tensor([self.object_families.index(f) for f in fams], dtype=torch.long, device=dev)
        F = len(self.object_families) if len(self.object_families) > 1 else 0
        self._family_mask = fam_of_obj[self.object_id][None, :] == torch.arange(F, device=dev)[:, None]
        """bool [F, E]: env e holds an object of family f (F = 0 with one family: nothing extra logged)."""
        self._succ_window_f = torch.zeros(F, **f32)
        self._done_window_f = torch.zeros(F, **f32)
        self._family_log_keys = [f"Episode/success_rate_{name}" for name in self.object_families[:F]]
        self._reward_log_keys = [f"Reward/{name}" for name in (*self.task.REWARD_TERMS, "extra")]
        """Log keys of the reward's terms: the task's, then the extra reward (the learning code's MPR)."""
        self.extras: dict = {}

        from .clouds import PointClouds  # after the scene: needs objects and device

        self.clouds = PointClouds(self, self.cfg.cloud)
        self.affordance = torch.zeros(E, self.clouds.num_object_points, **f32)
        """float32 [E, N]: per-point affordance of each env's object cloud (filled by the learning code)."""
        self.mpo_robot = torch.zeros(E, 3, **f32)
        """float32 [E, 3]: max-affordance point in the robot frame (filled by the learning code)."""
        self.use_mpo = False
        """Append the max-affordance point (robot frame) to the policy observation."""
        self.extra_obs = None
        """Optional float32 [E, X] appended to the policy observation (e.g. the multitask one-hot)."""
        self.extra_reward = None
        """Optional callable(env) -> float32 [E] added to the task reward (the learning code's MPR)."""
        self.step_hooks = []
        """Callables(env) run after physics, before rewards (e.g. contact-buffer insertion)."""
        self.points_hooks = []
        """Callables(env, points [E, P, 6]) run on every new observation cloud (e.g. per-step CP inference)."""
        self.graph_state_objects = []
        """Objects (with state_dict/load_state_dict) that hooks change: snapshotted while a step graph is verified."""
        self.step_graph_verify_diff = None

        self.reset()

    # ------------------------------------------------------------------------------------------
    # The data path of one env step.
    # ------------------------------------------------------------------------------------------
    def step(self, actions: torch.Tensor):
        """One control step of every env: (obs TensorDict, rewards [E], dones int64 [E], extras).

        With the CUDA step graph and ``step_graph_buffers=2`` the returned ``obs["points"]`` is one
        of the graph's two output buffers: valid until the step after next (clone it to keep it
        longer); every other output is a fresh copy."""
        _check_torch_stream(self.device)
        self._draw_reset_noise()  # outside the graph: the torch generator advances on the host
        if self._step_graph_enabled():
            return self._step_graphed(actions)
        return self._step_impl(actions)

    def _split_graph(self) -> bool:
        """Whether the step graph is the post-physics part only (``EnvCfg.step_graph == "split"``)."""
        mode = self.cfg.step_graph
        if mode not in (True, False, "split"):
            raise ValueError(f"EnvCfg.step_graph must be True, False or 'split', got {mode!r}")
        return mode == "split"

    def _step_impl(self, actions: torch.Tensor):
        """The step itself. Every persistent tensor is updated in place (a captured CUDA graph reads
        and writes the same addresses on every replay); nothing here reads host-side state that
        changes from step to step. ``_stage(name)`` is the torch stage ``_name`` (compiled on CUDA,
        see ``EnvCfg.compile_stages``); everything else is a Warp / Newton launch."""
        self._mark("start")
        self._pre_physics(actions)
        return self._post_physics()

    def _pre_physics(self, actions: torch.Tensor):
        """Steps 1-2 of the env step (outside the split step graph's part)."""
        # 1. actions -> accumulated joint targets (clamped to limits) and finger efforts.
        self._stage("apply_actions")(actions)
        self._mark("actions")

        # 2. physics: substeps of MuJoCo Warp (a CUDA graph on GPU; inside the step graph, captured with it).
        if self._capturing:
            self._substeps()
        else:
            self._simulate()
        self._mark("physics")

    def _post_physics(self):
        """Steps 3-7 of the env step: everything after the physics (the split step graph's part)."""
        # 3. detect non-finite or exploded physics and capacity overflow, on device (broken envs
        #    are made finite here and reset below).
        bad_physics, overflow, broken, solver_limit = self._stage("check_physics")()

        # 4. robot-part contacts in the part frame (-> the learning code's contact buffer).
        self.contacts_part = self._extract_contacts(broken)
        self._mark("checks+contacts")
        for hook in self.step_hooks:
            hook(self)
        self._mark("hooks (buffer, MPO)")

        # 5. task reward and success, 6. episode bookkeeping and resets of finished or broken envs.
        extra = self.extra_reward(self) if self.extra_reward is not None else None
        rewards, dones, success_any, finished_success, terms = self._stage("reward_and_reset")(bad_physics, overflow,
                                                                                               broken, extra)
        log = self._count_steps(bad_physics, overflow, broken, solver_limit, dones, finished_success, terms)
        self._reset_physics()  # the reset worlds' solver warm start and body poses (Newton)
        self.extras = {
            "time_outs": dones,  # time-out or broken: the value of the last state bootstraps
            "success": success_any,
            "episode_done": dones,
            "object_id": self.object_id,
            "broken": broken,  # reset for broken physics: not a finished episode, its transition must not train
            "log": log,
        }
        self._mark("reward+resets")

        # 7. observations (point clouds + robot state; ray-cast clouds sample afresh every step).
        if self.clouds.raycast is not None:
            self.clouds.raycast.advance()
        obs = self.get_observations()
        self._mark("observations")
        return obs, rewards, dones.to(torch.long), self.extras

    # Torch stages of the step (pure torch on device tensors: torch.compile fuses each into a few kernels).
    def _stage(self, name: str):
        """The torch stage ``_<name>``: compiled (``EnvCfg.compile_stages``) or the plain method."""
        fn = self._stages.get(name)
        if fn is None:
            fn = getattr(self, "_" + name)
            if name in self._compile_stages:
                fn = _CompiledStage(fn, name)
            self._stages[name] = fn
        return fn

    def set_compile_stages(self, on):
        """Switch the compiled torch stages on or off, or compile only the named ones (a tuple of
        ``STAGES`` names); the next step recaptures its graph."""
        self._compile_stages = _stage_set(on)
        self._stages.clear()
        self.invalidate_step_graph()

    @property
    def compiled_stages(self) -> list:
        """Names of the torch stages that currently run compiled."""
        return [k for k, v in self._stages.items() if isinstance(v, _CompiledStage) and v.compiled is not None]

    def _check_physics(self):
        """(bad_physics, overflow, broken, solver_limit) bool [E]; broken envs' state is made finite
        in place. (Per-env only: the counters over envs are summed in ``_count_steps``.)"""
        bad_physics = ~(torch.isfinite(self._q).all(1) & torch.isfinite(self._qd).all(1)) | (
            self._qd.abs().amax(1) > self.cfg.max_joint_speed
        )
        overflow_bits = self._or_bits(self._overflows)  # int32 [E], OR over the substeps
        overflow = (overflow_bits & self._capacity_bits) != 0  # capacity exceeded: contacts/constraints lost
        solver_limit = (overflow_bits & self._iteration_bits) != 0
        broken = bad_physics | overflow
        self._sanitize(broken)
        return bad_physics, overflow, broken, solver_limit

    def _reward_and_reset(self, bad_physics, overflow, broken, extra):
        """Reward [E], dones bool [E], success_any bool [E] (before the resets), the success of
        the episodes that finished this step bool [E] and the reward's terms float32 [T, E] (the
        task's ``REWARD_TERMS``, then the extra reward if any); resets the torch-side state of the
        done envs (``_reset_state``)."""
        view = self._task_view()
        terms = self.task.reward_terms(view)
        rewards = self.task.reward(view, terms)
        if extra is not None:
            rewards = rewards + extra
            terms = (*terms, extra)
        terms = torch.stack(terms)
        success = self.task.success(view) & ~broken
        self.success_any |= success
        rewards = torch.where(broken, torch.zeros_like(rewards), rewards)
        self.episode_return += rewards
        self.episode_length_buf += 1
        time_out = self.episode_length_buf >= self.max_episode_length
        dones = time_out | broken
        success_any = self.success_any.clone()
        finished_success = success_any & dones
        self._reset_state(dones)
        return rewards, dones, success_any, finished_success, terms

    def _count_steps(self, bad_physics, overflow, broken, solver_limit, dones, finished_success, terms) -> dict:
        """The counters summed over envs (this step included), and the log dict. Plain torch,
        outside the compiled stages, which keeps those per-env elementwise work: a Triton reduction
        took 481 us per step in the reward + resets segment at 4092 envs (H100, session 8), where
        ATen's sums take microseconds."""
        self.num_solver_limit_steps += solver_limit.sum()
        self.num_nonfinite_resets += bad_physics.sum()
        self.num_overflow_resets += overflow.sum()
        # Success of the episodes finished since reset_log_window() (the runner calls it per
        # iteration); a per-step ratio would be diluted by the steps where no episode ends. An
        # episode cut short by broken physics is not a finished one.
        ok = ~broken
        succ_ok, done_ok = finished_success & ok, dones & ok
        self._succ_window += succ_ok.sum()
        self._done_window += done_ok.sum()
        log = {
            "success_rate": self._succ_window / self._done_window.clamp(min=1.0),
            "nonfinite_resets": self.num_nonfinite_resets.float(),
            "overflow_resets": self.num_overflow_resets.float(),
            "solver_limit_steps": self.num_solver_limit_steps.float(),
        }
        # Each reward term's mean over this step's envs (broken ones left out; rsl-rl's logger
        # averages the steps of an iteration): what the policy is paid for, term by term.
        term_mean = (terms * ok).sum(1) / ok.sum().clamp(min=1)
        log.update(zip(self._reward_log_keys[: terms.shape[0]], term_mean.unbind()))
        if self._family_log_keys:  # per family: the same window over the envs of each family
            self._succ_window_f += (self._family_mask & succ_ok).sum(1)
            self._done_window_f += (self._family_mask & done_ok).sum(1)
            rate_f = self._succ_window_f / self._done_window_f.clamp(min=1.0)
            log.update(zip(self._family_log_keys, rate_f.unbind()))
        return log

    def _apply_actions(self, actions: torch.Tensor):
        """Actions [E, A] in [-1, 1] -> accumulated PD joint targets (clamped to the joint limits)
        and finger efforts, written in place into the Newton control; NaN actions count as 0."""
        cfg = self.cfg
        a = torch.clamp(actions.to(self.device, torch.float32), -1.0, 1.0)
        a = torch.nan_to_num(a, nan=0.0)
        self.targets.copy_(torch.clamp(
            self.targets + a[:, : self.num_pd] * (cfg.dt * cfg.action_scale),
            self.dof_lower[: self.num_pd], self.dof_upper[: self.num_pd],
        ))
        self._target_q[:, : self.num_pd] = self.targets
        self._joint_f[:, self.num_pd : self.num_actions] = a[:, self.num_pd :] * cfg.scene.robot.finger_effort
        self.prev_actions.copy_(a)

    # ------------------------------------------------------------------------------------------
    # The whole step as one CUDA graph.
    # ------------------------------------------------------------------------------------------
    def _draw_reset_noise(self):
        """U(0, 1) draws for this step's resets (host-side generator: never inside the graph)."""
        torch.rand(self._reset_uniform.shape, generator=self.generator, device=self.device, out=self._reset_uniform)

    def _step_graph_enabled(self) -> bool:
        return bool(self.cfg.step_graph) and self.wp_device.is_cuda and self._profile is None

    def _graph_key(self) -> tuple:
        """What the captured step depends on besides device memory; a change triggers a recapture."""
        xo = self.extra_obs
        return (self._split_graph(), self.use_mpo, id(self.extra_reward),
                None if xo is None else (xo.data_ptr(), tuple(xo.shape)),
                tuple(id(h) for h in self.step_hooks), tuple(id(h) for h in self.points_hooks))

    def invalidate_step_graph(self):
        """Recapture the step graph at the next step (call after changing what a hook does)."""
        self._step_graph = None

    def _step_graphed(self, actions: torch.Tensor):
        key = self._graph_key()
        if self._step_graph is None or self._step_graph_key != key:
            return self._capture_step(actions, key)
        io = self._step_graph_io
        if io["split"]:  # actions and physics as in an eager step, then the post-physics graph
            self._pre_physics(actions)
        else:
            io["actions"].copy_(actions)
        j = io["next"]
        self._step_graph[j].replay()
        io["next"] = (j + 1) % len(self._step_graph)
        return self._detach_outputs(io["outs"][j], keep_points=len(self._step_graph) > 1, pack=io["packs"][j])

    @staticmethod
    def _small_outputs(out) -> list:
        """The tensors of a step's outputs that :meth:`_detach_outputs` copies, except the cloud."""
        obs, rewards, dones, extras = out
        ts = [v for k, v in obs.items() if k != "points"] + [rewards, dones]
        ts += [v for k, v in extras.items() if torch.is_tensor(v) and k not in ("object_id", "log")]
        return ts + list(extras["log"].values())

    def _detach_outputs(self, out, keep_points: bool = False, pack: PackedOutputs | None = None):
        """Copies of a step's outputs (a graph overwrites its own outputs at its next replay, and
        rsl-rl keeps the observations of step t until after step t+1). ``keep_points``: the cloud
        is returned as is (double-buffered graphs: its buffer is next written two steps later).
        ``pack``: the graph's :class:`PackedOutputs` of :meth:`_small_outputs`, written by the
        replay: one clone per dtype instead of one per tensor. Aliases stay aliases."""
        obs, rewards, dones, extras = out
        copies = pack.copies() if pack is not None else {}

        def dup(t: torch.Tensor) -> torch.Tensor:
            if id(t) not in copies:  # only without a pack (the pack holds every small output)
                copies[id(t)] = t.clone()
            return copies[id(t)]

        ex = {k: (dup(v) if torch.is_tensor(v) and k != "object_id" else v) for k, v in extras.items() if k != "log"}
        ex["log"] = {k: dup(v) for k, v in extras["log"].items()}
        self.extras = ex
        obs = TensorDict({k: ((v if keep_points else v.clone()) if k == "points" else dup(v)) for k, v in obs.items()},
                         batch_size=obs.batch_size, device=obs.device)
        return obs, dup(rewards), dup(dones), ex

    def _snapshot(self) -> list:
        return [self.state_dict()] + [o.state_dict() for o in self.graph_state_objects]

    def _restore(self, snap: list):
        self.load_state_dict(snap[0])
        for o, d in zip(self.graph_state_objects, snap[1:]):
            o.load_state_dict(d)

    def _capture(self, fn, stream):
        """``(torch CUDA graph, Warp capture record, fn())`` of one capture of ``fn`` on ``stream``:
        torch drives the capture and Warp / Newton launch into it through an external Warp capture
        (so MuJoCo Warp's conditional solver loops become graph nodes). Nothing executes. The Warp
        record owns the memory Warp allocated inside the capture: keep it as long as the graph."""
        from .kernels import _util as U

        graph = torch.cuda.CUDAGraph()
        self._capturing = True
        try:
            with torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
                wps = U.wp_stream(self.device)  # the capture stream's Warp wrapper, the one the kernels launch on
                wp.capture_begin(stream=wps, external=True)
                try:
                    with wp.ScopedStream(wps, sync_enter=False, sync_exit=False):
                        out = fn()
                finally:
                    wp_graph = wp.capture_end(stream=wps)
        finally:
            self._capturing = False
        return graph, wp_graph, out

    def _capture_step(self, actions: torch.Tensor, key: tuple):
        """Capture ``_step_impl`` in a CUDA graph and verify it against an eager step.

        From one snapshot of the state (env + ``graph_state_objects``): an eager step gives the
        reference outputs (and loads every module on the device); the state is restored; the step
        is captured once per output buffer (``step_graph_buffers``, :meth:`_capture`) and each graph
        is replayed once from the snapshot. With
        ``step_graph="split"`` only ``_post_physics`` is captured; the actions stage and the physics
        graph run before each replay.
        Outputs within ``step_graph_atol`` of the eager ones (and equal dones) enable the graphs;
        otherwise, or if the capture fails, a warning is printed and the env steps eagerly (same
        results, only slower).
        """
        import warnings

        dev = self.device
        with torch.inference_mode(False):  # a normal tensor: later replays may run outside inference mode
            a_static = torch.zeros(actions.shape, dtype=torch.float32, device=dev)
        a_static.copy_(actions)
        snap = self._snapshot()
        ref = self._detach_outputs(self._step_impl(a_static))
        self._restore(snap)
        split = self._split_graph()
        n = int(self.cfg.step_graph_buffers)
        if n not in (1, 2):
            raise ValueError(f"step_graph_buffers must be 1 or 2, got {n}")
        graphs, outs, wp_graphs, packs = [], [], [], []
        stream = torch.cuda.Stream(device=dev)
        stream.wait_stream(torch.cuda.current_stream(dev))
        try:
            step = self._post_physics if split else (lambda: self._step_impl(a_static))

            def step_and_pack():
                out = step()
                pack = PackedOutputs(self._small_outputs(out))
                pack.write()  # the graph gathers its small outputs: one clone per dtype after a replay
                return out, pack

            for _ in range(n):  # nothing executes during a capture: the state stays the snapshot
                graph, wp_graph, (out, pack) = self._capture(step_and_pack, stream)
                graphs.append(graph)
                wp_graphs.append(wp_graph)
                outs.append(out)
                packs.append(pack)
        except Exception as exc:
            warnings.warn(f"CUDA graph capture of the env step failed ({exc!r}); stepping eagerly "
                          "(same results, slower; pass step_graph=False to silence)", stacklevel=3)
            self.cfg.step_graph = False
            self._restore(snap)
            return self._step_impl(actions)
        # Verify every graph against the eager step from the same state; the last one's replay is this step.
        diff = 0.0
        for j, graph in enumerate(graphs):
            if j:
                self._restore(snap)
            if split:
                self._pre_physics(a_static)
            graph.replay()
            res = self._detach_outputs(outs[j], keep_points=n > 1, pack=packs[j])
            d = max(float((res[0][k] - ref[0][k]).abs().max()) for k in ref[0].keys())
            d = max([d, float((res[1] - ref[1]).abs().max())]
                    + [float((res[3]["log"][k] - v).abs().max()) for k, v in ref[3]["log"].items()])
            same_dones = bool(torch.equal(res[2], ref[2]) and torch.equal(res[3]["success"], ref[3]["success"]))
            diff = max(diff, d)
            if not (d <= self.cfg.step_graph_atol and same_dones):
                warnings.warn(f"The captured env step differs from the eager one (max |diff| {d:.3g}, dones and "
                              f"success equal: {same_dones}); stepping eagerly (pass step_graph=False to silence)",
                              stacklevel=3)
                self.cfg.step_graph = False
                self._restore(snap)
                return self._step_impl(actions)
        self._step_graph, self._step_graph_key = graphs, key
        self._step_graph_io = {"actions": a_static, "outs": outs, "packs": packs, "warp_graphs": wp_graphs,
                               "stream": stream, "next": 0, "split": split}
        # graph n - 1 made this step: graph 0 makes the next
        self.num_step_graph_captures += 1
        self.step_graph_verify_diff = diff
        """Largest |graph - eager| output difference seen at the last capture."""
        return res

    # ------------------------------------------------------------------------------------------
    def enable_profile(self, on: bool = True):
        """Time the stages of step() (CUDA events on GPU: no host sync until ``profile_report``)."""
        from .timing import StageTimer

        self._profile = StageTimer(self.device) if on else None

    def _mark(self, name: str):
        if self._profile is not None:
            self._profile.mark(name)

    def profile_report(self) -> dict:
        """Mean milliseconds per step of each stage since ``enable_profile``; resets the record."""
        if self._profile is None:
            return {}
        timer = self._profile
        self.enable_profile()
        totals = timer.totals()
        totals.pop("start", None)  # the gaps between steps
        steps = max(timer.count("start"), 1)
        return {k: v / steps for k, v in totals.items()}

    @staticmethod
    def _or_bits(arrays) -> torch.Tensor:
        out = arrays[0].clone()
        for a in arrays[1:]:
            out |= a
        return out

    def reset_log_window(self):
        self._succ_window.zero_()
        self._done_window.zero_()
        self._succ_window_f.zero_()
        self._done_window_f.zero_()

    # ------------------------------------------------------------------------------------------
    def _substeps(self):
        dt = self.cfg.dt / self.cfg.substeps
        for obs in self._observables:
            self.solver.step(self.state, self.state, self.control, self.contacts, dt, observables=obs)

    def _simulate(self):
        substeps = self._substeps
        if self.wp_device.is_cuda and self.cfg.use_cuda_graph:
            if self._graph is None:
                substeps()  # this step runs eagerly (and loads the modules); the capture only records
                try:
                    with wp.ScopedCapture(device=self.wp_device) as cap:
                        substeps()
                    self._graph = cap.graph
                except Exception as exc:  # same results without the graph, only slower: say so loudly
                    import warnings

                    warnings.warn(f"CUDA graph capture of the physics step failed ({exc!r}); stepping without a "
                                  "graph (pass use_cuda_graph=False to silence)")
                    self.cfg.use_cuda_graph = False
                return
            wp.capture_launch(self._graph)
        else:
            substeps()

    def _extract_contacts(self, broken: torch.Tensor) -> dict | None:
        """Contacts of this step: dict of points [E, C, 3] (part frame), valid [E, C], object_ids [E, C]."""
        from .kernels import extract_contacts, proxy_contacts

        cfg = self.cfg
        if cfg.contact_source == "none":
            return None
        if cfg.contact_source == "physics":
            out = extract_contacts(
                self.contacts, self._shape_role, self.model.shape_body, self.model.shape_world, self.state.body_q,
                self._world_part_body, self.object_id32, capacity=cfg.contact_capacity,
                contact_force=self._observables[-1].contact_f, force_threshold=cfg.contact_force_threshold,
            )
        else:
            # Base points moved far away so that only moving-part points count as "near the part".
            part_only = torch.where(self.clouds.object_part_mask[..., None], self.clouds.object_points, 1.0e3)
            out = proxy_contacts(self.hand_tip_world, self.part_pose_world, self.part_qd, self.object_id32, part_only)
        out["valid"] = out["valid"] & ~broken[:, None]
        return out

    def _sanitize(self, broken: torch.Tensor):
        """Make broken envs' state finite now (they are reset at the end of this step)."""
        b = broken[:, None]
        self._q.copy_(torch.where(b, torch.nan_to_num(self._q, 0.0, 0.0, 0.0), self._q))
        self._qd.copy_(torch.where(b, torch.zeros_like(self._qd), self._qd))
        self._body_q.copy_(torch.where(broken[:, None, None], torch.nan_to_num(self._body_q, 0.0, 0.0, 0.0), self._body_q))

    # ------------------------------------------------------------------------------------------
    @property
    def part_q(self) -> torch.Tensor:
        """float32 [E]: object joint value."""
        return self._q[:, self.scene.part_dof_local]

    @property
    def part_qd(self) -> torch.Tensor:
        return self._qd[:, self.scene.part_dof_local]

    @property
    def robot_q(self) -> torch.Tensor:
        return self._q[:, : self.num_actions]

    @property
    def part_pose_world(self) -> torch.Tensor:
        """float32 [E, 7]: moving-part pose (px, py, pz, qx, qy, qz, qw)."""
        return self._body_q[:, self.scene.part_body_local]

    @property
    def object_poses_world(self) -> torch.Tensor:
        """float32 [E, 2, 7]: poses of the object's base and moving part."""
        return self._body_q.index_select(1, self._object_bodies)

    @property
    def hand_pose_world(self) -> torch.Tensor:
        """float32 [E, 7]: pose of link7 (which carries the hand)."""
        return self._body_q[:, self.scene.robot.hand_body]

    @property
    def finger_pose_world(self) -> torch.Tensor:
        """float32 [E, 2, 7]: left and right finger poses."""
        return self._body_q.index_select(1, self._finger_bodies)

    @property
    def hand_tip_world(self) -> torch.Tensor:
        """float32 [E, 3]: grasp centre between the fingertips."""
        return tmath.transform_point(self.hand_pose_world, self.hand_tip_link7.expand(self.num_envs, 3))

    def _task_view(self) -> TaskView:
        hand = self.hand_pose_world
        part = self.part_pose_world
        hand_axis = tmath.quat_rotate(hand[:, 3:7], self._z_axis)
        return TaskView(
            part_q=self.part_q,
            part_qd=self.part_qd,
            part_q_start=self.part_q_start,
            part_q_lower=self.part_q_lower,
            part_q_upper=self.part_q_upper,
            hand_tip_world=self.hand_tip_world,
            hand_axis_world=hand_axis,
            handle_world=tmath.transform_point(part, self.handle_part),
            part_front_world=tmath.quat_rotate(part[:, 3:7], self.front_part),
        )

    # ------------------------------------------------------------------------------------------
    def _reset_envs(self, mask: torch.Tensor):
        """Reset the envs in ``mask`` (bool [E]) to their start state, on device."""
        self._reset_state(mask)
        self._reset_physics()

    def _reset_state(self, mask: torch.Tensor):
        """Torch half of a reset: joint state, targets and episode buffers of the envs in ``mask``,
        and the world / articulation masks that ``_reset_physics`` hands to Newton."""
        E = self.num_envs
        m = mask[:, None]
        noise = (self._reset_uniform * 2 - 1) * self.cfg.reset_noise  # drawn by _draw_reset_noise
        off = 2 if self.cfg.scene.robot.slider_base else 0
        noise[:, :off] = 0.0
        noise[:, self.num_pd :] = 0.0
        q_robot = torch.clamp(self.q_robot_start + noise, self.dof_lower, self.dof_upper)
        new_q = self._q.clone()
        new_q[:, : self.num_actions] = q_robot
        new_q[:, self.scene.part_dof_local] = self.part_q_start
        self._q.copy_(torch.where(m, new_q, self._q))
        self._qd.copy_(torch.where(m, torch.zeros_like(self._qd), self._qd))
        # Targets reset with the episode (the public RLAfford code forgets to).
        self.targets.copy_(torch.where(m, q_robot[:, : self.num_pd], self.targets))
        self._target_q[:, : self.num_pd] = self.targets
        self._target_q[:, self.scene.part_dof_local] = self.part_q_start
        self._joint_f.copy_(torch.where(m, torch.zeros_like(self._joint_f), self._joint_f))
        self.prev_actions.masked_fill_(m, 0.0)
        self.episode_length_buf.masked_fill_(mask, 0)
        self.success_any &= ~mask
        self.episode_return.masked_fill_(mask, 0.0)
        self._world_mask[:E] = mask
        self._art_mask.copy_(mask.repeat_interleave(self._arts_per_world))

    def _reset_physics(self):
        """Newton half of a reset: clear MuJoCo's warm start etc. of the masked worlds and refresh
        their body poses by forward kinematics."""
        import newton

        self.solver.reset(self.state, world_mask=self._world_mask_wp, flags=0)
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state, mask=self._art_mask_wp)

    def reset(self):
        """Reset every env; returns the observations."""
        _check_torch_stream(self.device)
        self._draw_reset_noise()
        self._reset_envs(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self.get_observations()

    # ------------------------------------------------------------------------------------------
    def get_observations(self) -> TensorDict:
        """TensorDict: ``policy`` float32 [E, S] robot state; ``points`` float32 [E, P, 6] clouds."""
        points = self.clouds.compute(self)
        for hook in self.points_hooks:  # may refresh the affordance channel and mpo_robot (in place)
            hook(self, points)
        policy = self._stage("policy_obs")()
        return TensorDict({"policy": policy, "points": points}, batch_size=[self.num_envs], device=self.device)

    def policy_obs_slices(self) -> dict:
        """Name -> slice of the ``policy`` observation's columns (``mpo``, ``object_joint`` and
        ``extra`` only where present): read off :meth:`_policy_obs_parts`, the list that
        :meth:`_policy_obs` concatenates."""
        with torch.no_grad():
            parts = self._policy_obs_parts()
        out, at = {}, 0
        for name, t in parts:
            out[name] = slice(at, at + int(t.shape[1]))
            at += int(t.shape[1])
        return out

    def _policy_obs_parts(self) -> list:
        """(name, float32 [E, n]) pairs of the ``policy`` observation, in order: joints (normalised
        to [-1, 1]), scaled joint speeds, hand tip (robot frame), hand orientation, previous action
        [, MPO (robot frame)] [, object joint position and speed] [, extra]."""
        q = self.robot_q
        q_norm = 2.0 * (q - self.dof_lower) / (self.dof_upper - self.dof_lower) - 1.0
        qd = self._qd[:, : self.num_actions] * self.cfg.qd_obs_scale
        hand = self.hand_pose_world
        tip_robot = self.hand_tip_world - self.mount_world
        parts = [("joint_pos", q_norm), ("joint_vel", qd), ("hand_tip", tip_robot), ("hand_quat", hand[:, 3:7]),
                 ("prev_actions", self.prev_actions)]
        if self.use_mpo:
            parts.append(("mpo", self.mpo_robot))
        if self.cfg.full_obs:
            parts.append(("object_joint", torch.stack([self.part_q, self.part_qd], dim=1)))
        if self.extra_obs is not None:
            parts.append(("extra", self.extra_obs))
        return parts

    def _policy_obs(self) -> torch.Tensor:
        """float32 [E, S]: the parts of :meth:`_policy_obs_parts`, concatenated."""
        return torch.cat([t for _, t in self._policy_obs_parts()], dim=1)

    # Checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The env's full dynamic state (simulation, solver warm start, episode buffers, RNG)."""
        d = {
            "joint_q": self._q.clone(), "joint_qd": self._qd.clone(), "body_q": self._body_q.clone(),
            "target_q": self._target_q.clone(), "joint_f": self._joint_f.clone(),
            "targets": self.targets.clone(), "prev_actions": self.prev_actions.clone(),
            "episode_length_buf": self.episode_length_buf.clone(), "success_any": self.success_any.clone(),
            "episode_return": self.episode_return.clone(),
            "nonfinite_resets": self.num_nonfinite_resets.clone(), "overflow_resets": self.num_overflow_resets.clone(),
            "solver_limit_steps": self.num_solver_limit_steps.clone(),
            "generator": self.generator.get_state(),
            "affordance": self.affordance.clone(), "mpo_robot": self.mpo_robot.clone(),
            "log_window": torch.stack([self._succ_window, self._done_window]).clone(),
            "log_window_families": torch.stack([self._succ_window_f, self._done_window_f]).clone(),
        }
        if self.clouds.raycast is not None:
            d["cloud_step"] = self.clouds.raycast.step.clone()
        data = self.solver.mjw_data
        d["mjw"] = {k: wp.to_torch(getattr(data, k)).clone() for k in ("qacc_warmstart", "act", "qfrc_applied")}
        return d

    def load_state_dict(self, d: dict):
        for name, dst in (("joint_q", self._q), ("joint_qd", self._qd), ("body_q", self._body_q),
                          ("target_q", self._target_q), ("joint_f", self._joint_f)):
            if d[name].shape != dst.shape:
                raise ValueError(f"checkpoint env state {name} has shape {tuple(d[name].shape)}, this env {tuple(dst.shape)}: "
                                 "resume with the same task, objects and num_envs")
            dst.copy_(d[name])
        # In place: a captured step graph keeps reading these addresses.
        self.targets.copy_(d["targets"])
        self.prev_actions.copy_(d["prev_actions"])
        self.episode_length_buf.copy_(d["episode_length_buf"])
        self.success_any.copy_(d["success_any"])
        self.episode_return.copy_(d["episode_return"])
        self.num_nonfinite_resets.copy_(d["nonfinite_resets"])
        self.num_overflow_resets.copy_(d["overflow_resets"])
        self.num_solver_limit_steps.copy_(d.get("solver_limit_steps", torch.zeros((), dtype=torch.long)))
        self.generator.set_state(d["generator"].cpu())
        if "log_window" in d:
            self._succ_window.copy_(d["log_window"][0])
            self._done_window.copy_(d["log_window"][1])
        lwf = d.get("log_window_families")
        if lwf is not None and lwf.shape[1] == self._succ_window_f.shape[0]:
            self._succ_window_f.copy_(lwf[0])
            self._done_window_f.copy_(lwf[1])
        if "cloud_step" in d and self.clouds.raycast is not None:
            self.clouds.raycast.step.copy_(d["cloud_step"])
        self.affordance.copy_(d["affordance"])
        self.mpo_robot.copy_(d["mpo_robot"])
        data = self.solver.mjw_data
        for k, v in d["mjw"].items():
            wp.to_torch(getattr(data, k)).copy_(v)


def _check_torch_stream(device: torch.device) -> None:
    """A clear error when ``step`` / ``reset`` is called under a torch CUDA stream other than the
    legacy default one. Newton and MuJoCo Warp launch on Warp's streams, which are blocking: they
    are ordered with torch's legacy default stream (where the env's torch stages then run) and with
    nothing else, so on a side stream physics and the torch stages would race."""
    if device.type != "cuda":
        return
    handle = torch.cuda.current_stream(device).cuda_stream
    if handle != 0:
        raise RuntimeError(
            f"AffordEnv.step/reset ran under the torch CUDA stream {handle:#x} on {device}, not the default "
            "stream: Newton's launches are ordered only with the default stream. Call it outside "
            "`with torch.cuda.stream(...)` (the env's own CUDA graph already runs on a side stream).")


def _stage_set(on) -> frozenset:
    """The names of the stages to compile: all of ``AffordEnv.STAGES`` (True), none (False), or the
    given names (checked)."""
    if isinstance(on, bool):
        return frozenset(AffordEnv.STAGES) if on else frozenset()
    names = frozenset(on)
    bad = sorted(names - set(AffordEnv.STAGES))
    if bad:
        raise ValueError(f"unknown compile stage(s) {bad}; the stages are {list(AffordEnv.STAGES)}")
    return names


def _want_compile(flag: bool | None, device: torch.device) -> bool:
    """``EnvCfg.compile_stages`` resolved: None -> CUDA with Triton installed."""
    if flag is not None:
        return bool(flag)
    if device.type != "cuda":
        return False
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


class _CompiledStage:
    """A torch stage of the step through ``torch.compile`` (no graph breaks, static shapes).

    The first call compiles (outside any CUDA graph capture: the env's first step runs eagerly);
    if that fails (no C++ compiler or Triton), a warning says so and the plain method runs from
    then on (same math)."""

    def __init__(self, fn, name: str):
        self.fn, self.name = fn, name
        self.compiled = None
        self.failed = False

    def __call__(self, *args):
        if self.failed:
            return self.fn(*args)
        if self.compiled is None:
            self.compiled = torch.compile(self.fn, dynamic=False, fullgraph=True)
        try:  # compile errors (first call, or a recompile: another env, a changed flag) come before any execution
            return self.compiled(*args)
        except Exception as exc:
            import warnings

            warnings.warn(f"torch.compile of the env stage {self.name!r} failed ({type(exc).__name__}: "
                          f"{str(exc)[:200]}); running it eagerly from now on (same math; pass "
                          "compile_stages=False to silence)")
            self.failed = True
            self.compiled = None
            return self.fn(*args)


def _overflow_masks() -> tuple[int, int]:
    """(capacity bits, iteration-limit bits) of SolverMuJoCo's per-world OVERFLOW bitmask.

    Capacity overflows (constraint rows, broad/narrow phase, contact pipeline, nconmax) lose
    contacts or constraints: such an env is reset and counted. Iteration limits (solver / line
    search / CCD / EPA) only mean an unconverged step and are counted for the logs.
    """
    import mujoco_warp as mjw
    from newton.solvers import SolverMuJoCo

    T = mjw.OverflowType
    cap = int(T.NEFC) | int(T.NJMAX_NNZ) | int(T.BROADPHASE) | int(T.NARROWPHASE) | int(T.NVMAX)
    cap |= int(SolverMuJoCo.OverflowBits.CONTACT_PIPELINE) | int(SolverMuJoCo.OverflowBits.SOLVER_NCONMAX)
    it = int(T.ITERATIONS) | int(T.LS_ITERATIONS) | int(T.CCD) | int(T.EPA_HORIZON)
    return cap, it


def apply_overrides(cfg: EnvCfg, overrides: dict) -> EnvCfg:
    """Apply keyword overrides to the env config (nested: ``scene__nconmax=64``, ``robot__finger_effort=10``)."""
    for key, value in overrides.items():
        target = cfg
        path = key.split("__")
        if path[0] == "robot":
            path = ["scene", *path]
        for p in path[:-1]:
            if not hasattr(target, p):
                raise ValueError(f"Unknown env option {key!r}: {p!r} is not a field of {type(target).__name__}")
            target = getattr(target, p)
        if not dataclasses.is_dataclass(target) or path[-1] not in {f.name for f in dataclasses.fields(target)}:
            raise ValueError(
                f"Unknown env option {key!r}; options of {type(target).__name__}: "
                f"{sorted(f.name for f in dataclasses.fields(target))}"
            )
        setattr(target, path[-1], value)
    return cfg
