"""`derivscope export c`: the exported C, compiled with cc and run on a simulated rig's
recording, equals the library (warm-up, reset and pauses included) in both types; it
has no allocation and no global state; bad requests, and the variants float cannot
hold to 1e-4, are refused by name."""

from __future__ import annotations

import concurrent.futures
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import estimators
from service.bench import export as bench_export
from service.cli import main
from service.lab import export_c
from service.lab.export_c import files, golden

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler (cc)")

H = 1e-3
SECONDS = 1.8  # each recording (the algebraic's 0.2 s window needs about this)

VARIANTS = [(m, {}) for m in export_c.exportable_methods()] + [
    ("algebraic", {"kernel": "exact"}),
    ("algebraic", {"alpha": 1.0, "beta": 0.5, "T_samples": 60}),
    ("sliding_mode", {"discretization": "taylor"}),
    ("sliding_mode", {"discretization": "implicit"}),
    ("kalman", {"form": "alpha_beta_gamma"}),
    ("filtering_differentiator", {"discretization": "taylor", "n_f": 2}),
    ("filtering_differentiator", {"discretization": "implicit"}),
    ("filtering_differentiator", {"n_f": 0}),
    ("wiener_fir", {"weights": (0.2, 0.3, 0.0, -0.3, -0.2), "lag_samples": 2}),
    ("wiener_fir", {"weights": (1.0, -2.0, 1.0), "lag_samples": 1, "quantity": "acceleration"}),
    ("kalman_smoother", {"lag_samples": 5}),
    ("filtering_differentiator", {"discretization": "taylor"}),
    ("filtering_differentiator", {"n_f": 3}),
]


def _names():
    return [f"{m}_{i}" for i, (m, _) in enumerate(VARIANTS)]


def _offered(ctype, method, params) -> bool:
    if ctype is not export_c.CType.FLOAT:
        return True
    return export_c.float_refusal(method, export_c.resolved(method, H, params)) is None


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every variant written in both types (but float's refused ones), and each type's
    check program (one cc run each, with -pedantic). A type's cc runs in a thread while
    the next type is written: the compiles (4 s each) overlap the writing and each other."""
    out, programs = {}, {}
    with concurrent.futures.ThreadPoolExecutor(len(export_c.CType)) as cc:
        for ctype in export_c.CType:
            folder = tmp_path_factory.mktemp(f"export_{ctype}")
            written = [
                files.write(export_c.export(m, H, p, name, ctype), folder, SECONDS)
                for name, (m, p) in zip(_names(), VARIANTS, strict=True)
                if _offered(ctype, m, p)
            ]
            out[ctype] = (folder, written)
            programs[ctype] = cc.submit(files.build_checks, written, folder, files.STRICT_CFLAGS)
    return {ctype: (*out[ctype], programs[ctype].result()) for ctype in out}


@pytest.mark.parametrize("ctype", list(export_c.CType))
def test_every_exported_method_equals_the_library(exported, ctype):
    """Each variant's check: step on the perfect clock (two halves, a reset between),
    step_dt on the free-running DAQ's times (pauses restart it), two instances at once;
    the same NaN (warm-up) and flags as the library, the values within the type's
    tolerance (1e-12 of the range in double, 1e-4 in float: every offered variant)."""
    _, written, program = exported[ctype]
    bad = {}
    for w in written:
        r = files.run_check(program, w)
        assert "NaN on one side only: 0; wrong flags: 0" in r.output, r.output
        if not r.max_rel_diff <= ctype.tolerance:
            bad[w.exported.name] = r.max_rel_diff
        assert r.state_bytes == w.exported.state_bytes, w.exported.name  # as the header says
        assert f"state: {r.state_bytes} bytes" in w.exported.header
    assert not bad, f"{ctype}: beyond the tolerance: {bad}"


def test_float_offers_the_sliding_modes_on_the_positions_error(exported):
    """In float the explicit sliding modes are written on ``z0 - y`` (float resolves that
    error, not the 4 cm position it is the difference of); in double on the position, as
    the library (bit for bit). The variants refused in float are the table's."""
    folder, written, _ = exported[export_c.CType.FLOAT]
    names = {w.exported.name for w in written}
    refused = set(_names()) - names
    assert refused == {
        "kalman_4",
        "sliding_mode_13",
        "filtering_differentiator_15",
        "filtering_differentiator_16",
    }
    sm = (folder / "sliding_mode_3.c").read_text()
    assert "s->yl = y;" in sm and "position = y + s->z0" in sm
    _, double, _ = exported[export_c.CType.DOUBLE]
    (sm_double,) = (w for w in double if w.exported.name == "sliding_mode_3")
    assert "yl" not in sm_double.source.read_text()


def test_the_vectors_hold_warm_up_reset_and_restarts():
    """What the checks above rest on: the uniform file has a reset and the window
    methods' NaN warm-up on each side of it; the free-running one has pauses the
    library restarts at, and steps other than h."""
    alg = export_c.export("algebraic", H)
    u = golden.uniform_vectors(alg.estimator, H, SECONDS)
    (half,) = u.resets
    for start in (0, half):
        v = u.estimates[start:, 1]
        assert np.isnan(v[:199]).all() and np.isfinite(v[199:209]).all()
    rec = golden.rig_recording(H, SECONDS, True)
    steps = np.diff(rec.t)
    assert (steps > 10 * H).sum() >= 1 and (np.abs(steps - H) > 1e-6 * H).mean() > 0.5
    est = estimators.create("kalman", H)
    est.update(rec.y, rec.t)
    assert est.restarts >= 1


def test_a_difference_beyond_the_tolerance_fails_the_check(exported):
    """The check can fail: one estimate of the library's file moved by 1e-9 of the
    range makes the double check exit 1."""
    folder, written, program = exported[export_c.CType.DOUBLE]
    w = next(w for w in written if w.exported.method == "sliding_mode")
    lines = w.vectors[0].read_text().splitlines()
    rng = [float(x) for x in lines[2].split()[1:]]
    k = 500
    row = lines[k].split()
    row[3] = repr(float(row[3]) + 1e-9 * rng[1])  # the velocity
    lines[k] = " ".join(row)
    broken = folder / "broken_vectors.txt"
    broken.write_text("\n".join(lines) + "\n")
    proc = subprocess.run([str(program), w.exported.name, str(broken)], capture_output=True)
    assert proc.returncode == 1 and b"FAIL" in proc.stdout


@pytest.mark.parametrize("ctype", list(export_c.CType))
def test_no_allocation_no_global_state_math_h_only(exported, ctype):
    """The method's source includes math.h (and its header stdint.h) only, calls no
    allocator, and its object file has no data or bss symbol (read-only tables only)."""
    folder, written, _ = exported[ctype]

    def symbols(w) -> str:  # (on two threads: the compiles of two sources at once)
        obj = folder / f"{w.exported.name}.o"
        subprocess.run(
            ["cc", *files.STRICT_CFLAGS, "-c", str(w.source), "-o", str(obj)], check=True
        )
        return subprocess.run(["nm", str(obj)], capture_output=True, text=True).stdout

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        found = list(pool.map(symbols, written))
    for w, syms in zip(written, found, strict=True):
        src, hdr = w.source.read_text(), w.header.read_text()
        includes = re.findall(r"#include\s+(\S+)", src + hdr)
        assert set(includes) == {"<math.h>", "<stdint.h>", f'"{w.exported.name}.h"'}
        assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", src)
        writable = [s for s in syms.splitlines() if s.split()[-2] in "BbDdCGgSs"]
        assert not writable, f"{w.exported.name}: writable data: {writable}"


def test_two_instances_do_not_interfere(exported):
    """One instance fed one signal while another is fed a different one gives what it
    gives alone (a small C program of its own, beside the checks' lagged pair)."""
    folder, written, _ = exported[export_c.CType.DOUBLE]
    names = [w.exported.name for w in written]
    body = "".join(
        f"""
    {{
        {n}_state a, b, c;
        {n}_estimate ea, eb, ec;
        int k;
        {n}_init(&a); {n}_init(&b); {n}_init(&c);
        for (k = 0; k < 3000; ++k) {{
            double y = 0.04 * sin(0.003 * k), z = 0.01 * cos(0.011 * k);
            {n}_step(&a, y, &ea);
            {n}_step(&b, z, &eb);
            {n}_step(&c, y, &ec);
            if (memcmp(&ea, &ec, sizeof ea) != 0) {{
                printf("{n} interferes at %d\\n", k);
                return 1;
            }}
        }}
        (void)eb;
    }}"""
        for n in names
    )
    includes = "".join(f'#include "{n}.h"\n' for n in names)
    prog = folder / "two_instances.c"
    prog.write_text(
        f"#include <math.h>\n#include <stdio.h>\n#include <string.h>\n{includes}\n"
        f"int main(void)\n{{{body}\n    return 0;\n}}\n"
    )
    exe = folder / "two_instances"
    cmd = ["cc", *files.STRICT_CFLAGS, "-I", str(folder), str(prog)]
    cmd += [str(w.source) for w in written] + ["-lm", "-o", str(exe)]
    subprocess.run(cmd, check=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout


def test_the_documented_compile_line_works(tmp_path, capsys):
    """`export c` then the header's own instructions: cc NAME.c NAME_check.c, run in the
    folder on the default vector files; exit 0."""
    assert (
        main(
            [
                "export",
                "c",
                "three_point",
                "H_samples=20",
                "--h",
                "0.002",
                "--out",
                str(tmp_path),
                "--name",
                "tp",
                "--type",
                "float",
                "--seconds",
                "1",
            ]
        )
        == 0
    )
    assert "state" in capsys.readouterr().out
    hdr = (tmp_path / "tp.h").read_text()
    assert "H = 0.04 s (20 samples)" in hdr and "h = 0.002 s" in hdr and "type: float" in hdr
    assert "tuned: no" in hdr and "multiply-adds per sample: 6" in hdr
    subprocess.run(
        [
            "cc",
            "-std=c99",
            "-O2",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            "tp.c",
            "tp_check.c",
            "-lm",
            "-o",
            "tp_check",
        ],
        cwd=tmp_path,
        check=True,
    )
    proc = subprocess.run(["./tp_check"], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0 and " ok" in proc.stdout, proc.stdout


TUNED = """# derivscope tune: velocity MSE vs truth, rig at f = 0.5 Hz, h = 0.001 s
# load with: derivscope serve --config THIS_FILE

[methods.backward]
H_samples = 40

[methods.sm_implicit]
method = "sliding_mode"
discretization = "implicit"
L = 20.0

[methods.wiener_fir]
lag_samples = 1
weights = [0.5, 0.0, -0.5]
fit_h = 0.001

[methods.matern_smoother]
lag_samples = 5
"""


def test_a_tuned_file_exports_every_method_it_can(tmp_path, capsys):
    tuned = tmp_path / "tuned.toml"
    tuned.write_text(TUNED)
    out = tmp_path / "c"
    assert (
        main(["export", "c", "--tuned", str(tuned), "--out", str(out), "--check", "--seconds", "1"])
        == 0
    )
    captured = capsys.readouterr()
    assert "not exported: matern_smoother (matern_smoother)" in captured.err
    assert captured.out.count(" ok") == 3
    hdr = (out / "sm_implicit.h").read_text()
    assert "tuned: yes, derivscope tune: velocity MSE vs truth" in hdr
    assert "L = 20 m/s^3" in hdr and "discretization = implicit" in hdr


def test_a_tuned_file_in_float_names_the_variants_float_refuses(tmp_path, capsys):
    """`--tuned --type float`: the implicit sliding mode (and matern_smoother) named on
    stderr with the reason, the others written and checked."""
    tuned = tmp_path / "tuned.toml"
    tuned.write_text(TUNED)
    out = tmp_path / "c"
    argv = ["export", "c", "--tuned", str(tuned), "--out", str(out), "--type", "float"]
    assert main([*argv, "--check", "--seconds", "1"]) == 0
    captured = capsys.readouterr()
    why = export_c.float_refusal("sliding_mode", {"discretization": "implicit"})
    assert (
        "not exported: sm_implicit: sliding_mode (discretization implicit) cannot be exported "
        f"in float: {why.reason}; export --type double"
    ) in captured.err
    assert "not exported: matern_smoother (matern_smoother)" in captured.err
    assert captured.out.count(" ok") == 2
    assert sorted(p.name for p in out.glob("*.h")) == ["backward.h", "wiener_fir.h"]


@pytest.mark.parametrize("refused", export_c.FLOAT_REFUSED, ids=lambda r: r.label)
def test_float_refuses_what_it_cannot_hold_by_name_and_why(tmp_path, capsys, refused):
    """Each variant of the table: `--type float` exits 2 naming it with its reason and
    the measured figure, and writes nothing; `--type double` writes it."""
    params = [f"{k}={v[-1]}" for k, v in refused.where.items()]
    argv = ["export", "c", refused.method, *params, "--h", "0.001", "--type", "float"]
    assert main([*argv, "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert f"{refused.label} cannot be exported in float: {refused.reason}" in err
    assert re.search(r"\d\.\de-\d of (the|its) range over 20 s", refused.reason)
    assert not (tmp_path / "c").exists()
    argv[-1] = "double"
    assert main([*argv, "--out", str(tmp_path / "d"), "--seconds", "0.5"]) == 0


def test_the_manual_names_what_float_refuses():
    """service/README.md's export section says which variants float refuses (the table's
    labels) and the bench's table there marks them not offered."""
    readme = (Path(__file__).parents[1] / "service" / "README.md").read_text()
    section = readme[readme.index("## Export to a controller") :]
    section = section[: section.index("\n## ", 1)]
    words = " ".join(section.split())  # a label may wrap
    for r in export_c.FLOAT_REFUSED:
        assert f"`{r.label}`" in words, r.label
    not_offered = [
        label
        for label, m, p in bench_export.VARIANTS
        if export_c.float_refusal(m, export_c.resolved(m, H, p))
    ]
    assert len(not_offered) == 3
    for label in not_offered:
        assert f"| {label} | float | - | - | - | - | - | not offered |" in section


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["nobody", "--h", "0.001"], "unknown method 'nobody'"),
        (["backward", "Q=1", "--h", "0.001"], "unknown parameter 'Q' for method 'backward'"),
        (["backward", "H_samples=0", "--h", "0.001"], "H_samples out of range"),
        (["matern_smoother", "--h", "0.001"], "'matern_smoother' cannot be exported to C"),
        (["backward", "--h", "0.001", "--name", "2x"], "--name '2x' must be a C identifier"),
        (["--tuned", "TUNED", "--h", "0.005"], "was tuned at h = 0.001 s, not --h 0.005 s"),
        (["--tuned", "missing.toml"], "no such file"),
    ],
)
def test_bad_requests_are_refused_by_name(tmp_path, capsys, argv, message):
    tuned = tmp_path / "tuned.toml"
    tuned.write_text(TUNED)
    argv = [
        str(tuned) if a == "TUNED" else str(tmp_path / a) if a.endswith(".toml") else a
        for a in argv
    ]
    assert main(["export", "c", *argv, "--out", str(tmp_path / "c")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_a_method_without_an_exporter_is_named():
    assert export_c.refusal("matern_smoother")
    assert set(export_c.exportable_methods()) | {"matern_smoother"} == set(estimators.METHODS)
    with pytest.raises(ValueError, match="unknown method"):
        export_c.refusal("nobody")
