"""The `DatasetAdapter` contract every built-in adapter keeps: ``scenario_id(path)`` is the id
``load(path, split)`` gives, and ``find`` returns the file of an id or names what is missing.

Runs on the real AV2 / AV1 samples (``../shared/data``) and on fresh synthetic data of both
formats."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from trajbench.adapter import DatasetAdapter, ScenarioNotFoundError
from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter, SyntheticConfig
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.plots import ScenarioNotFoundError as PlotsScenarioNotFoundError
from trajbench.plots import load_scenario
from trajbench.scene import Scene, SceneError
from trajbench.submission.expected import dataset_scenarios


@pytest.fixture(scope="module")
def synth_av2_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three synthetic AV2-format val scenes (seed 4)."""
    root = tmp_path_factory.mktemp("contract_av2")
    generate("av2", root, 3, seed=4, split="val", progress=False)
    return root


def _cases(request: pytest.FixtureRequest) -> list[tuple[DatasetAdapter, Path, str]]:
    """(adapter, root, split) of every built-in adapter on the data this session has."""
    fv = request.getfixturevalue
    av2_root, av1_root = fv("av2_root"), fv("av1_root")
    cases: list[tuple[DatasetAdapter, Path, str]] = [
        (Av2Adapter(), av2_root, "val"),
        (Av1Adapter(), av1_root, "sample"),
        (Av1Adapter(), av1_root, "forecasting_sample"),
        (SyntheticAdapter(SyntheticConfig(map_radius=30.0)), fv("synth_root"), "val"),
        (SyntheticAdapter(), fv("synth_av2_root"), "val"),
    ]
    cases += [(Av2Adapter(), av2_root, s) for s in ("test", "fixture-variant")
              if (av2_root / s).is_dir()]
    return cases


def test_scenario_id_is_the_loaded_id(request: pytest.FixtureRequest) -> None:
    for adapter, root, split in _cases(request):
        files = adapter.scenario_files(root, split)
        assert files, (adapter.name, root, split)
        for path in files:
            scene = adapter.load(path, split)
            assert adapter.scenario_id(path) == scene.meta.scenario_id, path
            assert adapter.scenario_id(path, split) == scene.meta.scenario_id, path


def test_find_returns_the_file_of_each_id(request: pytest.FixtureRequest) -> None:
    for adapter, root, split in _cases(request):
        files = adapter.scenario_files(root, split)
        ids = [adapter.scenario_id(p) for p in files]
        assert len(set(ids)) == len(ids), (root, split)
        for sid, path in zip(ids, files, strict=True):
            assert adapter.find(root, split, sid) == path
        assert dataset_scenarios(adapter, root, split) == dict(zip(ids, files, strict=True))


def test_find_names_dataset_split_and_id_of_an_unknown_id(request: pytest.FixtureRequest
                                                          ) -> None:
    for adapter, root, split in _cases(request):
        with pytest.raises(ScenarioNotFoundError) as info:
            adapter.find(root, split, "no-such-scenario")
        text = str(info.value)
        assert isinstance(info.value, KeyError) and "\n" not in text
        assert f"'no-such-scenario' not found in dataset {adapter.name} at {root / split}" in text
        n = len(adapter.scenario_files(root, split))
        assert text.endswith(f"({n} scenario files)")


def test_load_scenario_uses_find(av2_root: Path) -> None:
    adapter = Av2Adapter()
    path = adapter.scenario_files(av2_root, "val")[3]
    scene = load_scenario(adapter, av2_root, "val", adapter.scenario_id(path), progress=False)
    assert scene.meta.source == str(path)
    assert PlotsScenarioNotFoundError is ScenarioNotFoundError
    with pytest.raises(ScenarioNotFoundError, match="'nope' not found in dataset av2"):
        load_scenario(adapter, av2_root, "val", "nope", progress=False)


def test_misnamed_av2_file_is_found_by_name_but_not_taken(av2_root: Path, tmp_path: Path
                                                           ) -> None:
    adapter = Av2Adapter()
    src = adapter.scenario_files(av2_root, "val")[0]
    sid = adapter.scenario_id(src)
    folder = tmp_path / "val" / "renamed"
    folder.mkdir(parents=True)
    shutil.copy(src, folder / "scenario_renamed.parquet")
    shutil.copy(src.with_name(f"log_map_archive_{sid}.json"),
                folder / "log_map_archive_renamed.json")
    assert adapter.find(tmp_path, "val", "renamed") == folder / "scenario_renamed.parquet"
    with pytest.raises(ScenarioNotFoundError, match=f"named after it, holds scenario '{sid}'"):
        load_scenario(adapter, tmp_path, "val", "renamed", progress=False)
    gt, failures = load_ground_truth(adapter, tmp_path, "val", scenario_ids=["renamed"],
                                     progress=False)
    assert len(gt) == 0 and failures == []  # the caller reports "renamed" as missing


class _Counting(Av1Adapter):
    """AV1 adapter that records the files it loads."""

    def __init__(self) -> None:
        super().__init__()
        self.loaded: list[str] = []

    def load(self, path: Path, split: str) -> Scene:
        self.loaded.append(Path(path).stem)
        return super().load(path, split)


class _ByContent(DatasetAdapter):
    """A third-party-style adapter that keeps the default `scenario_id` (it loads the scene);
    file ``5.csv`` is unusable."""

    name = "by-content"
    observed_steps, future_steps = 20, 30

    def __init__(self) -> None:
        self.inner = _Counting()

    def scenario_files(self, root: Path, split: str) -> list[Path]:
        return self.inner.scenario_files(root, split)[:8]

    def load(self, path: Path, split: str) -> Scene:
        if Path(path).stem == "5":
            raise SceneError(path, "broken on purpose")
        return self.inner.load(path, split)


def test_ground_truth_reads_only_the_wanted_files(av1_root: Path) -> None:
    adapter = _Counting()
    files = adapter.scenario_files(av1_root, "sample")
    wanted = [adapter.scenario_id(files[5]), adapter.scenario_id(files[2]), "not-there"]
    gt, failures = load_ground_truth(adapter, av1_root, "sample", scenario_ids=wanted,
                                     tracks="focal", progress=False)
    assert failures == [] and adapter.loaded == [files[2].stem, files[5].stem]
    assert gt.scenarios().tolist() == sorted(wanted[:2])  # the unknown id is simply missing


def test_default_scenario_id_loads_the_scene(av1_root: Path) -> None:
    adapter = _ByContent()
    files = adapter.scenario_files(av1_root, "sample")
    assert "5" in [f.stem for f in files]
    good = next(f for f in files if f.stem != "5")
    assert adapter.scenario_id(good, "sample") == good.stem
    with pytest.raises(TypeError, match="needs the split"):
        adapter.scenario_id(good)
    assert adapter.find(av1_root, "sample", files[-1].stem) == files[-1]
    with pytest.raises(ScenarioNotFoundError, match=r"\(8 scenario files; 1 unreadable, e.g. "
                                                    r".*5.csv: broken on purpose\)"):
        adapter.find(av1_root, "sample", "no-such-scenario")
    adapter.inner.loaded.clear()
    gt, failures = load_ground_truth(adapter, av1_root, "sample", scenario_ids=[good.stem],
                                     tracks="focal", progress=False)
    assert gt.scenarios().tolist() == [good.stem]
    assert [Path(f["source"]).stem for f in failures] == ["5"]
    assert len(adapter.inner.loaded) == 7  # each readable file once, no second pass
