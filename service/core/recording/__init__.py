"""Recording what the service computes, off the hot path: the interface every recording
implements (:mod:`.interface`), the Rerun writer, and the ways it runs beside the worker
(its own thread, its own process) with the hand-over between them."""
