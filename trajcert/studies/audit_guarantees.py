"""What the audit derives from its measurements for a planner and a safety engineer (issue 12).

Pure functions of the audit's records (:mod:`trajcert.studies.audit_records`) and, where a model
is needed, of explicitly passed predictors and scenes:

* :func:`worst_attack_comparison` — per scene the worst ADE over the transfer and adaptive attacks
  at one d_max (the smoothed model), paired against the unsmoothed model under its own attack at
  the same d_max: mean paired difference and its standard error over scenes;
* :func:`strongest_attack` — the attack whose re-estimated ADE comes closest to the certified ADE
  bound (median ratio over the scenes its whitened norm is covered on): the certificate's tightness;
* :func:`collision_summary` — ABD / FBD and the certified collision status against the ego's
  recorded future (:func:`certify.tubes.collision_status`), rates per radius;
* :func:`conformal_split` / :func:`calibrate_conformal` / :func:`conformal_summary` — split
  conformal regions and the robust tube (:mod:`certify.conformal`) calibrated on held-out scenes
  of other groups than the audited ones, and their coverage of the true future clean and under
  each attack within the radius grid;
* :func:`proxy_evaluation` — the variance proxy evaluated with :func:`certify.uncertainty.evaluate_proxy`
  on at least 100 smoothing draws per scene, clean against the adaptive attack.

Standard errors count independent units, not windows (issue 20 item 2): windows cut from one
track 0.1 s apart are correlated, so the unit is the target's track (:func:`independent_groups`). Paired differences use a cluster-robust
standard error over the scenes' groups (:mod:`certify.clustered`); coverage standard errors are
binomial at the stated level on the effective number of scenes, ``sqrt(L (1 - L) sum_g n_g^2) / n``
(``sqrt(L (1 - L) / n)`` for independent scenes): the spread a coverage share has when the guarantee
holds with equality and a group's windows are covered or missed together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from certify.certificate import Certificate
from certify.clustered import paired_difference
from trajcert.studies.audit_records import AuditData, SettingRecord
from trajectories.scene import Scenes

__all__ = [
    "ConformalCalibration",
    "PairedComparison",
    "StrongestAttack",
    "calibrate_conformal",
    "collision_summary",
    "conformal_split",
    "coverage_groups",
    "conformal_summary",
    "coverage_se",
    "independent_groups",
    "ego_future",
    "proxy_evaluation",
    "spread_selection",
    "strongest_attack",
    "track_keys",
    "worst_attack_comparison",
]


# ------------------------------------------------------------------------------ smoothing vs none
@dataclass(frozen=True)
class PairedComparison:
    """Worst-of-attacks ADE with smoothing against without, paired over scenes (metres).

    ``diff = mean(worst_smoothed - none)`` over the ``n`` scenes where both are finite, from
    ``groups`` independent groups (tracks or the table's groups: windows of one are correlated), ``se``
    its cluster-robust standard error over those groups (:func:`certify.clustered.paired_difference`;
    ``std / sqrt(n)`` when every scene is its own group; NaN for fewer than 2 groups);
    ``excess_low = diff - 2 se``: the smallest excess the data allow at about 97.7% one-sided
    confidence (the default gate requires it <= 0, i.e. no evidence that smoothing is worse)."""

    setting: str
    d_max: float
    attacks: tuple[str, ...]
    mean_smoothed: float
    mean_none: float
    diff: float
    se: float
    n: int
    groups: int = 0

    @property
    def excess_low(self) -> float:
        return self.diff - 2.0 * self.se if math.isfinite(self.se) else math.nan


def worst_attack_comparison(data: AuditData, setting: str, d_max: float) -> PairedComparison:
    """Per scene the worst (largest) ADE of ``setting`` over its transfer and adaptive attacks at
    ``d_max``, against the unsmoothed base model under its own control-action attack at ``d_max``."""
    s = data.settings[setting]
    d = float(d_max)
    if d not in data.base_transfer:
        raise ValueError(
            f"worst_attack_comparison: no attack at d_max={d:g}; the audit has {sorted(data.base_transfer)}"
        )
    attacks = [s.attack("transfer", d), s.attack("adaptive", d)]
    stacked = np.stack([a.ade for a in attacks])  # [2, B]
    finite = np.isfinite(stacked).all(axis=0) & np.isfinite(data.base_transfer[d])
    worst = stacked.max(axis=0)[finite]
    none = data.base_transfer[d][finite]
    diff = worst - none
    n = int(diff.size)
    paired = paired_difference(worst, none, None if data.groups is None else data.groups[finite])
    se = paired.se
    return PairedComparison(
        setting=setting,
        d_max=d,
        attacks=tuple(a.label for a in attacks),
        mean_smoothed=float(worst.mean()) if n else math.nan,
        mean_none=float(none.mean()) if n else math.nan,
        diff=float(diff.mean()) if n else math.nan,
        se=se,
        n=n,
        groups=paired.groups,
    )


# ------------------------------------------------------------------------------ tightness
@dataclass(frozen=True)
class StrongestAttack:
    """The attack closest to the certified ADE bound: ``median_ratio`` of empirical ADE to the
    certified ADE bound at the covering radius over its ``n_covered`` covered scenes."""

    label: str
    median_ratio: float
    median_empirical: float
    median_certified: float
    n_covered: int
    n_scenes: int


def strongest_attack(s: SettingRecord) -> StrongestAttack:
    """The attack of ``s`` with the largest median empirical / certified ADE ratio (NaN fields when no
    attack is covered by the radius grid on any scene)."""
    best: StrongestAttack | None = None
    n_scenes = int(s.clean_ade.size)
    for a in s.attacks.values():
        c = a.check
        ok = c.covered & np.isfinite(c.certified_ade) & (c.certified_ade > 0) & np.isfinite(c.empirical_ade)
        if not ok.any():
            continue
        ratio = float(np.median(c.empirical_ade[ok] / c.certified_ade[ok]))
        if best is None or ratio > best.median_ratio:
            best = StrongestAttack(
                a.label,
                ratio,
                float(np.median(c.empirical_ade[ok])),
                float(np.median(c.certified_ade[ok])),
                int(ok.sum()),
                n_scenes,
            )
    return best or StrongestAttack("none", math.nan, math.nan, math.nan, 0, n_scenes)


# ------------------------------------------------------------------------------ tubes
def ego_future(scenes: Scenes) -> np.ndarray:
    """The ego's recorded future [B, T, 2] (metres; NaN where missing)."""
    if scenes.ego is None:
        raise ValueError("ego_future: the scenes name no ego agent (Scenes.ego is None); pass a plan instead")
    fut = scenes.future.detach().double().cpu().numpy()  # [B, A, T, 2]
    idx = torch.as_tensor(scenes.ego).reshape(-1).expand(scenes.B).cpu().numpy()
    return fut[np.arange(scenes.B), idx]


def collision_summary(
    certificate: Certificate,
    ego: np.ndarray,
    r_ego: float,
    r_tar: float,
    footprints: dict[str, Any] | None = None,
    dt: float = 1.0,
) -> dict[str, Any]:
    """Tube sizes and certified collision status against the ego's future ``ego`` [B, T, 2]: discs
    of radii ``r_ego``, ``r_tar``, or with ``footprints`` (:func:`collision_footprints`) each
    scene's ego and target rectangles (length x width, the ego's heading from its path, the
    target's any heading; ``dt`` s tells standing from moving steps).

    Returns ``{"status": [B, R] strings, "rates": certify.tubes.collision_rates(...) keyed by rho,
    "abd_median": [R], "fbd_median": [R], "footprints": text}`` (metres; medians over scenes, inf
    where most abstain; the text describes the footprints for the findings).
    """
    from certify.tubes import box_sizes, collision_rates, collision_status

    if footprints is None:
        status = collision_status(certificate, ego, r_ego, r_tar)
        text = f"discs of radius {r_ego:g} m (ego) and {r_tar:g} m (target)"
    else:
        status = collision_status(
            certificate,
            ego,
            0.0,
            0.0,
            "rectangle",
            ego_size=footprints["ego"],
            tar_size=footprints["target"],
            tar_heading=footprints.get("target_heading", "any"),
            dt=dt,
        )
        text = footprints["text"]
    abd, fbd = box_sizes(certificate)
    return {
        "status": status,
        "rates": collision_rates(status, certificate.radii),
        "abd_median": np.median(abd, axis=0),
        "fbd_median": np.median(fbd, axis=0),
        "footprints": text,
    }


def collision_footprints(
    scenes: Scenes, how: str = "auto", target_heading: str = "path"
) -> dict[str, Any] | None:
    """The footprints of the collision checks (config ``tubes.footprint``): None for discs
    (``"disc"``, or ``"auto"`` where the scenes name neither agent types nor sizes: L-GAP, the
    synthetic scenes); else each scene's ego and target rectangle (length x width, metres:
    the table's size columns where given, else the agent type's footprint,
    :func:`trajectories.agent_types.footprints`; a car 4.7 x 2.1 m, not a 1 m disc), the ego's
    turned to its heading along its recorded path, the target's (``target_heading``) to the heading
    of the certificate's centre path (``"path"``: an assumption, stated in the text) or certified
    for every heading (``"any"``: its circumscribed disc; a car in the next lane, 3.5 m away, is
    then never free).

    Returns ``{"ego": [B, 2], "target": [B, 2], "per_kind": {kind: {"egos": n, "targets": n,
    "length": median m, "width": median m, "from_table": n}}, "target_heading": target_heading,
    "text": words}`` (scenes without an
    ego take a 0 x 0 ego: their checks are undecided anyway)."""
    from trajectories.agent_types import agent_kind, footprints

    if how not in ("auto", "disc", "type"):
        raise ValueError(f"collision_footprints: expected 'auto', 'disc' or 'type', got {how!r}")
    if target_heading not in ("path", "any"):
        raise ValueError(
            f"collision_footprints: expected target_heading 'path' or 'any', got {target_heading!r}"
        )
    info = scenes.info or {}
    rows = np.arange(scenes.B)
    tar = scenes.target_index.reshape(-1).expand(scenes.B).cpu().numpy()
    ego = (
        torch.as_tensor(scenes.ego).reshape(-1).expand(scenes.B).cpu().numpy()
        if scenes.ego is not None
        else tar
    )
    typed = "agent_type" in info and bool((info["agent_type"].cpu().numpy()[rows, tar] >= 0).any())
    sized = "agent_size" in info and bool(np.isfinite(info["agent_size"].cpu().numpy()[rows, tar]).any())
    if how == "disc" or (how == "auto" and not (typed or sized)):
        return None
    size = footprints(scenes)  # [B, A, 2]
    names = (scenes.meta or {}).get("type_names") or []
    codes = info["agent_type"].cpu().numpy() if "agent_type" in info else np.full((scenes.B, scenes.A), -1)
    table = (
        info["agent_size"].cpu().numpy() if "agent_size" in info else np.full((scenes.B, scenes.A, 2), np.nan)
    )
    per_kind: dict[str, dict[str, Any]] = {}
    for role, idx in (("targets", tar), ("egos", ego if scenes.ego is not None else None)):
        if idx is None:
            continue
        for b in rows:
            if not np.isfinite(size[b, idx[b]]).all():
                continue  # a scene without its ego
            code = int(codes[b, idx[b]])
            kind = agent_kind(names[code] if 0 <= code < len(names) else None)
            row = per_kind.setdefault(kind, {"egos": 0, "targets": 0, "sizes": [], "from_table": 0})
            row[role] += 1
            row["sizes"].append(size[b, idx[b]])
            row["from_table"] += int(np.isfinite(table[b, idx[b]]).all())
    parts = []
    for kind, row in sorted(per_kind.items()):
        med = np.median(np.array(row.pop("sizes")), axis=0)
        row["length"], row["width"] = float(med[0]), float(med[1])
        n = row["egos"] + row["targets"]
        src = {n: "the table's size columns", 0: "its type"}.get(
            row["from_table"], f"{row['from_table']} of {n} from the table's size columns, else its type"
        )
        parts.append(f"{kind} {row['length']:.1f} x {row['width']:.1f} m (median, from {src})")
    sz = np.nan_to_num(size, nan=0.0)
    return {
        "ego": sz[rows, ego] if scenes.ego is not None else np.zeros((scenes.B, 2)),
        "target": sz[rows, tar],
        "per_kind": per_kind,
        "target_heading": target_heading,
        "text": "rectangles of each road user's length x width ("
        + ", ".join(parts)
        + "; the ego turned to its recorded heading, the target "
        + (
            "to the heading of its certified centre path: an assumption, the certificate bounds its position)"
            if target_heading == "path"
            else "at every heading)"
        ),
    }


# ------------------------------------------------------------------------------ conformal
def conformal_split(test: Scenes, seed: int, by: str = "group") -> tuple[Scenes, Scenes]:
    """``(calibration, rest)`` of the held-out scenes.

    ``by="group"``: a quarter of their groups (at least one) for calibration when there are at least
    two groups (no group on both sides: the regions are tested on road users of other groups, and
    the coverage guarantee then needs the groups to be exchangeable), else as ``"scene"``.
    ``by="scene"``: a seeded split in halves of the held-out tracks (windows cut from one track, 0.1 s
    apart, all go to one side: a window next to an audited one is no exchangeable calibration
    scene), or of the scenes themselves where they name no tracks; the coverage guarantee then
    holds as stated for tracks exchangeable with the audited ones."""
    from certify.conformal import calibration_split

    if by not in ("group", "scene"):
        raise ValueError(f"conformal_split: expected by='group' or 'scene', got {by!r}")
    groups = None if test.group_id is None else np.unique(test.group_id.cpu().numpy())
    if by == "group" and groups is not None and groups.size >= 2:
        return calibration_split(test, by="group", seed=seed)
    keys = track_keys(test)
    if keys is not None and len(np.unique(keys)) >= 2:  # windows of one track stay on one side
        tracks = np.unique(keys)
        rng = np.random.default_rng(seed)
        cal_tracks = rng.permutation(tracks)[: max(1, len(tracks) // 2)]
        on = np.isin(keys, cal_tracks)
        return test[torch.as_tensor(np.flatnonzero(on))], test[torch.as_tensor(np.flatnonzero(~on))]
    return calibration_split(test, by="scene", seed=seed)


def track_keys(scenes: Scenes) -> np.ndarray | None:
    """[B] one id per (scene, track) of the windows' targets (``info["scene"]``, ``info["track"]`` of
    the track loaders), None without them."""
    info = scenes.info or {}
    if "track" not in info:
        return None
    track = info["track"].cpu().numpy().astype(np.int64)
    scene = info["scene"].cpu().numpy().astype(np.int64) if "scene" in info else np.zeros_like(track)
    # a multiplier of the whole table (not of this subset), so that subsets' keys agree
    names = (scenes.meta or {}).get("track_names")
    width = len(names) if names else (1 << 31)
    return scene * width + track


def independent_groups(scenes: Scenes) -> np.ndarray:
    """[B] the independent unit every standard error of the audit clusters on: the target's track
    where the loader names tracks (windows cut from one track 0.1 s apart share almost everything;
    different tracks are different road users), else each window on its own (the L-GAP trials and
    the synthetic scenes are independent samples)."""
    keys = track_keys(scenes)
    return keys if keys is not None else np.arange(scenes.B)


def coverage_groups(audited: Scenes, units: np.ndarray | None, calibration_from: str) -> np.ndarray | None:
    """[B] the units a coverage share's standard error clusters on: the audited scenes' groups
    (``group_id``) where the calibration came from other groups (:func:`calibration_description`:
    ``"of other groups"``; one fitted quantile then meets each test group's own distribution, so the
    scenes of a group are covered or missed together, and the independent units are the groups),
    else ``units`` (the tracks, :func:`independent_groups`)."""
    if calibration_from == "of other groups" and audited.group_id is not None:
        return audited.group_id.cpu().numpy().astype(np.int64)
    return units


def spread_selection(scenes: Scenes, k: int, seed: int) -> Scenes:
    """``k`` of ``scenes`` spread over their groups (``group_id``: recordings, subjects or tracks),
    and inside a group over its tracks (:func:`certify.clustered.spread_over_groups`), in their
    original order."""
    from certify.clustered import spread_over_groups

    if k >= scenes.B:
        return scenes
    groups = scenes.group_id.cpu().numpy() if scenes.group_id is not None else independent_groups(scenes)
    idx = spread_over_groups(groups, k, seed=seed, within=track_keys(scenes))
    return scenes[torch.as_tensor(idx, dtype=torch.long)]


def calibration_description(audited: Scenes, calibration: Scenes) -> str:
    """How the calibration scenes relate to the audited ones, in words for the findings: "of other
    groups" (no group on both sides) or "drawn at random from the same held-out scenes" (exchangeable)."""
    if audited.group_id is None or calibration.group_id is None:
        return "drawn at random from the same held-out scenes"
    a = set(np.unique(audited.group_id.cpu().numpy()).tolist())
    c = set(np.unique(calibration.group_id.cpu().numpy()).tolist())
    return "of other groups" if not a & c else "drawn at random from the same held-out scenes"


@dataclass
class ConformalCalibration:
    """The fitted clean split-conformal quantile ``tau`` and robust ``tau_robust`` of one setting,
    with the step weights ``weights`` [T] (``t dt``), on ``m`` calibration scenes."""

    alpha: float
    alpha_c: float
    tau: float
    tau_robust: float
    weights: np.ndarray
    m: int
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    robust_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def level(self) -> float:
        return 1.0 - self.alpha - 2.0 * self.alpha_c


def calibrate_conformal(
    model: Any,
    noise: Any,
    calibration: Scenes,
    *,
    alpha: float,
    alpha_c: float,
    n: int,
    k: int,
    band: str,
    seed: int,
    sequential: Any = None,
) -> ConformalCalibration:
    """Calibrate split conformal (around the smoothed median: the percentile certificate's centre at
    radius 0) and the robust tube (:class:`certify.conformal.RobustConformal`) on ``calibration``.

    The percentile certificates use ``n`` draws of ``k``-sample means at level ``alpha_c`` with the
    ``band``, the same estimator as the audit's certificates, so that the audited scenes' centres
    and boxes are exchangeable with the calibration scenes'. ``sequential`` (the plan settings of
    ``n = "auto"``, ``n`` then its n_max): the anytime-valid boxes, as the audited scenes get them."""
    from certify.conformal import RobustConformal, SplitConformal
    from trajcert.studies.certify_run import sequential_plan

    rc = RobustConformal(
        noise,
        n,
        alpha,
        alpha_c,
        "time",
        summary="mean",
        band=band,  # type: ignore[arg-type]
        k=k,
        seed=seed,
        plan=sequential_plan(sequential, n),
    )
    rc.fit(model, calibration)
    cert0 = rc.calibration_certificate
    assert cert0 is not None  # set by fit
    sc = SplitConformal(alpha).fit_predictions(cert0.center, calibration.target_future, calibration.dt)
    assert rc.weights_ is not None and rc.scores is not None and sc.scores is not None
    return ConformalCalibration(
        alpha=alpha,
        alpha_c=alpha_c,
        tau=sc.tau,
        tau_robust=rc.tau,
        weights=rc.weights_.copy(),
        m=rc.m,
        scores=sc.scores.copy(),
        robust_scores=rc.scores.copy(),
    )


def coverage_se(level: float, n: int, groups: np.ndarray | None = None) -> float:
    """Standard error of a coverage share of ``n`` scenes at the stated level (NaN for n = 0):
    binomial, ``sqrt(L (1 - L) / n)``, for independent scenes; with the scenes' ``groups`` [n] on
    the effective number of scenes ``n^2 / sum_g n_g^2`` (:func:`certify.clustered.stated_level_se`:
    exact when a group's windows are all covered or all missed)."""
    if n <= 0:
        return math.nan
    if groups is None:
        return math.sqrt(level * (1.0 - level) / n)
    from certify.clustered import stated_level_se

    return stated_level_se(level, groups)


def _robust_tube(cal: ConformalCalibration, certificate: Certificate) -> Any:
    from certify.conformal import RobustTube

    return RobustTube(certificate, cal.tau_robust, cal.weights, cal.alpha, cal.alpha_c, cal.robust_scores)


def conformal_summary(
    cal: ConformalCalibration,
    clean: Certificate,
    future: np.ndarray,
    attacked: dict[str, tuple[Certificate, np.ndarray]],
    groups: np.ndarray | None = None,
) -> dict[str, Any]:
    """Coverage of the true ``future`` [B, T, 2] by the clean split-conformal region (centred on the
    clean certificate's centre) and by the robust tube under each attack.

    ``attacked[label] = (percentile certificate at the attacked inputs [B, R], radius_index [B])``
    with the grid radius covering each scene's ``||delta||_w`` (-1: beyond the grid, left out).
    Returns ``{"clean": (coverage, s.e., n), "robust": {label: (coverage, s.e., n)},
    "clean_mean_radius": m, "robust_radius": {label: m}, "robust_mean_radius": m, "groups": G}``
    (s.e. at the stated level on the effective number of scenes of ``groups`` [B], :func:`coverage_se`;
    G the independent groups of the scenes; the robust radii are means over the scenes each attack
    is covered on, and over all of them; abstaining, infinite tubes left out)."""
    from certify.conformal import ConformalRegion

    region = ConformalRegion(clean.center, cal.tau * cal.weights, cal.alpha)
    covered = region.covers(future)
    n = int(covered.size)
    out: dict[str, Any] = {
        "clean": (float(covered.mean()) if n else math.nan, coverage_se(1 - cal.alpha, n, groups), n),
        "groups": n if groups is None else int(len(np.unique(groups))),
        "robust": {},
        "clean_mean_radius": float(np.mean(region.radii)),
        "robust_radius": {},
    }
    sizes = []
    for label, (cert, idx) in attacked.items():
        tube = _robust_tube(cal, cert)
        cov = tube.covers(future)  # [B, R]
        ok = idx >= 0
        hit = cov[np.flatnonzero(ok), idx[ok]]
        m = int(ok.sum())
        se = coverage_se(cal.level, m, None if groups is None else groups[ok])
        out["robust"][label] = (float(hit.mean()) if m else math.nan, se, m)
        mine = tube.sizes()["mean_radius"][np.flatnonzero(ok), idx[ok]]  # [m]
        mine = mine[np.isfinite(mine)]
        out["robust_radius"][label] = float(np.mean(mine)) if mine.size else math.nan
        sizes.append(mine)
    finite = np.concatenate(sizes) if sizes else np.zeros(0)
    out["robust_mean_radius"] = float(np.mean(finite)) if finite.size else math.nan
    return out


# ------------------------------------------------------------------------------ variance proxy
def proxy_evaluation(
    smoothed: Any, clean: Scenes, attacked_past: np.ndarray, *, n_draws: int, k: int, seed: int
) -> Any:
    """:func:`certify.uncertainty.evaluate_proxy` on ``n_draws`` smoothing draws (>= 100) of the clean
    scenes and of the same scenes with the attacked target pasts [B, H, 2], the tests counting the
    scenes' tracks (:func:`independent_groups`); None for fewer than 3 scenes (no rank correlation
    is defined)."""
    from certify.uncertainty import evaluate_proxy
    from trajcert.seeds import generator
    from trajectories.metrics import ade

    if clean.B < 3:
        return None
    attacked = clean.with_target_past(torch.as_tensor(attacked_past, dtype=clean.past.dtype))
    with torch.no_grad():
        dc = smoothed.draws(clean, n=n_draws, k=k, generator=generator(seed))  # [B, n, k, T, 2]
        da = smoothed.draws(attacked, n=n_draws, k=k, generator=generator(seed))
    truth = clean.target_future
    err_c = ade(dc.mean(dim=(1, 2))[:, None], truth).double().numpy()
    err_a = ade(da.mean(dim=(1, 2))[:, None], truth).double().numpy()
    return evaluate_proxy(dc, da, truth, err_c, err_a, seed=seed, groups=independent_groups(clean))
