"""``benchmarks/leaderboard_scale.py`` at a toy scale (12 val scenes, a 6-scene test-shaped split,
2 members): every CLI stage runs and is measured, eval reuses the cache, the test split gets a
store and no metrics, score parity holds, and a second invocation resumes without running any
stage. The growth table, its flags and the verdict (which need two scales) from made-up
measures, and the members' speed factors.

One val scale, not two: every stage is a fresh CLI process (~3-7 s of start-up each on 2 cores),
so a second scale would add ~35 s and test no other code path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
VAL_STEPS = ["synth", "preprocess", "eval.0", "eval.1", "ensemble", "submit", "score",
             "score_submission"]
TEST_STEPS = ["synth", "preprocess", "eval.0", "eval.1", "ensemble", "submit"]


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(BENCH))
    try:
        import leaderboard_scale
    finally:
        sys.path.remove(str(BENCH))
    return leaderboard_scale


def _run(tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(BENCH / "leaderboard_scale.py"), "--scenes", "12",
         "--test-scenes", "6", "--members", "2", "--workdir", str(tmp / "w"),
         "--out", str(tmp / "r.md"), "--json", str(tmp / "r.json"), "--allow-dirty"],
        cwd=REPO, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("leaderboard-scale")
    first = _run(tmp)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    state_after_first = json.loads((tmp / "w" / "state.json").read_text())
    second = _run(tmp)
    return {"tmp": tmp, "first": first, "second": second, "state": state_after_first,
            "report": json.loads((tmp / "r.json").read_text()),
            "markdown": (tmp / "r.md").read_text()}


@pytest.mark.slow
def test_every_stage_is_measured(toy):
    chains = toy["report"]["state"]["chains"]
    assert set(chains) == {"val-12", "test-6"}
    for key, chain in chains.items():
        assert list(chain["steps"]) == (VAL_STEPS if key.startswith("val") else TEST_STEPS)
        assert chain["done"] and chain["cleaned"]
        assert not (Path(chain["folder"]) / "data").exists()  # no --keep: deleted
        for step, m in chain["steps"].items():
            assert m["rc"] == 0 and m["wall_s"] > 0 and m["cpu_s"] > 0, (key, step)
            assert m["rss_mib"] > 0 and m["tree_rss_mib"] > 0 and m["output_mib"] > 0, (key, step)
            assert m["command"].startswith("python -m trajbench ")
    assert toy["report"]["state"]["baseline"]["rss_mib"] > 0


@pytest.mark.slow
def test_checks_hold(toy):
    report = toy["report"]
    assert report["verdict"]["checks_ok"] and report["verdict"]["memory_met"]
    for n in (12,):
        parity = report["state"]["chains"][f"val-{n}"]["parity"]
        assert parity["ok"] and parity["max_abs_diff"] <= 1e-9
        for value in parity["values"].values():
            assert value["store"] == pytest.approx(value["submission"], abs=1e-9)
        for m in (0, 1):
            run = report["state"]["chains"][f"val-{n}"]["steps"][f"eval.{m}"]
            assert run["cache_reused"] and run["metrics_json"] and run["store"]
    for m in (0, 1):
        run = report["state"]["chains"]["test-6"]["steps"][f"eval.{m}"]
        assert run["cache_reused"] and run["store"] and not run["metrics_json"]
        assert run["no_metrics_line"].startswith("no metrics for test")


@pytest.mark.slow
def test_second_invocation_resumes(toy):
    second = toy["second"]
    assert second.returncode == 0, second.stdout[-4000:] + second.stderr[-4000:]
    assert "| start" not in second.stdout
    assert second.stdout.count("all stages recorded: skipped") == 2
    again = json.loads((toy["tmp"] / "w" / "state.json").read_text())
    for key, chain in toy["state"]["chains"].items():
        assert again["chains"][key]["steps"] == chain["steps"]
    assert len(again["invocations"]) == 2


@pytest.mark.slow
def test_markdown_results(toy):
    text = toy["markdown"]
    assert text.startswith("# Leaderboard-scale CLI chain at ")
    assert "DIRTY" in text or "tree clean" in text
    for heading in ("## val, N=12", "## Test-shaped split", "## Score parity", "## Verdict"):
        assert heading in text
    assert "| eval mean of 2 |" in text and "| score --submission |" in text
    assert "Time growth: not measured (one finished val scale)." in text


def test_member_speed_factors(bench):
    from trajbench.predictors.constant_velocity import ConstantVelocityConfig

    assert ConstantVelocityConfig().speed_factors == bench.DEFAULT_SPEED_FACTORS
    assert [bench.member_factor(m) for m in range(5)] == [0.9, 0.95, 1.0, 1.05, 1.1]
    assert bench.member_speed_factors(2) == list(bench.DEFAULT_SPEED_FACTORS)
    assert bench.member_speed_factors(0) == [0.9, 0.9, 0.9, 0.675, 1.125, 0.27]


def _m(wall: float, rss: float) -> dict[str, Any]:
    return {"wall_s": wall, "rss_mib": rss, "tree_rss_mib": rss + 10, "output_mib": 1.0,
            "revision": "abc1234", "dirty": False}


def _chain(scenes: int, eval_wall: float, eval_rss: float, split: str = "val") -> dict[str, Any]:
    """Every stage linear in the scenes at 300 MiB, but eval (`eval_wall`, `eval_rss`)."""
    stages = [s for s in VAL_STEPS if split == "val" or s in TEST_STEPS]
    steps = {s: _m(eval_wall, eval_rss) if s.startswith("eval") else _m(scenes / 100, 300.0)
             for s in stages}
    chain = {"split": split, "scenes": scenes, "done": True, "cleaned": True, "steps": steps}
    if split == "val":
        value = {"store": 1.5, "submission": 1.5}
        chain["parity"] = {"values": {"brier_min_fde_k6": value, "min_fde_k6": value},
                           "max_abs_diff": 0.0, "tolerance": 1e-9, "ok": True}
    for m in (0, 1):
        steps[f"eval.{m}"].update(cache_reused=True, store=True, metrics_json=split == "val",
                                  no_metrics_line=None if split == "val" else "no metrics for")
    return chain


def _state(bench, eval_wall: float, eval_rss: float) -> dict[str, Any]:
    return {"created": "then", "baseline": None,
            "config": {"members": 2, "workers": 2, "seed": 0, "sample_interval": 0.1},
            "chains": {"val-1000": _chain(1000, 10.0, 500.0),
                       "test-1000": _chain(1000, 10.0, 500.0, "test"),
                       "val-4000": _chain(4000, eval_wall, eval_rss)}}


def test_growth_flags(bench):
    rows = {r["stage"]: r for r in bench.growth(_state(bench, 80.0, 2100.0))}
    assert rows["synth"]["pairs"][0]["time_vs_linear"] == pytest.approx(1.0)
    assert rows["synth"]["pairs"][0]["rss_ratio"] == pytest.approx(1.0)
    assert rows["synth"]["flags"] == []
    eval_row = rows["eval"]
    assert eval_row["pairs"][0]["time_vs_linear"] == pytest.approx(2.0)
    assert eval_row["pairs"][0]["rss_ratio"] == pytest.approx(4.2)
    assert [f.split()[0] for f in eval_row["flags"]] == ["time", "peak", "tree"]


ENV = {"cpu_model": "Some CPU", "cpu_count": 2, "cpu_affinity": 2,
       "cpu_flags_avx512_amx": ["avx512f"], "ram_gib": 16.0, "python": "3.11", "torch": "2.x",
       "pyarrow": "1", "av2": "0.3", "torch_capability": "AVX512", "torch_threads": 2,
       "pythondontwritebytecode": False}


@pytest.mark.parametrize(("eval_wall", "eval_rss", "met"), [(40.0, 600.0, True),
                                                            (80.0, 2100.0, False)])
def test_report_and_verdict(bench, eval_wall, eval_rss, met):
    text, payload = bench.report(_state(bench, eval_wall, eval_rss), ENV, "abc1234", False,
                                 ["python", "benchmarks/leaderboard_scale.py"])
    verdict = payload["verdict"]
    assert verdict["checks_ok"] and verdict["memory_met"] is met and verdict["time_met"] is met
    assert text.startswith("# Leaderboard-scale CLI chain at abc1234")
    assert "tree clean" in text and "Some CPU" in text and "AVX512" in text
    assert "| stage | 1000->4000 time/linear | 1000->4000 RSS ratio | flag |" in text
    eval_line = next(x for x in text.splitlines() if x.startswith("| eval | "))
    assert eval_line.startswith(f"| eval | {eval_wall / 10 / 4:.2f} | {eval_rss / 500:.2f} |")
    assert ("| - |" in eval_line) is met
    assert ("NOT met" in text) is not met
    assert "## Test-shaped split (history only), N=1000" in text
