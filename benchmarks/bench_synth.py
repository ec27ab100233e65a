"""Benchmark of the synthetic generator: ``python benchmarks/bench_synth.py --format av2
--scenes 1000 --workers 2`` writes into a temporary folder (or ``--out``) and prints scenes/s.

The target is 1,000 AV2 scenes in under 20 s with 2 workers on 2 idle CPU cores (at least
50 scenes/s: a 24,984-scene split in under 9 minutes). Measured on 2 AMD EPYC cores (AVX512):
300 scenes at about 46 scenes/s with 1 worker and 90 with 2 (before the batched simulation,
cached geometry and the other fast paths of datasets/synthetic: 23 and 44; the files are
byte-identical). Other processes on the cores show up directly in the 2-worker figure.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from trajbench.datasets.synthetic import generate


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--format", choices=("av2", "av1"), default="av2")
    parser.add_argument("--scenes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="train")
    parser.add_argument("--out", type=Path, default=None, help="keep the output here")
    args = parser.parse_args(argv)

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        t0 = time.perf_counter()
        report = generate(
            args.format,
            out,
            args.scenes,
            seed=args.seed,
            split=args.split,
            workers=args.workers,
            progress=False,
        )
        seconds = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        print(
            f"{args.format}: {report.scenes_written} scenes written ({report.scenes_skipped} "
            f"skipped) in {seconds:.2f} s with {args.workers} worker(s) on {os.cpu_count()} "
            f"CPU(s): {args.scenes / seconds:.1f} scenes/s, {size / 2**20:.1f} MiB"
        )
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
