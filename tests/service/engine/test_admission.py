"""The engine's admission phases (service.engine.admission): serving -> leaving -> draining, forward only."""

from __future__ import annotations

import pytest

from service.engine.admission import AdmissionGate, Phase
from service.errors import DrainingError


def test_phases_move_forward_and_admissions_outlive_the_drain() -> None:
    changes: list[Phase] = []
    gate = AdmissionGate(on_change=lambda: changes.append(gate.phase))
    assert gate.phase is Phase.SERVING and gate.open and not gate.leaving and not gate.draining
    before = gate.admit()
    assert gate.admitted == 1
    assert gate.leave() and gate.phase is Phase.LEAVING and gate.leaving and not gate.open
    during = gate.admit()  # leaving still admits: load balancers have not caught up yet
    assert gate.admitted == 2 and changes == [Phase.LEAVING]
    assert gate.drain() and gate.phase is Phase.DRAINING and gate.draining and not gate.leaving
    with pytest.raises(DrainingError):
        gate.admit()
    assert not gate.leave() and not gate.drain() and gate.phase is Phase.DRAINING  # never backwards
    with before, during:  # admitted before the drain: they run to their answer, then release
        assert gate.admitted == 2
    assert gate.admitted == 0
    during.release()  # idempotent
    assert gate.admitted == 0


def test_a_drain_without_leaving_skips_the_delay() -> None:
    gate = AdmissionGate(on_change=lambda: None)
    assert gate.drain() and gate.phase is Phase.DRAINING and not gate.leave()
