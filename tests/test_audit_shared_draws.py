"""The audit's robust-tube boxes on the checks' first-stage draws (``[certificate] robust_from_check``).

The key changes the robust boxes' draws only: every other part of the chunk records, and the
verdict, are those of the run without it; the boxes themselves are certificates on the draws the
check made at the same attacked input (tests/test_empirical.py shows those equal a fresh
certificate with the check's seed).
"""

from __future__ import annotations

import json
from pathlib import Path

from test_audit import PASSING_GATE, TINY

from trajcert.cli import main


def _chunks(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "work" / "chunks.jsonl").read_text().splitlines()[1:]]


def test_robust_boxes_from_the_checks_draws_change_those_boxes_only(tmp_path: Path) -> None:
    tiny = TINY.replace("max_scenes = 6", "max_scenes = 4")
    runs = {}
    for name, extra in (("own", ""), ("shared", "robust_from_check = true\n")):
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(tiny.replace("[certificate]\n", "[certificate]\n" + extra) + PASSING_GATE)
        out = tmp_path / name
        assert main(["audit", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
        runs[name] = _chunks(out)
    differ = 0
    for own, shared in zip(runs["own"], runs["shared"], strict=True):
        for setting, rec in own["settings"].items():
            other = shared["settings"][setting]
            assert {k: v for k, v in rec.items() if k != "robust"} == {
                k: v for k, v in other.items() if k != "robust"
            }
            assert (
                set(rec["robust"])
                == set(other["robust"])
                == {"transfer:1", "adaptive:1", "pgd", "statistic-pgd"}
            )
            for label, boxes in rec["robust"].items():
                mine = other["robust"][label]
                assert [b["radii"] for b in boxes] == [b["radii"] for b in mine]
                differ += sum(a["center"] != b["center"] for a, b in zip(boxes, mine, strict=True))
    assert differ > 0  # the key took effect: other draws, other centres
