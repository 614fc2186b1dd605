"""Map-merging benchmark: ours against the report's stitcher and ROS m-explore.

Thin wrapper over :mod:`fleetmesh.mapmerge.evaluate` (the code behind
``fleetmesh map evaluate``) that also times merging four 2000x2000 maps.

    uv run python bench/mapmerge.py --quick        # ~1-2 min
    uv run python bench/mapmerge.py                # full protocol
    uv run python bench/mapmerge.py --no-timing --sweeps explored-random

Results (CSV, summary.md, PNG plots) go to bench/results/mapmerge/ (with --quick to
bench/results/mapmerge-quick/, not committed) unless --out says otherwise.
"""

from __future__ import annotations

import os
import sys

# "one thread" per method: numpy's BLAS would otherwise start a thread per core (set before numpy loads)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from fleetmesh.mapmerge.evaluate import main  # noqa: E402

if __name__ == "__main__":
    argv = sys.argv[1:]
    if not any(a in ("--timing", "--no-timing") for a in argv):
        argv = [*argv, "--timing"]
    raise SystemExit(main(argv))
