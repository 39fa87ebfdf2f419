"""The audit's data-derived defaults (DESIGN 10.1; issue 11 item 4), from the training split.

Constants that an audit needs fixed before it attacks or certifies, derived once per run from the
*training* scenes (never the audited ones) with :func:`certify.calibration.data_defaults`, unless
the config gives them:

* ``attack.a_max`` — the control-action attack's acceleration limit (m/s^2), from the training
  targets' smoothed accelerations (robust to jittery tracks). Without it every chunk would take the
  limit of its own handful of audited scenes;
* ``certificate.v_max`` (``method = "bounded-mean"``) — the speed (m/s) of the bounded mean's output
  box ``p_0 +- v_max t dt``, per setting: at least the fastest training target and the speed 99.9 %
  of the setting's noisy training draws need;
* ``certificate.eps_y`` (``method = "alpha-trim"``) — the half-width (m) of alpha-trimming's accepted
  box per future step, per setting: the 99.5 % quantile of how far single noisy training draws fall
  from their median (the L-GAP default of 1 m abstains on every vehicle scene). The audit's
  summaries average ``certificate.k`` samples, which spread less than single draws, so this box is
  on the wide side: alpha-trimming then abstains less and certifies a looser bound, never a wrong one.

The values go into the chunk work (:func:`trajcert.studies.audit_chunk.process_chunk` reads
``cfg["derived"]``) and into ``summary.json`` ("data defaults"), with the share of values each one
clips on the training split; a :class:`~certify.certificate.CertificateWarning` names any that
clips more than 5 %. They are functions of the fingerprinted data, model, config and seed, so a
resumed audit derives the same values. Choosing them from the training split keeps every
certificate's guarantee: the boxes are fixed independently of the audited scenes' draws.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from trajcert.seeds import derive_seed
from trajectories.predictors.base import Predictor
from trajectories.scene import Scenes

__all__ = ["derive_audit_defaults"]


def derive_audit_defaults(
    cfg: dict[str, Any], train: Scenes, models: Mapping[str, Predictor]
) -> dict[str, Any]:
    """The derived defaults of an audit (module docstring), JSON-ready.

    Returns ``{"a_max": m/s^2, "a_max_source": "config" | "training split", "fractions":
    {"a_max_steps": share}, "settings": {setting: {"v_max": m/s, "eps_y": [T] m, "fractions": ...}},
    "training_scenes": B}``; a setting entry only where its certificate method needs one (bounded
    mean: ``v_max``; alpha-trimming: ``eps_y``) and the config does not give it. ValueError where a
    value is needed and the training split is empty.
    """
    from certify.calibration import data_defaults
    from trajcert.studies.audit_config import settings_of
    from trajcert.studies.audit_setup import setting_noise_and_denoiser
    from trajcert.studies.inputs import DenoisedBase

    at, ce = cfg["attack"], cfg["certificate"]
    method = ce["method"]
    need_v = method == "bounded-mean" and "v_max" not in ce
    need_eps = method == "alpha-trim" and "eps_y" not in ce
    out: dict[str, Any] = {"training_scenes": int(train.B), "settings": {}}
    if "a_max" in at:
        out.update(a_max=float(at["a_max"]), a_max_source="config", fractions={})
    if train.B == 0 and ("a_max" not in at or need_v or need_eps):
        raise ValueError(
            "audit: the training split is empty: give attack.a_max"
            + (", certificate.v_max" if need_v else "")
            + (", certificate.eps_y" if need_eps else "")
            + " in the config (they are derived from the training split otherwise)"
        )
    if "a_max" not in at:
        d = data_defaults(train, seed=derive_seed(cfg["seed"], "data-defaults"))
        out.update(
            a_max=float(d.a_max),
            a_max_source="training split",
            fractions={"a_max_steps": d.fractions["a_max_steps"]},
        )
    if not (need_v or need_eps):
        return out
    for name in settings_of(cfg):
        noise, denoiser = setting_noise_and_denoiser(cfg, name)
        model = models[name]  # the setting's own model (audit_setup.prepare_models)
        predictor = model if denoiser is None else DenoisedBase(model, denoiser)  # the draws certified
        d = data_defaults(
            train, predictor=predictor, noise=noise, seed=derive_seed(cfg["seed"], "data-defaults", name)
        )
        entry: dict[str, Any] = {"fractions": dict(d.fractions)}
        if need_v:
            entry["v_max"] = float(d.v_max)
        if need_eps:
            assert d.eps_y is not None  # calibrated with a predictor
            entry["eps_y"] = [float(e) for e in d.eps_y]
        out["settings"][name] = entry
    return out
