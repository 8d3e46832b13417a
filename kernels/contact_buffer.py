"""Per-object contact buffer (CB): a fixed-capacity store of contact positions in the part frame.

Insertion (paper: "the buffer randomly evicts one record whenever a new record of contact event is
inserted"): while object k's buffer holds fewer than L records a new record is appended; once it is
full every new record replaces a uniformly random slot in [0, L). ``policy="reservoir"`` instead
keeps the t-th record (0-based) of an object with probability L/(t+1) in a uniformly random slot
(Algorithm R: the buffer is then a uniform sample of everything ever inserted); the default
``"evict"`` follows the paper.

All M records of one :meth:`ContactBuffer.insert` go in ONE launch; the per-object ordinal comes
from an atomic increment of ``num_seen[k]``. Random numbers: record i of the c-th inserted record
overall uses ``wp.rand_init(seed, (rng_counter + i) mod 2^30)``; ``rng_counter`` advances by M per
call. It lives on the device (int64 [1]), so an insert captured in a CUDA graph draws fresh slots at
every replay; it is saved in ``state_dict``.

Determinism: on the CPU threads run in order, so the buffer is a pure function of (seed, sequence of
inserts). On CUDA, records of the same object in one launch race for their ordinals: which of them
is appended and which evicts (and, when two evict the same slot, which one survives) can differ from
run to run; the random slot drawn for record i is still a function of (seed, counter, i), and
counts / num_seen are exact.
"""

from __future__ import annotations

import torch
import warp as wp

from . import _util as U

__all__ = ["ContactBuffer"]

_RNG_MOD = 1 << 30
_POLICIES = {"evict": 0, "reservoir": 1}


@wp.kernel
def _insert_kernel(
    object_ids: wp.array(dtype=wp.int32),  # [M]
    positions: wp.array(dtype=wp.vec3),  # [M] part frame
    valid: wp.array(dtype=wp.bool),  # [M] or None (all valid)
    seed: int,
    rng_counter: wp.array(dtype=wp.int64),  # [1] records inserted before this call (mod 2^30)
    policy: int,
    records: wp.array2d(dtype=wp.vec3),  # [K, L]
    counts: wp.array(dtype=wp.int32),  # [K]
    num_seen: wp.array(dtype=wp.int64),  # [K]
):
    # Thread i inserts record i into object object_ids[i]'s ring (skipped if invalid or the id
    # is out of range).
    i = wp.tid()
    if valid:
        if not valid[i]:
            return
    k = object_ids[i]
    if k < 0 or k >= records.shape[0]:
        return
    cap = records.shape[1]
    t = wp.atomic_add(num_seen, k, wp.int64(1))  # this record's ordinal for object k
    slot = int(-1)
    if t < wp.int64(cap):
        slot = int(t)
        wp.atomic_max(counts, k, slot + 1)
    else:
        state = wp.rand_init(seed, int((rng_counter[0] + wp.int64(i)) % wp.int64(1073741824)))
        if policy == 0:
            slot = wp.randi(state, 0, cap)
        else:
            tt = wp.min(t, wp.int64(2147483646))
            j = wp.randi(state, 0, int(tt) + 1)
            if j < cap:
                slot = j
    if slot >= 0:
        records[k, slot] = positions[i]


class ContactBuffer:
    """Per-object ring of contact positions (part frame).

    Args:
        num_objects: K.
        capacity: L, records per object.
        device: torch device (or string) holding the buffers.
        seed: RNG seed for the evictions.
        policy: ``"evict"`` (paper, default) or ``"reservoir"``.

    Attributes:
        positions: float32 [K, L, 3], part frame; slots >= counts[k] are undefined (zeros after reset).
        counts: int32 [K], valid records per object (min(num_seen, L)).
        num_seen: int64 [K], records ever inserted per object.
    """

    def __init__(self, num_objects: int, capacity: int, device="cpu", seed: int = 0, policy: str = "evict"):
        if num_objects < 1 or capacity < 1:
            raise ValueError(f"num_objects and capacity must be >= 1, got {num_objects}, {capacity}")
        if policy not in _POLICIES:
            raise ValueError(f"policy must be one of {sorted(_POLICIES)}, got {policy!r}")
        self.num_objects = int(num_objects)
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.seed = int(seed)
        self.policy = policy
        self.positions = torch.zeros((self.num_objects, self.capacity, 3), dtype=torch.float32, device=self.device)
        self.counts = torch.zeros((self.num_objects,), dtype=torch.int32, device=self.device)
        self.num_seen = torch.zeros((self.num_objects,), dtype=torch.int64, device=self.device)
        self._rng_counter = torch.zeros((1,), dtype=torch.int64, device=self.device)

    @property
    def rng_counter(self) -> int:
        """Records inserted so far, mod 2^30 (reads the device counter: a host sync)."""
        return int(self._rng_counter[0])

    @property
    def records(self) -> torch.Tensor:
        """float32 [K, L, 3]: the buffer (first ``counts[k]`` of row k valid), part frame."""
        return self.positions

    def insert(self, object_ids, positions, valid=None) -> None:
        """Insert M records in one launch (no host sync).

        Args:
            object_ids: int [...] object of each record (out-of-range ids, e.g. -1, are skipped).
            positions: float32 [..., 3], part frame.
            valid: optional bool [...]; False records are skipped.
            Leading dims are flattened, so ``extract_contacts`` outputs [E, C, ...] go in directly.
        """
        pos = U.as_torch(positions, "positions")
        ids = U.as_torch(object_ids, "object_ids")
        if pos.shape[-1:] != (3,) or tuple(pos.shape[:-1]) != tuple(ids.shape):
            raise ValueError(f"positions {list(pos.shape)} must be object_ids' shape {list(ids.shape)} + [3]")
        M = ids.numel()
        pos = U.float3(pos.reshape(M, 3), "positions", (M,))
        ids = U.int32(ids.reshape(M), "object_ids", (M,))
        if valid is not None:
            v = U.as_torch(valid, "valid")
            if tuple(v.shape) != tuple(U.as_torch(object_ids).shape):
                raise ValueError(f"valid {list(v.shape)} must have object_ids' shape")
            valid = U.boolean(v.reshape(M), "valid", (M,))
        for t in (pos, ids, valid):
            if t is not None and t.device != self.device:
                raise ValueError(f"inputs must be on the buffer's device {self.device}, got {t.device}")
        if M == 0:
            return
        U.launch(
            _insert_kernel,
            (M,),
            [
                U.to_wp(ids),
                U.to_wp(pos, wp.vec3),
                None if valid is None else U.to_wp(valid),
                self.seed,
                U.to_wp(self._rng_counter),
                _POLICIES[self.policy],
                U.to_wp(self.positions, wp.vec3),
                U.to_wp(self.counts),
                U.to_wp(self.num_seen),
            ],
            self.device,
        )
        self._rng_counter.add_(M).remainder_(_RNG_MOD)  # on device: graph-safe

    def reset(self, object_ids=None) -> None:
        """Empty the buffers of all objects (or of ``object_ids``); the RNG counter is kept."""
        if object_ids is None:
            self.positions.zero_()
            self.counts.zero_()
            self.num_seen.zero_()
        else:
            ids = U.as_torch(object_ids, "object_ids").to(self.device).long()
            self.positions[ids] = 0.0
            self.counts[ids] = 0
            self.num_seen[ids] = 0

    def state_dict(self) -> dict:
        """Tensors (clones) of the whole state, RNG counter included."""
        return {
            "positions": self.positions.clone(),
            "counts": self.counts.clone(),
            "num_seen": self.num_seen.clone(),
            "rng_counter": self._rng_counter[0].clone(),
            "seed": torch.tensor(self.seed, dtype=torch.int64),
            "capacity": torch.tensor(self.capacity, dtype=torch.int64),
            "policy": torch.tensor(_POLICIES[self.policy], dtype=torch.int64),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` (same K and L) into this buffer's tensors, in place."""
        pos = state["positions"]
        if tuple(pos.shape) != tuple(self.positions.shape):
            raise ValueError(f"positions shape {list(pos.shape)} != buffer {list(self.positions.shape)}")
        self.positions.copy_(pos)
        self.counts.copy_(state["counts"])
        self.num_seen.copy_(state["num_seen"])
        self._rng_counter.fill_(state["rng_counter"].to(self.device) if torch.is_tensor(state["rng_counter"])
                                else int(state["rng_counter"]))
        if "seed" in state:
            self.seed = int(state["seed"])
        if "policy" in state:
            inv = {v: k for k, v in _POLICIES.items()}
            self.policy = inv[int(state["policy"])]
