"""Several recorders fed one hand-over: the Rerun recording and the Foxglove one, in the
recording process (:mod:`.process`), each item applied to every recorder in turn."""

from __future__ import annotations

from collections.abc import Callable

from .interface import RecordingContext, RecordingStats

_ITEMS = ("add_segment", "add_metrics", "add_loop_figures", "warn", "set_methods")


class Fanout(RecordingContext):
    """Each hand-over item to every recorder, ``pace`` called between two (the recording
    process yields the CPU there); one that raises does not keep the item from the others
    (the first error is raised after all have had it)."""

    def __init__(self, recorders: list, pace: Callable[[], None] = lambda: None) -> None:
        self.recorders = list(recorders)
        self.pace = pace

    def __getattr__(self, name: str):
        if name not in _ITEMS:
            raise AttributeError(name)

        def apply(*args) -> None:
            error = None
            for i, rec in enumerate(self.recorders):
                if i:
                    self.pace()
                try:
                    getattr(rec, name)(*args)
                except Exception as exc:  # noqa: BLE001 - raised after the others had it
                    error = error or exc
            if error is not None:
                raise error

        return apply

    @property
    def rigs(self) -> list[str]:
        return max((r.rigs for r in self.recorders), key=len)

    def stats(self) -> RecordingStats:
        return RecordingStats(rigs=len(self.rigs))

    def close(self) -> None:
        for rec in self.recorders:
            rec.close()


def open_recorders(
    sinks: dict | None,
    foxglove: dict | None,
    settings: tuple,
    say: Callable[[str], None],
    pace: Callable[[], None] = lambda: None,
) -> tuple[object, Callable[[float], None]]:
    """The recorder of the recording process and how to wait for its writers (a Rerun
    recording's flush, with a timeout in s): Rerun on ``sinks``
    (:func:`~.rerun_writer.open_recording`'s keywords; None: none), Foxglove on
    ``foxglove`` (:class:`~.foxglove_writer.FoxgloveSinks`' keywords; None: none);
    ``pace`` is called between slices of its messages and between the recorders;
    ``settings`` are the methods, the log interval, the record rate and the live window."""
    methods, log_interval, record_rate, live_window = settings
    recorders: list = []
    sync = lambda timeout: None  # noqa: E731
    try:
        if sinks is not None:
            from viewer.blueprint import attach_blueprint

            from ..config import figures_interval
            from .rerun_writer import RerunRecorder, open_recording

            rec, _ = open_recording(**sinks, say=say)
            live = bool(sinks.get("connect") or sinks.get("serve"))
            held = figures_interval(live)
            rerun = RerunRecorder(rec, methods, log_interval, record_rate, say, held)
            attach_blueprint(rerun, live_window=live_window)
            recorders.append(rerun)
            sync = lambda timeout: rec.flush(timeout_sec=timeout)  # noqa: E731
        if foxglove:
            from .foxglove_writer import FoxgloveRecorder, FoxgloveSinks

            fox = FoxgloveSinks(**foxglove, say=say)
            recorders.append(FoxgloveRecorder(fox, methods, record_rate, say, pace=pace))
    except BaseException:
        for r in recorders:
            r.close()
        raise
    return (recorders[0] if len(recorders) == 1 else Fanout(recorders, pace)), sync
