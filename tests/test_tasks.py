"""The four cabinet tasks' dense reward against RLAFFORD's formula, term by term (plain torch)."""

import pytest
import torch

from warp_afford.tasks import TASKS, TaskView


def view(q, q_start=0.0, d=0.5, facing=1.0):
    """One env: the hand tip ``d`` from the handle, approach axis ``facing`` along -front."""
    t = lambda *v: torch.tensor([list(v)], dtype=torch.float32)  # noqa: E731
    return TaskView(part_q=torch.tensor([q]), part_qd=torch.zeros(1), part_q_start=torch.tensor([q_start]),
                    part_q_lower=torch.zeros(1), part_q_upper=torch.tensor([1.0]),
                    hand_tip_world=t(d, 0.0, 0.0), hand_axis_world=t(-facing, 0.0, 0.0),
                    handle_world=t(0.0, 0.0, 0.0), part_front_world=t(1.0, 0.0, 0.0))


def reference(task: str, q, q_start, d, facing):
    """RLAFFORD.md: (1/(1+d^2))^2, doubled within 0.12 m, + 0.5 * orientation + 10 * progress (x2 for
    drawers) - 0.75; close tasks: - 10 * joint position instead of the progress term."""
    r = (1.0 / (1.0 + d * d)) ** 2 * (2.0 if d <= 0.12 else 1.0) + 0.5 * facing - 0.75
    if task in ("open_door", "pull_drawer"):
        return r + (20.0 if task == "pull_drawer" else 10.0) * (q - q_start)
    return r - 10.0 * q


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("q,q_start,d,facing", [(0.0, 0.0, 0.5, 1.0), (0.05, 0.0, 0.12, 1.0),
                                                 (0.3, 0.2, 0.1201, -1.0), (0.2, 0.2, 0.0, 0.0)])
def test_reward_matches_the_reference(task, q, q_start, d, facing):
    got = float(TASKS[task].reward(view(q, q_start, d, facing))[0])
    assert got == pytest.approx(reference(task, q, q_start, d, facing), rel=1e-5, abs=1e-5)


def test_close_tasks_penalise_the_joint_position_with_weight_10():
    for name in ("close_door", "push_drawer"):
        task = TASKS[name]
        assert task.mode == "close"
        r0, r1 = (float(task.reward(view(q))[0]) for q in (0.1, 0.2))
        assert r1 - r0 == pytest.approx(-1.0, abs=1e-5), name


@pytest.mark.parametrize("task", sorted(TASKS))
def test_handle_weight_scales_only_the_hand_to_handle_term(task):
    import dataclasses

    base = TASKS[task]
    for w in (0.0, 0.5):
        t = dataclasses.replace(base, handle_weight=w)
        for q, q_start, d, facing in ((0.05, 0.0, 0.1, 1.0), (0.2, 0.2, 0.7, -1.0)):
            want = reference(task, q, q_start, d, facing) - (1 - w) * (1.0 / (1.0 + d * d)) ** 2 * (2.0 if d <= 0.12 else 1.0)
            assert float(t.reward(view(q, q_start, d, facing))[0]) == pytest.approx(want, rel=1e-5, abs=1e-5)
    # without the term, where the hand is does not matter
    t0 = dataclasses.replace(base, handle_weight=0.0)
    assert float(t0.reward(view(0.1, 0.0, 0.0))[0]) == float(t0.reward(view(0.1, 0.0, 2.0))[0])
    with pytest.raises(ValueError, match="handle_weight must be >= 0"):
        dataclasses.replace(base, handle_weight=-1.0)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_reward_is_its_terms_plus_the_constant_bitwise(task):
    """reward_terms (logged by the env as Reward/<name>) are the weighted handle, orientation and
    progress terms; reward is exactly their sum plus the constant, terms given or not."""
    import dataclasses

    t = TASKS[task]
    assert t.REWARD_TERMS == ("handle", "orientation", "progress")
    for q, q_start, d, facing in ((0.05, 0.0, 0.1, 1.0), (0.3, 0.2, 0.7, -0.3), (0.0, 0.0, 0.0, 0.0)):
        v = view(q, q_start, d, facing)
        h, o, p = t.reward_terms(v)
        assert float(h[0]) == pytest.approx((1.0 / (1.0 + d * d)) ** 2 * (2.0 if d <= 0.12 else 1.0), rel=1e-6)
        assert float(o[0]) == pytest.approx(0.5 * facing, abs=1e-6)
        pw = 20.0 if task == "pull_drawer" else 10.0
        assert float(p[0]) == pytest.approx(pw * (q - q_start) if t.mode == "open" else -10.0 * q, abs=1e-5)
        assert torch.equal(t.reward(v), h + o + p + t.constant) and torch.equal(t.reward(v, (h, o, p)), t.reward(v))
    h0 = dataclasses.replace(t, handle_weight=0.0).reward_terms(view(0.1, 0.0, 0.05))[0]
    assert float(h0[0]) == 0.0
