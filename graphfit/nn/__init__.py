"""The GraphFit network: configuration, layers and model."""

from graphfit.nn.config import GraphFitConfig, LossConfig
from graphfit.nn.model import GraphFit, GraphFitOutput, save_checkpoint

__all__ = ["GraphFit", "GraphFitConfig", "GraphFitOutput", "LossConfig", "save_checkpoint"]
