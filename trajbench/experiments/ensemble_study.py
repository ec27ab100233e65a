"""What an ensemble table measures from its members' prediction stores (no retraining).

* `EnsembleScorer`: the K-means ensemble (`trajbench.evaluation.ensemble_stores`) of a set of
  member jobs, scored with the official metrics of the data's protocol against ground truth read
  once; each result is cached under ``WORKDIR/ensembles/<key>/`` (``metrics.json`` and the
  ensemble's ``predictions.parquet``), the key being the members' job ids and the settings.
* `knob_study`: every subset of 1, 2, 3, ... member seeds, ensembled with each initialisation
  (mean and population std over the subsets), from the same stores.
* `seed_noise`: the ensemble's gain over the members' mean, in units of the members' std.
* `submission_check`: the ensemble through the submission writer of the data's format, read
  back and scored again; the other format's writer is asked too, and its refusal is reported.

Members are always taken in seed order. The reference-model init of a subset starts from the
modes of its member with the lowest brier-minFDE6 on the table's split (reference spec section
8: "the model with the best val brier"; choosing on the evaluated split makes that init mildly
optimistic, which the results file says).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.evaluation.statistics import Interval
from trajbench.evaluation.store import PredictionStore
from trajbench.experiments.jobs import DataSource, Job
from trajbench.experiments.specs import EnsembleKnobs

#: clusters (output modes) of every ensemble
ENSEMBLE_MODES = 6


class EnsembleScorer:
    """Scores K-means ensembles of finished member jobs of one split (module docstring)."""

    def __init__(self, source: DataSource, workdir: Path, progress: bool = False) -> None:
        self.source, self.workdir, self.progress = source, Path(workdir), progress
        self._stores: dict[str, PredictionStore] = {}
        self._truth: Any = None
        self._adapter: Any = None

    def store(self, job: Job) -> PredictionStore:
        """The member's prediction store (read once)."""
        if job.id not in self._stores:
            self._stores[job.id] = PredictionStore.read(job.store)
        return self._stores[job.id]

    @staticmethod
    def reference_member(jobs: Sequence[Job], metric: str = "brier_min_fde_k6") -> int:
        """Index (in seed order) of the member with the lowest `metric` (ties: lower seed)."""
        members = sorted(jobs, key=lambda j: j.seed)
        values = []
        for job in members:
            metrics = job.metrics()
            if metrics is None or metric not in metrics.metrics:
                raise ValueError(f"{job.metrics_path}: no {metric} to pick the reference model")
            values.append(float(metrics.metrics[metric]))
        return int(np.argmin(values))

    @classmethod
    def key(cls, jobs: Sequence[Job], init: str = "kmeans++", seed: int = 0) -> str:
        """The cache key of an ensemble: its members (in seed order) and settings."""
        from trajbench.io import stable_digest

        members = [j.id for j in sorted(jobs, key=lambda j: j.seed)]
        settings: dict[str, Any] = {"members": members, "init": init, "k": ENSEMBLE_MODES}
        if init == "kmeans++":
            settings["seed"] = seed
        else:
            settings["reference_member"] = cls.reference_member(jobs)
        return stable_digest(settings, 12)

    def folder(self, jobs: Sequence[Job], init: str = "kmeans++", seed: int = 0) -> Path:
        return self.workdir / "ensembles" / self.key(jobs, init, seed)

    def protocol(self, split: str) -> str:
        return "av1" if self.data_format(split) == "av1" else "av2"

    def data_format(self, split: str) -> str:
        """``"av1"`` or ``"av2"``: the layout of the table's data."""
        return str(self.adapter().data_format(self.source.root, split))

    def adapter(self) -> Any:
        from trajbench.registry import build_adapter

        if self._adapter is None:
            self._adapter = build_adapter(self.source.dataset, self.source.options)
        return self._adapter

    def _ground_truth(self, store: PredictionStore) -> Any:
        from trajbench.evaluation.ground_truth import load_ground_truth

        if self._truth is None:
            self._truth, failed = load_ground_truth(
                self.adapter(), self.source.root, store.provenance.split,
                scenario_ids=list(store.scenarios()), progress=self.progress)
            if failed:
                raise ValueError(f"{self.source.root}: {len(failed)} scenario(s) of the "
                                 f"{store.provenance.split} split cannot be read (e.g. "
                                 f"{failed[0]}); the ensemble would be scored on fewer scenes "
                                 f"than its members")
        return self._truth

    def ensemble_store(self, jobs: Sequence[Job], init: str = "kmeans++",
                       seed: int = 0) -> PredictionStore:
        """The ensemble's store (computed and cached by `score` when missing)."""
        path = self.folder(jobs, init, seed) / "predictions.parquet"
        if not path.is_file():
            self.score(jobs, init, seed)
        return PredictionStore.read(path)

    def score(self, jobs: Sequence[Job], init: str = "kmeans++", seed: int = 0) -> dict:
        """The scored ensemble of `jobs` (``score_store``'s dict), from the cache if present."""
        from trajbench.evaluation.ensemble_stores import ensemble_stores
        from trajbench.evaluation.results import dumps_strict, restore_non_finite
        from trajbench.evaluation.scoring import score_store
        from trajbench.io import atomic_write_text

        out = self.folder(jobs, init, seed)
        metrics_path = out / "metrics.json"
        if metrics_path.is_file() and (out / "predictions.parquet").is_file():
            return restore_non_finite(json.loads(metrics_path.read_text()))
        members = sorted(jobs, key=lambda j: j.seed)
        stores = [self.store(j) for j in members]
        reference = self.reference_member(members) if init == "reference" else 0
        ensemble = ensemble_stores(stores, k=ENSEMBLE_MODES, init=init, seed=seed,
                                   reference_model=reference,
                                   names=[str(j.store) for j in members])
        ensemble.write(out / "predictions.parquet")
        truth = self._ground_truth(stores[0])
        scored = score_store(ensemble, truth, protocol=self.protocol(stores[0].provenance.split))
        scored["members"] = [{"seed": j.seed, "id": j.id} for j in members]
        scored["ensemble"] = {"init": init, "k": ENSEMBLE_MODES, **(
            {"seed": seed} if init == "kmeans++" else {"reference_seed": members[reference].seed})}
        atomic_write_text(metrics_path, dumps_strict(scored, indent=1))
        return scored


    def pooled_oracle(self, jobs: Sequence[Job]) -> float:
        """minFDE of the best of all M x 6 candidates of the members (mean over the scored
        tracks, official protocol): how close the pooled modes come before any merge."""
        from trajbench.evaluation.scoring import score_store
        from trajbench.evaluation.store import Provenance, match_pairs

        members = sorted(jobs, key=lambda j: j.seed)
        ref = self.store(members[0])
        aligned = [ref] + [st.take(match_pairs(st.pairs(), ref.pairs()))
                           for st in (self.store(j) for j in members[1:])]
        pooled = PredictionStore(
            ref.scenario_ids, ref.track_ids, ref.categories,
            np.concatenate([st.trajs for st in aligned], axis=1),
            np.concatenate([st.probs for st in aligned], axis=1) / len(aligned),
            Provenance(dataset=ref.provenance.dataset, split=ref.provenance.split,
                       predictor="pooled", config_hash="pooled"))
        budget = pooled.num_modes
        scored = score_store(pooled, self._ground_truth(ref), k=budget, groups=(),
                             protocol=self.protocol(ref.provenance.split))
        return float(scored["metrics"][f"min_fde_k{budget}"])


@dataclass
class KnobCell:
    """Ensembles of every `members`-subset of the seeds with one initialisation:
    ``values {metric: [one value per subset]}``, ``subsets [[seed, ...], ...]``."""

    init: str
    members: int
    subsets: list[list[int]] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=dict)

    def mean(self, metric: str) -> float:
        return float(np.mean(self.values[metric]))

    def std(self, metric: str) -> float:
        """Sample std (ddof 1) over the subsets; 0 for one subset."""
        values = self.values[metric]
        return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def knob_study(scorer: EnsembleScorer, jobs: Sequence[Job], knobs: EnsembleKnobs,
               metrics: Sequence[str]) -> list[KnobCell]:
    """Every subset of ``knobs.member_counts`` seeds (counts above the finished seeds are
    left out), ensembled with every init of ``knobs.inits`` (k-means++ with ``knobs.seed``)."""
    members = sorted(jobs, key=lambda j: j.seed)
    cells = []
    for init in knobs.inits:
        for count in knobs.member_counts:
            if count > len(members):
                continue
            cell = KnobCell(init, count)
            for subset in itertools.combinations(members, count):
                scored = scorer.score(subset, init, knobs.seed)
                cell.subsets.append([j.seed for j in subset])
                for m in metrics:
                    cell.values.setdefault(m, []).append(float(scored["metrics"][m]))
            cells.append(cell)
    return cells


def knob_markdown(cells: Sequence[KnobCell], metrics: Sequence[str], floor: dict[str, float],
                  seed: int) -> str:
    """The knob study as a Markdown section: one line per member count, a column per init and
    metric (mean ± std over the subsets)."""
    from tabulate import tabulate

    from trajbench.experiments.tables import metric_label

    inits = list(dict.fromkeys(c.init for c in cells))
    counts = sorted({c.members for c in cells})
    by = {(c.init, c.members): c for c in cells}
    headers = ["members", "subsets"] + [f"{metric_label(m)} {_init_label(i, seed)}"
                                        for m in metrics for i in inits]
    lines = []
    for n in counts:
        first = next(by[(i, n)] for i in inits if (i, n) in by)
        row = [str(n), str(len(first.subsets))]
        for m in metrics:
            for i in inits:
                cell = by.get((i, n))
                if cell is None:
                    row.append("-")
                else:
                    text = f"{cell.mean(m):.3f}"
                    row.append(text + (f" ± {cell.std(m):.3f}" if len(cell.subsets) > 1 else ""))
        lines.append(row)
    floor_text = ", ".join(f"{metric_label(m)} {floor[m]:.3f}" for m in metrics if m in floor)
    return "\n".join([
        "## The ensemble's knobs (same stores, no retraining)", "",
        "Every subset of the member seeds of each size is ensembled (K-means into 6 modes) and "
        "scored; a cell is the mean ± sample std over those subsets (they share members, so "
        "the std shows how much the choice of members moves the ensemble, not an interval). "
        "One member is the model alone (its 6 modes re-sorted by probability), so the first "
        "line is the members' mean. `k-means++` starts from greedy weighted k-means++ with a "
        "fixed seed; `reference init` starts from the 6 modes of the subset's member with the "
        "lowest brier-minFDE6 on this split (the reference spec's choice, section 8; picking "
        "on the evaluated split flatters it slightly). "
        + (f"Constant-velocity floor: {floor_text}." if floor_text else ""), "",
        tabulate(lines, headers=headers, tablefmt="github", disable_numparse=True),
    ])


def _init_label(init: str, seed: int) -> str:
    return f"k-means++ (seed {seed})" if init == "kmeans++" else "reference init"


@dataclass(frozen=True)
class SeedNoise:
    """The ensemble against its members on one metric."""

    metric: str
    members: list[float]
    ensemble: float

    @property
    def mean(self) -> float:
        return float(np.mean(self.members))

    @property
    def std(self) -> float:
        """Sample std (ddof 1) over the members; 0 for one member."""
        return float(np.std(self.members, ddof=1)) if len(self.members) > 1 else 0.0

    @property
    def gain(self) -> float:
        """``ensemble - members' mean`` (negative: the ensemble is better)."""
        return self.ensemble - self.mean

    @property
    def gain_in_stds(self) -> float | None:
        """`gain` / the members' std; None when the members agree exactly (std 0)."""
        return self.gain / self.std if self.std > 0 else None

    def to_dict(self) -> dict[str, Any]:
        return {"metric": self.metric, "members": self.members, "ensemble": self.ensemble,
                "mean": self.mean, "std": self.std, "best": min(self.members),
                "worst": max(self.members), "gain": self.gain,
                "gain_in_stds": self.gain_in_stds, "beats_mean": self.gain < 0,
                "beats_best": self.ensemble < min(self.members)}


def _stds(value: float | None) -> str:
    return "n/a (members agree)" if value is None else f"{value:+.2f}"


def seed_noise_markdown(noise: Sequence[SeedNoise], seeds: Sequence[int],
                        pooled_min_fde: float | None = None,
                        headline: Sequence[str] = ("brier_min_fde_k6", "min_fde_k6"),
                        gains: Mapping[str, Interval] | None = None) -> str:
    """The verdict on the `headline` metrics and the per-seed numbers of every metric as a
    Markdown section; `pooled_min_fde`: `EnsembleScorer.pooled_oracle` of the members;
    `gains`: per metric, the paired bootstrap interval of ``ensemble - members' mean``
    (`trajbench.evaluation.statistics.compare_rows`, on the scenes, conditional on the
    members), which decides the verdict."""
    from tabulate import tabulate

    from trajbench.experiments.tables import metric_label

    gains = gains or {}
    rows = []
    for n in noise:
        gain = gains.get(n.metric)
        rows.append([metric_label(n.metric)] + [f"{v:.3f}" for v in n.members]
                    + [f"{n.mean:.3f} ± {n.std:.3f}", f"{n.ensemble:.3f}", f"{n.gain:+.3f}",
                       "-" if gain is None else f"[{gain.low:+.3f}, {gain.high:+.3f}]",
                       "-" if gain is None else gain.verdict, _stds(n.gain_in_stds)])
    headers = (["metric"] + [f"seed {s}" for s in seeds]
               + ["members mean ± std", "ensemble", "ensemble − mean",
                  "95 % CI (paired, scenes)", "verdict", "in member stds"])
    verdicts = []
    for n in (n for n in noise if n.metric in headline):
        gain = gains.get(n.metric)
        if gain is None:
            word = "beats" if n.gain < 0 else "does not beat"
            verdicts.append(f"{metric_label(n.metric)}: the ensemble {word} the members' mean "
                            f"({n.ensemble:.3f} against {n.mean:.3f} ± {n.std:.3f}, "
                            f"{_stds(n.gain_in_stds)} member stds; no interval)")
            continue
        word = {"better": "beats", "worse": "is worse than",
                "not resolved": "cannot be told from",
                "not computable": "cannot be compared with"}[gain.verdict]
        verdicts.append(f"{metric_label(n.metric)}: the ensemble {word} the members' mean "
                        f"({n.ensemble:.3f} against {n.mean:.3f}: {gain.describe()}, "
                        f"{_stds(n.gain_in_stds)} member stds)")
    pooled = "" if pooled_min_fde is None else (
        f" The best of all {len(seeds)} x 6 pooled candidates has minFDE {pooled_min_fde:.3f} "
        f"(an oracle over {6 * len(seeds)} modes, not a 6-mode forecast): what the members "
        f"hold before K-means merges them into 6.")
    scenes = next(iter(gains.values())).scenarios if gains else None
    how = "" if scenes is None else (
        f" The interval is a paired bootstrap over the {scenes} scenes "
        f"({next(iter(gains.values())).resamples:,} resamples), conditional on these "
        f"{len(seeds)} members: it says whether the ensemble beats the mean of these members "
        f"on scenes like these, not what another set of seeds would give (one ensemble does "
        f"not measure its own seed noise; the knob study's spread over subsets shows it).")
    return "\n".join(["## Ensemble gain against seed noise", "",
                      "**" + "; ".join(verdicts) + ".**" + pooled + how + " Every metric, per "
                      "seed (lower is better for all; std: sample std over the members):", "",
                      tabulate(rows, headers=headers, tablefmt="github",
                               disable_numparse=True)])


def submission_check(scorer: EnsembleScorer, jobs: Sequence[Job], split: str,
                     metric: str = "min_fde_k6") -> dict[str, Any]:
    """Write the ensemble's challenge file in the data's own format (AV1 h5 or AV2 parquet)
    next to its cached store, validated against the split's scored tracks, read it back and
    score it again; ask the other format's writer too and keep its refusal. Returns what the
    results file reports (paths, the two scores, the refusal)."""
    from trajbench.evaluation.scoring import score_store
    from trajbench.submission import (
        SubmissionError,
        expected_tracks,
        submission_to_store,
        write_submission,
    )

    fmt = scorer.data_format(split)
    other = "av2" if fmt == "av1" else "av1"
    store = scorer.ensemble_store(jobs)
    folder = scorer.folder(jobs)
    adapter, root = scorer.adapter(), scorer.source.root
    expected = expected_tracks(adapter, root, split, dataset=scorer.source.dataset,
                               progress=False)
    path = folder / f"submission-{split}.{'h5' if fmt == 'av1' else 'parquet'}"
    report = write_submission(store, path, fmt, expected=expected, source=str(folder))
    back = submission_to_store(path, scorer.source.dataset, split, root,
                               scorer.source.options, progress=False)
    truth = scorer._ground_truth(store)
    protocol = scorer.protocol(split)
    direct = float(scorer.score(jobs)["metrics"][metric])  # the cached score of that store
    read_back = float(score_store(back, truth, protocol=protocol)["metrics"][metric])
    refusal = None
    try:
        write_submission(store, folder / f"refused.{'h5' if other == 'av1' else 'parquet'}",
                         other, expected=expected, source=str(folder))
    except (SubmissionError, ValueError) as exc:  # the count, then the first problem
        lines = [line.strip() for line in str(exc).splitlines()]
        refusal = " ".join(lines[:2]).replace(str(folder), "the ensemble's store")
    return {"format": fmt, "path": str(path), "bytes": path.stat().st_size,
            "scenarios": report.num_scenarios, "tracks": report.num_tracks,
            "metric": metric, "store_value": direct, "submission_value": read_back,
            "other_format": other, "other_format_refusal": refusal}


def submission_markdown(check: dict[str, Any], split: str) -> str:
    """Which submission format applies to the table's data, and the check that it goes
    through."""
    fmt, other = check["format"], check["other_format"]
    name = {"av1": "the Argoverse 1 EvalAI h5 (`trajbench submit --format av1`)",
            "av2": "the Argoverse 2 challenge parquet (`trajbench submit --format av2`)"}
    why = ("the scenes are Argoverse 1 format (CSV sequences with integer ids, 2 s of history "
           "and a 3 s = 30-step horizon at 10 Hz, one focal agent scored), which is what the "
           "AV1 h5 holds; the AV2 parquet is for AV2 scenarios (string scenario and track ids, "
           "a 6 s = 60-step horizon)" if fmt == "av1" else
           "the scenes are Argoverse 2 scenarios (6 s = 60-step horizon, string ids)")
    refused = (f" Asked for the {other} format, the writer refuses the same store: "
               f"\"{check['other_format_refusal']}\"." if check["other_format_refusal"] else "")
    return "\n".join([
        "## Submission format", "",
        f"The format that applies is {name[fmt]}: {why}.{refused} The ensemble's store was "
        f"written in that format and checked against the {split} split's scored tracks "
        f"({check['scenarios']} scenarios, {check['tracks']} tracks, {check['bytes']:,} bytes, "
        f"under the workdir's `ensembles/` folder), read back and scored again: "
        f"{check['metric']} {check['submission_value']:.6f} from the file against "
        f"{check['store_value']:.6f} from the store (the h5 keeps coordinates in float32). "
        f"It is a {split}-split file for local scoring (`trajbench score`); a leaderboard takes "
        f"the test split, which the synthetic data does not have.",
    ])


def knob_plot(cells: Sequence[KnobCell], metrics: Sequence[str], floor: dict[str, float],
              seed: int, out: Path, title: str) -> Path | None:
    """`metrics` (one panel each) against the number of members, one line per init (error
    bars: std over subsets), with the constant-velocity floor; None without cells."""
    from trajbench.experiments.tables import metric_label
    from trajbench.plots._canvas import new_figure, save_png

    if not cells:
        return None
    fig = new_figure(4.4 * len(metrics), 3.8)
    fig.set_layout_engine("constrained")  # room for the axis labels and the title
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    for ax, m in zip(axes, metrics, strict=True):
        for init, marker in zip(dict.fromkeys(c.init for c in cells), "os", strict=False):
            mine = sorted((c for c in cells if c.init == init), key=lambda c: c.members)
            ax.errorbar([c.members for c in mine], [c.mean(m) for c in mine],
                        yerr=[c.std(m) for c in mine], marker=marker, capsize=3,
                        label=_init_label(init, seed))
        if m in floor:
            ax.axhline(floor[m], color="0.4", linestyle=":", label="constant velocity")
        ax.set_xlabel("members (every subset of the seeds)")
        ax.set_ylabel(metric_label(m))
        ax.set_xticks(sorted({c.members for c in cells}))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    return save_png(fig, out)
