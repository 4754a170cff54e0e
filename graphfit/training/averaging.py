"""A running average of the weights a run trains (``TrainConfig.weight_average_decay``).

At a high learning rate the weights wander about a minimum (the campaign's validation swings by
0.8 degrees between validations at lr 1e-3); their running average sits nearer its centre, as
annealing the rate would, at no cost to the training itself, which never sees it. The average is
taken by :class:`torch.optim.swa_utils.AveragedModel` over the parameters and the BatchNorm
statistics alike (``use_buffers=True``), so that the averaged network runs with statistics of
about its own weights.
"""

from typing import Any

import torch
from torch import Tensor
from torch.optim.swa_utils import AveragedModel

from graphfit.nn.model import GraphFit
from graphfit.validation import check_float

__all__ = ["WeightAverage", "check_decay"]


def check_decay(owner: str, name: str, value: Any) -> None:
    """Raises TypeError unless ``value`` is a real number, ValueError unless it is in [0, 1)."""
    check_float(owner, name, value, positive=False, below=1)


class WeightAverage:
    """The running average of a model's weights and BatchNorm statistics ``w``, updated after
    each optimizer step: the first update copies them, the n-th makes
    ``a <- d a + (1 - d) w`` with ``d = min(decay, (n - 1) / n)``, so the average is the plain
    mean of every step so far until ``n`` reaches ``1 / (1 - decay)``, and an exponential
    average of about that many steps after. A restarted average (a run resumed from a
    checkpoint, which does not hold one) thus never leans on its first step. The integer
    buffers (BatchNorm's batch counts) are the model's own.

    Args:
        model: the trained network (not its compiled wrapper: the average copies the module).
        decay: in [0, 1): 0.999 averages about the last 1,000 steps; 0 is the last step's copy.

    Raises:
        TypeError, ValueError: for a decay that is not a number in [0, 1), naming it.
    """

    def __init__(self, model: GraphFit, decay: float) -> None:
        check_decay(type(self).__name__, "decay", decay)
        self._decay = float(decay)
        self._averaged = AveragedModel(model, multi_avg_fn=self._average, use_buffers=True)

    @property
    def decay(self) -> float:
        """The decay it was made with."""
        return self._decay

    @property
    def model(self) -> GraphFit:
        """The averaged network (a GraphFit of the trained one's config and patch sampling)."""
        return self._averaged.module

    @property
    def updates(self) -> int:
        """Steps averaged so far (0: the average is still the copy made at construction)."""
        return int(self._averaged.n_averaged)

    @torch.no_grad()
    def update(self, model: GraphFit) -> None:
        """Takes one more step's weights (and BatchNorm statistics) of ``model`` into the
        average."""
        self._averaged.update_parameters(model)
        for own, trained in zip(self.model.buffers(), model.buffers(), strict=True):
            if not own.is_floating_point():
                own.copy_(trained)

    def state_dict(self) -> dict[str, Any]:
        """The average and its update count, for a run's ``last_state.pt``."""
        return self._averaged.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` returned."""
        self._averaged.load_state_dict(state)

    def _average(self, averages: list[Tensor], weights: list[Tensor], done: Tensor) -> None:
        """AveragedModel's update of one group of tensors of one dtype, ``done`` of them
        averaged before (>= 1); integer groups are left to :meth:`update`."""
        if not averages[0].is_floating_point():
            return
        steps = int(done)
        decay = min(self._decay, steps / (steps + 1))
        for average, weight in zip(averages, weights, strict=True):
            average.lerp_(weight, 1.0 - decay)
