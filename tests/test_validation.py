"""graphfit.validation: the argument checks every layer shares."""

import math

import pytest

from graphfit.validation import check_float


@pytest.mark.parametrize(
    ("value", "bounds"),
    [
        (0.0, {"positive": False, "below": 1}),
        (0.999, {"positive": False, "below": 1}),
        (1.0, {"positive": True, "at_most": 1}),
        (1e-300, {"positive": True}),
        (3, {"positive": False}),
    ],
)
def test_check_float_accepts_its_range(value, bounds):
    check_float("owner", "x", value, **bounds)


@pytest.mark.parametrize(
    ("value", "bounds", "message"),
    [
        (
            1.0,
            {"positive": False, "below": 1},
            r"owner: expected a finite x in \[0, 1\), got x=1.0",
        ),
        (
            0.0,
            {"positive": True, "at_most": 1},
            r"owner: expected a finite x in \(0, 1\], got x=0.0",
        ),
        (
            1.5,
            {"positive": True, "at_most": 1},
            r"owner: expected a finite x in \(0, 1\], got x=1.5",
        ),
        (math.inf, {"positive": True}, "owner: expected a finite x > 0, got x=inf"),
        (-1, {"positive": False}, "owner: expected a finite x >= 0, got x=-1"),
    ],
)
def test_check_float_names_the_whole_range(value, bounds, message):
    with pytest.raises(ValueError, match=message):
        check_float("owner", "x", value, **bounds)


def test_check_float_types():
    with pytest.raises(TypeError, match="owner: expected x to be a number, got True"):
        check_float("owner", "x", True, positive=False)
    with pytest.raises(
        TypeError, match=r"check_float: expected below or at_most, got both \(1, 2\)"
    ):
        check_float("owner", "x", 0.5, positive=False, below=1, at_most=2)
