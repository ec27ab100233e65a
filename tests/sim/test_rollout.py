"""Rollouts and their metrics: log replay scores zero induced events, and the metrics can fail."""

from __future__ import annotations

import numpy as np
import pytest

from trajbench.sim.env import ClosedLoopEnv
from trajbench.sim.metrics import score_rollout
from trajbench.sim.policy import LogReplayPolicy
from trajbench.sim.rollout import closed_loop, run_episode


class Teleport(LogReplayPolicy):
    """The focal agent jumps to a fixed city-frame point (or onto another track) every step."""

    def __init__(self, target=None, onto: int | None = None) -> None:
        self.target, self.onto = target, onto

    def __call__(self, env: ClosedLoopEnv) -> dict[str, np.ndarray]:
        actions = super().__call__(env)
        focal = env.possible_agents[0]
        point = self.target if self.onto is None else \
            env.scene.tracks.positions[self.onto, env.t + 1]
        if focal in actions:
            actions[focal] = env.city_to_action(focal, np.asarray(point)[None])
        return actions


def _zero_induced(agg: dict) -> None:
    assert agg["ade"] < 1e-9 and agg["fde"] < 1e-9 and agg["focal_ade"] < 1e-9
    assert agg["collision_rate"] == 0 and agg["collision_rate_distance"] == 0
    assert agg["offroad_rate"] == 0
    assert all(v is not None and v < 1e-9 for v in agg["jsd"].values()), agg["jsd"]


def test_log_replay_induces_nothing_on_real_av2(av2_root, av2_adapter):
    result = closed_loop(av2_adapter, av2_root, "val", LogReplayPolicy(), progress=False)
    agg = result["aggregate"]
    assert result["failures"] == [] and agg["num_scenarios"] == 19 and agg["num_agents"] > 19
    _zero_induced(agg)
    # the log itself has box overlaps and off-road agents: those are not counted as induced
    assert agg["log_collision_rate"] > 0 and agg["log_offroad_rate"] > 0
    for r in result["scenarios"]:
        assert r["collision_rate"] == 0 and r["offroad_rate"] == 0


def test_log_replay_induces_nothing_on_synthetic_av1(av1_root, av1_adapter):
    result = closed_loop(av1_adapter, av1_root, "val", LogReplayPolicy(), progress=False)
    agg = result["aggregate"]
    assert agg["num_scenarios"] == 3 and agg["num_agents"] == 3
    _zero_induced(agg)
    assert all(r["offroad_rate"] is not None for r in result["scenarios"])  # raster maps


def test_driving_into_a_track_or_off_the_map_is_caught(av2_scene):
    tr = av2_scene.tracks
    others = [i for i in range(len(tr)) if i not in ClosedLoopEnv(av2_scene).controlled
              and tr.valid[i, 50:].all()]
    r = score_rollout(run_episode(av2_scene, Teleport(onto=others[0])))
    assert r["collision_rate"] == pytest.approx(0.25) and r["collision_rate_distance"] == \
        pytest.approx(0.25)  # the focal, one of four agents
    assert r["focal_ade"] > 1.0 and r["jsd"]["speed"] > 0
    far = tr.positions[av2_scene.focal_index, 49] + 5000.0
    r = score_rollout(run_episode(av2_scene, Teleport(target=far)))
    assert r["offroad_rate"] == pytest.approx(0.25) and r["collision_rate"] == 0
    assert r["focal_fde"] == pytest.approx(
        np.linalg.norm(far - tr.positions[av2_scene.focal_index, -1]))


def test_a_bad_scenario_is_reported_and_skipped(av2_root, av2_adapter, tmp_path):
    root = tmp_path / "av2"
    (root / "val").mkdir(parents=True)
    for folder in sorted((av2_root / "val").iterdir())[:2]:
        (root / "val" / folder.name).symlink_to(folder)
    broken = root / "val" / "ffff0000-broken"
    broken.mkdir()
    (broken / "scenario_ffff0000-broken.parquet").write_bytes(b"not a parquet file")
    (broken / "log_map_archive_ffff0000-broken.json").write_text("{}")
    seen = []
    result = closed_loop(av2_adapter, root, "val", LogReplayPolicy(), progress=False,
                         on_failure=seen.append)
    assert result["aggregate"]["num_scenarios"] == 2 and len(result["failures"]) == 1
    assert "ffff0000-broken" in result["failures"][0]["file"] and result["failures"][0]["reason"]
    assert seen == result["failures"]


def test_finished_scenarios_resume_from_the_done_folder(av2_root, av2_adapter, tmp_path):
    class Counting(LogReplayPolicy):
        resets = 0

        def reset(self, env):
            Counting.resets += 1

    first = closed_loop(av2_adapter, av2_root, "val", Counting(), limit=2, done_dir=tmp_path,
                        tag="a", progress=False)
    assert Counting.resets == 2 and len(list(tmp_path.glob("*.json"))) == 2
    again = closed_loop(av2_adapter, av2_root, "val", Counting(), limit=3, done_dir=tmp_path,
                        tag="a", progress=False)
    assert Counting.resets == 3  # only the third scenario ran
    assert again["scenarios"][:2] == first["scenarios"]
    closed_loop(av2_adapter, av2_root, "val", Counting(), limit=2, done_dir=tmp_path, tag="b",
                progress=False)
    assert Counting.resets == 5  # another tag: run again
