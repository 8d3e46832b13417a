"""rsl-rl's PPO with the transitions of broken envs kept out of training.

When an env's physics breaks (non-finite or exploded state, contact overflow: ``extras["broken"]``)
the env resets it and reports the step as a time-out with reward 0. Plain PPO would then store the
transition ``(s_t, a_t, r = gamma * V(s_t))`` and learn from it: an advantage of about
``(gamma - 1) * V(s_t)`` on the very action that broke the simulation, and a value target for it.
:class:`AffordPPO` instead

- ends the trajectory at ``s_t`` with its own value (the stored reward becomes ``V(s_t)``, so the
  broken transition's TD error and advantage are 0 and the steps before it bootstrap from
  ``V(s_t)``, as at a truncation);
- leaves the broken transitions out of the advantage normalisation and out of every mini-batch
  (no policy, value or entropy term). A mini-batch of broken transitions only (possible with tiny
  batches) is kept, with zero advantages, so that every process runs the same number of steps.

Nothing changes when no env broke in the rollout (one device -> host read per iteration).

It also reports the KL divergence that the adaptive learning-rate schedule sees (``Loss/kl_mean``,
over every mini-batch of the update) and the KL of the update's first mini-batch, computed before any
optimiser step (``Loss/kl_start``): at identical parameters that one measures only how far the
update's forward pass is from the one the actions were drawn with (0 when both are the same code;
on CUDA the fused bf16 acting kernels and the compiled bf16 update round differently). A
``kl_start`` near ``desired_kl / 2`` would keep the schedule from ever raising the learning rate.
Two more device -> host reads per iteration (and one for the action means' figures below).

It reports how far the policy's action means sit beyond the env's clip to [-1, 1] (``Loss/mu_beyond_clip``:
the share of mean components with |mu| > 1 over the update's mini-batches; ``Loss/bounds``: the bounds
loss below, mean per sample), and with ``bounds_loss_coef`` > 0 (``train/run.py --bounds-loss-coef``)
adds that bounds loss to the PPO loss: ``coef * mean_b sum_a (relu(mu - 1.1)^2 + relu(-mu - 1.1)^2)``, a
soft bound on the means (rl_games' ``bounds_loss_coef``). A mean far beyond the clip drives its joint at
full rate whatever the noise draws, so its samples all clip to the same action and the advantages
cannot pull it back. Off by default (the reference has no such term).

With a value normaliser on the critic (``train/run.py --value-norm``,
:mod:`warp_afford.models.value_norm`) it adds every rollout's (valid) returns to the normaliser's
statistics in :meth:`AffordPPO.compute_returns` (the advantages are computed first, from the
denormalised values), and its update trains the critic's head on normalised targets: the rollout's
values in the units of the head's outputs (the statistics they were produced with, or the updated
ones after a rescale, below), the returns with the updated ones, so rsl-rl's clipped value loss (and
``Loss/value``) is in units of the returns' std.
The statistics update reads nothing back to the host; ``Loss/value_target_mean`` and
``Loss/value_target_std`` log them (two more host reads per iteration). A checkpoint whose critic
has no normaliser (a run on raw returns, resumed with ``--value-norm``) is converted by
:meth:`AffordPPO.load`: a fresh normaliser (mean 0, std 1), and at the first statistics update an
output-preserving rescale of the head's last layer
(:func:`~warp_afford.models.value_norm.preserve_outputs`), after which the rollout's values are
normalised with the new statistics (they are the rescaled head's outputs). With ``popart`` (the mode
``--value-norm`` alone gives) that rescale follows every statistics update; ``cumulative`` does it
only at a conversion.

Its adaptive schedule can go lower than rsl-rl's: rsl-rl clamps the rate to [1e-5, 1e-2] inside
``PPO.update`` (hard-coded), and session 34's pull_drawer runs ended 16-54 % of their updates at that
floor (why: the next paragraph). With
``learning_rate_min`` (``train/run.py --lr-min``) the schedule runs unchanged on a rate scaled by
``learning_rate_min / 1e-5``: the ``x 1.5`` / ``/ 1.5`` steps are scale-free, so the rate the optimiser
steps with (:attr:`AffordPPO.step_learning_rate`, logged and checkpointed) is clamped to
``[learning_rate_min, 1e-2 * learning_rate_min / 1e-5]``. rsl-rl's own ``learning_rate`` attribute is then
the schedule's unscaled value; optimiser hooks apply the scale for each step only. At the default
(1e-5) nothing changes. ``learning_rate_max`` (``train/run.py --lr-max``) sets the ceiling on its own:
before every optimiser step the schedule's rate is held at or below it (so it never winds up above
it), and an initial rate above it starts at it; ``--lr-min X --lr-max X`` fixes the rate.

rsl-rl adapts the rate after every mini-batch, on the KL accumulated since the rollout: the first
mini-batches of each update see a KL near 0 (the weights have barely moved) and raise the rate, and
it is cut only once that KL passes ``2 x desired_kl``, so every update swings its rate and overshoots
(session 34, ``train/probe_kl.py``: one update went 7.6e-5 -> 2.6e-4 -> 1e-5 and ended at a KL of 1.5x
desired_kl, where a fixed 1e-5 gave 0.1x). ``kl_schedule="update"`` (``train/run.py --kl-schedule
update``) instead keeps one rate through the update and adapts it once afterwards, by the same rule
and bounds, on the KL between the rollout's action distributions and the updated policy over every
``num_mini_batches``-th transition (one extra forward pass over a mini-batch's worth of samples,
without gradients; all-reduced across processes). ``Loss/kl_mean`` is then that KL, and there is no
``kl_start``.

With ``log_std_lr`` (``train/run.py --log-std-lr``) the actor's learned std parameter gets its own
optimiser group, stepped at that fixed rate whatever the KL schedule does to the rest (a step
pre-hook puts it back after rsl-rl sets every group's rate). Under the schedule the std can hardly
move: Adam moves a parameter by at most about its rate per step, and session 44's open_door runs,
whose schedule held 1.5-7.6e-5, could have moved any log-std by at most 0.2-1.0 in 10 minutes (it
moved 11-33 % of that); their policies still need their noise to succeed. The schedule still sees the
KL of the std's change. Group 0 stays the schedule's (rsl-rl reads its rate back on load). A run
resumed with or without the flag converts the optimiser's state between one group and two
(:meth:`AffordPPO.load`), each parameter keeping its Adam moments. Off by default (the reference has one rate).

With ``sync_free`` (``train/run.py --sync-free-update``) the update runs its own mini-batch loop,
:meth:`AffordPPO._update_sync_free`, in place of rsl-rl's ``PPO.update``: the same losses, clipping,
gradient clipping and adaptive schedule in the same order, with nothing read back to the host until the
update ends. rsl-rl's loop reads the device four or five times per mini-batch (the schedule's one or two
KL comparisons between the forward and the backward pass, three loss ``.item()``s after the step): each
read waits for the card to drain, which then waits for the host to launch the next work (64-80 waits per
16-mini-batch update; session 48's profile at 4092 envs: the update's kernels ~500 ms of its 673-749). Here the schedule's rate lives on the device (a float64 schedule value; every optimiser group
but the std's fixed one steps with it as a tensor rate, float32 on CUDA where only the fused Adam takes a
tensor rate, so the optimiser runs fused there) and the losses add up on the device; one read at the end
puts the rate back into ``learning_rate`` and the groups (plain floats again, so checkpoints do not
change). On the CPU it reproduces rsl-rl's update exactly (a test). Feed-forward policies without RND or
symmetry only; a mini-batch generator that drops broken transitions still reads the device (rare).
"""

from __future__ import annotations

import math

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage

from .models.value_norm import ValueNormalizer, preserve_outputs


RSL_LR_MIN = 1e-5
"""The floor of rsl-rl's adaptive schedule (hard-coded in ``rsl_rl.algorithms.PPO.update``)."""
RSL_LR_MAX = 1e-2
"""Its ceiling."""
KL_SCHEDULES = ("minibatch", "update")
"""When the adaptive learning rate changes: after every mini-batch (rsl-rl's) or once per update."""
BOUNDS_SOFT = 1.1
"""|mu| beyond which the bounds loss acts (the env clips actions to [-1, 1])."""


def bounds_excess(mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(relu(mu - 1.1), relu(-mu - 1.1))``, each shaped like ``mu`` ([B, A] action means)."""
    return (mu - BOUNDS_SOFT).clamp_min(0.0), (-mu - BOUNDS_SOFT).clamp_min(0.0)


def bounds_loss(mu: torch.Tensor) -> torch.Tensor:
    """The bounds loss per sample, ``[B]``: ``sum_a relu(|mu| - 1.1)^2`` (``--bounds-loss-coef`` weighs its mean)."""
    over, under = bounds_excess(mu)
    return (over.square() + under.square()).sum(-1)


def _select(v, keep: torch.Tensor):
    """``v`` (a tensor, TensorDict, tuple of them or None) at the rows ``keep`` (bool [B])."""
    if v is None:
        return None
    if isinstance(v, tuple):
        return tuple(_select(x, keep) for x in v)
    return v[keep]


class AffordPPO(PPO):
    """PPO whose updates never see a transition of a broken env (see the module docstring)."""

    def __init__(self, *args, learning_rate_min: float = RSL_LR_MIN, learning_rate_max: float | None = None,
                 kl_schedule: str = "minibatch", bounds_loss_coef: float = 0.0, log_std_lr: float | None = None,
                 sync_free: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.log_std_lr = None
        """The fixed rate of the actor's std parameter (its own optimiser group), or None: the schedule's rate."""
        self._single_order = self._optimizer_order()  # the parameters as rsl-rl's one group orders them
        if log_std_lr is not None:
            rate = float(log_std_lr)
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(f"log_std_lr={log_std_lr!r}: give a rate > 0 (or leave it out: the schedule's rate)")
            self.log_std_lr = rate
            std = self._std_parameter()
            opt = self.optimizer
            others = [q for q in self._single_order if q is not std]
            self.optimizer = type(opt)([{"params": others}, {"params": [std], "lr": rate, "fixed_lr": True}],
                                       **opt.defaults)
            self.optimizer.register_step_pre_hook(self._fixed_rates)
        self.sync_free = bool(sync_free)
        """Run the update's mini-batch loop without host reads (:meth:`_update_sync_free`)."""
        if self.sync_free:
            if self.rnd or self.symmetry:
                raise ValueError("sync_free: the sync-free update has no RND or symmetry terms; leave "
                                 "--sync-free-update out (rsl-rl's update runs them)")
            self._fused_for_tensor_rate()
        self._device_lr: torch.Tensor | None = None  # the schedule's value during a sync-free update (float64 [])
        if not (math.isfinite(bounds_loss_coef) and bounds_loss_coef >= 0):
            raise ValueError(f"bounds_loss_coef={bounds_loss_coef!r}: give a coefficient >= 0 (0: no bounds loss)")
        self.bounds_loss_coef = float(bounds_loss_coef)
        """Weight of the soft bound on the action means (0: off, only measured)."""
        self._bounds: list[torch.Tensor] | None = None  # per mini-batch [bounds loss, share |mu| > 1] of the running update
        if kl_schedule not in KL_SCHEDULES:
            raise ValueError(f"kl_schedule={kl_schedule!r}: use one of {', '.join(KL_SCHEDULES)}")
        self.kl_schedule = kl_schedule
        """``"minibatch"`` (rsl-rl's: the rate adapts after every mini-batch) or ``"update"`` (once per update)."""
        self._per_update = kl_schedule == "update" and self.schedule == "adaptive" and self.desired_kl is not None
        if self._per_update:
            self.schedule = "per_update"  # not "adaptive": rsl-rl's mini-batch loop leaves the rate alone
        lr_min = float(learning_rate_min)
        if not (math.isfinite(lr_min) and lr_min > 0):
            raise ValueError(f"learning_rate_min={learning_rate_min!r}: give a rate > 0 (rsl-rl's floor is {RSL_LR_MIN:g})")
        self.lr_scale = lr_min / RSL_LR_MIN
        """The optimiser's rate over rsl-rl's ``learning_rate`` (1 at rsl-rl's floor: no hooks)."""
        self._lr_cap = None  # the ceiling in the schedule's units (None: rsl-rl's own clamp only)
        if learning_rate_max is None:  # lr_max: the ceiling of the rate the optimiser steps with
            self.lr_max = RSL_LR_MAX * self.lr_scale
        else:
            self.lr_max = float(learning_rate_max)
            if not (math.isfinite(self.lr_max) and self.lr_max >= lr_min):
                raise ValueError(f"learning_rate_max={learning_rate_max!r}: give a rate >= the schedule's floor "
                                 f"learning_rate_min={lr_min:g}")
            self._lr_cap = self.lr_max / self.lr_scale
        if self.lr_scale != 1.0 or self._lr_cap is not None:
            self.learning_rate = self.learning_rate / self.lr_scale  # the schedule's value
            self._cap_schedule()
            self._set_group_lr(self.learning_rate)
            self.optimizer.register_step_pre_hook(self._before_step)
            self.optimizer.register_step_post_hook(lambda opt, args, kwargs: self._set_group_lr(self.learning_rate))
        self.invalid: torch.Tensor | None = None
        """bool [T, E, 1]: the rollout's transitions of broken envs (rewritten every rollout)."""
        self.num_invalid_last = 0
        """Broken transitions left out of the last update."""
        self._has_invalid = False
        self._value_stats_rollout = None  # (mean, std) of the value normaliser when the rollout was collected
        self.value_norm_converted = False  # load() gave a raw-returns critic a fresh value normaliser
        self._kls: list[torch.Tensor] | None = None  # mean KL of each mini-batch of the running update
        kl_divergence = self.actor.get_kl_divergence

        def recorded_kl(old, new):
            kl = kl_divergence(old, new)
            if self._kls is not None:
                self._kls.append(kl.detach().float().mean())
            return kl

        self.actor.get_kl_divergence = recorded_kl  # this instance only: what PPO.update calls
        output_log_prob = self.actor.get_output_log_prob

        def log_prob_and_bounds(actions):  # PPO.update calls it right after the mini-batch's forward pass
            out = output_log_prob(actions)
            if self._bounds is not None and torch.is_grad_enabled():
                self._bound_means(self.actor.output_mean)
            return out

        self.actor.get_output_log_prob = log_prob_and_bounds

    def _bound_means(self, mu: torch.Tensor) -> None:
        """Record the mini-batch's bounds loss and share of |mu| > 1 (``mu``: [B, A], the actor's means) and,
        with ``bounds_loss_coef`` > 0, add the bounds loss's gradient to ``mu``'s: a tensor hook adds
        ``coef * d/dmu mean_b sum_a (relu(mu - 1.1)^2 + relu(-mu - 1.1)^2)`` to what the PPO loss sends back,
        which is the gradient of the PPO loss plus that term (it depends on the means only), clipped with
        the rest by rsl-rl's gradient clipping. Non-finite means (none reach a mini-batch) count as 0."""
        with torch.no_grad():
            m = torch.nan_to_num(mu.detach().float(), nan=0.0, posinf=0.0, neginf=0.0)
            over, under = bounds_excess(m)
            self._bounds.append(torch.stack((bounds_loss(m).mean(), (m.abs() > 1.0).float().mean())))
        if self.bounds_loss_coef > 0 and mu.requires_grad:
            step = (over - under) * (2.0 * self.bounds_loss_coef / max(1, m.shape[0]))  # d(coef * loss) / d mu
            mu.register_hook(lambda g: g + step.to(g.dtype))

    @property
    def step_learning_rate(self) -> float:
        """The rate the optimiser steps with: rsl-rl's ``learning_rate`` x :attr:`lr_scale`."""
        return self.learning_rate * self.lr_scale

    def set_step_learning_rate(self, lr: float) -> None:
        """Set the rate the optimiser steps with (e.g. from a checkpoint)."""
        self.learning_rate = float(lr) / self.lr_scale
        self._set_group_lr(self.learning_rate)

    def _cap_schedule(self) -> None:
        """Hold the schedule's rate at or below the ceiling (``learning_rate_max``): applied before every
        optimiser step, right after rsl-rl's per mini-batch ``x 1.5``, so the schedule's state never
        winds up above it (a rate at the ceiling comes down at the first ``/ 1.5``)."""
        if self._lr_cap is not None and self.learning_rate > self._lr_cap:
            self.learning_rate = self._lr_cap

    def _before_step(self, optimizer, args, kwargs) -> None:
        """Optimiser step pre-hook: the ceiling, then the scaled rate for this step (returns None: a
        value would replace the step's arguments). A sync-free update sets its groups' rates itself."""
        if self._device_lr is not None:
            return
        self._cap_schedule()
        self._set_group_lr(self.step_learning_rate)

    def _set_group_lr(self, lr) -> None:
        """Every group's rate but the std's fixed one (``lr``: a float, or a tensor in a sync-free update)."""
        if self._device_lr is not None and not isinstance(lr, torch.Tensor):
            return  # the post-step hook of a sync-free update: the groups keep their tensor rate
        for g in self.optimizer.param_groups:
            if not g.get("fixed_lr"):
                g["lr"] = lr

    def _std_parameter(self) -> torch.nn.Parameter:
        """The actor's learned std parameter (rsl-rl's Gaussian: ``log_std_param`` or ``std_param``)."""
        dist = getattr(self.actor, "distribution", None)
        for name in ("log_std_param", "std_param"):
            p = getattr(dist, name, None)
            if isinstance(p, torch.nn.Parameter) and p.requires_grad:
                return p
        raise ValueError("log_std_lr: the actor's distribution has no learned std parameter "
                         f"({type(dist).__name__}); leave --log-std-lr out")

    def _optimizer_order(self) -> list[torch.nn.Parameter]:
        """Every optimised parameter in the optimiser's order (its state's indices)."""
        return [q for g in self.optimizer.param_groups for q in g["params"]]

    def _fixed_rates(self, optimizer, args, kwargs) -> None:
        """Optimiser step pre-hook: the std group's fixed rate (rsl-rl's schedule sets every group's)."""
        for g in optimizer.param_groups:
            if g.get("fixed_lr"):
                g["lr"] = self.log_std_lr

    def _regroup_optimizer_state(self, state: dict) -> dict:
        """An optimiser state dict of a run with the other grouping (one group, or the std apart), in this
        optimiser's: each parameter's Adam state moves to its index here; the hyper-parameters come from the
        saved group 0 (the schedule's), the std group's rate is :attr:`log_std_lr`."""
        saved = state["param_groups"]
        if len(saved) not in (1, 2):
            raise ValueError(f"optimizer state: {len(saved)} parameter groups; this policy's optimiser has one, "
                             "or two with the std apart (log_std_lr)")
        two = len(saved) == 2
        std = self._std_parameter()
        if two:  # the saved order: the others, then the std
            old_order = [q for q in self._single_order if q is not std] + [std]
        else:
            old_order = self._single_order
        if sum(len(g["params"]) for g in saved) != len(old_order):
            raise ValueError("optimizer state: the checkpoint's parameter count does not match this policy's")
        new_order = self._optimizer_order()
        old_ids = [i for g in saved for i in g["params"]]
        index = {id(q): i for i, q in enumerate(new_order)}
        remap = {old: index[id(old_order[k])] for k, old in enumerate(old_ids)}
        groups = []
        for g in self.optimizer.param_groups:
            h = {k: v for k, v in saved[0].items() if k not in ("params", "fixed_lr")}
            if g.get("fixed_lr"):
                h.update(lr=self.log_std_lr, fixed_lr=True)
            h["params"] = sorted(index[id(q)] for q in g["params"])
            groups.append(h)
        return {"state": {remap[i]: v for i, v in state["state"].items()}, "param_groups": groups}

    def process_env_step(self, obs, rewards, dones, extras) -> None:
        st = self.storage
        step = st.step
        values = self.transition.values  # [E, 1]: V(s_t), kept before the transition is cleared
        super().process_env_step(obs, rewards, dones, extras)
        broken = extras.get("broken") if isinstance(extras, dict) else None
        if broken is None:
            return
        if self.invalid is None or self.invalid.shape != st.rewards.shape:
            self.invalid = torch.zeros(st.rewards.shape, dtype=torch.bool, device=st.rewards.device)
        b = broken.to(st.rewards.device).view(-1, 1).bool()
        self.invalid[step] = b
        st.rewards[step] = torch.where(b, values, st.rewards[step])  # delta_t = V(s_t) - V(s_t) = 0

    @property
    def value_normalizer(self):
        """The critic's :class:`~warp_afford.models.value_norm.ValueNormalizer` (``train/run.py
        --value-norm``), or None."""
        return getattr(self._raw_critic, "value_normalizer", None)

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """rsl-rl's load; a critic with a value normaliser given a checkpoint whose critic has none (a run
        on raw returns resumed with ``--value-norm``) gets a fresh normaliser (mean 0, std 1: its outputs
        are the raw values as before) and rescales its head at the first statistics update
        (:func:`~warp_afford.models.value_norm.preserve_outputs`). ``self.value_norm_converted`` tells.
        An optimiser state of the other grouping (one group, or the std apart: ``log_std_lr``) is
        regrouped into this optimiser's first (:meth:`_regroup_optimizer_state`)."""
        vn = self.value_normalizer
        sd = loaded_dict.get("critic_state_dict")
        self.value_norm_converted = False
        if (vn is not None and isinstance(sd, dict) and (load_cfg is None or load_cfg.get("critic"))
                and not any(k.startswith("value_normalizer.") for k in sd)):
            fresh = {f"value_normalizer.{k}": v for k, v in ValueNormalizer().state_dict().items()}  # mean 0, std 1
            loaded_dict = dict(loaded_dict, critic_state_dict={**sd, **fresh})
            self.value_norm_converted = True
        osd = loaded_dict.get("optimizer_state_dict")
        if (isinstance(osd, dict) and (load_cfg is None or load_cfg.get("optimizer"))
                and len(osd.get("param_groups", ())) != len(self.optimizer.param_groups)):
            loaded_dict = dict(loaded_dict, optimizer_state_dict=self._regroup_optimizer_state(osd))
        out = super().load(loaded_dict, load_cfg, strict)
        if self.sync_free:  # a checkpoint's groups and step counters as the tensor rate needs them
            self._fused_for_tensor_rate()
        if self.value_norm_converted:
            vn.preserve_next = True
        return out

    def _critic_head_out(self) -> torch.nn.Linear:
        """The critic head's last layer (its output is the normalised value)."""
        last = [m for m in self._raw_critic.mlp.modules() if isinstance(m, torch.nn.Linear)]
        if not last:
            raise RuntimeError("the critic's head has no linear layer to rescale")
        return last[-1]

    def compute_returns(self, obs) -> None:
        super().compute_returns(obs)
        inv = self.invalid
        self._has_invalid = inv is not None and bool(inv.any())  # the one host read per iteration
        self.num_invalid_last = int(inv.sum()) if self._has_invalid else 0
        vn = self.value_normalizer
        if vn is not None:  # the rollout's values came out of the critic with these statistics
            self._value_stats_rollout = (vn.mean.clone(), vn.std.clone())
            returns = self.storage.returns[~inv] if self._has_invalid else self.storage.returns
            vn.update(returns, self.gpu_world_size if self.is_multi_gpu else 1)
            if vn.popart or vn.preserve_next:  # keep the head's values across the new statistics
                preserve_outputs(self._critic_head_out(), self._value_stats_rollout, (vn.mean, vn.std))
                self._value_stats_rollout = (vn.mean.clone(), vn.std.clone())  # the rescaled head's units
                vn.preserve_next = False
        if not self._has_invalid:
            return
        st = self.storage
        adv = st.returns - st.values  # before normalisation (super() normalised over every sample)
        if not self.normalize_advantage_per_mini_batch:
            valid = adv[~inv]
            adv = (adv - valid.mean()) / (valid.std() + 1e-8) if valid.numel() > 1 else adv
        st.advantages = torch.where(inv, torch.full_like(adv, float("nan")), adv)  # NaN marks a broken sample

    def update(self) -> dict:
        self._kls = []
        self._bounds = []
        vn = self.value_normalizer
        if vn is not None:  # the critic's head learns (R - mean) / std; its clip is in those units
            self.normalize_value_targets()
            vn.raw = True
        try:
            out = self._update()
        finally:
            kls, self._kls = self._kls, None
            bounds, self._bounds = self._bounds, None
            if vn is not None:
                vn.raw = False
        if bounds:  # one device -> host read: [bounds loss, share of |mu| > 1], mean over the mini-batches
            b = torch.stack(bounds).mean(0).tolist()
            out = dict(out, bounds=b[0], mu_beyond_clip=b[1])
        if vn is not None:
            out = dict(out, value_target_mean=float(vn.mean), value_target_std=float(vn.std))
        if kls:  # the adaptive schedule computed them (desired_kl set)
            out = dict(out, kl_start=float(kls[0]), kl_mean=float(torch.stack(kls).mean()))
        if self._per_update:
            kl = self._update_kl()
            if kl > 2.0 * self.desired_kl:
                self.learning_rate = max(RSL_LR_MIN, self.learning_rate / 1.5)
            elif 0.0 < kl < self.desired_kl / 2.0:
                self.learning_rate = min(RSL_LR_MAX, self.learning_rate * 1.5)
            self._cap_schedule()
            self._set_group_lr(self.learning_rate)
            out = dict(out, kl_mean=kl)
        return out

    def normalize_value_targets(self, storage: RolloutStorage | None = None) -> None:
        """With a value normaliser, rewrite ``storage``'s (default: this algorithm's) values and returns
        in place into the units the critic's head learns: the values in the units of the head's outputs
        (the statistics they were produced with, or the new ones once the head was rescaled: PopArt, a
        conversion), the returns with the statistics that include them. Nothing without a normaliser."""
        vn = self.value_normalizer
        if vn is None:
            return
        st = storage if storage is not None else self.storage
        mean, std = self._value_stats_rollout or (vn.mean.clone(), vn.std.clone())
        st.values.copy_(((st.values.double() - mean) / std).to(st.values.dtype))
        st.returns.copy_(vn.normalize(st.returns))

    def rollout_divergence(self, idx: torch.Tensor, storage: RolloutStorage | None = None):
        """(KL(rollout's action distribution || current policy), mean |delta mu| over the actions), both
        float32 [len(idx)], at the flat (step-major) transitions ``idx`` of ``storage`` (default: this
        algorithm's), without gradients."""
        st = storage if storage is not None else self.storage
        old = tuple(p.flatten(0, 1)[idx].float() for p in st.distribution_params)
        with torch.inference_mode():
            self.actor(st.observations.flatten(0, 1)[idx], stochastic_output=True)
            new = tuple(p.float() for p in self.actor.output_distribution_params)
            kl = self.actor.get_kl_divergence(old, new).reshape(-1).float()
        return kl, (new[0] - old[0]).abs().mean(dim=-1)

    def _update_kl(self) -> float:
        """Mean KL(rollout's action distribution || updated policy) over every ``num_mini_batches``-th
        stored transition (broken ones left out), averaged over processes."""
        st = self.storage
        idx = torch.arange(0, st.rewards.numel(), max(1, self.num_mini_batches), device=st.rewards.device)
        if self.invalid is not None and self.invalid.shape == st.rewards.shape:
            keep = ~self.invalid.flatten(0, 1).view(-1)[idx]
            idx = idx[keep] if bool(keep.any()) else idx
        kl = self.rollout_divergence(idx)[0].mean()
        if self.is_multi_gpu:
            torch.distributed.all_reduce(kl, op=torch.distributed.ReduceOp.SUM)
            kl /= self.gpu_world_size
        return float(kl)

    def _update(self) -> dict:
        loop = self._update_sync_free if self.sync_free else super().update
        if not self._has_invalid:
            return loop()
        if self.actor.is_recurrent or self.critic.is_recurrent:
            raise NotImplementedError("AffordPPO drops broken transitions from feed-forward mini-batches only")
        st = self.storage
        plain = st.mini_batch_generator

        def valid_batches(num_mini_batches: int, num_epochs: int = 8):
            for batch in plain(num_mini_batches, num_epochs):
                keep = ~torch.isnan(batch.advantages).view(-1)
                if not bool(keep.any()):  # only broken rows (tiny batches): they are yielded inert
                    batch.advantages = torch.zeros_like(batch.advantages)  # no policy gradient; returns = values
                    yield batch
                    continue
                yield RolloutStorage.Batch(**{k: _select(v, keep) if k != "hidden_states" else v
                                              for k, v in vars(batch).items()})

        st.mini_batch_generator = valid_batches  # this update only (an instance attribute)
        try:
            return loop()
        finally:
            del st.mini_batch_generator
            self._has_invalid = False

    def _fused_for_tensor_rate(self, devices: tuple[str, ...] = ("cuda",)) -> None:
        """On CUDA (``devices``), switch the optimiser's groups to the fused kernel (the one that steps
        with a tensor rate; foreach refuses one) and its step counters onto the device, as the fused kernel
        keeps them. Called at construction and after a checkpoint's optimiser state is loaded. Nothing on
        the CPU, where the single-tensor Adam takes a tensor rate (a test passes ``("cpu",)``)."""
        params = [q for g in self.optimizer.param_groups for q in g["params"]]
        if not params or params[0].device.type not in devices:
            return
        if "fused" not in self.optimizer.defaults:
            raise ValueError(f"sync_free: {type(self.optimizer).__name__} has no fused CUDA kernel to step with a "
                             "rate kept on the device; use Adam, or leave --sync-free-update out")
        for g in self.optimizer.param_groups:
            g["fused"], g["foreach"] = True, False
        for q, st in self.optimizer.state.items():
            if torch.is_tensor(st.get("step")):
                st["step"] = st["step"].to(device=q.device, dtype=torch.float32)

    def _adapt_on_device(self, kl_mean: torch.Tensor) -> None:
        """rsl-rl's per mini-batch rule on the device schedule value: / 1.5 (floor 1e-5) above 2 x desired_kl,
        x 1.5 (ceiling 1e-2) below desired_kl / 2 when the KL is > 0; then the ceiling ``learning_rate_max``
        and the scaled rate into every group but the std's fixed one."""
        lr, kl = self._device_lr, kl_mean  # compared in the KL's own dtype, as rsl-rl compares it
        lower = torch.clamp(lr / 1.5, min=RSL_LR_MIN)
        higher = torch.clamp(lr * 1.5, max=RSL_LR_MAX)
        lr = torch.where(kl > self.desired_kl * 2.0, lower, torch.where((kl < self.desired_kl / 2.0) & (kl > 0.0), higher, lr))
        self._device_lr = lr
        self._device_step_lr()

    def _device_step_lr(self) -> None:
        """The rate the groups step with, from the device schedule value: capped, scaled, in the dtype the
        optimiser reads (float32 for CUDA's fused Adam)."""
        if self._lr_cap is not None:
            self._device_lr = torch.clamp(self._device_lr, max=self._lr_cap)
        step = self._device_lr * self.lr_scale
        for g in self.optimizer.param_groups:
            if not g.get("fixed_lr"):
                g["lr"] = step.to(torch.float32) if step.device.type == "cuda" else step

    def _update_sync_free(self) -> dict:
        """One PPO update (rsl-rl's losses, in its order) with no device -> host read inside the mini-batch
        loop: the adaptive schedule on the device, the losses summed on the device, one read at the end."""
        if self.actor.is_recurrent or self.critic.is_recurrent:
            raise NotImplementedError("sync_free: feed-forward policies only; leave --sync-free-update out")
        adaptive = self.desired_kl is not None and self.schedule == "adaptive"
        dev = self.storage.rewards.device
        if adaptive:
            self._device_lr = torch.tensor(self.learning_rate, dtype=torch.float64, device=dev)
            if self.log_std_lr is not None:
                self._fixed_rates(self.optimizer, (), {})
        sums = torch.zeros(3, dtype=torch.float64, device=dev)  # value loss, surrogate loss, entropy
        clip = self.clip_param
        try:
            for batch in self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs):
                adv = batch.advantages
                if self.normalize_advantage_per_mini_batch and adv.numel() > 1:
                    with torch.no_grad():
                        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                with torch.amp.autocast(device_type=dev.type, enabled=self.use_mixed_precision, dtype=torch.bfloat16):
                    self.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0],
                               stochastic_output=True)
                    log_prob = self.actor.get_output_log_prob(batch.actions)
                    values = self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
                    params_now = tuple(self.actor.output_distribution_params)
                    entropy = self.actor.output_entropy
                    if adaptive:
                        with torch.inference_mode():
                            kl_mean = self.actor.get_kl_divergence(batch.old_distribution_params, params_now).mean()
                            if self.is_multi_gpu:  # every process then takes the same step: no broadcast
                                torch.distributed.all_reduce(kl_mean, op=torch.distributed.ReduceOp.SUM)
                                kl_mean = kl_mean / self.gpu_world_size
                        with torch.no_grad():  # a normal tensor: the optimiser reads it outside inference mode
                            self._adapt_on_device(kl_mean)
                    a = adv.squeeze(-1)
                    ratio = torch.exp(log_prob - batch.old_actions_log_prob.squeeze(-1))
                    surrogate = torch.max(-a * ratio, -a * torch.clamp(ratio, 1.0 - clip, 1.0 + clip)).mean()
                    if self.use_clipped_value_loss:
                        v_clipped = batch.values + (values - batch.values).clamp(-clip, clip)
                        value_loss = torch.max((values - batch.returns).pow(2), (v_clipped - batch.returns).pow(2)).mean()
                    else:
                        value_loss = (batch.returns - values).pow(2).mean()
                    entropy_mean = entropy.mean()
                    loss = surrogate + self.value_loss_coef * value_loss - self.entropy_coef * entropy_mean
                self.optimizer.zero_grad()
                loss.backward()
                if self.is_multi_gpu:
                    self.reduce_parameters()
                torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
                self.optimizer.step()
                sums += torch.stack([x.detach().double() for x in (value_loss, surrogate, entropy_mean)])
        finally:
            lr, self._device_lr = self._device_lr, None
            if lr is not None:  # the one read: the schedule's value back into the float rates
                self.learning_rate = float(lr)
                self._set_group_lr(self.learning_rate)
        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        n = self.num_learning_epochs * self.num_mini_batches
        value, surrogate, entropy = (sums / n).tolist()
        self.storage.clear()
        return {"value": value, "surrogate": surrogate, "entropy": entropy}
