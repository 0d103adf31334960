"""Events serialise to strict JSON: one object a line, no NaN or Infinity, ever."""

from __future__ import annotations

import json
import math

import pytest

from canspoofd.model.events import Summary


def _strict(text: str) -> object:
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_figure_is_null_in_the_json(value):
    summary = Summary(
        time=value, counts={"fixes": 3}, reconstruction_error_m={"mean": value, "max": 1.5}
    )
    body = _strict(summary.to_json())
    assert body == {
        "event": "summary",
        "time": None,
        "counts": {"fixes": 3},
        "reconstruction_error_m": {"mean": None, "max": 1.5},
    }
