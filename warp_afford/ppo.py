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
Two more device -> host reads per iteration.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage


def _select(v, keep: torch.Tensor):
    """``v`` (a tensor, TensorDict, tuple of them or None) at the rows ``keep`` (bool [B])."""
    if v is None:
        return None
    if isinstance(v, tuple):
        return tuple(_select(x, keep) for x in v)
    return v[keep]


class AffordPPO(PPO):
    """PPO whose updates never see a transition of a broken env (see the module docstring)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.invalid: torch.Tensor | None = None
        """bool [T, E, 1]: the rollout's transitions of broken envs (rewritten every rollout)."""
        self.num_invalid_last = 0
        """Broken transitions left out of the last update."""
        self._has_invalid = False
        self._kls: list[torch.Tensor] | None = None  # mean KL of each mini-batch of the running update
        kl_divergence = self.actor.get_kl_divergence

        def recorded_kl(old, new):
            kl = kl_divergence(old, new)
            if self._kls is not None:
                self._kls.append(kl.detach().float().mean())
            return kl

        self.actor.get_kl_divergence = recorded_kl  # this instance only: what PPO.update calls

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

    def compute_returns(self, obs) -> None:
        super().compute_returns(obs)
        inv = self.invalid
        self._has_invalid = inv is not None and bool(inv.any())  # the one host read per iteration
        self.num_invalid_last = int(inv.sum()) if self._has_invalid else 0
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
        try:
            out = self._update()
        finally:
            kls, self._kls = self._kls, None
        if kls:  # the adaptive schedule computed them (desired_kl set)
            out = dict(out, kl_start=float(kls[0]), kl_mean=float(torch.stack(kls).mean()))
        return out

    def _update(self) -> dict:
        if not self._has_invalid:
            return super().update()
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
            return super().update()
        finally:
            del st.mini_batch_generator
            self._has_invalid = False
