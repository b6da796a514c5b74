"""`derivscope bench export`: each exportable method at the study's settings (``h`` = 1
ms), exported to C, compiled with the system compiler (``cc -std=c99 -O2 -Wall -Wextra
-Werror``, one run for every method of a type) and run on 20 s of the simulated rig: one
row per method and type with ``max_rel_diff`` (the largest difference from the library
on the same samples, relative to each output's range, over the perfect clock's recording
with a reset and the free-running DAQ's with pauses), ``ns_per_sample`` (``NAME_step`` on
this machine), ``state_bytes`` (the compiled ``sizeof``) and ``macs_per_sample``.

Targets: ``max_rel_diff <= 1e-12`` in double and ``<= 1e-4`` in float, at most 1 us per
sample, no compiler warning (a warning is an error: the bench stops). A variant not
offered in float (``export_c.FLOAT_REFUSED``) is a row with ``refused``, the reason, in
place of the figures."""

from __future__ import annotations

import tempfile
from pathlib import Path

from ..lab import export_c
from ..lab.export_c import files
from .report import Column, Format, render
from .settings import ExportBench

TARGET_NS = 1000.0  # ns per sample

#: (label, registry method, parameters): every exportable method at its defaults, and
#: the other discretisations, kernels and forms
VARIANTS = [(m, m, {}) for m in export_c.exportable_methods()] + [
    ("algebraic exact", "algebraic", {"kernel": "exact"}),
    ("sliding_mode taylor", "sliding_mode", {"discretization": "taylor"}),
    ("sliding_mode implicit", "sliding_mode", {"discretization": "implicit"}),
    ("kalman alpha_beta_gamma", "kalman", {"form": "alpha_beta_gamma"}),
    ("filtering_differentiator taylor", "filtering_differentiator", {"discretization": "taylor"}),
    (
        "filtering_differentiator implicit",
        "filtering_differentiator",
        {"discretization": "implicit"},
    ),
]

COLUMNS = [
    Column("method", "method"),
    Column("type", "type"),
    Column("max rel diff", "max_rel_diff", ".2e"),
    Column("ns/sample", "ns_per_sample", ".1f"),
    Column("state bytes", "state_bytes", "d"),
    Column("MACs/sample", "macs_per_sample", "d"),
    Column("steps", "steps"),
    Column("target met", lambda r: "not offered" if "refused" in r else r["met"]),
]


def _c_name(label: str) -> str:
    return label.replace(" ", "_")


def run(bench: ExportBench | None = None) -> list[dict]:
    """One row per variant and type (``bench``: the settings, default ExportBench())."""
    bench = bench or ExportBench()
    rows = []
    with tempfile.TemporaryDirectory(prefix="derivscope-export-") as tmp:
        for ctype in bench.types:
            out = Path(tmp) / ctype
            refused, written = {}, []
            for label, m, p in VARIANTS:
                try:
                    exp = export_c.export(m, bench.h, p, _c_name(label), ctype)
                except export_c.Refused:
                    why = export_c.float_refusal(m, export_c.resolved(m, bench.h, p))
                    refused[label] = {"method": label, "type": ctype, "refused": why.reason}
                    continue
                written.append(files.write(exp, out, bench.seconds))
            program = files.build_checks(written, out, files.CFLAGS)
            tol = export_c.CType(ctype).tolerance
            checked = iter(written)
            for label, _, _ in VARIANTS:
                if label in refused:
                    rows.append(refused[label])
                    continue
                w = next(checked)
                r = files.run_check(program, w, timing=True)
                ok = r.max_rel_diff <= tol and (r.ns_per_sample or 0.0) <= TARGET_NS
                rows.append(
                    {
                        "method": label,
                        "type": ctype,
                        "max_rel_diff": r.max_rel_diff,
                        "ns_per_sample": r.ns_per_sample,
                        "state_bytes": r.state_bytes,
                        "macs_per_sample": w.exported.macs_per_sample,
                        "steps": str(w.exported.steps),
                        "tolerance": tol,
                        "met": ok,
                    }
                )
    return rows


def target(rows: list[dict]) -> dict:
    """Whether every offered row is within its type's tolerance and 1 us per sample, and
    the variants not offered."""
    name = lambda r: f"{r['method']} ({r['type']})"  # noqa: E731
    missed = [name(r) for r in rows if "refused" not in r and not r["met"]]
    return {
        "target": "max_rel_diff <= 1e-12 (double), 1e-4 (float); <= 1 us per sample",
        "met": not missed,
        "missed": missed,
        "not_offered": [name(r) for r in rows if "refused" in r],
    }


def report(rows: list[dict], fmt: Format) -> str:
    return render(rows, COLUMNS, fmt)
