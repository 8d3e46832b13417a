"""Behaviour tests of the simulation core on CPU Warp: scenes, tasks, resets, bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from conftest import shipped, small_env


def run_scripted(env, steps=None):
    from warp_afford.scripted import ScriptedPolicy

    pol = ScriptedPolicy(env)
    env.reset()
    q_min = env.part_q.clone()
    q_max = env.part_q.clone()
    success = torch.zeros(env.num_envs, dtype=torch.bool)
    peak = record_capacity_peaks(env)
    for _ in range((steps or env.max_episode_length) - 1):
        _, _, _, extras = env.step(pol())
        q_min = torch.minimum(q_min, env.part_q)
        q_max = torch.maximum(q_max, env.part_q)
        success |= extras["success"]
    # The capacities sized from the scene hold every world's contacts and constraint rows of the
    # scripted motion at every substep, with room.
    assert int(env.num_overflow_resets) == 0
    c, r = peak["contacts"].max(), peak["rows"].max()
    assert c > 0 and 2 * c <= env.scene.nconmax, (peak, env.scene.nconmax)
    assert r > 0 and 1.5 * r <= env.scene.njmax, (peak, env.scene.njmax)
    return q_min, q_max, success


def record_capacity_peaks(env) -> dict:
    """Wrap the solver's step so that every substep raises the per-world peaks of MuJoCo Warp's
    contacts and constraint rows: dict of int64 [W] arrays "contacts", "rows" (updated in place)."""
    peak = {"contacts": np.zeros(env.num_envs, dtype=np.int64), "rows": np.zeros(env.num_envs, dtype=np.int64)}
    step = type(env.solver).step.__get__(env.solver)  # the solver's own step, also when wrapped before

    def recording_step(*args, **kwargs):
        out = step(*args, **kwargs)
        np.maximum(peak["contacts"], contacts_per_world(env), out=peak["contacts"])
        np.maximum(peak["rows"], env.solver.mjw_data.nefc.numpy(), out=peak["rows"])
        return out

    env.solver.step = recording_step
    return peak


def contacts_per_world(env) -> np.ndarray:
    """int64 [W]: MuJoCo Warp contacts of each world after the last substep."""
    d = env.scene.solver.mjw_data
    n = int(d.nacon.numpy()[0])
    return np.bincount(d.contact.worldid.numpy()[:n], minlength=env.num_envs)


# --- scene ------------------------------------------------------------------------------------
def test_scene_two_objects_two_replicas(door_env):
    sc = door_env.scene
    assert door_env.num_envs == 4 and sc.model.world_count == 4
    assert sc.world_object.tolist() == [0, 0, 1, 1]
    assert door_env.num_actions == 11  # 2 slider + 7 arm + 2 fingers
    assert sc.model.body_count == 4 * sc.bodies_per_world
    obs = door_env.get_observations()
    assert obs["policy"].shape[0] == 4 and obs["points"].shape == (4, 256 + 64, 6)
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(obs["points"]).all()


def test_observed_cloud_channels_against_numpy(door_env):
    """Every channel of the policy's cloud from the env's own state, recomputed in NumPy (float64)."""
    from warp_afford.assets.spec import quat_to_matrix

    env = door_env
    saved = env.affordance.clone()
    try:
        env.affordance.copy_(torch.rand(env.affordance.shape, generator=torch.Generator().manual_seed(0)))
        pts = env.get_observations()["points"].numpy()
        N = env.clouds.num_object_points
        canon = env.clouds.object_points.numpy().astype(np.float64)
        part_mask = env.clouds.object_part_mask.numpy()
        poses = env.object_poses_world.numpy().astype(np.float64)  # [E, 2, 7]: base, moving part
        fposes = env.finger_pose_world.numpy().astype(np.float64)
        mount = env.mount_pose_world.numpy().astype(np.float64)
        floc = env.clouds.finger_local.numpy().astype(np.float64)
        F = floc.shape[1]

        def to_robot(e, pose, x):
            w = x @ quat_to_matrix(pose[3:]).T + pose[:3]
            return (w - mount[e, :3]) @ quat_to_matrix(mount[e, 3:])

        for e in range(env.num_envs):
            k = int(env.object_id[e])
            m = part_mask[k]
            want = np.where(m[:, None], to_robot(e, poses[e, 1], canon[k]), to_robot(e, poses[e, 0], canon[k]))
            np.testing.assert_allclose(pts[e, :N, :3], want, atol=2e-5)
            np.testing.assert_array_equal(pts[e, :N, 3], m.astype(np.float32))
            np.testing.assert_array_equal(pts[e, :N, 4], env.affordance[e].numpy())
            for f in range(2):
                np.testing.assert_allclose(pts[e, N + f * F:N + (f + 1) * F, :3], to_robot(e, fposes[e, f], floc[f]),
                                           atol=2e-5)
        assert (pts[:, :N, 5] == 0).all() and (pts[:, N:, 5] == 1).all() and (pts[:, N:, 3:5] == 0).all()
    finally:
        env.affordance.copy_(saved)


def test_each_world_simulates_its_own_geometry(door_env):
    """MuJoCo Warp's per-world geom sizes equal each world's own object (Newton #2314 guard)."""
    sc = door_env.scene
    sizes = sc.solver.mjw_model.geom_size.numpy()  # [worlds, ngeom, 3]
    assert sizes.shape[0] == 4
    for w, k in enumerate(sc.world_object):
        obj = sc.objects[k]
        want = np.array([b.half_extents for b in obj.base.boxes + obj.moving.boxes])
        got = sizes[w, -len(want):]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(sizes[0, -4:], sizes[2, -4:])
    # Behaviour: each world's hand starts in front of its own object's door (different mounts).
    np.testing.assert_allclose(door_env.mount_world[0], door_env.mount_world[1])
    assert not torch.allclose(door_env.mount_world[0], door_env.mount_world[2])


def test_same_seed_same_scene_and_rollout():
    a = small_env("push_drawer", [0], replicas=2, seed=3)
    b = small_env("push_drawer", [0], replicas=2, seed=3)
    g = torch.Generator().manual_seed(0)
    acts = [torch.rand(2, 11, generator=g) * 2 - 1 for _ in range(5)]
    for act in acts:
        oa, ra, _, _ = a.step(act)
        ob, rb, _, _ = b.step(act)
    torch.testing.assert_close(oa["policy"], ob["policy"])
    torch.testing.assert_close(oa["points"], ob["points"])
    torch.testing.assert_close(ra, rb)


# --- tasks: the robot really opens and closes ---------------------------------------------------
def test_scripted_robot_closes_doors():
    env = small_env("close_door", [0, 1])
    q_min, _, success = run_scripted(env)
    torch.testing.assert_close(env.part_q_start, torch.full((2,), 0.3))
    assert success.all(), q_min
    assert (q_min < 0.01).all()


def test_scripted_robot_opens_a_door():
    env = small_env("open_door", [1])
    _, q_max, success = run_scripted(env)
    assert success.all() and q_max[0] > 0.15, q_max  # well past the 0.09 rad threshold


def test_scripted_robot_pushes_and_pulls_drawers():
    push = small_env("push_drawer", [0, 1])
    q_min, _, success = run_scripted(push)
    assert success.all() and (q_min < 0.01).all(), q_min
    pull = small_env("pull_drawer", [0, 2])
    _, q_max, success = run_scripted(pull)
    assert success.all() and (q_max >= 0.09).all(), q_max


def test_success_flips_exactly_at_threshold():
    from warp_afford.tasks import TaskView, get_task

    def view(q):
        q = torch.tensor(q, dtype=torch.float32)
        z = torch.zeros(len(q), 3)
        return TaskView(q, q * 0, q * 0, q * 0, q * 0 + 1.5, z, z, z, z)

    thr = torch.tensor(0.09, dtype=torch.float32).item()
    below = float(np.nextafter(np.float32(thr), np.float32(0)))
    opening = get_task("open_door")
    assert opening.success(view([below, thr])).tolist() == [False, True]
    closing = get_task("push_drawer")
    c = torch.tensor(0.01, dtype=torch.float32).item()
    above = float(np.nextafter(np.float32(c), np.float32(1)))
    assert closing.success(view([c, above])).tolist() == [True, False]
    strict = get_task("pull_drawer", success_fraction=0.75)  # 75 % of the 1.5 range
    assert strict.success(view([1.12, 1.125])).tolist() == [False, True]
    with pytest.raises(ValueError, match="success_fraction=0.5 applies to open tasks only; 'push_drawer' closes"):
        get_task("push_drawer", success_fraction=0.5)  # a close task's test ignores it: refused, not silent
    for bad in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match=f"success_fraction must be in \\(0, 1\\].*got {bad}"):
            get_task("open_door", success_fraction=bad)


# --- resets -----------------------------------------------------------------------------------
def test_reset_restores_start_state_and_targets(door_env):
    env = door_env
    env.reset()
    q0 = env._q.clone()
    t0 = env.targets.clone()
    g = torch.Generator().manual_seed(1)
    for _ in range(10):
        env.step(torch.rand(4, 11, generator=g) * 2 - 1)
    assert not torch.allclose(env.targets, t0)
    env.reset()
    # Start state: object at its start value, robot at the start pose (+ seeded noise within bounds).
    torch.testing.assert_close(env.part_q, env.part_q_start)
    assert torch.all((env._q[:, 2:9] - q0[:, 2:9]).abs() <= 2 * env.cfg.reset_noise + 1e-6)
    torch.testing.assert_close(env.targets, env._q[:, : env.num_pd])
    assert torch.all(env.prev_actions == 0) and torch.all(env.episode_length_buf == 0)
    assert torch.all(env._qd == 0)


def test_time_out_resets_targets_and_reports_done():
    env = small_env("pull_drawer", [0], replicas=2, episode_length=4)
    for i in range(4):
        _, _, dones, extras = env.step(torch.ones(2, 11))
    assert dones.tolist() == [1, 1] and extras["time_outs"].all()
    torch.testing.assert_close(env.targets, env._q[:, : env.num_pd])
    assert torch.all(env.episode_length_buf == 0)
    assert extras["object_id"].tolist() == [0, 0]


def test_success_window_is_also_kept_per_object_family():
    """Two families (drawer, drawer_with_door): each family's success rate over the episodes that
    ended since the window reset, and the families together give the overall rate."""
    env = small_env("pull_drawer", [0, 1, 2], replicas=2, episode_length=3)
    assert env.object_families == ["drawer", "drawer_with_door"]
    fam = ["drawer_with_door" if n.startswith("drawer_with_door") else "drawer"
           for n in (env.scene.objects[i].name for i in env.object_id.tolist())]
    env.reset_log_window()
    forced = torch.tensor([True, False, True, True, False, False])  # envs of objects 0, 0, 1, 1, 2, 2
    for i in range(3):
        if i == 2:  # the criterion "held" in these episodes: they end as successes at the time-out
            env.success_any |= forced
        _, _, dones, extras = env.step(torch.zeros(6, 11))
    assert dones.all()
    log = extras["log"]
    for f in env.object_families:
        sel = torch.tensor([x == f for x in fam])
        want = float(forced[sel].float().mean())
        assert float(log[f"Episode/success_rate_{f}"]) == pytest.approx(want), f
    assert float(log["success_rate"]) == pytest.approx(float(forced.float().mean()))
    # The window resets with the overall one, and the per-family window is part of the state.
    sd = env.state_dict()
    assert sd["log_window_families"].tolist() == [[1.0, 2.0], [4.0, 2.0]]
    env.reset_log_window()
    assert env._succ_window_f.tolist() == [0.0, 0.0] and env._done_window_f.tolist() == [0.0, 0.0]
    env.load_state_dict(sd)
    assert env._succ_window_f.tolist() == [1.0, 2.0]
    one = small_env("pull_drawer", [0], replicas=2, episode_length=3)  # one family: nothing extra
    _, _, _, ex = one.step(torch.zeros(2, 11))
    assert not any(k.startswith("Episode/success_rate_") for k in ex["log"])


def test_reward_terms_are_logged_per_step_over_the_unbroken_envs():
    """extras["log"]["Reward/<term>"]: each weighted reward term's mean over this step's envs, the
    extra reward (the learning code's MPR) as Reward/extra; they add up, with the task's constant,
    to the mean reward; a broken env is left out of the means."""
    env = small_env("pull_drawer", [0], replicas=3)
    keys = [f"Reward/{k}" for k in env.task.REWARD_TERMS]
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        _, rew, _, ex = env.step(torch.rand(3, 11, generator=g) * 2 - 1)
        log = ex["log"]
        assert "Reward/extra" not in log
        total = sum(float(log[k]) for k in keys) + env.task.constant
        assert total == pytest.approx(float(rew.mean()), abs=1e-5)
    assert float(log["Reward/orientation"]) != 0.0 and float(log["Reward/handle"]) > 0.0
    env.extra_reward = lambda e: torch.arange(e.num_envs, dtype=torch.float32, device=e.device) * 0.01
    _, rew, _, ex = env.step(torch.zeros(3, 11))
    assert float(ex["log"]["Reward/extra"]) == pytest.approx(0.01)
    total = sum(float(ex["log"][k]) for k in keys + ["Reward/extra"]) + env.task.constant
    assert total == pytest.approx(float(rew.mean()), abs=1e-5)
    env._qd[0, 3] = float("nan")  # env 0 breaks: reward 0, and it is not in the means
    _, rew, dones, ex = env.step(torch.zeros(3, 11))
    assert dones.tolist()[0] == 1 and float(rew[0]) == 0.0
    assert float(ex["log"]["Reward/extra"]) == pytest.approx(0.015)
    total = sum(float(ex["log"][k]) for k in keys + ["Reward/extra"]) + env.task.constant
    assert total == pytest.approx(float(rew[1:].mean()), abs=1e-5)


def test_nonfinite_physics_is_reset_and_counted():
    env = small_env("pull_drawer", [0], replicas=2)
    env.step(torch.zeros(2, 11))
    env._qd[0, 3] = float("nan")
    obs, rew, dones, extras = env.step(torch.zeros(2, 11))
    assert dones.tolist() == [1, 0]
    assert int(env.num_nonfinite_resets) == 1
    assert torch.isfinite(rew).all() and rew[0] == 0
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(obs["points"]).all()
    torch.testing.assert_close(env.part_q[0], env.part_q_start[0])


def test_contact_capacity_is_sized_from_the_scene_geoms():
    import newton

    from warp_afford.scene import SceneCfg, contact_capacity

    collide, visual = int(newton.ShapeFlags.COLLIDE_SHAPES), int(newton.ShapeFlags.VISIBLE)

    class Model:  # the two fields contact_capacity reads
        def __init__(self, flags, dofs):
            self.shape_flags = type("A", (), {"numpy": lambda _s: np.asarray(flags, dtype=np.int32)})()
            self.joint_dof_count = dofs

    # 2 worlds of 5 collidable + 1 visual-only shape, 12 DoF each.
    m = Model([collide | visual] * 10 + [visual] * 2, 24)
    assert contact_capacity(m, 2, SceneCfg()) == (15, 4 * 15 + 24 + 16)
    assert contact_capacity(m, 2, SceneCfg(contacts_per_geom=1.1)) == (6, 4 * 6 + 24 + 16)  # ceil
    more = Model([collide] * 20, 24)  # more convex pieces -> more room
    assert contact_capacity(more, 2, SceneCfg())[0] == 30
    assert contact_capacity(m, 2, SceneCfg(nconmax=7, njmax=50)) == (7, 50)
    assert contact_capacity(m, 2, SceneCfg(nconmax=7)) == (7, 28 + 24 + 16)
    assert contact_capacity(Model([collide] * 50, 24), 2, SceneCfg(contacts_per_geom=2.2))[0] == 55  # not 56
    condim6 = Model([collide] * 10, 24)  # an asset with condim 6: 10 rows per pyramidal contact
    condim6.mujoco = type("M", (), {"condim": type("A", (), {"numpy": lambda _s: np.array([3, 6, 3])})()})()
    assert contact_capacity(condim6, 2, SceneCfg()) == (15, 10 * 15 + 24 + 16)
    condim6.mujoco.condim.numpy = lambda: np.array([1, 1])  # frictionless contacts: one row each
    assert contact_capacity(condim6, 2, SceneCfg()) == (15, 15 + 24 + 16)
    for bad, name in ((dict(nconmax=0), "scene__nconmax=0"), (dict(njmax=2.5), "scene__njmax=2.5"),
                      (dict(contacts_per_geom=0.0), "scene__contacts_per_geom=0.0"),
                      (dict(contacts_per_geom=float("inf")), "scene__contacts_per_geom=inf"),
                      (dict(contacts_per_geom="3"), "scene__contacts_per_geom='3'"),
                      (dict(nconmax=8, contacts_per_geom=-1.0), "scene__contacts_per_geom=-1.0")):
        with pytest.raises(ValueError, match=name):
            contact_capacity(m, 2, SceneCfg(**bad))


def test_contact_capacity_overflow_is_counted_not_silent():
    env = small_env("close_door", [0], scene__nconmax=1)
    from warp_afford.scripted import ScriptedPolicy

    pol = ScriptedPolicy(env)
    for _ in range(60):
        env.step(pol())
    assert int(env.num_overflow_resets) > 0


def _env_with_loop(mode, raycast_scores="canonical"):
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop

    env = small_env("pull_drawer", [0], replicas=2, cloud__mode=mode, cloud__raycast_resolution=24)
    AffordanceLoop(env, AffordanceCfg(variant="ours", cp_small=True, raycast_scores=raycast_scores))
    return env


def test_mpo_equals_max_affordance_point_of_the_moved_cloud():
    """Pre-sampled mode: the MPO from per-object sums moved with the part poses equals the kernel's
    max-affordance point over the observed (moved) cloud, in the robot frame, with the door opening."""
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop
    from warp_afford.kernels import max_affordance_point
    from warp_afford.scripted import ScriptedPolicy

    env = small_env("open_door", [0, 1])
    loop = AffordanceLoop(env, AffordanceCfg(variant="ours", cp_small=True))
    g = torch.Generator().manual_seed(3)
    loop.scores.copy_(torch.rand(loop.scores.shape, generator=g))
    loop.scores[0, :40] = 0.95 + 0.05 * torch.rand(40, generator=g)  # a band of many selected points
    loop._update_env_maps()
    import newton

    pol = ScriptedPolicy(env)
    N = env.clouds.num_object_points

    def check(obs):
        want = max_affordance_point(obs["points"][:, :N, :3].contiguous(), env.affordance, delta=loop.cfg.mpo_delta)
        torch.testing.assert_close(env.mpo_robot, want, atol=1e-5, rtol=0)

    for _ in range(3):  # the arm moves
        check(env.step(pol())[0])
    env._q[:, env.scene.part_dof_local] = 0.9  # the door swings open: part points move, base points stay
    newton.eval_fk(env.model, env.state.joint_q, env.state.joint_qd, env.state)
    before = env.mpo_robot.clone()
    loop._update_mpo()
    check(env.get_observations())
    assert (env.mpo_robot - before).abs().max() > 0.05  # the selected door points moved with the door


@pytest.mark.parametrize("loop_clouds, raycast_scores", [(None, None), ("presampled", "canonical"),
                                                          ("raycast", "canonical"), ("raycast", "per_step")])
def test_step_makes_no_host_round_trip(monkeypatch, door_env, loop_clouds, raycast_scores):
    """Also with the affordance loop's hooks (buffer insert, MPO, MPR; in ray-cast mode the score
    transfer, or the CP run on every cloud with ``raycast_scores='per_step'``)."""
    env = door_env if loop_clouds is None else _env_with_loop(loop_clouds, raycast_scores)
    env.step(torch.zeros(env.num_envs, env.num_actions))  # warm

    def boom(*a, **k):
        raise AssertionError("host round trip inside step()")

    # Also every implicit device -> host read (bool/int/float of a tensor, nonzero): on a GPU each
    # is a sync, and inside a captured step graph an error.
    for name in ("item", "cpu", "numpy", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero"):
        monkeypatch.setattr(torch.Tensor, name, boom)
    monkeypatch.setattr(torch, "nonzero", boom)
    env.step(torch.zeros(env.num_envs, env.num_actions))


# --- bad input ----------------------------------------------------------------------------------
def test_unknown_task():
    from warp_afford import make_env

    with pytest.raises(ValueError, match="Unknown task 'open_window'"):
        make_env("open_window", 4, device="cpu")


def test_num_envs_not_multiple_of_objects():
    from warp_afford import make_env

    with pytest.raises(ValueError, match="num_envs=3 is not a positive multiple of the object count 2"):
        make_env("close_door", 3, device="cpu", objects=list(shipped("door")[:2]))


def test_topology_mismatch_names_the_object():
    from warp_afford import make_env

    with pytest.raises(ValueError, match=r"object '.*' is a drawer, not a door: pass only door objects"):
        make_env("open_door", 1, device="cpu", objects=[shipped("drawer")[0]])


def test_cuda_without_gpu():
    import warp as wp

    from warp_afford import make_env

    if wp.is_cuda_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(RuntimeError, match="device='cuda:0' was asked for, but this machine has no CUDA GPU"):
        make_env("open_door", 1, device="cuda:0")


def test_cuda_index_and_spelling_are_checked(monkeypatch):
    """A GPU index the machine does not have, or a malformed one, is named (a faked 2-GPU machine)."""
    import warp as wp

    from warp_afford import resolve_device

    monkeypatch.setattr(wp, "is_cuda_available", lambda: True)
    monkeypatch.setattr(wp, "get_cuda_device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda") == "cuda:0" and resolve_device("cuda:1") == "cuda:1"
    with pytest.raises(ValueError, match=r"device='cuda:2': this machine has 2 CUDA GPU\(s\) \(cuda:0 to cuda:1\)"):
        resolve_device("cuda:2")
    with pytest.raises(ValueError, match="Unknown device 'cuda:x'"):
        resolve_device("cuda:x")


def test_missing_and_malformed_usd(tmp_path):
    from warp_afford import make_env

    with pytest.raises((FileNotFoundError, ValueError), match="nope.usda"):
        make_env("open_door", 1, device="cpu", objects=[str(tmp_path / "nope.usda")])
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n(\n)\ndef Xform \"Thing\" {}\n")
    with pytest.raises(ValueError, match="bad.usda"):
        make_env("open_door", 1, device="cpu", objects=[str(bad)])


def test_malformed_or_missing_urdf(tmp_path):
    from warp_afford.robot import RobotCfg, franka_builder

    with pytest.raises(FileNotFoundError, match="missing.urdf"):
        franka_builder(RobotCfg(urdf_path=str(tmp_path / "missing.urdf")))
    bad = tmp_path / "bad.urdf"
    bad.write_text("<notarobot/>")
    with pytest.raises(ValueError, match="bad.urdf"):
        franka_builder(RobotCfg(urdf_path=str(bad)))


def test_franka_template_is_parsed_once_and_each_call_gets_its_own_copy():
    from warp_afford import robot

    cfg = robot.RobotCfg()
    a, layout_a = robot.franka_builder(cfg)
    n_cached = len(robot._TEMPLATES)
    a.add_body(label="scratch")  # a caller's change stays in its copy
    b, layout_b = robot.franka_builder(robot.RobotCfg())
    assert len(robot._TEMPLATES) == n_cached  # same settings: no second parse
    assert b.body_count == a.body_count - 1 and b is not a and repr(layout_b) == repr(layout_a)
    assert b.shape_source[0] is not a.shape_source[0] or b.shape_source[0] is None  # meshes copied too
    c, layout_c = robot.franka_builder(robot.RobotCfg(slider_base=False))  # other settings: their own
    assert len(robot._TEMPLATES) == n_cached + 1 and c.joint_dof_count == b.joint_dof_count - 2


def test_unknown_env_option():
    with pytest.raises(ValueError, match="Unknown option 'sucess_fraction' \\(did you mean 'success_fraction'\\?\\)"):
        small_env("open_door", [0], sucess_fraction=0.75)
    with pytest.raises(ValueError, match="Unknown env option 'scene__ncon'"):
        small_env("open_door", [0], scene__ncon=3)
    with pytest.raises(ValueError, match="step_graph must be True, False or 'split', got 'whole'"):
        small_env("open_door", [0], step_graph="whole")


def test_raycast_clouds_see_inside_only_when_the_door_opens():
    """True occlusion: the cabinet's interior appears in the ray-cast cloud once the door swings open."""
    import newton

    env = small_env("open_door", [1], cloud__mode="raycast", cloud__num_points=1024, cloud__raycast_resolution=48)
    lo, hi = env.scene.objects[0].base.surface_mesh().bounds

    def interior_points():
        pts = env.get_observations()["points"][0, :1024]
        p = pts[:, :3] + env.mount_world[0]
        base = pts[:, 3] < 0.5
        inside = (p[:, 0] > lo[0] + 0.05) & (p[:, 0] < hi[0] - 0.005) & (p[:, 2] > lo[2] + 0.05) \
            & (p[:, 2] < hi[2] - 0.05) & (p[:, 1].abs() < (hi[1] - lo[1]) / 2 - 0.03)
        return int((base & inside).sum())

    assert interior_points() == 0
    env._q[:, env.scene.part_dof_local] = 1.3
    newton.eval_fk(env.model, env.state.joint_q, env.state.joint_qd, env.state)
    assert interior_points() > 50


def _swept_vertices(obj):
    base = np.asarray(obj.base.surface_mesh().vertices, dtype=np.float64)
    part = obj.moving.surface_mesh()
    pv = np.c_[np.asarray(part.vertices, dtype=np.float64), np.ones(len(part.vertices))]
    return np.vstack([base] + [(pv @ obj.part_pose_at(q).T)[:, :3] for q in np.linspace(*obj.joint_limits, 9)])


@pytest.mark.parametrize("category,index", [("door", 0), ("door", 7), ("drawer", 3)])
def test_fit_framing_keeps_the_swept_object_inside_the_view_and_is_tight(category, index):
    """'fit' framing: every vertex of the object, posed from closed to fully open, projects inside the
    central 1/margin of each view's image, and some vertex touches that bound (no closer camera would do)."""
    from warp_afford.clouds import CloudCfg
    from warp_afford.kernels import look_at_pose
    from warp_afford.raycast import camera_placement
    from warp_afford.assets.spec import pose_to_matrix

    obj = shipped(category)[index]
    cfg = CloudCfg(raycast_framing="fit", raycast_fov_deg=40.0, raycast_margin=1.05)
    centre, dist = camera_placement(obj, cfg)
    v = _swept_vertices(obj)
    t = np.tan(np.radians(20.0)) / 1.05
    for d, r in zip(cfg.views, dist):
        u = np.asarray(d) / np.linalg.norm(d)
        T = pose_to_matrix(look_at_pose(centre + r * u, centre).astype(np.float64))  # camera -> object
        pc = (np.c_[v, np.ones(len(v))] @ np.linalg.inv(T).T)[:, :3]  # OpenGL camera: looks along -z
        z = -pc[:, 2]
        assert z.min() > 0
        ratio = np.maximum(np.abs(pc[:, 0]), np.abs(pc[:, 1])) / z
        assert ratio.max() == pytest.approx(t, rel=1e-4)
    fixed_centre, fixed = camera_placement(obj, CloudCfg(raycast_framing="fixed"))
    assert np.all(fixed == 2.5)


def test_fit_framing_gives_distinct_raycast_points_at_the_default_resolution():
    """At the default 64 x 64 pixels x 3 views, 'fit' framing hits more than the 2048 points the cloud
    keeps (no repeats), closed and open; 'fixed' at 2.5 m hits fewer on the same objects."""
    import newton

    counts = {}
    for framing in ("fit", "fixed"):
        env = small_env("pull_drawer", [0, 12], cloud__mode="raycast", cloud__num_points=2048,
                        cloud__raycast_framing=framing)
        assert env.clouds.cfg.raycast_resolution == 64
        seen = []
        for opened in (False, True):
            if opened:
                env._q[:, env.scene.part_dof_local] = 0.2
                newton.eval_fk(env.model, env.state.joint_q, env.state.joint_qd, env.state)
            env.get_observations()
            seen.append(env.clouds.raycast.valid_counts.cpu().numpy().ravel())
        counts[framing] = np.concatenate(seen)
    assert counts["fit"].min() > 2048
    assert counts["fixed"].min() < 2048


def test_raycast_framing_bad_values_are_named():
    with pytest.raises(ValueError, match="cloud__raycast_framing 'tight'"):
        small_env("pull_drawer", [0], cloud__mode="raycast", cloud__raycast_framing="tight")
    with pytest.raises(ValueError, match="cloud__raycast_margin=0.9"):
        small_env("pull_drawer", [0], cloud__mode="raycast", cloud__raycast_margin=0.9)


def test_proxy_contact_source_records_the_tip_near_the_moving_part():
    """contact_source='proxy' (the public implementation's proxy): while a scripted hand opens a door,
    the step's contacts are the hand tip in the part frame, valid only when the tip is within 5 cm
    of a moving-part point and the part moves."""
    from warp_afford.scripted import ScriptedPolicy

    env = small_env("open_door", [0], replicas=2, contact_source="proxy")
    seen = []
    extract = env._extract_contacts

    def spy(broken):
        out = extract(broken)
        seen.append({k: v.clone() for k, v in out.items()})
        return out

    env._extract_contacts = spy
    pol = ScriptedPolicy(env)
    env.reset()
    for _ in range(80):
        env.step(pol())
    assert seen and all(c["points"].shape == (2, 1, 3) for c in seen)
    valid = torch.cat([c["valid"] for c in seen])
    assert bool(valid.any()) and not bool(valid.all())  # the hand touches the door only for part of the motion
    pts = torch.cat([c["points"] for c in seen])[valid]  # [M, 3] part frame
    part_pts = env.clouds.object_points[0][env.clouds.object_part_mask[0]]
    assert float(torch.cdist(pts, part_pts).min(1).values.max()) < 0.05
    assert (torch.cat([c["object_ids"] for c in seen])[valid] == 0).all()


def test_solver_iteration_limits_are_counted_not_reset(monkeypatch):
    """MuJoCo Warp flags line-search iteration limits in OVERFLOW too: logged, but not a capacity overflow."""
    import mujoco_warp as mjw

    env = small_env("pull_drawer", [0], replicas=2)
    env.step(torch.zeros(2, 11))
    original = env._simulate

    def simulate_with_bits():
        original()
        env._overflows[0][0] |= int(mjw.OverflowType.LS_ITERATIONS)
        env._overflows[-1][1] |= int(mjw.OverflowType.NARROWPHASE)

    monkeypatch.setattr(env, "_simulate", simulate_with_bits)
    _, _, dones, _ = env.step(torch.zeros(2, 11))
    assert dones.tolist() == [0, 1]
    assert int(env.num_solver_limit_steps) == 1 and int(env.num_overflow_resets) == 1


def test_step_updates_state_in_place(door_env):
    """What a captured CUDA graph of the step needs: every persistent tensor keeps its storage
    through step(), resets and load_state_dict() (a graph replays reads and writes of fixed addresses)."""
    env = door_env
    names = ("targets", "prev_actions", "episode_length_buf", "success_any", "episode_return",
             "num_nonfinite_resets", "num_overflow_resets", "num_solver_limit_steps", "affordance", "mpo_robot",
             "_reset_uniform", "_succ_window", "_done_window")
    ptr = {n: getattr(env, n).data_ptr() for n in names}
    snap = env.state_dict()
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        env.step(torch.rand(env.num_envs, env.num_actions, generator=g) * 2 - 1)
    env._reset_envs(torch.tensor([True, False, True, False]))
    env.load_state_dict(snap)
    assert {n: getattr(env, n).data_ptr() for n in names} == ptr


def test_step_outputs_do_not_alias_the_next_step(door_env):
    """rsl-rl stores the observations of step t after calling step t+1: they must not change."""
    env = door_env
    obs, rew, dones, extras = env.step(torch.ones(env.num_envs, env.num_actions))
    keep = obs.clone(), rew.clone(), extras["success"].clone()
    env.step(-torch.ones(env.num_envs, env.num_actions))
    assert torch.equal(obs["points"], keep[0]["points"]) and torch.equal(obs["policy"], keep[0]["policy"])
    assert torch.equal(rew, keep[1]) and torch.equal(extras["success"], keep[2])


def test_reset_noise_is_drawn_once_per_step_and_restored_with_the_state(door_env):
    env = door_env
    snap = env.state_dict()
    env.step(torch.zeros(env.num_envs, env.num_actions))
    u1 = env._reset_uniform.clone()
    env.load_state_dict(snap)
    env.step(torch.zeros(env.num_envs, env.num_actions))
    assert torch.equal(env._reset_uniform, u1)  # generator state travels with the env state
    env.step(torch.zeros(env.num_envs, env.num_actions))
    assert not torch.equal(env._reset_uniform, u1)


def test_profile_report_per_stage(door_env):
    env = door_env
    env.enable_profile()
    try:
        for _ in range(2):
            env.step(torch.zeros(env.num_envs, env.num_actions))
        rep = env.profile_report()
        assert list(rep) == ["actions", "physics", "checks+contacts", "hooks (buffer, MPO)", "reward+resets",
                             "observations"]
        assert all(v >= 0.0 for v in rep.values()) and rep["physics"] > 0.0
        assert env.profile_report() == {}  # the record was reset (profiling stays on)
    finally:
        env.enable_profile(False)
    assert env.profile_report() == {}


@pytest.mark.skipif(not (shutil.which("g++") or shutil.which("c++")), reason="torch.compile on the CPU needs a C++ compiler")
def test_compiled_torch_stages_match_the_eager_step():
    """EnvCfg.compile_stages (on by default on CUDA): the torch stages through torch.compile give
    the eager step's outputs and state, with the affordance loop's MPR / MPO attached, time-outs and
    a non-finite env reset on the way (the CPU inductor backend here, Triton on a GPU)."""
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop

    envs = []
    for flag in (False, True):
        env = small_env("pull_drawer", [0, 1], episode_length=3, compile_stages=flag)
        AffordanceLoop(env, AffordanceCfg(variant="ours", cp_small=True))
        env.affordance.copy_(torch.linspace(0.0, 1.0, env.affordance.numel()).view_as(env.affordance))
        envs.append(env)
    gen = torch.Generator().manual_seed(1)
    n_done = 0
    for i in range(7):
        a = torch.rand(2, 11, generator=gen) * 2 - 1
        if i == 4:
            for env in envs:
                env._qd[1, 2] = float("nan")
        (o0, r0, d0, x0), (o1, r1, d1, x1) = (env.step(a) for env in envs)
        torch.testing.assert_close(o1["policy"], o0["policy"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(o1["points"], o0["points"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(r1, r0, rtol=1e-5, atol=1e-5)
        assert torch.equal(d1, d0) and torch.equal(x1["success"], x0["success"])
        n_done += int(d0.sum())
        for k in x0["log"]:
            torch.testing.assert_close(x1["log"][k], x0["log"][k])
    assert int(envs[0].num_nonfinite_resets) == int(envs[1].num_nonfinite_resets) == 1
    assert n_done == 4  # both time out at step 3; env 1 breaks (NaN) at step 5, env 0 times out at step 6
    torch.testing.assert_close(envs[1].targets, envs[0].targets)
    assert sorted(envs[1].compiled_stages) == ["apply_actions", "check_physics", "policy_obs", "reward_and_reset"]
    assert envs[0].compiled_stages == []
    # a subset by name (the bench's leave-one-out A/B); an unknown name is named in the error
    envs[1].set_compile_stages(("check_physics",))
    envs[1].step(torch.zeros(2, 11))
    assert envs[1].compiled_stages == ["check_physics"]
    with pytest.raises(ValueError, match=r"unknown compile stage\(s\) \['rewards'\]"):
        envs[1].set_compile_stages(("rewards",))


def test_double_buffered_outputs_keep_only_the_cloud(door_env):
    """step_graph_buffers=2: a replay's cloud is handed out as is (its buffer is next written two
    steps later); the policy state, rewards, dones and extras are still copies."""
    env = door_env
    out = env._step_impl(torch.zeros(env.num_envs, env.num_actions))
    obs, rew, dones, extras = env._detach_outputs(out, keep_points=True)
    assert obs["points"] is out[0]["points"]
    assert obs["policy"].data_ptr() != out[0]["policy"].data_ptr() and torch.equal(obs["policy"], out[0]["policy"])
    assert rew.data_ptr() != out[1].data_ptr() and extras["success"].data_ptr() != out[3]["success"].data_ptr()
    copied = env._detach_outputs(out)[0]
    assert copied["points"].data_ptr() != out[0]["points"].data_ptr()
    assert extras["time_outs"] is extras["episode_done"]  # one tensor under two names, as in an eager step
    assert extras["object_id"] is out[3]["object_id"]  # static: not copied


def test_packed_outputs_detach_like_per_tensor_clones(door_env):
    """The step graph's PackedOutputs path of _detach_outputs hands out the same values, shapes,
    dtypes and aliasing as per-tensor clones, in fresh memory that a later write does not touch."""
    from warp_afford.packed_outputs import PackedOutputs

    env = door_env
    out = env._step_impl(torch.zeros(env.num_envs, env.num_actions))
    pack = PackedOutputs(env._small_outputs(out))
    assert pack.num_buffers == 3  # float32 (state, rewards, log), int64 (dones), bool (time-outs, success)
    pack.write()
    plain = env._detach_outputs(out, keep_points=True)
    packed = env._detach_outputs(out, keep_points=True, pack=pack)
    assert sorted(packed[0].keys()) == sorted(plain[0].keys()) and packed[0]["points"] is out[0]["points"]
    assert torch.equal(packed[0]["policy"], plain[0]["policy"])
    for a, b in ((packed[1], plain[1]), (packed[2], plain[2])):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    assert packed[3].keys() == plain[3].keys() and packed[3]["log"].keys() == plain[3]["log"].keys()
    for k, v in plain[3].items():
        if k != "log" and torch.is_tensor(v):
            assert packed[3][k].dtype == v.dtype and torch.equal(packed[3][k], v), k
    for k, v in plain[3]["log"].items():
        assert torch.equal(packed[3]["log"][k], v), k
    assert packed[3]["time_outs"] is packed[3]["episode_done"]
    # fresh memory: the sources change (as at the next replay) and the handed-out copies do not
    out[1].add_(1.0)
    out[0]["policy"].mul_(2.0)
    pack.write()
    assert torch.equal(packed[1], plain[1]) and torch.equal(packed[0]["policy"], plain[0]["policy"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the step graph is CUDA only")
@pytest.mark.parametrize("mode", [True, "split"])
def test_step_graph_outputs_stay_valid_through_the_next_step(mode):  # pragma: no cover - needs a GPU
    from warp_afford import make_env

    objs = [shipped("drawer")[i] for i in (0, 1)]
    env = make_env("pull_drawer", 4, device="cuda", objects=objs, step_graph=mode)
    gen = torch.Generator(device="cuda").manual_seed(0)
    outs = []
    for _ in range(4):
        obs = env.step(torch.rand(4, env.num_actions, generator=gen, device="cuda") * 2 - 1)[0]
        outs.append((obs, obs["points"].clone()))
        if len(outs) >= 2:  # the previous step's cloud is untouched by this step
            assert torch.equal(outs[-2][0]["points"], outs[-2][1])
    assert len(env._step_graph) == 2 and env.step_graph_verify_diff is not None


def test_step_refuses_a_non_default_torch_cuda_stream(monkeypatch, door_env):
    """Newton launches on Warp's blocking streams, ordered only with torch's legacy default stream:
    under a side stream the env would race, so step/reset say so (the check itself, with torch's
    current stream faked: this machine has no CUDA)."""
    import types

    from warp_afford import env as env_mod

    env_mod._check_torch_stream(torch.device("cpu"))  # no CUDA device: nothing to check
    handles = {"cuda:0": 0}
    monkeypatch.setattr(torch.cuda, "current_stream",
                        lambda device=None: types.SimpleNamespace(cuda_stream=handles[str(device)]))
    env_mod._check_torch_stream(torch.device("cuda:0"))  # the legacy default stream
    handles["cuda:0"] = 0x5F00
    with pytest.raises(RuntimeError, match=r"torch CUDA stream 0x5f00 on cuda:0, not the default stream"):
        env_mod._check_torch_stream(torch.device("cuda:0"))
    seen = []  # step and reset both check (on the env's device)
    monkeypatch.setattr(env_mod, "_check_torch_stream", lambda device: seen.append(device))
    door_env.step(torch.zeros(door_env.num_envs, door_env.num_actions))
    door_env.reset()
    assert seen == [door_env.device, door_env.device]
