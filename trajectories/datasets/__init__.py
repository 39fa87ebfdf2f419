"""Data sets as :class:`trajectories.Scenes`: L-GAP, ETH/UCY, the synthetic gap-acceptance
generator (the built-in default) and held-out splits by group.

Real data is read from ``$TRAJCERT_DATA`` or ``../shared/data`` beside the checkout (never
copied into the repository, never unpickled).
"""

from trajectories.datasets.eth_ucy import (
    ETH_UCY_DT,
    ETH_UCY_EXTRA,
    ETH_UCY_FILES,
    ETH_UCY_SCENES,
    load_eth_ucy,
    scene_files,
)
from trajectories.datasets.lgap import default_data_root, find_data_file, load_lgap
from trajectories.datasets.splits import DATA_NAMES, default_data, split_by_group, train_val_split
from trajectories.datasets.synthetic import GapAcceptanceParams, gap_acceptance, gap_acceptance_statistics

__all__ = [
    "DATA_NAMES",
    "ETH_UCY_DT",
    "ETH_UCY_EXTRA",
    "ETH_UCY_FILES",
    "ETH_UCY_SCENES",
    "GapAcceptanceParams",
    "default_data",
    "default_data_root",
    "find_data_file",
    "gap_acceptance",
    "gap_acceptance_statistics",
    "load_eth_ucy",
    "load_lgap",
    "scene_files",
    "split_by_group",
    "train_val_split",
]
