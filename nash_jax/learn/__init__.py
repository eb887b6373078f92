"""Learning equilibrium policies (SPEC.md: Data and evaluation; docs/LEARNING.md).

- Models: `ValueNetwork`, `CostateNetwork` (both `AbstractPolicyModel`), `make_model`,
  `make_models`, `stack_models`, `unstack_models`, `model_count`.
- Data: `TrainingSet`, `training_set`, `concatenate_sets`, `pad_set`, `stack_sets`.
- Training: `TrainOptions`, `TrainHistory`, `train`, `train_many`, `training_loss`,
  `validation_error`.
- Evaluation: `closed_loop` (`ClosedLoopResult`), `costate_error`.
- Warm starts for `solve`: `model_warm_start` (also `solve(..., warm_start=model)`),
  `stacked_model_warm_start` (each model of a stack from its own states).
- Checkpoints: `save_models`, `load_models`.
- Active learning (paper, Alg. 1): `acquisition_scores` (PMP compliance of predicted
  co-states), `acquisition_scores_many`, `compliance_score`, `ActiveOptions`,
  `active_iteration`.
"""

from ._acquisition import (
    acquisition_scores as acquisition_scores,
    acquisition_scores_many as acquisition_scores_many,
    compliance_score as compliance_score,
)
from ._active import ActiveOptions as ActiveOptions, active_iteration as active_iteration
from ._checkpoint import load_models as load_models, save_models as save_models
from ._closed_loop import (
    ClosedLoopResult as ClosedLoopResult,
    closed_loop as closed_loop,
    costate_error as costate_error,
)
from ._models import (
    AbstractPolicyModel as AbstractPolicyModel,
    CostateNetwork as CostateNetwork,
    ValueNetwork as ValueNetwork,
    make_model as make_model,
    make_models as make_models,
    model_count as model_count,
    stack_models as stack_models,
    unstack_models as unstack_models,
)
from ._samples import (
    TrainingSet as TrainingSet,
    concatenate_sets as concatenate_sets,
    pad_set as pad_set,
    stack_sets as stack_sets,
    training_set as training_set,
)
from ._structured_costate import structured_costate as structured_costate
from ._train import (
    TrainHistory as TrainHistory,
    TrainOptions as TrainOptions,
    train as train,
    train_many as train_many,
    training_loss as training_loss,
    validation_error as validation_error,
)
from ._warm_start import model_warm_start as model_warm_start, stacked_model_warm_start as stacked_model_warm_start
