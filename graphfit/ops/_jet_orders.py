"""The jet orders graphfit::jet_fit solves (kMinJetOrder and kMaxJetOrder of csrc/jet_basis.h),
defined once for the operators, their route off the CPU and the model configuration."""

__all__ = ["MAX_JET_ORDER", "MIN_JET_ORDER"]

MIN_JET_ORDER = 1
MAX_JET_ORDER = 4
