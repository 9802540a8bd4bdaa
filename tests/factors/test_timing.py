"""The per-call cost measurement runs and reports every factor (numbers themselves are machine-dependent)."""

from __future__ import annotations

import math

from factors.timing import factor_costs, format_costs
from islam_gtsam.backend.batched import batched_costs


def test_factor_costs_cover_every_factor_and_are_positive():
    costs = factor_costs(num_factors=30, repeats=1)
    costs.update(batched_costs(num_pairs=30, repeats=1))
    assert len(costs) == 13
    for name, (lin, err) in costs.items():
        assert math.isfinite(lin) and lin > 0, name
        assert math.isfinite(err) and err >= 0, name
    table = format_costs(costs)
    assert "CustomFactor" in table and "built-in" in table and "batched" in table
