"""Held-out splits by group (L-GAP subject, ETH/UCY file, synthetic subject) and the default data.

Splitting by group keeps every scene of one subject (or one recording) on one side, so test
scores measure generalisation to unseen drivers; the seed paper evaluated on its training data,
which ``split="none"`` reproduces.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from trajectories.datasets.eth_ucy import load_eth_ucy
from trajectories.datasets.lgap import load_lgap
from trajectories.datasets.synthetic import gap_acceptance
from trajectories.scene import Scenes

__all__ = ["DATA_NAMES", "default_data", "split_by_group", "train_val_split"]

#: Names accepted by :func:`default_data` (``eth:<scene>`` takes an ETH/UCY scene name).
DATA_NAMES = ("synthetic", "lgap", "eth:<scene>")


def _groups(scenes: Scenes, who: str) -> np.ndarray:
    if scenes.group_id is None:
        raise ValueError(f"{who}: Scenes.group_id is None; expected a group id [B] per scene")
    return scenes.group_id.cpu().numpy()


def _with_split(scenes: Scenes, index: np.ndarray, info: dict) -> Scenes:
    part = scenes[torch.from_numpy(index)]
    part.meta = {**scenes.meta, "holdout": info}
    return part


def split_by_group(
    scenes: Scenes,
    n_test: int | None = None,
    test_groups: Sequence[int] | None = None,
    seed: int = 0,
) -> tuple[Scenes, Scenes]:
    """Split into (train, test) so that no group is on both sides.

    ``test_groups`` names the test groups explicitly; otherwise ``n_test`` groups (default: a
    quarter of them, at least 1; L-GAP: 4 of 16 subjects) are drawn without replacement from the
    sorted group ids by ``numpy.random.default_rng(seed)``. Both parts keep the original order
    and record ``meta["holdout"] = {"test_groups": [...], "seed": seed}``.
    """
    g = _groups(scenes, "split_by_group")
    groups = np.unique(g)
    if test_groups is not None:
        chosen = np.unique(np.asarray(list(test_groups), dtype=np.int64))
        missing = np.setdiff1d(chosen, groups)
        if len(missing):
            raise ValueError(
                f"split_by_group: test_groups {missing.tolist()} not in the group ids {groups.tolist()}"
            )
        if len(chosen) == 0 or len(chosen) == len(groups):
            raise ValueError(f"split_by_group: expected 1..{len(groups) - 1} test groups, got {len(chosen)}")
    else:
        if len(groups) < 2:
            raise ValueError(f"split_by_group: need at least 2 groups, got {groups.tolist()}")
        k = max(1, round(len(groups) / 4)) if n_test is None else int(n_test)
        if not 1 <= k <= len(groups) - 1:
            raise ValueError(f"split_by_group: n_test must be in [1, {len(groups) - 1}], got {n_test}")
        chosen = np.sort(np.random.default_rng(seed).choice(groups, size=k, replace=False))
    is_test = np.isin(g, chosen)
    info = {"test_groups": chosen.tolist(), "seed": seed}
    return _with_split(scenes, np.nonzero(~is_test)[0], info), _with_split(
        scenes, np.nonzero(is_test)[0], info
    )


def train_val_split(scenes: Scenes, val_fraction: float = 0.1, seed: int = 0) -> tuple[Scenes, Scenes]:
    """Split into (train, val) with about ``val_fraction`` of the scenes in val, by group if possible.

    With at least 2 groups, the groups in a seeded random order join val while it stays at or
    below ``val_fraction * B`` scenes (the smallest group if none fits); no group is on both
    sides. With fewer than 2 groups (or ``group_id`` None) it is a seeded random split by scene.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"train_val_split: val_fraction must be in (0, 1), got {val_fraction}")
    if scenes.B < 2:
        raise ValueError(f"train_val_split: need at least 2 scenes, got B={scenes.B}")
    rng = np.random.default_rng(seed)
    target = val_fraction * scenes.B
    g = scenes.group_id.cpu().numpy() if scenes.group_id is not None else None
    groups, counts = np.unique(g, return_counts=True) if g is not None else (np.zeros(0), np.zeros(0))
    if g is not None and len(groups) >= 2:
        val_groups, n_val = [], 0
        for i in rng.permutation(len(groups)):
            if n_val + counts[i] <= target:
                val_groups.append(groups[i])
                n_val += counts[i]
        if not val_groups:
            val_groups = [groups[np.argmin(counts)]]
        is_val = np.isin(g, val_groups)
        info = {"val_groups": sorted(int(v) for v in val_groups), "seed": seed}
    else:
        n_val = min(max(1, round(target)), scenes.B - 1)
        is_val = np.zeros(scenes.B, bool)
        is_val[rng.permutation(scenes.B)[:n_val]] = True
        info = {"val_groups": None, "seed": seed}
    return _with_split(scenes, np.nonzero(~is_val)[0], info), _with_split(scenes, np.nonzero(is_val)[0], info)


def default_data(
    name: str,
    seed: int = 0,
    n_synthetic: int = 1024,
    split: Literal["group", "none"] = "group",
    root: str | os.PathLike | None = None,
) -> tuple[Scenes, Scenes]:
    """(train, test) for a data set name.

    * ``"synthetic"``: ``gap_acceptance(n_synthetic, seed)``, 4 of its 16 subjects held out.
    * ``"lgap"``: :func:`load_lgap` (``root``: the file or a data folder), 4 of 16 subjects held
      out (12 train) by ``split_by_group(..., n_test=4, seed=seed)``.
    * ``"eth:<scene>"``: leave-one-scene-out, train = the other files, test = the scene
      (:func:`load_eth_ucy`, ``root``: a data folder or the ``eth_ucy`` folder).

    ``split="none"`` returns the same scenes as train and test (the seed study's choice; for
    ETH/UCY the named scene).
    """
    if split not in ("group", "none"):
        raise ValueError(f"default_data: split must be 'group' or 'none', got {split!r}")
    if name == "synthetic" or name == "lgap":
        scenes = gap_acceptance(n_synthetic, seed=seed) if name == "synthetic" else load_lgap(root)
        if split == "none":
            return scenes, scenes
        return split_by_group(scenes, n_test=4, seed=seed)
    if name.startswith("eth:"):
        scene = name[4:]
        test = load_eth_ucy(scene, root=root, split="test")
        if split == "none":
            return test, test
        return load_eth_ucy(scene, root=root, split="train"), test
    raise ValueError(f"default_data: unknown data {name!r}; expected one of {DATA_NAMES}")
