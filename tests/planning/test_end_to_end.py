"""Register → plan → robot moves → control scan → reported error within the predicted bound."""

import numpy as np
import pytest

from ctbot.planning.simulated_placement import run_case


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["series", "line"])
def test_reported_error_within_predicted_bound_on_95_percent(mode):
    cases = [run_case(seed, mode=mode) for seed in range(20)]
    done = [c for c in cases if c["registered"] and c["planned"] and c["reported_total_mm"] is not None]
    assert len(done) >= 19, [c.get("reason") for c in cases if c not in done]
    assert np.mean([c["reported_within_bound"] for c in done]) >= 0.95
    assert np.mean([c["true_within_bound"] for c in done]) >= 0.9  # the prediction alone, vs the truth
    # the errors are not trivially small: the bound is doing work
    assert np.median([c["reported_total_mm"] for c in done]) > 0.2
