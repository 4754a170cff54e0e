"""The GraphFit network: configuration, layers and model."""

from graphfit.nn.config import GraphFitConfig
from graphfit.nn.model import GraphFit, GraphFitOutput, save_checkpoint

__all__ = ["GraphFit", "GraphFitConfig", "GraphFitOutput", "save_checkpoint"]
