"""Test-only fault injection for ``flycrane-onboard`` (docs/design.md §8).

Nothing here is active unless ``flycrane-onboard run`` is given
``--inject FAULT`` (or ``--clock-offset-s``, see :mod:`onboard.io.clock`);
a drone in service never passes them. They exist so the fault matrix
(``flycrane-sitl faults``) can provoke, in a real process, failures that have
no real trigger on a simulated drone.

Faults (armed at start, **active between SIGUSR1 and SIGUSR2**, so a test can
time them to the millisecond from outside; the signals are wired in
:mod:`onboard.cli`):

``solver-nan``
    Every primal solve returns non-finite values (NaN) with a "success" flag,
    as a solver that diverges silently would. The service must notice the
    non-finite plan, fly the shifted previous plan for at most
    ``safety.plan_reuse_s``, then HOLD, and never put a non-finite number on
    the wire or into a setpoint (docs/design.md §8, "solver failure / non-finite result").

Sans IO: the injector wraps the solver object the agent's MPC calls
(:class:`onboard.core.solver.Solver`'s ``rti_step`` / ``solve``); the caller flips
:attr:`FaultInjector.active`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import numpy as np

from onboard.core.solver import StepInfo

log = logging.getLogger(__name__)

#: Faults ``--inject`` accepts.
KINDS: tuple[str, ...] = ("solver-nan",)


class FaultInjector:
    """The faults given with ``--inject``; :attr:`active` switches them on and off."""

    def __init__(self, kinds: Iterable[str]) -> None:
        self.kinds = tuple(dict.fromkeys(kinds))
        for kind in self.kinds:
            if kind not in KINDS:
                raise ValueError(f"--inject: unknown fault {kind!r}; expected one of {list(KINDS)}")
        self.active = False
        #: Solves replaced by the fault so far.
        self.injected = 0

    def __bool__(self) -> bool:
        return bool(self.kinds)

    def set_active(self, active: bool) -> None:
        if active != self.active:
            log.warning("injected faults %s now %s", list(self.kinds), "ON" if active else "off")
        self.active = active

    def install(self, mpc: Any) -> None:
        """Wrap ``mpc.solver`` (an :class:`onboard.core.mpc.Mpc`) if ``solver-nan`` is armed."""
        if "solver-nan" in self.kinds:
            mpc.solver = _NanSolver(mpc.solver, self)


class _NanSolver:
    """Delegates to the real solver; returns NaN instead while the injector is active."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self._inner = inner
        self._injector = injector

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _nan(self, w: Any) -> tuple[Any, StepInfo]:
        self._injector.injected += 1
        return np.full_like(np.asarray(w, dtype=float), np.nan), StepInfo(True, 1, float("nan"))

    def rti_step(self, w: Any, p: Any, *args: Any) -> tuple[Any, StepInfo]:
        if self._injector.active:
            return self._nan(w)
        result: tuple[Any, StepInfo] = self._inner.rti_step(w, p, *args)
        return result

    def solve(self, w: Any, p: Any, *args: Any, **kwargs: Any) -> tuple[Any, StepInfo]:
        if self._injector.active:
            return self._nan(w)
        result: tuple[Any, StepInfo] = self._inner.solve(w, p, *args, **kwargs)
        return result
