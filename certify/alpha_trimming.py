"""alpha-trimming certificates after Rekavandi et al., NeurIPS 2024 (DESIGN.md 6.3).

Accepted region A: a box ``[c - eps_y, c + eps_y]`` around a centre c fixed from ``n0`` selection
draws. The deployment smoother ``g(x)`` is the coordinate-wise alpha-trimmed mean of ``n_deploy``
fresh summaries ``z_i = S(f(x + eps_i))``, trimming ``k = floor(trim * n_deploy)`` values from each
tail (:func:`smoothing.trim_count`: the same k in the smoother and in the bound). If at most k
draws leave the box, trimming k per tail per coordinate removes all of them, so

    P_eps[g(x) in A] >= BinomCDF(k; n_deploy, 1 - p_A(x)),   p_A(x) = P_eps[z in A],

and ``BinomCDF(k; n, 1 - q) = BetaCDF(q; n - k, k + 1)`` is increasing in q. With
``q* = BetaPPF(P; n - k, k + 1)`` (:func:`required_base_probability`), ``P[g(x + delta) in A] >= P``
whenever ``p_A(x + delta) >= q*``; ``x -> Phi^-1(p_A(x))`` is 1-Lipschitz in the whitened norm, so
this holds for all ``||delta||_w <= Phi^-1(p_A(x)) - Phi^-1(q*)``. ``p_A(x)`` is replaced by its
one-sided Clopper-Pearson lower bound from ``n_tr`` estimation draws, independent of the selection.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from scipy import stats
from torch import Tensor

from certify.bounds import check_count, check_probability, clopper_pearson
from certify.certificate import (
    Certificate,
    CertificateWarning,
    DrawSpec,
    check_radii,
    make_certificate,
)
from smoothing import median, trim_count, trimmed_mean
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = [
    "alpha_trimming_certificate",
    "check_trim",
    "deployment_output",
    "draws_needed",
    "required_base_probability",
]


def check_trim(trim: float, where: str) -> float:
    """``trim`` as a float in [0, 0.5), or a ValueError."""
    try:
        t = float(trim)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected trim in [0, 0.5), got {trim!r}") from None
    if not 0.0 <= t < 0.5:
        raise ValueError(
            f"{where}: expected trim in [0, 0.5) (the share trimmed from each tail), got {trim!r}"
        )
    return t


def required_base_probability(n: int, trim: float, P: float) -> float:
    """q*: the base probability of the box at which the trimmed mean of n draws stays in it w.p. P.

    ``q*`` solves ``BinomCDF(k; n, 1 - q*) = P`` with ``k = trim_count(trim, n) = floor(trim n)``,
    the count the deployment smoother trims from each tail; by
    ``BinomCDF(k; n, 1 - q) = BetaCDF(q; n - k, k + 1)``, ``q* = BetaPPF(P; n - k, k + 1)``
    (k = 0: ``q* = P ** (1 / n)``). If every draw lies in A with probability >= q*, the trimmed
    mean lies in A with probability >= P.
    """
    where = "required_base_probability"
    n = check_count(n, "n", where=f"{where}: ")
    trim = check_trim(trim, where)
    P = check_probability(P, "P", where=f"{where}: ")
    k = trim_count(trim, n)
    if not 0 <= 2 * k < n:  # pragma: no cover - excluded by trim < 0.5
        raise ValueError(f"{where}: cannot trim {k} values from each tail of n={n}")
    return float(stats.beta.ppf(P, n - k, k + 1))


def deployment_output(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    n_deploy: int,
    trim: float,
    *,
    summary: Literal["mean", "sample"] = "sample",
    k: int | None = None,
    generator: torch.Generator | None = None,
    chunk_size: int | None = None,
    denoiser: object = None,
) -> Tensor:
    """The deployment smoother g(x) [B, T, 2]: coordinate-wise trimmed mean of n_deploy summaries.

    Trims ``trim_count(trim, n_deploy)`` values from each tail of every coordinate
    (:func:`smoothing.trimmed_mean`); the summaries are those of :func:`alpha_trimming_certificate`
    (``summary="sample"``: one base sample per draw, which is
    ``SmoothedPredictor(predictor, noise, n=n_deploy, aggregate="trimmed", trim=trim,
    denoiser=denoiser).sample(scenes, 1)``).
    """
    where = "deployment_output"
    spec = DrawSpec.for_certificate(
        noise, n_deploy, summary, k, chunk_size, denoiser, where, n_name="n_deploy"
    )
    trim = check_trim(trim, where)
    spec.check_memory(scenes.B, predictor.horizon_for(scenes), "alpha-trimming")
    return trimmed_mean(spec.draw(predictor, scenes, generator), trim, dim=1)


def draws_needed(fraction: np.ndarray, target: np.ndarray, beta: float, cap: float = 1e12) -> np.ndarray:
    """Smallest n with ``ClopperPearsonLower(floor(fraction n), n, beta) >= target`` (vectorised).

    An estimate of the estimation draws a certificate would need if the in-box fraction stayed
    ``fraction``: +inf where ``fraction <= target`` (no n suffices) or the answer exceeds ``cap``.
    """
    f = np.asarray(fraction, dtype=np.float64)
    t = np.broadcast_to(np.asarray(target, dtype=np.float64), f.shape)
    f, t = np.broadcast_arrays(f, t)
    out = np.full(f.shape, np.inf)
    feasible = f > t

    def ok(n: np.ndarray, ff: np.ndarray, tt: np.ndarray) -> np.ndarray:
        kk = np.floor(ff * n + 1e-9)
        return clopper_pearson(np.minimum(kk, n), n, beta, "lower").low >= tt

    if not feasible.any():
        return out
    ff, tt = f[feasible], t[feasible]
    hi = np.ones_like(ff)
    good = ok(hi, ff, tt)
    while not good.all() and hi.max() < cap:
        hi = np.where(good, hi, hi * 2)
        good = ok(hi, ff, tt)
    lo = np.where(hi > 1, np.floor(hi / 2), 0.0)  # ok(lo) is False (or lo = 0)
    while np.any(hi - lo > 1):
        mid = np.floor((lo + hi) / 2)
        m_ok = ok(np.maximum(mid, 1), ff, tt)
        hi = np.where((hi - lo > 1) & m_ok, mid, hi)
        lo = np.where((hi - lo > 1) & ~m_ok, mid, lo)
    res = np.where(good, hi, np.inf)
    out[feasible] = res
    return out


def _eps_array(eps_y: float | Sequence[float] | np.ndarray | Tensor, T: int) -> np.ndarray:
    e = np.asarray(eps_y.detach().cpu() if isinstance(eps_y, Tensor) else eps_y, dtype=np.float64)
    if e.ndim == 1:
        e = e[:, None]
    try:
        e = np.broadcast_to(e, (T, 2)).copy()
    except ValueError:
        raise ValueError(
            f"alpha_trimming_certificate: eps_y must be a scalar, [T={T}] or [T={T}, 2] half-widths (metres), "
            f"got shape {e.shape}"
        ) from None
    if np.any(~np.isfinite(e)) or np.any(e <= 0):
        raise ValueError("alpha_trimming_certificate: expected finite half-widths eps_y > 0 (metres)")
    return e


def alpha_trimming_certificate(
    predictor: Predictor,
    scenes: Scenes,
    noise: object,
    n0: int,
    n_tr: int,
    beta: float,
    eps_y: float | Sequence[float] | np.ndarray | Tensor,
    trim: float,
    n_deploy: int,
    P: float,
    seed: int = 0,
    radii: Sequence[float] | np.ndarray | None = None,
    summary: Literal["mean", "sample"] = "sample",
    k: int | None = None,
    chunk_size: int | None = None,
    denoiser: object = None,
) -> Certificate:
    """Certified radius of the alpha-trimmed deployment smoother for every scene.

    Selection: ``n0`` draws fix the box centre ``c`` = their coordinate-wise median; the accepted
    box is ``A = [c - eps_y, c + eps_y]`` (``eps_y`` scalar, [T] or [T, 2] metres). Estimation:
    ``n_tr`` fresh draws give ``k_A = #{z_i in A}`` and ``p_A = BetaPPF(beta; k_A, n_tr - k_A + 1)``
    (one-sided Clopper-Pearson, 0 at k_A = 0). With ``q* = required_base_probability(n_deploy, trim,
    P)`` the certified radius is ``rho = Phi^-1(p_A) - Phi^-1(q*)`` for the deployment smoother
    (:func:`deployment_output`) and ``rho_f = Phi^-1(p_A) - Phi^-1(P)`` for a single base
    prediction (``per_scene["radius"]``, ``per_scene["radius_base"]``).

    Guarantee, per scene: with probability >= 1 - beta over the n0 + n_tr certification draws, for
    every perturbation delta of the target's past with ``||delta||_w <= rho`` (the whitened norm of
    ``noise``), ``P_eps[g(x + delta) in A] >= P`` over the deployment smoother's own n_deploy
    fresh draws, and ``P_eps[z(x + delta) in A] >= P`` for ``||delta||_w <= rho_f``.

    Boxes on the query grid ``radii`` (default ``[0]``): ``A`` where ``rho > 0`` and the query
    radius is ``<= rho``, else an abstention (infinite box) with its reason and ``n_needed``, the
    estimation draws that would certify that radius if the in-box fraction ``k_A / n_tr`` stayed
    the same (+inf where no number of draws would: the box is too small for P). A
    :class:`CertificateWarning` is issued when a scene has no certified radius or more draws would
    certify an abstained radius. ``center`` is the box centre c.
    ``summary="sample"`` (default, k = 1) matches
    ``SmoothedPredictor(..., aggregate="trimmed", trim=trim, n=n_deploy).sample(scenes, 1)``.
    All draws are ``z_i = S(f(D(x + eps_i)))`` with D the ``denoiser`` (DESIGN 4.1; identity
    for None), in the certification and in the deployment smoother alike; with a linear denoiser
    under position noise the radius also holds in ``smoothing.projected_whitened_norm``.
    """
    where = "alpha_trimming_certificate"
    selection = DrawSpec.for_certificate(noise, n0, summary, k, chunk_size, denoiser, where, n_name="n0")
    n0 = selection.n
    estimation = selection.with_n(check_count(n_tr, "n_tr", where=f"{where}: "))
    n_tr = estimation.n
    n_deploy = check_count(n_deploy, "n_deploy", where=f"{where}: ")
    beta = check_probability(beta, "beta", where=f"{where}: ")
    P = check_probability(P, "P", where=f"{where}: ")
    trim = check_trim(trim, where)
    radii_arr = check_radii([0.0] if radii is None else radii, where)
    T_pred = predictor.horizon_for(scenes)
    eps = _eps_array(eps_y, T_pred)
    q_star = required_base_probability(n_deploy, trim, P)
    k_trim = trim_count(trim, n_deploy)

    selection.check_memory(scenes.B, T_pred, "alpha-trimming", draws=n0 + n_tr)
    generator = torch.Generator().manual_seed(int(seed))
    z0 = selection.draw(predictor, scenes, generator)  # [B, n0, T, 2]
    centre = median(z0.double(), dim=1).cpu().numpy()  # [B, T, 2]
    z1 = estimation.draw(predictor, scenes, generator).double().cpu().numpy()  # [B, n_tr, T, 2]
    B = z1.shape[0]
    inside = (np.abs(z1 - centre[:, None]) <= eps[None, None]).all(axis=(2, 3))  # [B, n_tr]
    k_A = inside.sum(axis=1)
    p_A = np.asarray(clopper_pearson(k_A, n_tr, beta, "lower").low, dtype=np.float64)
    with np.errstate(divide="ignore"):
        rho = stats.norm.ppf(p_A) - stats.norm.ppf(q_star)  # -inf at p_A = 0
        rho_f = stats.norm.ppf(p_A) - stats.norm.ppf(P)

    R = radii_arr.shape[0]
    certified = (rho > 0)[:, None] & (radii_arr[None, :] <= rho[:, None])  # [B, R]
    abstain = ~certified
    lower = np.where(certified[..., None, None], (centre - eps)[:, None], -np.inf)
    upper = np.where(certified[..., None, None], (centre + eps)[:, None], np.inf)
    # draws that would certify each abstained radius, at the observed in-box fraction
    target = stats.norm.cdf(radii_arr + stats.norm.ppf(q_star))  # [R]
    target = np.maximum(target, np.nextafter(q_star, 1.0))  # rho > 0 is needed even at radius 0
    n_needed = np.full((B, R), np.nan)
    if abstain.any():
        frac = np.broadcast_to((k_A / n_tr)[:, None], (B, R))
        need = draws_needed(frac[abstain], np.broadcast_to(target, (B, R))[abstain], beta)
        n_needed[abstain] = need
    reasons = [[""] * R for _ in range(B)]
    for b, r in zip(*np.nonzero(abstain)):
        base = f"p_A >= {p_A[b]:.4g} from k_A={k_A[b]} of n_tr={n_tr} in the box (beta={beta:g}), q*={q_star:.4g}"
        if rho[b] <= 0:
            why = f"no certified radius (rho={rho[b]:.3g} <= 0): {base}"
        else:
            why = f"radius {radii_arr[r]:g} exceeds the certified radius {rho[b]:.4g}: {base}"
        need = n_needed[b, r]
        why += (
            f"; about n_tr >= {need:g} needed at the same in-box fraction"
            if math.isfinite(need)
            else "; no n_tr suffices at this in-box fraction (enlarge eps_y or lower P)"
        )
        reasons[b][r] = why
    by_n = int(np.isfinite(n_needed[abstain]).sum())
    uncertified = int((rho <= 0).sum())
    if by_n or uncertified:  # not for radii beyond a positive radius that more draws cannot reach
        warnings.warn(
            f"{where}: {uncertified} of {B} scenes have no certified radius; {int(abstain.sum())} of {B * R} "
            f"scene/radius pairs abstain, {by_n} of them could be certified with more estimation draws "
            f"(see Certificate.n_needed and reasons)",
            CertificateWarning,
            stacklevel=2,
        )

    statement = (
        f"With probability >= {1 - beta:g} over the n0={n0} + n_tr={n_tr} certification draws, for every "
        f"perturbation delta of the target's past with {estimation.norm_text('rho')} (rho the scene's certified "
        f"radius), the deployment smoother g(x + delta) - the coordinate-wise trimmed mean of n_deploy={n_deploy} "
        f"fresh summaries {estimation.summary_text()}, trimming k={k_trim} from each tail - lies in the box "
        f"A = [lower, upper] with probability >= {P:g} over its own draws."
    )
    return make_certificate(
        "alpha-trimming",
        estimation,
        scenes,
        alpha=beta,
        seed=seed,
        radii=radii_arr,
        lower=lower,
        upper=upper,
        center=centre,
        statement=statement,
        abstain=abstain,
        reasons=reasons,
        n_needed=n_needed,
        params={
            "n0": n0,
            "n_tr": n_tr,
            "beta": beta,
            "eps_y": eps.tolist(),
            "trim": trim,
            "k_trim": k_trim,
            "n_deploy": n_deploy,
            "P": P,
            "q_star": q_star,
        },
        per_scene={"radius": rho, "radius_base": rho_f, "p_A": p_A, "k_A": k_A},
    )
