"""The kick benchmark's window figures (``flycrane-sitl bench kick``)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.testbed.bench.kick import window
from sitl.testbed.closed_loop import ClosedLoopLog


def test_a_window_takes_only_its_samples() -> None:
    log = ClosedLoopLog()
    for k, gap in enumerate([1.0, 0.4, 0.9, 0.2]):
        log.t.append(float(k))
        log.p_robots.append(np.array([[0.0, 0.0, 1.0], [gap, 0.0, 1.0], [5.0, 0.0, 1.0]]))
        log.alpha.append(np.array([1.3, 1.3 - 0.1 * k, 1.3 + 0.1 * k]))
    w = window(log, 1.0, 3.0)  # t = 1, 2
    assert w["min_separation_m"] == pytest.approx(0.4)
    assert w["alpha_min_rad"] == pytest.approx(1.1)
    assert w["alpha_max_rad"] == pytest.approx(1.5)
