"""What a split expects in a submission: its scenario ids and their scored tracks.

* `dataset_scenarios` maps the scenario ids of a split to their files: the adapter's
  `scenario_id` of each of its `scenario_files` (for the built-in adapters, from the file name).
* `expected_tracks` gives, per scenario, the **scored tracks** (FOCAL and SCORED categories, in
  the scene's order) and the focal track. For AV2-format files it reads only the
  ``scenario_id``, ``track_id`` and ``object_category`` columns of each scenario parquet (the
  adapter copies the categories verbatim; ~100x faster than loading the scene and its map);
  other formats are loaded with the adapter.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter
from trajbench.evaluation.ground_truth import scenario_file_map
from trajbench.scene import SceneError, TrackCategory
from trajbench.submission.problems import Problem, raise_if_any

CATEGORY_COLUMNS = ("scenario_id", "track_id", "object_category")


def dataset_scenarios(adapter: DatasetAdapter, root: str | Path, split: str) -> dict[str, Path]:
    """Scenario id -> file of every scenario of `split` under `root` (``adapter.scenario_id``;
    `trajbench.evaluation.ground_truth.scenario_file_map`)."""
    return scenario_file_map(adapter, root, split)


@dataclass(frozen=True)
class ExpectedTracks:
    """Scored tracks of a split: ``tracks`` scenario id -> {track id: `TrackCategory`}.

    Only FOCAL and SCORED tracks are kept, in the scene's order; ``focal`` maps scenario id ->
    focal track id.
    """

    dataset: str
    split: str
    tracks: dict[str, dict[str, int]]
    focal: dict[str, str]

    def scenarios(self) -> list[str]:
        """Sorted scenario ids."""
        return sorted(self.tracks)


def _parquet_tracks(path: Path) -> tuple[str, dict[str, int]]:
    """(scenario id, {track id: category}) of one AV2 scenario parquet, from three columns."""
    try:
        table = pq.read_table(path, columns=list(CATEGORY_COLUMNS))
    except (pa.ArrowException, OSError) as exc:
        raise SceneError(path, f"unreadable scenario parquet ({exc})") from exc
    ids = pc.unique(table.column("scenario_id")).to_pylist()
    if len(ids) != 1:
        raise SceneError(path, f"expected one scenario_id, found {len(ids)}")
    cats: dict[str, int] = {}  # first-seen order = the scene's track order
    for track, cat in zip(table.column("track_id").to_pylist(),
                          table.column("object_category").to_pylist(), strict=True):
        if cats.setdefault(track, int(cat)) != int(cat):
            raise SceneError(path, f"track {track!r} has several object categories")
    return str(ids[0]), cats


def _scene_tracks(adapter: DatasetAdapter, path: Path, split: str) -> tuple[str, dict[str, int]]:
    scene = adapter.load(path, split)
    t = scene.tracks
    return scene.meta.scenario_id, {tid: int(c) for tid, c in zip(t.ids, t.categories,
                                                                  strict=True)}


def expected_tracks(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    scenario_ids: Iterable[str] | None = None,
    dataset: str = "",
    progress: bool = True,
) -> ExpectedTracks:
    """The scored tracks (FOCAL + SCORED) of `split` (or of its `scenario_ids`).

    Raises `SubmissionError` naming each scenario that cannot be read or has no focal track, and
    each requested scenario id that the split does not hold.
    """
    files = dataset_scenarios(adapter, root, split)
    fmt = adapter.data_format(Path(root), split)
    wanted = sorted(files) if scenario_ids is None else sorted({str(s) for s in scenario_ids})
    problems = [Problem(s, "*", f"not a scenario of {root}/{split}") for s in wanted
                if s not in files]
    tracks: dict[str, dict[str, int]] = {}
    focal: dict[str, str] = {}
    for sid in tqdm([s for s in wanted if s in files], desc=f"scored tracks {split}",
                    unit="scene", disable=not progress):
        path = files[sid]
        try:
            read_id, cats = (_parquet_tracks(path) if fmt == "av2" and path.suffix == ".parquet"
                             else _scene_tracks(adapter, path, split))
        except SceneError as exc:
            problems.append(Problem(sid, "*", f"unreadable ({exc.source}: {exc.reason})"))
            continue
        if read_id != sid:
            problems.append(Problem(sid, "*", f"{path} holds scenario {read_id}"))
            continue
        foc = [t for t, c in cats.items() if c == TrackCategory.FOCAL]
        if len(foc) != 1:
            problems.append(Problem(sid, "*", f"{len(foc)} focal tracks in {path}"))
            continue
        tracks[sid] = {t: c for t, c in cats.items() if c >= TrackCategory.SCORED}
        focal[sid] = foc[0]
    raise_if_any(f"{root}/{split}", problems)
    return ExpectedTracks(dataset or adapter.name, split, tracks, focal)
