"""The certified-trajectory-prediction protocol of Bahari et al. (CVPR 2025) with trajcert's valid bounds.

Their protocol: ETH/UCY, 8 observed and 12 predicted steps, the target's observed past perturbed by
at most ``r`` = 0.1 m in L2 (one ball over the whole past), Gaussian position noise sigma from 0.08
to 0.4 m, n = 100 draws per scene, median smoothing; reported are the ADE / FDE of the smoothed
median, the bounds' size ABD / FBD (mean over the future steps / last step of the half diagonal of
each step's box) and the certified ADE / FDE (per step the distance from the ground truth to the
farthest corner of the box, averaged over the steps / at the last one).

Per sigma (and per ``--denoisers``) this prints the same quantities twice, from the same draws:

* **empirical** - the way their released code computes them: the box of a step is the pair of
  plain sample quantiles (linear interpolation, ``torch.quantile``) at the levels
  ``Phi(-+ r / sigma)`` of the n draws, no confidence level. This box is *not* guaranteed: with n =
  100 draws it falls inside the true smoothed percentiles' box about half the time per coordinate.
* **valid** - :func:`certify.percentile_certificate` at the whitened radius ``r / sigma``
  (binomial order statistics, ``--alpha``): with probability >= 1 - alpha over the draws, for every
  perturbation of L2 norm <= r of the target's past, the smoothed median of every coordinate lies
  in the box (all 12 steps, both coordinates jointly). Where n = 100 cannot give that at
  ``--alpha`` the scene abstains (the share is printed).

The gap between the two is the price of validity at n = 100. Their reported reference (diffusion
denoiser): FBD 0.65 m at FDE 1.3 m.

The model: a CVAE trained on the other ETH/UCY scenes (leave one out), e.g.
``trajcert train --data eth:crowds_zara01 --model cvae --epochs 12 --max-train 8000 --val-fraction 0
--out runs/eth/cvae-zara01``; each draw is the mean of ``--k`` of its samples (a deterministic
predictor, as theirs).

Run: ``python benchmarks/bahari_protocol.py --model runs/eth/cvae-zara01 --scene crowds_zara01``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(ROOT)
sys.path.append(str(Path(__file__).resolve().parent))  # after the packages: the shared set-up
from _common import load_model  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--model", default=str(ROOT / "runs" / "eth" / "cvae-zara01"), help="a trajcert checkpoint"
    )
    p.add_argument("--scene", default="crowds_zara01", help="the held-out ETH/UCY scene (data eth:<scene>)")
    p.add_argument("--max-scenes", type=int, default=200, help="a seeded random subset of its windows")
    p.add_argument("--r", type=float, default=0.1, help="L2 perturbation budget over the target's past (m)")
    p.add_argument(
        "--sigmas", type=float, nargs="+", default=[0.08, 0.12, 0.16, 0.2, 0.24, 0.28, 0.32, 0.36, 0.4]
    )
    p.add_argument(
        "--denoisers", nargs="+", default=["none"], help="denoiser specs (none, projection:2, ...)"
    )
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--k", type=int, default=20, help="model samples averaged per draw")
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="", help="append one JSON line per row to this file")
    return p.parse_args(argv)


def empirical_and_valid(model, scenes, sigma: float, den_spec: str, args: argparse.Namespace) -> dict:
    """The row of one sigma and denoiser: their empirical numbers and the valid ones, same draws."""
    import numpy as np
    import torch
    from scipy import stats

    from certify import percentile_certificate
    from certify.certificate import DrawSpec
    from certify.tubes import box_sizes
    from smoothing import PositionNoise, denoiser_from_spec

    noise = PositionNoise(sigma)
    den = denoiser_from_spec(den_spec, noise)
    rho = args.r / sigma
    seed = args.seed * 100003 + int(round(sigma * 1000))
    y = scenes.target_future.double().numpy()  # [B, T, 2]
    spec = DrawSpec.for_certificate(noise, args.n, "mean", args.k, None, den, "bahari_protocol")
    z = spec.draw(model, scenes, torch.Generator().manual_seed(seed)).double()  # [B, n, T, 2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an abstention is counted below
        cert = percentile_certificate(
            model, scenes, noise, [rho], n=args.n, alpha=args.alpha, band="binomial", summary="mean",
            k=args.k, seed=seed, denoiser=den,
        )  # fmt: skip
    # the certificate drew the same z (same spec and seed): its centre is z's ceil(n/2)-th order statistic
    centre_z = torch.sort(z, dim=1).values[:, (args.n + 1) // 2 - 1].numpy()
    assert np.allclose(centre_z, cert.center), "the certificate's draws differ from the benchmark's"

    def numbers(lo: np.ndarray, hi: np.ndarray, med: np.ndarray) -> dict[str, float]:
        half = np.linalg.norm((hi - lo) / 2, axis=-1)  # [B, T]
        err = np.linalg.norm(med - y, axis=-1)  # [B, T]
        far = np.linalg.norm(np.maximum(np.abs(lo - y), np.abs(hi - y)), axis=-1)  # [B, T]
        ok = np.isfinite(half).all(axis=1)
        return {
            "ADE": float(err.mean(1).mean()),
            "FDE": float(err[:, -1].mean()),
            "ABD": float(half[ok].mean(1).mean()) if ok.any() else float("inf"),
            "FBD": float(half[ok, -1].mean()) if ok.any() else float("inf"),
            "cert_ADE": float(far[ok].mean(1).mean()) if ok.any() else float("inf"),
            "cert_FDE": float(far[ok, -1].mean()) if ok.any() else float("inf"),
            "finite": float(ok.mean()),
        }

    p_minus, p_plus = stats.norm.cdf(-rho), stats.norm.cdf(rho)
    emp = numbers(
        torch.quantile(z, p_minus, dim=1).numpy(),
        torch.quantile(z, p_plus, dim=1).numpy(),
        torch.quantile(z, 0.5, dim=1).numpy(),
    )
    valid = numbers(cert.lower[:, 0], cert.upper[:, 0], cert.center)
    # the valid numbers are the library's (box_sizes, certified_ade / _fde), checked here
    abd, fbd = box_sizes(cert)
    ok = np.isfinite(abd[:, 0])
    if ok.any():
        for mine, lib in (
            (valid["ABD"], abd[ok, 0]),
            (valid["FBD"], fbd[ok, 0]),
            (valid["cert_ADE"], cert.certified_ade(scenes.target_future)[ok, 0]),
            (valid["cert_FDE"], cert.certified_fde(scenes.target_future)[ok, 0]),
        ):
            assert np.isclose(mine, lib.mean()), (mine, lib.mean())
    return {"denoiser": den_spec, "sigma": sigma, "rho": rho, "empirical": emp, "valid": valid}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    import numpy as np
    import torch

    from trajectories.datasets import default_data

    model, what = load_model(args.model, args.threads, args.seed)
    _, test = default_data(f"eth:{args.scene}", seed=0)
    g = np.random.default_rng(args.seed)
    idx = np.sort(g.choice(test.B, size=min(args.max_scenes, test.B), replace=False))
    scenes = test[torch.as_tensor(idx)]
    print(
        f"Bahari et al.'s protocol on eth:{args.scene}: {scenes.B} windows, {what}; r = {args.r} m (L2 over "
        f"the target's past), n = {args.n}, each draw the mean of {args.k} samples; valid: alpha = {args.alpha}"
    )
    print(
        "| denoiser | sigma | r / sigma | ADE / FDE of the median | ABD / FBD, empirical (theirs) | "
        "ABD / FBD, valid | certified ADE / FDE, empirical | certified ADE / FDE, valid | valid finite |"
    )
    print("|---|---:|---:|---|---|---|---|---|---:|")
    for den in args.denoisers:
        for sigma in args.sigmas:
            t0 = time.time()
            row = empirical_and_valid(model, scenes, sigma, den, args)
            row["time_s"] = round(time.time() - t0, 1)
            e, v = row["empirical"], row["valid"]
            print(
                f"| {den} | {sigma:g} | {row['rho']:.3g} | {e['ADE']:.2f} / {e['FDE']:.2f} | "
                f"{e['ABD']:.2f} / {e['FBD']:.2f} | {v['ABD']:.2f} / {v['FBD']:.2f} | "
                f"{e['cert_ADE']:.2f} / {e['cert_FDE']:.2f} | {v['cert_ADE']:.2f} / {v['cert_FDE']:.2f} | "
                f"{v['finite']:.0%} |",
                flush=True,
            )
            if args.out:
                with open(args.out, "a") as fh:
                    fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
