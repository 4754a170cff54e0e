"""Autograd registrations shared by the graphfit operators."""

import torch

__all__ = ["refuse_double_backward"]


def refuse_double_backward(backward_op: str) -> None:
    """Registers an autograd formula for the hand-written backward op ``backward_op`` (e.g.
    "graphfit::_jet_fit_backward") that raises: its own derivative is not implemented, and
    differentiating it must fail loudly rather than return a wrong zero."""

    def refuse(ctx, *grads):
        raise RuntimeError(f"{backward_op}: double backward is not supported")

    torch.library.register_autograd(
        backward_op, refuse, setup_context=lambda ctx, inputs, output: None
    )
