"""A scripted hand-tip controller: differential IK on the env's own kinematics.

Used by the behaviour tests (a door really opens and closes under a scripted motion) and by
``train/run.py --policy scripted``. It drives the hand tip to world-frame waypoints with a damped
least-squares step on a finite-difference Jacobian from ``newton.eval_fk``, and turns the joint
step into the env's delta-target actions. Runs on any device; each call evaluates FK
``num_pd + 1`` times (fine for tests and demos, not meant for training throughput).
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from . import tmath


class HandTipController:
    def __init__(self, env, damping: float = 0.05, eps: float = 1e-3):
        import newton

        self.env = env
        self.damping = damping
        self.eps = eps
        self._scratch = env.model.state()
        self._q_wp = wp.clone(env.state.joint_q)
        self._q = wp.to_torch(self._q_wp).view(env.num_envs, -1)
        self._body_q = wp.to_torch(self._scratch.body_q).view(env.num_envs, env.scene.bodies_per_world, 7)
        self._newton = newton

    def _tip(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        env = self.env
        self._q.copy_(q)
        self._newton.eval_fk(env.model, self._q_wp, env.state.joint_qd, self._scratch)
        hand = self._body_q[:, env.scene.robot.hand_body]
        tip = tmath.transform_point(hand, env.hand_tip_link7.expand(env.num_envs, 3))
        return tip, hand

    def _features(self, q, axes_local):
        tip, hand = self._tip(q)
        E = self.env.num_envs
        rot = tmath.quat_mul(hand[:, 3:7], self.env.hand_quat_link7.expand(E, 4))  # hand frame
        cols = [tip] + [tmath.quat_rotate(rot, a.expand(E, 3)) for a in axes_local]
        return torch.cat(cols, dim=1)

    def jacobian(self, axes_local=()):
        """d(features)/d(targets) [E, 3 + 3 * len(axes), num_pd] and the features at the targets.

        Features: the tip position and the given hand-frame axes in the world frame.
        """
        env = self.env
        q = env._q.clone()
        q[:, : env.num_pd] = env.targets
        f0 = self._features(q, axes_local)
        cols = []
        for j in range(env.num_pd):
            qj = q.clone()
            qj[:, j] += self.eps
            cols.append((self._features(qj, axes_local) - f0) / self.eps)
        return torch.stack(cols, dim=2), f0

    def actions(self, tip_target_world: torch.Tensor, finger, axes=(), max_step: float = 0.03,
                axis_weight: float = 0.3) -> torch.Tensor:
        """Actions [E, A] moving the tip towards ``tip_target_world`` [E, 3] (at most max_step m per step).

        ``finger``: finger action in [-1, 1] (+1 opens, -1 closes), a float or [E] tensor.
        ``axes``: pairs (hand-frame axis [3], world target direction [E, 3]) to align, e.g. the
        approach axis (0, 0, 1) and the finger axis (0, 1, 0); axes after the first are sign-symmetric.
        """
        env = self.env
        axes_local = [torch.as_tensor(a, dtype=torch.float32, device=env.device) for a, _ in axes]
        J, f = self.jacobian(axes_local)
        err = tip_target_world - f[:, :3]
        n = torch.linalg.norm(err, dim=1, keepdim=True).clamp(min=1e-9)
        err = err * torch.clamp(max_step / n, max=1.0)
        errs = [err]
        for i, (_, t) in enumerate(axes):
            cur = f[:, 3 + 3 * i : 6 + 3 * i]
            if i > 0:  # secondary axes (e.g. the finger axis) are sign-symmetric
                t = t * torch.sign((t * cur).sum(-1, keepdim=True) + 1e-6)
            errs.append(axis_weight * (t - cur))
        e = torch.cat(errs, dim=1)
        w = torch.ones(e.shape[1], device=env.device)
        w[3:] = axis_weight
        Jw = J * w[None, :, None]
        JT = Jw.transpose(1, 2)
        A = Jw @ JT + (self.damping**2) * torch.eye(Jw.shape[1], device=env.device)
        dq = (JT @ torch.linalg.solve(A, e[..., None]))[..., 0]
        a = torch.zeros(env.num_envs, env.num_actions, device=env.device)
        a[:, : env.num_pd] = dq / (env.cfg.dt * env.cfg.action_scale)
        if torch.is_tensor(finger):
            finger = finger.to(env.device, torch.float32).reshape(-1, 1)
        a[:, env.num_pd :] = finger
        return torch.clamp(a, -1.0, 1.0)


class ScriptedPolicy:
    """Phase-scripted cabinet manipulation on top of ``HandTipController`` (no learning).

    close / push: approach the handle from well in front, then push along the part's inward
    normal. open / pull: approach, grasp the handle (fingers closing across the handle's long
    side), then pull along the part's outward normal (for a door that follows the arc).
    Phases are timed by each env's episode step, so envs reset independently.
    """

    def __init__(self, env, approach: float = 0.20, pre_grasp: float = 0.06, tilt: float = 0.5):
        self.env = env
        self.tilt = tilt
        self.ctl = HandTipController(env)
        self.approach = approach
        self.pre_grasp = pre_grasp
        he = []
        for o in env.scene.objects:
            h = o.handle_half_extents if o.handle_half_extents is not None else [0.01, 0.01, 0.05]
            he.append(h)
        he = torch.as_tensor(np.array(he), dtype=torch.float32, device=env.device)[env.object_id]
        # The handle's long axis in the part frame: fingers close across it.
        self.handle_long_part = torch.nn.functional.one_hot(he.argmax(1), 3).float()

    def __call__(self, obs=None) -> torch.Tensor:
        env = self.env
        v = env._task_view()
        t = env.episode_length_buf[:, None]
        n = v.part_front_world
        long_world = tmath.quat_rotate(env.part_pose_world[:, 3:7], self.handle_long_part)
        finger_axis = torch.cross(long_world, n, dim=1)
        finger_axis = finger_axis / torch.linalg.norm(finger_axis, dim=1, keepdim=True).clamp(min=1e-6)
        if env.task.mode == "close":
            target = torch.where(t < 50, v.handle_world + n * self.approach,
                                 torch.where(t < 80, v.handle_world + n * self.pre_grasp, v.handle_world - n * 0.06))
            finger = torch.where(t < 50, 1.0, -1.0)
        else:
            target = torch.where(t < 50, v.handle_world + n * self.approach,
                                 torch.where(t < 90, v.handle_world + n * 0.005, v.hand_tip_world + n * 0.05))
            finger = torch.where(t < 85, 1.0, -1.0)
        down = torch.tensor([0.0, 0.0, -1.0], device=env.device)
        approach = -n + self.tilt * down
        approach = approach / torch.linalg.norm(approach, dim=1, keepdim=True)
        return self.ctl.actions(target, finger, max_step=0.02,
                                axes=[((0.0, 0.0, 1.0), approach), ((0.0, 1.0, 0.0), finger_axis)])
