"""Run closed-loop episodes: one scene (`run_episode`) or a dataset split (`closed_loop`).

`closed_loop` loads each scenario with the dataset adapter, runs the policy in a fresh
`ClosedLoopEnv`, scores the rollout (`trajbench.sim.metrics`) and aggregates. A scenario that
fails (bad file, unusable scene, policy error) is reported with its file and reason and skipped.
Finished scenarios can be kept in a folder (``done_dir``, one JSON each) so that a re-run resumes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from trajbench.adapter import DatasetAdapter
from trajbench.io import atomic_write_text
from trajbench.scene import Scene, SceneError
from trajbench.sim.env import ClosedLoopEnv, SimConfig
from trajbench.sim.metrics import Rollout, aggregate, score_rollout
from trajbench.sim.policy import Policy


def run_episode(scene: Scene, policy: Policy, config: SimConfig | None = None) -> Rollout:
    """Roll `policy` out on `scene` from the start step to the end of the horizon."""
    begin = time.perf_counter()
    env = ClosedLoopEnv(scene, config)
    env.reset()
    policy.reset(env)
    forwards = getattr(policy, "forwards", 0)
    while env.agents:
        env.step(policy(env))
    return Rollout(scene=scene, positions=env.trajectories(), headings=env.headings.copy(),
                   log_headings=env.log_headings.copy(), controlled=env.controlled.copy(),
                   start=env.start, replans=getattr(policy, "forwards", 0) - forwards,
                   seconds=time.perf_counter() - begin)


def closed_loop(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    policy: Policy,
    config: SimConfig | None = None,
    limit: int | None = None,
    done_dir: str | Path | None = None,
    tag: str = "",
    progress: bool = True,
    on_failure: Callable[[dict[str, str]], None] | None = None,
) -> dict[str, Any]:
    """Closed-loop metrics of every scenario of `split` (the first `limit`), and their aggregate.

    Returns ``{"config", "scenarios": [...], "failures": [{"file", "reason"}], "aggregate"}``.
    With `done_dir`, a scenario whose JSON there carries the same `tag` is not run again.
    """
    config = config or SimConfig()
    files = adapter.scenario_files(Path(root), split)
    if not files:
        raise FileNotFoundError(f"no scenarios of split {split!r} under {root}")
    files = files[:limit] if limit is not None else files
    done = Path(done_dir) if done_dir is not None else None
    if done is not None:
        done.mkdir(parents=True, exist_ok=True)
    results, failures = [], []
    for path in tqdm(files, desc=f"closed loop {split}", unit="scene", disable=not progress):
        cached = _cached(done, path, tag)
        if cached is not None:
            results.append(cached)
            continue
        try:
            scene = adapter.load(path, split)
            result = score_rollout(run_episode(scene, policy, config))
        except (SceneError, ValueError, KeyError, IndexError, RuntimeError, OSError) as exc:
            failure = {"file": str(path), "reason": f"{type(exc).__name__}: {exc}"}
            failures.append(failure)
            if on_failure is not None:
                on_failure(failure)
            continue
        result["file"] = str(path)
        if done is not None:
            atomic_write_text(_done_path(done, path), json.dumps({"tag": tag, "result": result},
                                                                 default=float))
        results.append(result)
    return {"config": asdict(config), "scenarios": results, "failures": failures,
            "aggregate": aggregate(results)}


def _done_path(done: Path, path: Path) -> Path:
    return done / f"{Path(path).stem}.json"


def _cached(done: Path | None, path: Path, tag: str) -> dict[str, Any] | None:
    if done is None or not _done_path(done, path).is_file():
        return None
    try:
        saved = json.loads(_done_path(done, path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return saved["result"] if saved.get("tag") == tag else None
