"""A real planner drives on the certified sets (DESIGN 13; the optional extra ``planner``).

CommonRoad (``commonroad-io`` scenarios, ``commonroad-drivability-checker``,
``commonroad-reactive-planner``, ``commonroad-crime``) closes the loop: the target's set per
future step becomes the ``Occupancy`` shapes of a ``SetBasedPrediction``, the reactive planner
replans the ego around it every few steps while the real target replays its recorded future, and
each episode records ego-caused collisions, progress, minimum distance, TTC* and steps without a
feasible plan.

Modules (each imports CommonRoad; install it with ``pip install -e ".[planner]"``):

* :mod:`trajcert.planner.occupancy`: sets (boxes dilated by discs, points with a rectangle,
  discs) as CommonRoad shapes, occupancies and ``SetBasedPrediction``; XML round trip.
* :mod:`trajcert.planner.episodes`: closed-loop episodes (ego and target tracks, dt, footprints,
  reference path, map) from L-GAP, DUT, CommonRoad files and any Scenes with an ego; and their
  export as CommonRoad scenarios with a planning problem.
* :mod:`trajcert.planner.sets`: the target's set per variant (plain clean / attacked,
  certified tube at the threat set, robust conformal tube, reachable set).
* :mod:`trajcert.planner.closed_loop`: one episode with the reactive planner.
* :mod:`trajcert.planner.study`: the closed-loop study behind ``trajcert plan``.
"""

from __future__ import annotations

import importlib.util

__all__ = ["PLANNER_PACKAGES", "extra_installed", "require_commonroad"]

#: the modules of the ``planner`` extra that :mod:`trajcert.planner` needs
PLANNER_PACKAGES = ("commonroad", "commonroad_dc", "commonroad_rp")


def extra_installed() -> bool:
    """Whether every module of :data:`PLANNER_PACKAGES` can be found, without importing any (callers
    that must not import CommonRoad where it is absent, e.g. the audit, ask this first)."""
    return all(importlib.util.find_spec(m) is not None for m in PLANNER_PACKAGES)


def require_commonroad(what: str = "trajcert.planner") -> None:
    """Raise a clear ImportError when the CommonRoad packages (the ``planner`` extra) are missing."""
    try:
        import commonroad  # noqa: F401
        import commonroad_dc  # noqa: F401
        import commonroad_rp  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"{what} needs the CommonRoad packages: pip install -e '.[planner]' "
            f"(in a separate virtual environment from Ray, see README; missing: {err.name})"
        ) from None
