"""Run ids leave out what does not change the trained function: the number of processes and
DGFNet's runtime fields (``checkpoint_fusion``, ``tile_rows``, ``bucket_ratio``), while every id
made before those rules stays what it was."""

from __future__ import annotations

import dataclasses

from trajbench.engine.runs import RunSpec, hashed_fields, run_hash
from trajbench.registry import PREDICTORS

#: the id of `_spec()` computed by the trajbench of f8b5a2b (before tile_rows / bucket_ratio
#: existed and while checkpoint_fusion and world_size were hashed)
ID_BEFORE_RUNTIME_FIELDS = "73e71fcf09a8d778"


def _spec(world_size: int = 1, **config_changes) -> RunSpec:
    config = dataclasses.asdict(PREDICTORS.get("dgfnet").config(**config_changes))
    return RunSpec(predictor="dgfnet", predictor_config=config, dataset="av1", root="/data/av1",
                   options={"map_radius": 30}, layout="av1", feature_config={"layout": "av1"},
                   data={"train": "abc", "val": "def"}, seed=0, epochs=1, batch_size=4,
                   lr={"milestones": [0.0], "values": [1e-3]}, world_size=world_size)


def test_old_ids_stay_and_runtime_fields_do_not_enter_the_id():
    base = _spec()
    assert run_hash(base) == ID_BEFORE_RUNTIME_FIELDS
    changed = [_spec(checkpoint_fusion=True), _spec(tile_rows=0), _spec(tile_rows=512),
               _spec(bucket_ratio=2.0), _spec(world_size=2), _spec(world_size=4)]
    assert {run_hash(s) for s in changed} == {ID_BEFORE_RUNTIME_FIELDS}
    hashed = hashed_fields(_spec(world_size=2, checkpoint_fusion=True, tile_rows=64))
    assert hashed["world_size"] == 1 and hashed["predictor_config"]["checkpoint_fusion"] is False
    assert "tile_rows" not in hashed["predictor_config"]
    # a field that changes the function still does
    assert run_hash(_spec(tau=2.0)) != ID_BEFORE_RUNTIME_FIELDS
