"""Case time as the MCAP and Foxglove time of a lockstep session: one rule for the recorder and the live views.

A message's own case time is its `t_s` in integer nanoseconds on a timeline from 0 (as rosbag2 records with
--use-sim-time); a message without one (DeviceInfo, OperatorCommand, FaultInjection, RecorderEvent, a
ControllerHistory's list of times, an alarm acknowledgement's t_s of 0) takes the greatest case time seen
before it."""
from __future__ import annotations


def case_ns(t_s: float) -> int:
    """A case time in seconds as integer nanoseconds."""
    return round(t_s * 1_000_000_000)


def own_case_ns(msg: object) -> int | None:
    """A message's own case time in ns, None when it carries none (see the module docstring)."""
    t_s = getattr(msg, "t_s", None)
    if type(t_s) is not float or (t_s == 0.0 and getattr(msg, "acknowledged", False) is True):
        return None
    return case_ns(t_s)
