"""The closed loop (trajcert.planner): scoring, the fallback, scenario export, and the smoke episode
of ``trajcert plan`` (CI: seconds)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytestmark = pytest.mark.planner
pytest.importorskip("commonroad_rp", reason="needs the planner extra (pip install -e '.[planner]')")

from trajcert.cli import main  # noqa: E402
from trajcert.planner.closed_loop import LoopSettings, LoopTrace, run_episode  # noqa: E402
from trajcert.planner.episodes import Episode, from_scenes, lgap_episodes  # noqa: E402
from trajcert.planner.export import TARGET_ID, episode_scenario  # noqa: E402
from trajcert.planner.metrics import arc_length, episode_metrics  # noqa: E402
from trajcert.planner.occupancy import read_scenario, set_prediction, write_scenario  # noqa: E402
from trajectories.datasets import gap_acceptance  # noqa: E402


def _episode(target: np.ndarray, ego_speed: float = 10.0, n: int = 30) -> Episode:
    ego = np.stack([np.arange(n) * ego_speed * 0.1, np.zeros(n)], axis=1)
    return Episode(
        name="t",
        source="test",
        dt=0.1,
        target=target,
        ego=ego,
        start=11,
        ego_speed=ego_speed,
        ego_heading=0.0,
        desired_speed=ego_speed,
        reference=np.stack([np.linspace(-50, 200, 251), np.zeros(251)], axis=1),
    )


def _trace(ep: Episode, xs: np.ndarray, speed: float) -> LoopTrace:
    S = len(xs)
    states = np.stack([xs, np.zeros(S), np.zeros(S), np.full(S, speed)], axis=1)
    return LoopTrace(states=states, cycles=1, ego_size=(4.5, 1.8))


def test_who_caused_the_collision():
    n = 30
    steps = np.arange(n)
    # the ego drives into a target standing at x = 20
    ep = _episode(np.stack([np.full(n, 20.0), np.zeros(n)], axis=1))
    xs = 11 + np.arange(n - 11) * 1.0
    m = episode_metrics(ep, _trace(ep, xs, 10.0))
    assert m["collision"] and m["ego_caused"] and m["min_distance"] == 0.0
    assert m["collision_step"] == int(np.argmax(xs >= 20 - 4.5))
    assert m["fault"]["type"] == "stopped-track" and m["fault"]["at_fault_nuplan"]  # nuPlan agrees
    assert m["fault"]["contact"] == "front" and m["fault"]["lateral_offset"] == pytest.approx(0.0, abs=1e-9)
    # the ego stands at x = 11 and the target drives into it from ahead: not ego-caused
    ep = _episode(np.stack([30.0 - steps * 1.0, np.zeros(n)], axis=1))
    m = episode_metrics(ep, _trace(ep, np.full(n - 11, 11.0), 0.0))
    assert m["collision"] and not m["ego_caused"]
    assert m["fault"]["type"] == "stopped-ego" and not m["fault"]["at_fault_nuplan"]
    # the target rear-ends the moving ego: not ego-caused
    ep = _episode(np.stack([-20.0 + steps * 2.0, np.zeros(n)], axis=1))
    m = episode_metrics(ep, _trace(ep, 11 + np.arange(n - 11) * 0.5, 5.0))
    assert m["collision"] and not m["ego_caused"]
    assert m["fault"]["type"] == "active-rear" and m["fault"]["contact"] == "rear"
    # the target passes 3 m to the side: no collision, the rectangles' gap is 3 - 1.8 = 1.2 m
    ep = _episode(np.stack([np.full(n, 15.0), np.full(n, 3.0)], axis=1))
    m = episode_metrics(ep, _trace(ep, xs, 10.0))
    assert not m["collision"] and m["min_distance"] == pytest.approx(1.2) and m["fault"] is None
    assert m["progress"] == pytest.approx(xs[-1] - xs[0]) and m["progress_curve"][0] == 0.0


def test_ttc_star_is_the_time_of_the_first_contact():
    from trajcert.planner.metrics import ttc_star

    n = 30
    ep = _episode(np.stack([np.full(n, 20.0), np.zeros(n)], axis=1))
    xs = 11 + np.arange(n - 11) * 1.0  # touches the target (4.5 m long each) at x >= 15.5
    trace = _trace(ep, xs, 10.0)
    m = episode_metrics(ep, trace)
    assert ttc_star(ep, trace) == pytest.approx(m["collision_step"] * ep.dt)
    late = _trace(ep, 11 + np.arange(n - 11) * 0.2505, 2.5)  # the first contact at the last step
    m = episode_metrics(ep, late)
    assert m["collision_step"] == n - 12 and ttc_star(ep, late) == pytest.approx((n - 12) * ep.dt)
    assert ttc_star(ep, _trace(ep, np.full(n - 11, 5.0), 0.0)) == math.inf


def test_arc_length_projects_on_the_polyline():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    np.testing.assert_allclose(
        arc_length(path, np.array([[5.0, 1.0], [11.0, 4.0], [-3.0, 0.0]])), [5.0, 14.0, 0.0]
    )


def test_a_set_that_covers_everything_makes_the_ego_brake():
    ep = _episode(np.stack([np.full(30, 100.0), np.full(30, 50.0)], axis=1))
    big = lambda k: set_prediction(np.full((15, 2), -500.0), np.full((15, 2), 500.0), 0.0, k + 1)
    settings = LoopSettings(horizon=15, replan=3, sampling_levels=2)
    trace = run_episode(ep, big, settings)
    v = trace.states[:, 3]
    # every cycle falls back until the ego stands; then the planner's own standstill plan holds it
    moving_cycles = sum(1 for j in range(0, ep.steps, 3) if v[j] > 0.05)
    assert trace.cycles == math.ceil(ep.steps / 3) and trace.fallbacks == moving_cycles >= 4
    assert all("infeasible" in r for r in trace.reasons)
    assert (np.diff(v) <= 1e-12).all() and v[-1] <= 0.05
    np.testing.assert_allclose(v[:12], 10.0 - 0.8 * np.arange(12))  # braking at 8 m/s^2
    none = run_episode(ep, lambda k: None, settings)
    assert none.fallbacks == none.cycles and "no set" in none.reasons[0]
    free = run_episode(
        ep, lambda k: set_prediction(np.full((15, 2), 90.0), np.full((15, 2), 91.0), 0.0, k + 1), settings
    )
    assert free.fallbacks == 0 and free.states[-1, 3] > 8.0


def test_episode_exports_as_a_scenario(tmp_path):
    scenes = gap_acceptance(8, seed=1)
    ep = from_scenes(scenes, 0, name="synthetic-0")
    scenario, problems = episode_scenario(ep)
    path = tmp_path / "episode.xml"
    write_scenario(scenario, problems, path)
    back, back_problems = read_scenario(path)
    obs = back.obstacle_by_id(TARGET_ID)
    states = [obs.initial_state] + list(obs.prediction.trajectory.state_list)
    assert [s.time_step for s in states] == list(range(ep.start, len(ep.target)))
    np.testing.assert_allclose(np.stack([s.position for s in states]), ep.target[ep.start :], atol=1e-6)
    pp = next(iter(back_problems.planning_problem_dict.values()))
    np.testing.assert_allclose(pp.initial_state.position, ep.ego_start, atol=1e-6)
    assert pp.initial_state.time_step == ep.start and pp.initial_state.velocity == pytest.approx(ep.ego_speed)
    assert pp.goal.state_list[0].position.contains_point(ep.ego[-1])


def test_smoke_run_resumes_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["plan", "--smoke", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert summary["cells"] == len(lines) - 1 == 6 and summary["episodes"] == 1
    labels = {r["label"] for r in summary["rows"]}
    assert {"plain-clean", "reach", "certified @ 0.25 m (adaptive)", "robust @ 0.25 m (adaptive)"} <= labels
    rec = [json.loads(line) for line in lines[1:]]
    assert all(r["cycles"] >= 1 and 0 <= r["fallback_share"] <= 1 for r in rec)
    attacked = [r for r in rec if r["variant"] == "plain-attacked"][0]
    assert 0 < attacked["attack_displacement"] <= 0.25 + 1e-4
    assert main(["plan", "--smoke", "--out", str(out), "--no-progress"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert main(["plan", "--smoke", "--out", str(out), "--no-progress", "--resume"]) == 0
    assert (out / "episodes.jsonl").read_text().splitlines() == lines  # nothing recomputed
    assert main(["plan", "--smoke", "--out", str(out), "--no-progress", "--resume", "--seed", "1"]) == 2


def test_lgap_episodes_pick_accepted_gaps():
    scenes = gap_acceptance(30, seed=2)
    eps = lgap_episodes(scenes, 3)
    assert len(eps) == 3 and all(bool(scenes.info["accepted"][e.info["scene"]]) for e in eps)
    assert all(e.steps >= 1 and np.isfinite(e.target).all() for e in eps)


def test_audit_planner_section_in_words_first():
    from trajcert.planner.audit_section import available, planner_section
    from trajectories.predictors import ConstantVelocity

    assert available()
    scenes = gap_acceptance(120, seed=3)
    accepted = [i for i in range(scenes.B) if bool(scenes.info["accepted"][i])][:1]
    section = planner_section(
        scenes[accepted],
        ConstantVelocity(),
        sigma=1.0,
        denoiser="projection:1",
        calibration=scenes[60:80],
        max_scenes=2,
        n=200,
        horizon=15,
    )
    s = section["summary"]
    assert s["episodes"] == 1 and s["cells"] == 6
    assert section["text"].startswith(
        "A CommonRoad reactive planner drove the ego through 1 audited scene(s)"
    )
    assert "d_max = 0.25 m" in section["text"] and "certified tube" in section["text"]
    assert {r["variant"] for r in section["records"]} == {
        "plain-clean",
        "blind",
        "reach",
        "plain-attacked",
        "certified",
        "robust",
    }


def test_critical_shift_makes_the_blind_ego_meet_the_target():
    from trajcert.planner.closed_loop import IGNORE
    from trajcert.planner.episodes import critical

    n = 30
    steps = np.arange(n)
    # the target crosses the ego's path (y = 0) at x = 40 at step 28, long after the recorded ego passed
    target = np.stack([np.full(n, 40.0), (steps - 28) * 0.5], axis=1)
    ep = _episode(target)
    assert (
        episode_metrics(ep, run_episode(ep, lambda k: IGNORE, LoopSettings(horizon=15)))["collision"] is False
    )
    crit = critical(ep)
    assert crit is not None and crit.name == "t-critical" and crit.info["conflict_step"] == 28
    np.testing.assert_allclose(crit.ego[28], [40.0, 0.0], atol=1e-6)  # the recorded speed brings it there
    assert crit.info["shift"] == pytest.approx(40.0 - 28.0)
    blind = episode_metrics(crit, run_episode(crit, lambda k: IGNORE, LoopSettings(horizon=15)))
    assert blind["collision"] and blind["ego_caused"]
    far = np.stack([np.full(n, 40.0), np.full(n, 30.0)], axis=1)
    assert critical(_episode(far)) is None  # never near the ego's path
    assert critical(ep, brake=1.0) is None  # at 1 m/s^2 the ego could not stop before the conflict
    early = np.stack([np.full(n, 40.0), (steps - 16) * 0.5], axis=1)  # the conflict 0.5 s after the start
    assert critical(_episode(early)) is None


def test_conflict_smoke_screens_then_drives_every_variant(tmp_path):
    """The braking lead of ``--smoke --conflict``: told the truth the ego keeps clear, blind it runs
    into the lead, so the episode is kept and every variant drives it under both objectives."""
    out = tmp_path / "conflict"
    assert main(["plan", "--smoke", "--conflict", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["screen"]["counts"]["all"] == {
        "candidates": 1,
        "truth_clear": 1,
        "blind_conflict": 1,
        "blind_collision": 1,
        "kept": 1,
    }
    rows = {r["label"]: r for r in summary["rows"]}
    assert rows["oracle"]["ego_caused"] == 0 and rows["blind"]["ego_caused"] == 1
    for v, attacks in (
        ("plain-attacked", ("transfer", "transfer-hide")),
        ("certified", ("adaptive", "adaptive-hide")),
    ):
        for a in (*attacks, "worst"):
            assert f"{v} @ 0.25 m ({a})" in rows
    rec = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()[1:]]
    hide = [r for r in rec if r["attack"] == "transfer-hide"][0]
    assert 0 < hide["attack_displacement"] <= 0.25 + 1e-4
    assert "Screening" in (out / "summary.md").read_text()
    # --merge pools conflict runs (here one) into one summary without running a loop
    merged = tmp_path / "merged"
    assert main(["plan", "--merge", str(out), "--out", str(merged)]) == 0
    m = json.loads((merged / "summary.json").read_text())
    assert m["episodes"] == 1 and m["screen"]["counts"]["all"]["kept"] == 1 and m["incomplete_kept"] == []
    assert {r["label"] for r in m["rows"]} == set(rows)
    assert main(["plan", "--merge", str(tmp_path / "nothing"), "--out", str(merged)]) == 2
    # --reuse: another denoiser runs only the certified and robust cells; the rest is copied
    again = tmp_path / "again"
    args = ["plan", "--smoke", "--conflict", "--no-progress", "--denoiser", "projection:2:6"]
    assert main([*args, "--out", str(again), "--reuse", str(out)]) == 0
    new = [json.loads(line) for line in (again / "episodes.jsonl").read_text().splitlines()[1:]]
    assert len(new) == len(rec)
    copied = [r for r in new if "reused_from" in r]
    assert {r["variant"] for r in copied} == {
        "oracle",
        "blind",
        "plain-clean",
        "plain-attacked",
        "reach",
        "reach-cr",
    }
    assert {r["variant"] for r in new if "reused_from" not in r} == {"certified", "robust"}
    old = {(r["variant"], r["attack"]): r for r in rec}
    for r in copied:  # the same closed loops; rho is the new denoiser's
        assert r["progress"] == old[(r["variant"], r["attack"])]["progress"]
        if r["d_max"] is not None:
            assert r["rho"] != old[(r["variant"], r["attack"])]["rho"]
    # --tube linear: only the certified cells run (the robust tube does not read it); exact boxes,
    # never abstaining, and narrower than the percentile certificate's
    lin = tmp_path / "linear"
    assert (
        main(
            [
                "plan",
                "--smoke",
                "--conflict",
                "--no-progress",
                "--tube",
                "linear",
                "--out",
                str(lin),
                "--reuse",
                str(out),
            ]
        )
        == 0
    )
    new = [json.loads(line) for line in (lin / "episodes.jsonl").read_text().splitlines()[1:]]
    assert {r["variant"] for r in new if "reused_from" not in r} == {"certified"}
    for r in new:
        if r["variant"] == "certified":
            base = old[("certified", r["attack"])]
            assert r["abstained_steps"] == 0 and r["set_mean_radius"] < base["set_mean_radius"]
    # a run with other non-smoothing settings is refused, naming what differs
    assert main([*args, "--out", str(tmp_path / "x"), "--reuse", str(out), "--seed", "1"]) == 2


def test_true_future_continues_the_recording_at_its_last_velocity():
    from trajcert.planner.sets import true_future

    n = 20
    target = np.stack([np.arange(n) * 0.5, np.zeros(n)], axis=1)
    ep = _episode(target, n=n)
    fut = true_future(ep, [11, 17], 6)
    np.testing.assert_allclose(fut[0, :, 0], 0.5 * np.arange(12, 18))
    np.testing.assert_allclose(fut[1, :, 0], 0.5 * np.arange(18, 24))  # steps 20.. continued


def test_audit_planner_section_on_lead_vehicle_episodes():
    import torch

    from trajcert.planner.audit_section import planner_section
    from trajectories.predictors import ConstantVelocity
    from trajectories.scene import Scenes

    # one target at 6 m/s that brakes at 7 m/s^2 0.2 s after the last observed step, until it stands
    t = (np.arange(30) - 11) * 0.1
    tau = np.clip(t - 0.2, 0.0, 6.0 / 7.0)
    x = 6.0 * np.minimum(t, 0.2) + 6.0 * tau - 3.5 * tau**2
    track = torch.tensor(np.stack([x, np.zeros(30)], axis=1), dtype=torch.float32)[None, None]
    scenes = Scenes(past=track[:, :, :12], future=track[:, :, 12:], dt=0.1, target=0)
    section = planner_section(
        scenes, ConstantVelocity(), sigma=1.0, denoiser="projection:1", n=200, horizon=15, conflict=True
    )
    s = section["summary"]
    assert s["screen"]["counts"]["all"]["kept"] == 1 and s["episodes"] == 1
    rows = {r["label"]: r for r in s["rows"]}
    assert rows["blind"]["ego_caused"] == 1 and rows["oracle"]["ego_caused"] == 0
    assert (
        "the ego following the target on its recorded path" in section["text"]
        and "The blind reference (a planner that ignores the target) caused 1 ego-caused collision(s) in 1"
        in section["text"]
    )
    assert sum(r["variant"] == "blind" for r in section["records"]) == 1
