"""The jet orders graphfit::jet_fit solves (kMinJetOrder and kMaxJetOrder of csrc/jet_basis.h)
and the monomials of each, defined once for the operators, their pure-PyTorch twins and the
model configuration."""

__all__ = [
    "MAX_JET_ORDER",
    "MIN_JET_ORDER",
    "jet_coefficient_count",
    "jet_monomials",
    "jet_order_of",
]

MIN_JET_ORDER = 1
MAX_JET_ORDER = 4


def jet_coefficient_count(order: int) -> int:
    """Number of coefficients (n + 1)(n + 2) / 2 of a jet of order n."""
    return (order + 1) * (order + 2) // 2


def jet_order_of(coefficient_count: int, max_order: int = MAX_JET_ORDER) -> int | None:
    """The order n <= ``max_order`` of a jet with ``coefficient_count`` coefficients, or None
    if that count is no jet's of such an order."""
    for order in range(max_order + 1):
        if jet_coefficient_count(order) == coefficient_count:
            return order
    return None


def jet_monomials(order: int) -> list[tuple[int, int]]:
    """Powers (a, b) of the monomials x^a y^b of a jet, in coefficient order 1, x, y, x^2, ..."""
    return [(degree - b, b) for degree in range(order + 1) for b in range(degree + 1)]
