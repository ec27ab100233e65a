"""The ``plot`` subcommand (see `trajbench.cli`): ``plot scene``, ``plot curves``,
``plot compare`` and ``plot efficiency``, each writing one PNG (headless; `trajbench.plots`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from trajbench.cli.options import adapter_options, store_path

SCENE_HELP = """\
One scenario of a dataset split with the predictions of one or more prediction stores side by
side (city frame, one shared view window centred on the focal agent): drivable area, lanes,
every track's history, the ground-truth future (when the split has it) and the K predicted
trajectories, endpoint markers sized by probability. Panel titles are the stores' predictor
names (or --labels) with the focal agent's minADE / minFDE / brier-minFDE at K.

example:
  trajbench eval --predictor constant_velocity --set future_steps=60 --dataset av2 \
      --root DATA --split val --out CV
  trajbench plot scene --predictions CV --ground-truth --dataset av2 --root DATA \
      --scenario ID --out scene.png
"""


def cmd_plot_scene(args: argparse.Namespace) -> int:
    from trajbench.evaluation.store_files import StoreReader
    from trajbench.plots import load_scenario, oracle_store, plot_scene
    from trajbench.plots.scene import ScenarioNotFoundError
    from trajbench.registry import build_adapter

    stores, labels = [], []
    for given in args.predictions:
        path = store_path(given)
        reader = StoreReader(path)  # only the scenario's rows are kept, chunk by chunk
        found = [c.select(scenario_ids=[args.scenario]) for c in reader.chunks()
                 if args.scenario in c.scenarios()]
        if not found:
            ids = reader.scenarios()
            raise ScenarioNotFoundError(
                f"{path}: scenario {args.scenario!r} is not in this prediction store "
                f"({reader.provenance.predictor}, {len(ids)} scenarios, e.g. "
                f"{ids[:3].tolist()})")
        store = found[0]
        stores.append(store)
        labels.append(store.provenance.predictor)
    if args.labels:
        if len(args.labels) != len(stores):
            raise ValueError(f"--labels gives {len(args.labels)} names for {len(stores)} stores")
        labels = list(args.labels)
    split = args.split or (stores[0].provenance.split if stores else "val")
    other = sorted({s.provenance.split for s in stores} - {split})
    if other:
        print(f"note: plotting split {split!r}; a store was made on split(s) {other}")
    adapter = build_adapter(args.dataset, adapter_options(args))
    scene = load_scenario(adapter, Path(args.root), split, args.scenario,
                          progress=not args.no_progress)
    if args.ground_truth:
        stores.append(oracle_store(scene, args.tracks))
        labels.append("ground truth")
    if not stores:
        raise ValueError("nothing to plot: give --predictions STORE ... and / or --ground-truth")
    out = plot_scene(scene, stores, args.out, labels=labels, tracks=args.tracks,
                     radius=args.radius, dpi=args.dpi)
    print(f"wrote {out} ({len(stores)} panel(s), scenario {args.scenario})")
    return 0


def cmd_plot_curves(args: argparse.Namespace) -> int:
    from trajbench.plots import plot_curves, read_run_log

    log = read_run_log(args.run)
    if log.skipped:
        print(f"note: skipped {log.skipped} unreadable line(s) of {log.path}")
    out = plot_curves(args.run, args.out, metrics=args.metrics, smooth=args.smooth,
                      dpi=args.dpi)
    print(f"wrote {out} ({len(log.steps)} steps, {len(log.epochs)} epochs, best epoch "
          f"{log.best_epoch})")
    return 0


def cmd_plot_compare(args: argparse.Namespace) -> int:
    from trajbench.plots import plot_val_comparison

    runs = []
    for given in args.run:
        label, sep, folder = given.partition("=")
        if not sep or not label or not folder:
            raise ValueError(f"--run {given!r}: expected LABEL=RUN_DIR")
        runs.append((label, folder))
    out = plot_val_comparison(runs, args.out, metric=args.metric, floor=args.floor,
                              floor_label=args.floor_label, title=args.title, dpi=args.dpi)
    print(f"wrote {out} ({len(runs)} run(s))")
    return 0


def cmd_plot_efficiency(args: argparse.Namespace) -> int:
    from trajbench.plots import plot_efficiency_table

    out = plot_efficiency_table(args.table, args.out, metric=args.metric)
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plot scene|curves|compare|efficiency`` to the ``trajbench`` parser."""
    plot = sub.add_parser("plot", help="figures: scenes with predictions, training curves, "
                                       "params vs accuracy")
    plot_sub = plot.add_subparsers(dest="plot_command", metavar="FIGURE", required=True)

    p = plot_sub.add_parser("scene", help="one scenario with the predictions of 1+ stores",
                            description=SCENE_HELP,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictions", nargs="*", default=[], metavar="STORE",
                   help="prediction stores (.parquet or eval --out folders), one panel each")
    p.add_argument("--dataset", required=True, help="registry name: av2, av1, synthetic, ...")
    p.add_argument("--root", required=True, help="dataset root (contains the split folders)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset adapter option, e.g. --option map_dir=DIR (av1)")
    p.add_argument("--scenario", required=True, help="scenario id (AV1: the sequence number)")
    p.add_argument("--split", default=None, help="default: the first store's split, else val")
    p.add_argument("--out", required=True, help="output .png")
    p.add_argument("--labels", nargs="+", default=None, help="panel titles, one per store "
                   "(default: the stores' predictor names)")
    p.add_argument("--tracks", choices=("focal", "scored", "all"), default="scored",
                   help="whose predictions and ground truth are drawn (default: scored = focal "
                        "and scored tracks)")
    p.add_argument("--ground-truth", action="store_true",
                   help="add a panel with the ground-truth future as a K=1 'prediction'")
    p.add_argument("--radius", type=float, default=None,
                   help="half width of the view window in m (default: fits the focal agent)")
    p.add_argument("--dpi", type=int, default=120)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_plot_scene)

    p = plot_sub.add_parser("curves", help="loss, LR and val metrics of a training run",
                            description="Training curves from RUN_DIR/log.jsonl: loss per "
                                        "step (raw and smoothed) and per epoch, the learning "
                                        "rate on a twin axis, the validation metrics per epoch "
                                        "and the best epoch.")
    p.add_argument("--run", required=True, help="a training run folder (trajbench train --out)")
    p.add_argument("--out", required=True, help="output .png")
    p.add_argument("--metrics", nargs="+", default=None,
                   help="validation metrics (default: brier_min_fde_k6 min_fde_k6 min_ade_k6)")
    p.add_argument("--smooth", type=float, default=0.9,
                   help="EMA weight of the smoothed step loss, in [0, 1) (default 0.9)")
    p.add_argument("--dpi", type=int, default=120)
    p.set_defaults(func=cmd_plot_curves)

    p = plot_sub.add_parser("compare", help="one val metric of several runs against a floor",
                            description="One validation metric per epoch of several training "
                                        "runs against the optimiser step (log scale), with an "
                                        "optional floor line (e.g. constant velocity).")
    p.add_argument("--run", action="append", required=True, metavar="LABEL=RUN_DIR",
                   help="a labelled training run folder (repeat per run)")
    p.add_argument("--out", required=True, help="output .png")
    p.add_argument("--metric", default="min_fde_k6", help="validation metric (default "
                   "min_fde_k6)")
    p.add_argument("--floor", type=float, default=None, help="draw this value as a line")
    p.add_argument("--floor-label", default="constant velocity")
    p.add_argument("--title", default=None)
    p.add_argument("--dpi", type=int, default=120)
    p.set_defaults(func=cmd_plot_compare)

    p = plot_sub.add_parser("efficiency", help="params vs accuracy of an efficiency table",
                            description="The params-vs-accuracy figure of an efficiency "
                                        "table's JSON (trajbench reproduce efficiency writes "
                                        "WORKDIR/results/efficiency-<dataset>-<scale>."
                                        "json).")
    p.add_argument("--table", required=True, help="the table's .json")
    p.add_argument("--out", required=True, help="output .png")
    p.add_argument("--metric", default="brier_min_fde_k6", help="accuracy metric of the table")
    p.set_defaults(func=cmd_plot_efficiency)
