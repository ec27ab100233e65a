"""The ``synthetic`` dataset: files written by ``trajbench data synth``, read by the real adapters.

The generator writes genuine Argoverse-format files, so reading them needs no special code: this
adapter only finds out which format a root holds (AV2 scenario folders, or AV1 ``data/*.csv``
with a ``map_files/`` folder beside the splits) and delegates to `Av2Adapter` or `Av1Adapter`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from trajbench.adapter import DatasetAdapter
from trajbench.registry import DATASETS
from trajbench.scene import Scene


@dataclass(frozen=True)
class SyntheticConfig:
    """Options of the synthetic reader: ``format`` is "auto", "av2" or "av1"; ``map_radius``
    (AV1 format only) is the half side (m) of the focal-centred square whose lanes are kept
    (`Av1Adapter`; smaller gives fewer lane segments and faster smoke runs)."""

    format: str = "auto"
    map_radius: float = 80.0


def detect_format(root: Path, split: str) -> str:
    """``"av2"`` or ``"av1"`` from the files under ``root/split``."""
    folder = Path(root) / split
    if next(folder.glob("*/scenario_*.parquet"), None) is not None:
        return "av2"
    if next(folder.glob("data/*.csv"), None) is not None or next(folder.glob("*.csv"), None):
        return "av1"
    raise FileNotFoundError(f"{folder}: neither AV2 scenario folders nor AV1 CSVs found")


class SyntheticAdapter(DatasetAdapter):
    """Reads `trajbench data synth` output in either format through the real adapters."""

    name = "synthetic"

    def __init__(self, config: SyntheticConfig | None = None) -> None:
        self.config = config or SyntheticConfig()
        self._delegates: dict[tuple[str, str], DatasetAdapter] = {}

    def _delegate(self, root: Path, split: str) -> DatasetAdapter:
        fmt = self.config.format
        if fmt == "auto":
            fmt = detect_format(root, split)
        key = (fmt, str(root))
        if key not in self._delegates:
            if fmt == "av2":
                from trajbench.datasets.argoverse2 import Av2Adapter

                self._delegates[key] = Av2Adapter()
            elif fmt == "av1":
                from trajbench.datasets.argoverse1 import Av1Adapter

                maps = Path(root) / "map_files"
                self._delegates[key] = Av1Adapter(
                    map_dir=maps if maps.is_dir() else None, map_radius=self.config.map_radius
                )
            else:
                raise ValueError(f"unknown synthetic format {fmt!r}; use auto, av2 or av1")
        return self._delegates[key]

    def scenario_files(self, root: Path, split: str) -> list[Path]:
        return self._delegate(Path(root), split).scenario_files(root, split)

    def input_files(self, path: Path) -> list[Path]:
        """As the delegate of the file's format: AV2 parquet + map JSON, or the AV1 CSV."""
        if Path(path).suffix == ".parquet":
            from trajbench.datasets.argoverse2 import av2_input_files

            return av2_input_files(path)
        return [Path(path)]

    def data_format(self, root: Path, split: str) -> str:
        return self._delegate(Path(root), split).name

    def scenario_id(self, path: Path, split: str | None = None) -> str:
        """The id the delegate gives the file: ``<id>`` of ``scenario_<id>.parquet`` (AV2
        format), the stem of ``<seq_id>.csv`` (AV1 format)."""
        path = Path(path)
        if path.suffix == ".parquet":
            from trajbench.datasets.argoverse2 import Av2Adapter

            return Av2Adapter().scenario_id(path)
        from trajbench.datasets.argoverse1 import Av1Adapter

        return Av1Adapter().scenario_id(path)

    def load(self, path: Path, split: str) -> Scene:
        path = Path(path)
        root = path.parents[2] if path.suffix == ".parquet" or path.parent.name == "data" \
            else path.parents[1]
        return self._delegate(root, split).load(path, split)

    def fingerprint(self) -> str:
        delegates = sorted({d.fingerprint() for d in self._delegates.values()})
        return f"synthetic[{self.config.format}]:{','.join(delegates)}"


@DATASETS.register("synthetic", config=SyntheticConfig)
def synthetic_adapter(config: SyntheticConfig) -> SyntheticAdapter:
    """Procedural synthetic data (`trajbench data synth`), AV2 or AV1 format, auto-detected."""
    return SyntheticAdapter(config)
