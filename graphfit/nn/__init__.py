"""The GraphFit network: configuration, layers, model and its inference copy."""

from graphfit.data.patches import PatchSampling
from graphfit.nn.config import GraphFitConfig
from graphfit.nn.model import GraphFit, GraphFitOutput, save_checkpoint

__all__ = ["GraphFit", "GraphFitConfig", "GraphFitOutput", "PatchSampling", "save_checkpoint"]
