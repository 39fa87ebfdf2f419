"""The batch type of trajcert: :class:`Scenes` (DESIGN.md section 2).

A batch holds B scenes with A agents each, H observed and T future steps. Only the *target*
agent's past is ever smoothed or attacked; models receive positions only.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

__all__ = ["FLOAT32_WARN_METRES", "Scenes"]

#: Scenes warns when the target's float32 coordinates reach this far from the origin (metres):
#: float32 then resolves about 1 mm or worse, enough to bias attacks and whitened norms.
FLOAT32_WARN_METRES = 1.0e4


def _bad(field_name: str, message: str, scene: int | None = None) -> ValueError:
    where = f" (scene {scene})" if scene is not None else ""
    return ValueError(f"Scenes.{field_name}{where}: {message}")


def _warn_if_far(target_past: Tensor) -> None:
    """A UserWarning when the target's observed float32 (or coarser) coordinates exceed
    FLOAT32_WARN_METRES (the past only: the part that is smoothed and attacked; cheap)."""
    if target_past.dtype == torch.float64 or target_past.numel() == 0:
        return
    reach = float(target_past.detach().abs().amax())
    if reach > FLOAT32_WARN_METRES:
        warnings.warn(
            f"Scenes: the target's coordinates reach {reach:.0f} m from the origin in {target_past.dtype} "
            f"(resolution about {reach * torch.finfo(target_past.dtype).eps:.1e} m); make them scene-local "
            "(subtract the target's last observed position, as the trajectories.datasets loaders do) or "
            "use float64",
            UserWarning,
            stacklevel=4,
        )


def _as_long(value: Any, batch: int, field_name: str) -> Tensor:
    t = torch.as_tensor(value)
    if t.dim() == 0:
        t = t.expand(batch).clone()
    if t.dim() != 1 or t.shape[0] != batch:
        raise _bad(field_name, f"expected shape [B={batch}] or a scalar, got {tuple(t.shape)}")
    if t.is_floating_point() and not torch.all(t == t.round()):
        raise _bad(field_name, "expected integer indices")
    return t.long()


@dataclass
class Scenes:
    """A batch of B scenes (validated in ``__post_init__``; ``dataclasses.replace`` re-validates).

    Fields
    ------
    past : Tensor [B, A, H, 2]
        Observed positions in metres, oldest first; index ``H - 1`` is time 0. Non-target agents
        may be NaN where they were not observed (padding); the target's past must be finite.
    future : Tensor [B, A, T, 2]
        Future positions in metres; NaN marks missing steps (see :attr:`future_mask`).
    dt : float
        Time step in seconds (> 0).
    target : Tensor [B] (long)
        Index of the agent whose future is predicted and whose past an attacker may alter.
        A Python int is broadcast to all scenes.
    ego : Tensor [B] (long) or None
        Index of the vehicle the prediction serves (L-GAP: ``ego``), if any.
    scene_id : Tensor [B] (long) or None
        An identifier per scene (row index in the source data set by default of the loaders).
    group_id : Tensor [B] (long) or None
        The group used for held-out splits (L-GAP: subject id; ETH/UCY: scene file index).
    agent_names : tuple of str or None
        Names of the A agent slots, e.g. ``("ego", "tar")``.
    info : dict of str -> Tensor [B, ...] or None
        Per-scene labels that travel with indexing, ``repeat`` and ``cat`` (L-GAP: ``accepted``,
        ``path_id``, ``t0``).
    meta : dict
        Free, map-free metadata that is not batched (source, units, ...).
    """

    past: Tensor
    future: Tensor
    dt: float
    target: Tensor | int = 0
    ego: Tensor | int | None = None
    scene_id: Tensor | None = None
    group_id: Tensor | None = None
    agent_names: tuple[str, ...] | None = None
    info: dict[str, Tensor] | None = None
    meta: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        B, A, H = self._check_positions()
        self._check_dt()
        self._check_indices(B, A)
        self._check_info(B)
        self._check_agent_names(A)
        tp = self.target_past
        finite = torch.isfinite(tp).all(dim=-1).all(dim=-1)
        if not bool(finite.all()):
            i = int((~finite).nonzero()[0, 0])
            raise _bad("past", f"target's observed past [H={H}, 2] has non-finite values", scene=i)
        _warn_if_far(tp)

    def _check_positions(self) -> tuple[int, int, int]:
        """Coerce ``past`` and ``future`` to tensors and check their shapes; returns (B, A, H)."""
        if not isinstance(self.past, Tensor):
            self.past = torch.as_tensor(self.past, dtype=torch.float32)
        if not isinstance(self.future, Tensor):
            self.future = torch.as_tensor(self.future, dtype=torch.float32)
        if self.past.dim() != 4 or self.past.shape[-1] != 2:
            raise _bad("past", f"expected shape [B, A, H, 2], got {tuple(self.past.shape)}")
        if self.future.dim() != 4 or self.future.shape[-1] != 2:
            raise _bad("future", f"expected shape [B, A, T, 2], got {tuple(self.future.shape)}")
        B, A, H, _ = self.past.shape
        if self.future.shape[0] != B:
            raise _bad("future", f"expected B={B} scenes like past, got {self.future.shape[0]}")
        if self.future.shape[1] != A:
            raise _bad("future", f"expected A={A} agents like past [B, A, H, 2], got {self.future.shape[1]}")
        if H < 2:
            raise _bad("past", f"expected at least H=2 observed steps, got shape {tuple(self.past.shape)}")
        if not self.past.is_floating_point() or not self.future.is_floating_point():
            raise _bad("past", "expected floating point positions")
        return B, A, H

    def _check_dt(self) -> None:
        try:
            dt = float(self.dt)
        except (TypeError, ValueError):
            raise _bad("dt", f"expected a positive number of seconds, got {self.dt!r}") from None
        if not (dt > 0) or dt != dt or dt == float("inf"):
            raise _bad("dt", f"expected a positive finite number of seconds, got {self.dt!r}")
        self.dt = dt

    def _agent_index(self, value: Any, B: int, A: int, field_name: str) -> Tensor:
        """``value`` (a [B] tensor or a scalar) as [B] long on ``past``'s device, each in [0, A)."""
        index = _as_long(value, B, field_name).to(self.past.device)
        bad = (index < 0) | (index >= A)
        if bad.any():
            i = int(bad.nonzero()[0, 0])
            raise _bad(field_name, f"index {int(index[i])} out of range [0, {A})", scene=i)
        return index

    def _check_indices(self, B: int, A: int) -> None:
        self.target = self._agent_index(self.target, B, A, "target")
        if self.ego is not None:
            self.ego = self._agent_index(self.ego, B, A, "ego")
        if self.scene_id is not None:
            self.scene_id = _as_long(self.scene_id, B, "scene_id")
        if self.group_id is not None:
            self.group_id = _as_long(self.group_id, B, "group_id")

    def _check_info(self, B: int) -> None:
        if self.info is None:
            return
        self.info = {k: torch.as_tensor(v) for k, v in self.info.items()}
        for k, v in self.info.items():
            if v.dim() == 0 or v.shape[0] != B:
                raise _bad("info", f"label {k!r}: expected shape [B={B}, ...], got {tuple(v.shape)}")

    def _check_agent_names(self, A: int) -> None:
        if self.agent_names is None:
            return
        self.agent_names = tuple(self.agent_names)
        if len(self.agent_names) != A:
            raise _bad("agent_names", f"expected {A} names (one per agent), got {len(self.agent_names)}")

    # ------------------------------------------------------------------ shapes
    @property
    def B(self) -> int:
        return self.past.shape[0]

    @property
    def A(self) -> int:
        return self.past.shape[1]

    @property
    def H(self) -> int:
        return self.past.shape[2]

    @property
    def T(self) -> int:
        return self.future.shape[2]

    def __len__(self) -> int:
        return self.B

    @property
    def device(self) -> torch.device:
        return self.past.device

    # ------------------------------------------------------------------ target views
    @property
    def _rows(self) -> Tensor:
        return torch.arange(self.B, device=self.past.device)

    @property
    def target_index(self) -> Tensor:
        """[B] long: ``target`` as a tensor (``__post_init__`` turns an int into one; an int assigned
        later is broadcast here the same way)."""
        if isinstance(self.target, Tensor):
            return self.target
        return _as_long(self.target, self.B, "target").to(self.past.device)

    @property
    def target_past(self) -> Tensor:
        """The target's observed positions, [B, H, 2] (differentiable view of ``past``)."""
        return self.past[self._rows, self.target_index]

    @property
    def target_future(self) -> Tensor:
        """The target's future positions, [B, T, 2], NaN where missing."""
        return self.future[self._rows, self.target_index]

    @property
    def future_mask(self) -> Tensor:
        """[B, T] bool, True where the target's future step is observed."""
        return torch.isfinite(self.target_future).all(dim=-1)

    @property
    def agent_mask(self) -> Tensor:
        """[B, A] bool, True where an agent is observed at the last past step (time 0)."""
        return torch.isfinite(self.past[:, :, -1]).all(dim=-1)

    # ------------------------------------------------------------------ batch operations
    def _batched_fields(self) -> list[str]:
        return ["past", "future", "target", "ego", "scene_id", "group_id"]

    def __getitem__(self, index: int | slice | Sequence[int] | Tensor) -> Scenes:
        """Select scenes; an int keeps the batch dimension (B = 1)."""
        if isinstance(index, int):
            if not -self.B <= index < self.B:
                raise IndexError(f"scene index {index} out of range for B={self.B}")
            index = slice(index % self.B, index % self.B + 1)
        elif not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.past.device)
            if index.dtype == torch.bool:
                index = index.nonzero().flatten()
            index = index.long()
        changes = {}
        for name in self._batched_fields():
            value = getattr(self, name)
            if value is not None:
                changes[name] = value[index] if isinstance(index, slice) else value[index.to(value.device)]
        if self.info is not None:
            changes["info"] = {
                k: v[index] if isinstance(index, slice) else v[index.to(v.device)]
                for k, v in self.info.items()
            }
        return dataclasses.replace(self, **changes)

    def to(self, device: torch.device | str) -> Scenes:
        """Move every tensor field to ``device``."""
        changes = {
            n: getattr(self, n).to(device) for n in self._batched_fields() if getattr(self, n) is not None
        }
        if self.info is not None:
            changes["info"] = {k: v.to(device) for k, v in self.info.items()}
        return dataclasses.replace(self, **changes)

    def repeat(self, n: int) -> Scenes:
        """Each scene repeated n times, scene-major: [s0, s0, ..., s1, s1, ...] (B * n scenes).

        Differentiable with respect to ``past``.
        """
        if n < 1:
            raise ValueError(f"Scenes.repeat: expected n >= 1, got {n}")
        changes = {
            name: getattr(self, name).repeat_interleave(n, dim=0)
            for name in self._batched_fields()
            if getattr(self, name) is not None
        }
        if self.info is not None:
            changes["info"] = {k: v.repeat_interleave(n, dim=0) for k, v in self.info.items()}
        return dataclasses.replace(self, **changes)

    def with_target_past(self, target_past: Tensor) -> Scenes:
        """A copy whose target past is ``target_past`` [B, H, 2]; differentiable w.r.t. it."""
        if target_past.shape != (self.B, self.H, 2):
            raise _bad(
                "past",
                f"replacement target past: expected shape [B={self.B}, H={self.H}, 2], "
                f"got {tuple(target_past.shape)}",
            )
        past = self.past.clone().to(target_past.dtype)
        past = past.index_put((self._rows, self.target_index), target_past)
        return dataclasses.replace(self, past=past)

    def with_target_future(self, target_future: Tensor) -> Scenes:
        """A copy whose target future is ``target_future`` [B, T, 2]."""
        if target_future.shape != (self.B, self.T, 2):
            raise _bad(
                "future",
                f"replacement target future: expected shape [B={self.B}, T={self.T}, 2], "
                f"got {tuple(target_future.shape)}",
            )
        future = self.future.clone().to(target_future.dtype)
        future = future.index_put((self._rows, self.target_index), target_future)
        return dataclasses.replace(self, future=future)

    def detach(self) -> Scenes:
        return dataclasses.replace(self, past=self.past.detach(), future=self.future.detach())

    @staticmethod
    def cat(batches: Sequence[Scenes]) -> Scenes:
        """Concatenate batches with equal A, H, T and dt."""
        if not batches:
            raise ValueError("Scenes.cat: expected at least one batch")
        first = batches[0]
        for i, b in enumerate(batches):
            if (b.A, b.H, b.T) != (first.A, first.H, first.T) or b.dt != first.dt:
                raise ValueError(
                    f"Scenes.cat: batch {i} has (A, H, T, dt) = {(b.A, b.H, b.T, b.dt)}, "
                    f"expected {(first.A, first.H, first.T, first.dt)}"
                )
        changes: dict[str, Any] = {}
        for name in first._batched_fields():
            values = [getattr(b, name) for b in batches]
            if all(v is not None for v in values):
                changes[name] = torch.cat(values, dim=0)
            else:
                changes[name] = None
        infos = [b.info for b in batches if b.info is not None]
        if len(infos) == len(batches) and all(set(i) == set(infos[0]) for i in infos):
            changes["info"] = {k: torch.cat([i[k] for i in infos], dim=0) for k in infos[0]}
        else:
            changes["info"] = None
        return dataclasses.replace(first, **changes)
