"""Equilibrium datasets (SPEC.md: Data and evaluation; docs/DATASETS.md).

- `equilibria_on_grid`, `cost_to_go`, `default_times`, `collisions`: samples of solved
  equilibria on the paper's time grid `T0`.
- `generate_dataset`, `load_dataset`, `SplitSpec`, `paper_splits`: named splits stored
  as hashed, resumable `.npz` shards plus a JSON manifest, with the fitted co-state
  structure of every trajectory; solved over all local devices and, under
  `jax.distributed`, several processes (`shard_owner`).
- `fit_costate_structure`, `split_structure`, `interaction_type`, ...: the co-state
  structure `y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i)`.
- `load_reference_mat`: trajectories published as `.mat` files by the paper's authors,
  for comparisons (`benchmarks/authors_data.py`).
"""

from ._dataset import (
    COLLISION as COLLISION,
    FORMAT as FORMAT,
    FORMAT_1 as FORMAT_1,
    FORMATS as FORMATS,
    KEPT as KEPT,
    NO_TYPE as NO_TYPE,
    NOT_CONVERGED as NOT_CONVERGED,
    PAPER_SEEDS as PAPER_SEEDS,
    STATUS_NAMES as STATUS_NAMES,
    STRUCTURE_FIELDS as STRUCTURE_FIELDS,
    SURPLUS as SURPLUS,
    Dataset as Dataset,
    SplitSpec as SplitSpec,
    generate_dataset as generate_dataset,
    load_dataset as load_dataset,
    paper_splits as paper_splits,
    round_seed as round_seed,
    shard_owner as shard_owner,
)
from ._grid import (
    GridSamples as GridSamples,
    collisions as collisions,
    cost_to_go as cost_to_go,
    default_times as default_times,
    equilibria_on_grid as equilibria_on_grid,
)
from ._reference import (
    ReferenceTrajectories as ReferenceTrajectories,
    load_reference_mat as load_reference_mat,
)
from ._structure import (
    CostateStructure as CostateStructure,
    fit_costate_structure as fit_costate_structure,
    interaction_type as interaction_type,
    reconstruct_controls as reconstruct_controls,
    reconstruct_costate as reconstruct_costate,
    restrict_structure as restrict_structure,
    split_structure as split_structure,
    structure_report as structure_report,
    trajectory_structure as trajectory_structure,
)
