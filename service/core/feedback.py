"""What a closed loop runs on: a registered method with its parameters, or the truth."""

from __future__ import annotations

FEEDBACK_TRUTH = "truth"  # the true-state controller, its loop published


def parse_feedback(spec: str, control_h: float, where: str = "--feedback: "):
    """``"METHOD P=V ..."`` (or ``truth``) -> ``(spec, estimator at control_h or None)``.

    The method must be registered and its parameters valid at the control period
    ``control_h`` (s): the same checks and messages as ``serve --param``."""
    import estimators

    from .config import parse_params

    tokens = spec.split()
    if not tokens:
        raise ValueError(f"{where}name a method (or {FEEDBACK_TRUTH})")
    method, assignments = tokens[0], tokens[1:]
    if method == FEEDBACK_TRUTH:
        if assignments:
            raise ValueError(f"{where}{FEEDBACK_TRUTH} takes no parameters")
        return FEEDBACK_TRUTH, None
    if method not in estimators.METHODS:
        known = ", ".join(sorted(estimators.METHODS))
        raise ValueError(f"{where}unknown method {method!r}; known: {known}, {FEEDBACK_TRUTH}")
    params = parse_params(assignments, where)
    try:
        est = estimators.create(method, control_h, **params)
    except ValueError as exc:
        raise ValueError(f"{where}{method} at control_h = {control_h:g} s: {exc}") from None
    return " ".join(tokens), est
