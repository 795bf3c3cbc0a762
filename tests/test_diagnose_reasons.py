"""Every drop reason has an explanation that names its evidence (a clock jump's topic, time
and size among them): the build never ends in a KeyError whatever drops most frames."""

from __future__ import annotations

from types import SimpleNamespace

from uscenes_tools import diagnose
from uscenes_tools.align import DropReason
from uscenes_tools.clocks import ClockStep

MS = 1_000_000


def test_every_drop_reason_has_an_explanation() -> None:
    assert sorted(diagnose._EXPLAIN) == sorted(r.value for r in DropReason)


def test_clock_jump_names_topic_time_and_size() -> None:
    step = ClockStep(log_time_ns=5_000_000_000, stamp_ns=15_000_000_000, step_ns=10_000 * MS,
                     frames_dropped=40)
    alignment = SimpleNamespace(clocks=[SimpleNamespace(topic="/sonar", steps=(step,))])
    cause, evidence, fix = diagnose._EXPLAIN["clock_jump"](None, alignment, [], None)
    assert cause.startswith("the clock of /sonar jumps by +10000 ms at log time 5.000000000")
    assert evidence == "clock jumps: /sonar at log time 5.000000000: +10000 ms (40 frames)"
    assert "time.stamp_source" in fix
