"""The DQN Replay Dataset format, and the datasets ISW-BC trains on.

On disk (Agarwal et al., 2020; Dopamine's ``OutOfGraphReplayBuffer``), one directory per
game/run holds, per checkpoint ``N``, gzipped ``np.save`` files:

- ``$store$_observation_ckpt.N.gz``: ``uint8 [n, 84, 84]`` single frames (ALE), or
  ``uint8 [n, C, H, W]`` frames of ``C`` channels (MinAtar: ``[n, C, 10, 10]``, 0/1);
- ``$store$_action_ckpt.N.gz``: ``int32 [n]``, the action taken at frame ``i``;
- ``$store$_reward_ckpt.N.gz``: ``float32 [n]``;
- ``$store$_terminal_ckpt.N.gz``: ``uint8 [n]``, 1 when the episode ended after step ``i``;
- ``add_count_ckpt.N.gz`` (scalar) and ``invalid_range_ckpt.N.gz`` (indices).

Frames are stored once, as ``uint8``; the 4-frame state of transition ``i`` is built at
sampling time from frames ``i-3 .. i``, with the frames of an earlier episode (or from
before the start of the slice, or of another buffer) replaced by zeros, as Dopamine does.
So memory stays at the raw frame bytes plus a few bytes per transition
(:data:`BYTES_PER_TRANSITION`), not four stacked frames.

The frame shape is read from the stored arrays and the stack depth is an argument of
the datasets (``stack``, :data:`STACK` by default): a state is ``uint8 [stack * C, H, W]``
(``C = 1`` for single frames), so ALE data give ``[4, 84, 84]`` and MinAtar data, read
with ``stack=1``, give its ``[C, 10, 10]`` state (``recipes/atari/minatar.py``).
"""

from __future__ import annotations

import gzip
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from lightning_iswbc import UnionDataset

STACK = 4
FRAME_SHAPE = (84, 84)
# Held per transition: one uint8 frame, an int16 action, a bool terminal and a bool
# "stack cut" flag (terminal or end of a buffer slice).
BYTES_PER_TRANSITION = FRAME_SHAPE[0] * FRAME_SHAPE[1] + 2 + 1 + 1
_KEYS = {"observation": np.uint8, "action": np.int32, "reward": np.float32, "terminal": np.uint8}


# --------------------------------------------------------------------------- format
def _path(directory: str, name: str, ckpt: int) -> str:
    return os.path.join(directory, f"{name}_ckpt.{ckpt}.gz")


def write_checkpoint(
    directory: str,
    ckpt: int,
    observation: np.ndarray,
    action: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    frame_shape: tuple[int, ...] = FRAME_SHAPE,
) -> None:
    """Write one checkpoint in the DQN Replay Dataset layout (what the loader reads).

    ``frame_shape`` is the shape of one stored frame: ``(84, 84)`` (ALE single frames) or
    ``(C, H, W)`` (frames of ``C`` channels, e.g. MinAtar's ``(C, 10, 10)``).

    Files are written under a temporary name and renamed, so a crash never leaves a
    checkpoint that looks complete.
    """
    n = len(observation)
    arrays = {"observation": observation, "action": action, "reward": reward, "terminal": terminal}
    for k, v in arrays.items():
        if len(v) != n:
            raise ValueError(f"`{k}` has {len(v)} entries but `observation` has {n}")
    if len(frame_shape) not in (2, 3):
        raise ValueError(f"`frame_shape` should be (H, W) or (C, H, W), got {frame_shape}")
    if observation.shape[1:] != tuple(frame_shape):
        kind = "single frames" if len(frame_shape) == 2 else "frames"
        raise ValueError(f"frames should be {tuple(frame_shape)} {kind}, got {observation.shape[1:]}")
    os.makedirs(directory, exist_ok=True)
    out = {f"$store$_{k}": np.ascontiguousarray(v, dtype=_KEYS[k]) for k, v in arrays.items()}
    out["add_count"] = np.array(n, dtype=np.int64)
    out["invalid_range"] = np.zeros(0, dtype=np.int64)
    # Observation last: its presence marks a complete checkpoint.
    for name in sorted(out, key=lambda s: s.endswith("observation")):
        tmp = _path(directory, name, ckpt) + ".tmp"
        with gzip.open(tmp, "wb", compresslevel=1) as f:
            np.save(f, out[name], allow_pickle=False)
        os.replace(tmp, _path(directory, name, ckpt))


def checkpoint_exists(directory: str, ckpt: int) -> bool:
    """True when all four ``$store$`` arrays of checkpoint ``ckpt`` are in ``directory``."""
    return all(os.path.exists(_path(directory, f"$store$_{k}", ckpt)) for k in _KEYS)


def read_checkpoint(directory: str, ckpt: int, first: int | None = None) -> dict[str, np.ndarray]:
    """Read checkpoint ``ckpt`` (frames, actions, rewards, terminals), first ``first`` only.

    Loaded with ``allow_pickle=False``: replay files are data, never code.

    Raises:
        FileNotFoundError: naming the missing file and the files that are there.
        ValueError: on arrays of the wrong shape or mismatched lengths.
    """
    out = {}
    for k in _KEYS:
        p = _path(directory, f"$store$_{k}", ckpt)
        if not os.path.exists(p):
            have = sorted(os.listdir(directory)) if os.path.isdir(directory) else []
            raise FileNotFoundError(f"no {os.path.basename(p)} in {directory!r} (found: {have[:12]})")
        try:
            with gzip.open(p, "rb") as f:
                a = np.load(f, allow_pickle=False)
        except (OSError, EOFError, ValueError) as err:  # truncated gzip, not .npy, or pickled objects
            raise ValueError(f"{p} is not a readable gzipped .npy array (truncated, or pickled objects, "
                             f"which are never loaded): {err}") from err  # fmt: skip
        out[k] = a[:first] if first is not None else a
    n = len(out["observation"])
    if n == 0:
        raise ValueError(f"checkpoint {ckpt} in {directory!r} holds no frames")
    if out["observation"].ndim not in (3, 4) or out["observation"].dtype != np.uint8:
        raise ValueError(
            f"observations should be uint8 [n, 84, 84] single frames or [n, C, H, W] frames, got "
            f"{out['observation'].dtype} {out['observation'].shape} in checkpoint {ckpt}"
        )
    for k in ("action", "reward", "terminal"):
        if len(out[k]) != n:
            raise ValueError(f"checkpoint {ckpt}: `{k}` has {len(out[k])} entries but there are {n} frames")
    return out


# --------------------------------------------------------------------------- datasets
class ReplayDataset(Dataset[dict[str, Tensor]]):
    """Transitions of one or more replay slices; samples ``{"obs": uint8 [4, 84, 84], "action", "is_init"}``
    (``is_init``: the first step of an episode or a slice, which episode pooling of weights and DemoDICE read).

    Slices are concatenated; a stack never reaches across a terminal or into another
    slice: those frames are zeros. ``obs`` is ``[stack * C, H, W]`` in general: frames of
    ``C`` channels (``[n, C, H, W]`` arrays) are stacked channel-wise, oldest first.

    Args:
        slices: dicts with ``observation``, ``action`` and ``terminal`` arrays
            (from :func:`read_checkpoint`), all with the same frame shape.
        stack: frames per state: :data:`STACK` (4) for ALE single frames, 1 for MinAtar.
        with_next: samples also carry ``next_obs`` (the stack after the step; the same
            stack where the episode or the slice ends) and ``done`` (1.0 at a terminal or a
            slice end), which DemoDICE needs. Built at sampling time too: nothing more is stored.
    """

    def __init__(self, slices: Sequence[dict[str, np.ndarray]], with_next: bool = False, stack: int = STACK) -> None:
        if not slices:
            raise ValueError("ReplayDataset needs at least one replay slice")
        if stack < 1:
            raise ValueError(f"`stack` should be >= 1, got {stack}")
        shapes = {s["observation"].shape[1:] for s in slices}
        if len(shapes) != 1:
            raise ValueError(f"every slice should hold frames of one shape, got {sorted(shapes)}")
        self.stack = stack
        # One zero frame appended: the padding of every stack, so a batch is one gather.
        zero = np.zeros((1, *slices[0]["observation"].shape[1:]), np.uint8)
        self.frames = torch.from_numpy(np.concatenate([s["observation"] for s in slices] + [zero]))
        self.actions = torch.from_numpy(np.concatenate([s["action"] for s in slices]).astype(np.int16))
        self.terminals = torch.from_numpy(np.concatenate([s["terminal"] for s in slices]).astype(bool))
        cut = self.terminals.clone()
        ends = np.cumsum([len(s["observation"]) for s in slices])
        cut[torch.as_tensor(ends - 1)] = True
        self._cut = cut  # a stack never reaches back past a cut
        self.slice_ends = ends
        self.with_next = with_next
        if (self.actions < 0).any():
            raise ValueError("actions should be >= 0 (indices into the game's minimal action set)")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays."""
        return sum(t.numel() * t.element_size() for t in (self.frames, self.actions, self.terminals, self._cut))

    def stack_indices(self, idx: Tensor) -> tuple[Tensor, Tensor]:
        """Frame indices ``[n, stack]`` (oldest first), the zero frame where a stack has no real one."""
        stack = self.stack
        offsets = torch.arange(stack - 1, -1, -1)
        src = idx[:, None] - offsets[None, :]
        valid = torch.ones_like(src, dtype=torch.bool)
        # Walk back from the newest frame: frame i-k is valid if i-k+1 was and i-k is not
        # the end of an episode (or of a slice) nor before the start.
        for k in range(1, stack):
            j = idx - k
            ok = (j >= 0) & ~self._cut[j.clamp(min=0)]
            valid[:, stack - 1 - k] = valid[:, stack - k] & ok
        return torch.where(valid, src, len(self)), valid

    def __getitems__(self, indices: Sequence[int] | Tensor) -> dict[str, Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        src, _ = self.stack_indices(idx)
        out = {"obs": self._states(src), "action": self.actions[idx].long(),
               "is_init": (idx == 0) | self._cut[(idx - 1).clamp(min=0)]}  # fmt: skip
        if self.with_next:
            end = self._cut[idx]
            nxt, _ = self.stack_indices(torch.where(end, idx, idx + 1))
            out["next_obs"] = self._states(nxt)
            out["done"] = end.float()
        return out

    def _states(self, src: Tensor) -> Tensor:
        """Frames ``[n, stack, (C,) H, W]`` as states ``[n, stack * C, H, W]``."""
        x = self.frames[src]
        return x.flatten(1, 2) if x.ndim == 5 else x

    def initial_indices(self) -> Tensor:
        """Indices of the first step of every episode (and slice)."""
        starts = torch.zeros(len(self), dtype=torch.bool)
        starts[0] = True
        starts[1:] = self._cut[:-1]
        return starts.nonzero().reshape(-1)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        b = self.__getitems__([int(index)])
        return {k: v[0] for k, v in b.items()}


class ReplayView(Dataset[dict[str, Tensor]]):
    """Transitions ``[start, stop)`` of a :class:`ReplayDataset`, sharing its frames (no copy)."""

    def __init__(self, base: ReplayDataset, start: int, stop: int) -> None:
        if not 0 <= start < stop <= len(base):
            raise ValueError(f"a view needs 0 <= start < stop <= {len(base)}, got [{start}, {stop})")
        self.base, self.start, self.stop = base, start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitems__(self, indices: Sequence[int] | Tensor) -> dict[str, Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= len(self)):
            raise IndexError(f"indices should lie in [0, {len(self)}), got [{int(idx.min())}, {int(idx.max())}]")
        return self.base.__getitems__(idx + self.start)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        b = self.__getitems__([int(index)])
        return {k: v[0] for k, v in b.items()}


class ReplayUnion(UnionDataset):
    """The union ``D_E ∪ D_S`` of replay data, fetched a whole batch at a time.

    The core :class:`~lightning_iswbc.UnionDataset` has no ``__getitems__``: its batches
    and the callback's full-union passes would build every 4-frame stack one sample at a
    time. This subclass stores expert and supplementary slices once, in one
    :class:`ReplayDataset` (``self.all``, expert first as the core's index contract says),
    answers a batch of union indices with one gather, and exposes the expert and
    supplementary parts as views of it.
    """

    def __init__(
        self,
        expert: dict[str, np.ndarray],
        supplementary: Sequence[dict[str, np.ndarray]],
        is_corrupted: Tensor | None = None,
        with_next: bool = False,
        stack: int = STACK,
    ) -> None:
        self.all = ReplayDataset([expert, *supplementary], with_next=with_next, stack=stack)
        n_e = len(expert["action"])
        self.expert_data = ReplayView(self.all, 0, n_e)
        self.supplementary_data = ReplayView(self.all, n_e, len(self.all))
        super().__init__(self.expert_data, self.supplementary_data, is_corrupted)
        # Union index ranges of each buffer, expert first: what the batch sampler splits over.
        ends = self.all.slice_ends
        self.buffer_ranges = [(int(a), int(b)) for a, b in zip([0, *ends[:-1]], ends, strict=True)]

    def __getitems__(self, indices: Sequence[int] | Tensor) -> dict[str, Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        batch = self.all.__getitems__(idx)
        batch["index"] = idx
        batch["is_expert"] = idx < self.num_expert
        return batch

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        b = self.__getitems__([int(index)])
        return {k: v[0] for k, v in b.items()}


class SplitBatchSampler(Sampler[list[int]]):
    """Batches drawn with replacement, split evenly across index ranges (buffers).

    Each batch takes ``batch_size // len(ranges)`` indices from every range (the remainder
    goes to the first ranges), so buffers count equally whatever their sizes, as in the
    published Atari code. The draw is a pure function of ``(seed, epoch)``.

    Args:
        ranges: ``[(start, stop), ...]`` index ranges, one per buffer.
        batch_size: indices per batch.
        num_batches: batches per epoch.
        seed: seed of the draws.
    """

    def __init__(self, ranges: Sequence[tuple[int, int]], batch_size: int, num_batches: int, seed: int = 0) -> None:
        if not ranges or any(b <= a for a, b in ranges):
            raise ValueError(f"`ranges` should be non-empty (start, stop) pairs with stop > start, got {list(ranges)}")
        if batch_size < len(ranges):
            raise ValueError(f"`batch_size` ({batch_size}) should be >= the number of buffers ({len(ranges)})")
        if num_batches < 1:
            raise ValueError(f"`num_batches` should be >= 1, got {num_batches}")
        self.ranges, self.batch_size, self.num_batches, self.seed = list(ranges), batch_size, num_batches, seed
        self.epoch = 0
        base, extra = divmod(batch_size, len(self.ranges))
        self.counts = [base + (i < extra) for i in range(len(self.ranges))]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        for _ in range(self.num_batches):
            parts = [a + torch.randint(b - a, (c,), generator=g) for (a, b), c in zip(self.ranges, self.counts, strict=True)]
            yield torch.cat(parts).tolist()


# --------------------------------------------------------------------------- settings
@dataclass
class ReplayData:
    """What one setting of one game gives the learners."""

    union: ReplayUnion
    expert: ReplayView
    num_actions: int


def load_setting(
    directory: str,
    setting: str = "full_replay",
    *,
    expert_ckpt: int = 49,
    supplementary_ckpts: Sequence[int] = (45, 46, 47, 48),
    first: int | None = 100_000,
    noisy_ckpt: int = 45,
    num_actions: int | None = None,
    seed: int = 0,
    with_next: bool = False,
    stack: int = STACK,
) -> ReplayData:
    """Expert = checkpoint ``expert_ckpt``, supplementary = ``supplementary_ckpts``,
    the first ``first`` transitions of each.

    ``setting="noisy_expert"`` replaces the actions of checkpoint ``noisy_ckpt`` by
    uniform random actions (seeded), and flags those samples as corrupted (diagnostics
    only; the learners never see the flags). ``with_next`` adds ``next_obs`` and ``done`` to
    every sample (DemoDICE). ``stack``: frames per state (1 for MinAtar).

    Raises:
        ValueError: on an unknown setting or a noisy checkpoint that is not supplementary.
    """
    if setting not in ("full_replay", "noisy_expert"):
        raise ValueError(f"`setting` should be 'full_replay' or 'noisy_expert', got {setting!r}")
    if setting == "noisy_expert" and noisy_ckpt not in supplementary_ckpts:
        raise ValueError(f"`noisy_ckpt` {noisy_ckpt} should be one of the supplementary checkpoints {list(supplementary_ckpts)}")
    expert = read_checkpoint(directory, expert_ckpt, first)
    supp = [read_checkpoint(directory, c, first) for c in supplementary_ckpts]
    if num_actions is None:
        num_actions = 1 + int(max(int(s["action"].max()) for s in [expert, *supp]))
    flags = []
    for c, s in zip(supplementary_ckpts, supp, strict=True):
        noisy = setting == "noisy_expert" and c == noisy_ckpt
        if noisy:
            rng = np.random.default_rng([seed, c])
            s["action"] = rng.integers(num_actions, size=len(s["action"])).astype(np.int32)
        flags.append(np.full(len(s["action"]), noisy))
    union = ReplayUnion(
        expert,
        supp,
        torch.from_numpy(np.concatenate(flags)) if setting == "noisy_expert" else None,
        with_next=with_next,
        stack=stack,
    )
    return ReplayData(union=union, expert=union.expert_data, num_actions=num_actions)
