"""An exponential moving average of the weights a run trains (``TrainConfig.weight_average_decay``).

At a high learning rate the weights wander about a minimum (the campaign's validation swings by
0.8 degrees between validations at lr 1e-3); their running average sits nearer its centre, as
annealing the rate would, at no cost to the training itself, which never sees it. The average is
taken by :class:`torch.optim.swa_utils.AveragedModel` over the parameters and the BatchNorm
statistics alike (``use_buffers=True``), so that the averaged network runs with statistics of
about its own weights.
"""

from typing import Any

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from graphfit.nn.model import GraphFit

__all__ = ["WeightAverage"]


class WeightAverage:
    """The running average ``a <- decay a + (1 - decay) w`` of a model's weights ``w``, updated
    after each optimizer step; the first update copies them.

    Args:
        model: the trained network (not its compiled wrapper: the average copies the module).
        decay: in [0, 1): the weight of the past, ``1 / (1 - decay)`` steps its horizon (0.999:
            about 1,000 steps). Checked by :class:`graphfit.training.TrainConfig`.
    """

    def __init__(self, model: GraphFit, decay: float) -> None:
        self.decay = decay
        self._averaged = AveragedModel(
            model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True
        )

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

    def state_dict(self) -> dict[str, Any]:
        """The average and its update count, for a run's ``last_state.pt``."""
        return self._averaged.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` returned."""
        self._averaged.load_state_dict(state)
