"""Where a recording goes: the sinks :func:`~.rerun_writer.open_recording` opens (a .rrd
file, a viewer to connect to, a gRPC server viewers join), and the file used when none
is given. Light to import: the recording process's owner decides the file without
importing Rerun."""

from __future__ import annotations

import datetime as _dt


def with_default_sink(sinks: dict) -> tuple[dict, str | None]:
    """``sinks`` (``open_recording``'s keywords) with a timestamped .rrd file in the
    working directory when none is given, and the line that says so (None: given)."""
    if has_rerun_sink(sinks):
        return sinks, None
    rrd = f"derivscope-{_dt.datetime.now():%Y%m%d-%H%M%S}.rrd"
    return {**sinks, "rrd": rrd}, f"no sink given: recording to {rrd}"


def has_rerun_sink(sinks: dict) -> bool:
    """Whether ``sinks`` name a Rerun sink (a file, a viewer or a gRPC server)."""
    return bool(sinks.get("rrd") or sinks.get("connect") or sinks.get("serve"))
