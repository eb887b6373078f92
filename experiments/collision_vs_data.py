"""The paper's experiment: collision % and co-state error against training size for the
value network, the static co-state network and the active co-state network (docs/RESULTS.md).

    python experiments/collision_vs_data.py --data runs/paper --out runs/experiment \
        [--sizes 50,100,150,200,250,300] [--runs 20] [--methods value,static,active] [--seed 0]

The same as `nash-jax experiment ...`: resumable (rerun the same command after a kill), the
report (Fig. 3a/3b/4 PNGs, RESULTS.md, summary.json) under `OUT/report/`. Build the dataset
first with `nash-jax data --out runs/paper`, or run everything with `nash-jax reproduce`.
"""

import sys

from nash_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", *sys.argv[1:]]))
