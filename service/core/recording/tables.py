"""The markdown tables a recording shows beside its plots: the rolling error per method
and the position loop's figures."""

from __future__ import annotations

import numpy as np

from viewer import entities as ent


def summary_markdown(methods: list[str], table: np.ndarray, primary: str, t: float) -> str:
    """Markdown table of rolling MSE/STD per method (``table[method, quantity, stat]``);
    the best of each column in bold."""
    cols = [(qi, si) for qi in range(len(ent.QUANTITIES)) for si in range(len(ent.STATS))]
    head = " | ".join(f"{ent.QUANTITIES[qi][:3]}. {ent.STATS[si].upper()}" for qi, si in cols)
    lines = [
        f"**Rolling error vs {primary}** at t = {t:.2f} s of sample time (velocity m/s, "
        "acceleration m/s²)",
        "",
        f"| method | {head} |",
        "|---" * (len(cols) + 1) + "|",
    ]
    best = {}
    for c in cols:
        column = table[:, c[0], c[1]]
        best[c] = float(np.min(column[np.isfinite(column)])) if np.isfinite(column).any() else None
    for i, m in enumerate(methods):
        cells = []
        idle = "warming up" if not np.isfinite(table[i]).any() else "-"  # (no figure yet)
        for c in cols:
            v = table[i, c[0], c[1]]
            txt = f"{v:.3e}" if np.isfinite(v) else idle
            cells.append(f"**{txt}**" if best[c] is not None and v == best[c] else txt)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def loop_markdown(loop: dict, t: float) -> str:
    """The loop's figures as a markdown table (mm, mm, V/s)."""

    def cell(v, scale):
        return "-" if v is None else f"{v * scale:.3g}"

    rows = [
        ("RMS tracking error (mm)", "rms_tracking", 1e3),
        ("RMS chattering (mm)", "rms_chattering", 1e3),
        ("valve activity (V/s)", "valve_tv", 1.0),
    ]
    state = loop.get("unstable") or "holds"
    lines = [
        f"**Loop on {loop.get('feedback')}** at t = {t:.1f} s: {state}",
        "",
        "| figure | rolling | steady |",
        "|---|---|---|",
    ]
    for label, key, scale in rows:
        fig = loop.get(key) or {}
        lines.append(
            f"| {label} | {cell(fig.get('rolling'), scale)} | {cell(fig.get('steady'), scale)} |"
        )
    return "\n".join(lines)
