"""Writing an export to a folder, and building its check programs with the system C
compiler (one ``cc`` run for many methods: each check's ``main`` renamed, one driver)."""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from . import Exported, golden

#: how the bench and the tests compile: C99, optimised, every warning an error
CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror")
STRICT_CFLAGS = (*CFLAGS, "-pedantic")
DEFAULT_SECONDS = 2.0  # s of each golden recording (longer where the warm-up needs it)


@dataclass(frozen=True)
class Written:
    """The files of one exported method."""

    exported: Exported
    header: Path
    source: Path
    check: Path
    vectors: tuple[Path, ...]


def write(exp: Exported, out: Path, seconds: float = DEFAULT_SECONDS) -> Written:
    """``NAME.h``, ``NAME.c``, ``NAME_check.c`` and the golden vectors in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    name = exp.name
    header, source = out / f"{name}.h", out / f"{name}.c"
    header.write_text(exp.header)
    source.write_text(exp.source)
    check = out / f"{name}_check.c"
    check.write_text(golden.check_program(name, exp.ctype.tolerance))
    span = golden.seconds_for(exp.estimator, exp.h, seconds)
    title = f"{name}: {exp.method} {_params_line(exp)}, h = {exp.h:g} s"
    vectors = []
    for suffix, make in (("", golden.uniform_vectors), ("_dt", golden.dt_vectors)):
        v = make(exp.estimator, exp.h, span)
        path = out / f"{name}_vectors{suffix}.txt"
        path.write_text(v.text(f"{title}; the library's estimates ({v.mode})"))
        vectors.append(path)
    return Written(exp, header, source, check, tuple(vectors))


def _params_line(exp: Exported) -> str:
    from estimators.params import short_text

    return short_text({k: v for k, v in exp.params.items() if k != "h"})


def compiler() -> str:
    """The system C compiler (``cc``); ValueError when there is none."""
    cc = shutil.which("cc")
    if cc is None:
        raise ValueError("no C compiler: `cc` is not on PATH (Debian: apt-get install gcc)")
    return cc


def build_checks(written: list[Written], out: Path, flags=CFLAGS) -> Path:
    """One program running every check: ``PROGRAM NAME [VECTORS ...] [--time]``. One
    ``cc`` run; RuntimeError with the compiler's output on any warning or error."""
    names = [w.exported.name for w in written]
    driver = out / "checks_main.c"
    decls = "".join(f"int check_{n}(int argc, char **argv);\n" for n in names)
    cases = "".join(
        f'    if (strcmp(argv[1], "{n}") == 0) {{\n'
        f"        return check_{n}(argc - 1, argv + 1);\n    }}\n"
        for n in names
    )
    driver.write_text(
        "#include <stdio.h>\n#include <string.h>\n\n"
        + decls
        + "\nint main(int argc, char **argv)\n{\n"
        + '    if (argc < 2) {\n        fprintf(stderr, "usage: checks NAME [VECTORS ...]\\n");\n'
        + "        return 2;\n    }\n"
        + cases
        + '    fprintf(stderr, "checks: no method %s\\n", argv[1]);\n    return 2;\n}\n'
    )
    program = out / "checks"
    cmd = [compiler(), *flags, "-I", str(out)]
    cmd += [f"-D{n}_CHECK_MAIN=check_{n}" for n in names]
    for w in written:
        cmd += [str(w.source), str(w.check)]
    cmd += [str(driver), "-lm", "-o", str(program)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode or proc.stderr.strip():
        raise RuntimeError(f"{' '.join(cmd[:6])} ...: {proc.stderr.strip() or proc.returncode}")
    return program


_RESULT = re.compile(
    r"result max_rel_diff (\S+) tolerance (\S+) state_bytes (\d+) ns_per_sample (\S+) (ok|FAIL)"
)


@dataclass(frozen=True)
class CheckResult:
    """What a check program printed: the largest difference relative to the range, the
    state's ``sizeof``, the time per sample (ns; None when not timed) and its verdict."""

    name: str
    max_rel_diff: float
    state_bytes: int
    ns_per_sample: float | None
    ok: bool
    returncode: int
    output: str


def run_check(program: Path, w: Written, timing: bool = False) -> CheckResult:
    """Run ``w``'s check in ``program`` on its vectors."""
    cmd = [str(program), w.exported.name, *map(str, w.vectors)] + (["--time"] if timing else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    m = _RESULT.search(proc.stdout)
    if m is None:
        raise RuntimeError(f"{w.exported.name}: no result line: {proc.stdout}{proc.stderr}")
    ns = float(m.group(4))
    return CheckResult(
        w.exported.name,
        float(m.group(1)),
        int(m.group(3)),
        ns if ns >= 0 else None,
        m.group(5) == "ok",
        proc.returncode,
        proc.stdout,
    )
