"""Start a model from a checkpoint of a model with fewer state inputs (fine-tuning).

The two-stage ablation (w/o E2E) fine-tunes the manipulation module that was pretrained without
affordance: the pretrained ``rl`` policy saw no max-affordance point (MPO), the fine-tuned one
does, so its first head layer has 3 more input columns. :func:`widen_state_dict` copies every
tensor over and, where a weight is wider by ``n`` input columns at ``insert_at``, gives the new
columns zero weight: the widened model computes exactly what the pretrained one did until
training moves those weights.
"""

from __future__ import annotations

import torch


def widen_state_dict(old: dict, new: dict, insert_at: int, n: int) -> dict:
    """``old`` (a pretrained state dict) shaped like ``new`` (the target model's state dict).

    Tensors of equal shape are copied. A 2-D ``[out, in]`` weight of ``new`` whose ``in`` is
    ``old``'s plus ``n`` gets ``old``'s columns ``[:insert_at]`` and ``[insert_at:]`` around ``n``
    zero columns at ``insert_at``. Any other difference (a key missing on either side, another
    shape) raises a ``ValueError`` naming the key and both shapes.
    """
    if n < 0 or insert_at < 0:
        raise ValueError(f"widen_state_dict: insert_at ({insert_at}) and n ({n}) must be >= 0")
    missing, extra = sorted(set(new) - set(old)), sorted(set(old) - set(new))
    if missing or extra:
        raise ValueError(f"pretrained state dict does not match the model: missing {missing}, unexpected {extra}")
    out = {}
    for k, t_new in new.items():
        t_old = old[k]
        if t_old.shape == t_new.shape:
            out[k] = t_old.detach().clone().to(t_new.dtype)
        elif (t_old.dim() == 2 and t_new.dim() == 2 and t_new.shape[0] == t_old.shape[0]
              and t_new.shape[1] == t_old.shape[1] + n and insert_at <= t_old.shape[1]):
            w = torch.zeros_like(t_new)
            w[:, :insert_at] = t_old[:, :insert_at]
            w[:, insert_at + n :] = t_old[:, insert_at:]
            out[k] = w
        else:
            raise ValueError(f"pretrained {k!r} has shape {tuple(t_old.shape)}; the model's is {tuple(t_new.shape)} "
                             f"(only {n} input columns inserted at {insert_at} can be widened)")
    return out
