"""Recording what the service computes, off the hot path.

- :mod:`.interface`: the one interface every recording implements (:class:`Recording`).
- :mod:`.handover`: a segment as a recording consumes it (:class:`Segment`, named columns).
- :mod:`.rerun_writer`: the Rerun recording (:class:`RerunRecorder`); :mod:`.sinks`: where
  it goes.
- :mod:`.rig_buffer`, :mod:`.tables`: a rig's rows waiting to be sent; the markdown tables.
- :mod:`.process`: the recorder in a child process (`serve`); :mod:`.thread`: on a thread
  of the worker's process (`demo`).
"""
