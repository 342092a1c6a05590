"""The whole suite plans on an injected clock, so that no result depends on the machine's load.

A planner made without ``clock=`` reads :data:`mpcmerge.planning.mpc.DEFAULT_CLOCK`; here it is a
:class:`TickClock`, which advances one microsecond at every reading: a step's deadline machinery
runs (its time left, the bounded solver's iteration cap, the escalation's build check) but decides
the same on a busy or an idle machine, on any CPU. The planner's real-time behaviour, on the wall
clock, is measured in ``benchmarks/`` (``bench_worst_case.py``, ``fuzz_planner.py``). A test of the
deadline machinery injects a clock of its own (``clock=``).
"""

from __future__ import annotations

import pytest


class TickClock:
    """A clock that advances ``tick`` seconds at every reading (and ``advance(dt)`` on demand)."""

    def __init__(self, tick: float = 1e-6) -> None:
        self.now = 0.0
        self.tick = tick

    def __call__(self) -> float:
        self.now += self.tick
        return self.now

    def advance(self, dt: float) -> None:
        self.now += dt


@pytest.fixture(autouse=True)
def _planners_on_an_injected_clock(monkeypatch):
    from mpcmerge.planning import mpc

    monkeypatch.setattr(mpc, "DEFAULT_CLOCK", TickClock())
