"""Golden vectors: a simulated rig's positions and the library's estimates of them, as
text the check program reads with plain stdio.

Two recordings of the default rig (``plant.sources.SimulatedRig``):

* ``uniform``: a perfect clock (``NAME_step``), in two halves with ``reset`` between
  them: the second half is a fresh library estimator's (so the warm-up is checked twice
  and ``NAME_reset`` is checked to give a fresh estimator);
* ``dt``: a free-running DAQ (jitter, lost samples, pauses longer than ten periods:
  ``NAME_step_dt`` on ``t_k - t_(k-1)``), the library stepping on the samples' times.

File layout (one item a line; ``#`` starts a comment)::

    mode uniform|dt
    range RP RV RA      (each output's range over the library's finite estimates)
    t y position velocity acceleration
    ...
    reset
    ...
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

RIG_SEED = 0
JITTER = 0.3  # the dt recording's steps: h (1 + F u), u uniform in [-1, 1]
DROP = 0.01  # its lost samples
PAUSE_EVERY = 0.7  # s of running time between its pauses (mean) ...
PAUSE_LENGTH = 0.05  # ... each this long: a restart for every method at h = 1 ms


class Mode(StrEnum):
    """Which step function a vector file checks."""

    UNIFORM = "uniform"  # NAME_step, samples h apart
    DT = "dt"  # NAME_step_dt, on the samples' times


@dataclass(frozen=True)
class Recording:
    """A rig's samples: times (s) and positions (m)."""

    t: np.ndarray
    y: np.ndarray


@functools.lru_cache(maxsize=8)
def rig_recording(h: float, seconds: float, free_running: bool) -> Recording:
    """``seconds`` of the default simulated rig sampled every ``h`` (a perfect clock), or
    through a free-running DAQ with jitter, lost samples and pauses."""
    from plant.params import DaqParams
    from plant.sources import SimulatedRig

    daq = (
        DaqParams(jitter=JITTER, drop=DROP, pause_every=PAUSE_EVERY, pause_length=PAUSE_LENGTH)
        if free_running
        else DaqParams()
    )
    rig = SimulatedRig(h=h, duration=seconds, seed=RIG_SEED, daq=daq)
    parts = [b for batches in rig.batches(max(1, round(1.0 / h))) for b in batches]
    t = np.concatenate([b.t for b in parts])
    y = np.concatenate([b.y for b in parts])
    return Recording(t, y)


@dataclass(frozen=True)
class Vectors:
    """One vector file's content: samples, the library's estimates, where it resets."""

    mode: Mode
    t: np.ndarray
    y: np.ndarray
    estimates: np.ndarray  # (n, 3): position, velocity, acceleration
    resets: tuple[int, ...] = ()  # a reset before these samples

    @property
    def ranges(self) -> np.ndarray:
        """Each output's range over the finite estimates (1 where there are none)."""
        out = np.ones(3)
        for i in range(3):
            col = self.estimates[:, i]
            col = col[np.isfinite(col)]
            if col.size and np.ptp(col) > 0:
                out[i] = np.ptp(col)
        return out

    def text(self, title: str) -> str:
        ranges = " ".join(repr(float(r)) for r in self.ranges)
        lines = [f"# {title}", f"mode {self.mode}", f"range {ranges}"]
        lines.append("# t y position velocity acceleration")
        resets = set(self.resets)
        for k in range(len(self.y)):
            if k in resets:
                lines.append("reset")
            row = (self.t[k], self.y[k], *self.estimates[k])
            lines.append(" ".join(repr(float(x)) for x in row))
        return "\n".join(lines) + "\n"


def _estimates(est, y: np.ndarray, t: np.ndarray | None) -> np.ndarray:
    out = est.update(y, t)
    return np.column_stack((out.position, out.velocity, out.acceleration))


def warmup_samples(make) -> int:
    """How many samples a fresh estimator (``make()``) gives NaN for on a constant signal,
    in the outputs it ever estimates (up to 10^6 samples)."""
    n = 1024
    while True:
        est = _estimates(make(), np.zeros(n), None)
        finite = np.isfinite(est)
        cols = finite.any(axis=0)
        if cols.any() and finite[-1, cols].all():
            return int(max(np.argmax(finite[:, c]) for c in np.flatnonzero(cols)))
        if n >= 1_000_000:
            return n
        n *= 4


def uniform_vectors(make, h: float, seconds: float) -> Vectors:
    """The perfect clock's recording, the library fresh on each half."""
    rec = rig_recording(h, seconds, False)
    half = len(rec.y) // 2
    first = _estimates(make(), rec.y[:half], None)
    second = _estimates(make(), rec.y[half:], None)
    return Vectors(Mode.UNIFORM, rec.t, rec.y, np.vstack((first, second)), (half,))


def dt_vectors(make, h: float, seconds: float) -> Vectors:
    """The free-running DAQ's recording, the library on the samples' times."""
    rec = rig_recording(h, seconds, True)
    return Vectors(Mode.DT, rec.t, rec.y, _estimates(make(), rec.y, rec.t))


def seconds_for(make, h: float, least: float) -> float:
    """A recording long enough that each half is at least ``least`` s and warms the
    method up with as much again to spare."""
    return max(least, 2.0 * (2 * warmup_samples(make) * h + 0.5))


CHECK_PROGRAM = r"""/*
 * The golden check of @NAME@: runs the vectors `derivscope export c` wrote (a rig
 * recording's positions and the library's estimates) through the exported code, in two
 * instances at once (the second @LAG@ samples behind the first), and prints the largest
 * difference relative to each output's range. Exits 1 beyond the tolerance.
 *
 *   cc -std=c99 -O2 @NAME@.c @NAME@_check.c -lm -o @NAME@_check
 *   ./@NAME@_check [VECTORS ...] [--tolerance X] [--time]
 *
 * (default vectors: @NAME@_vectors.txt @NAME@_vectors_dt.txt; default tolerance: @TOL@,
 * this type's; --time also measures the time per sample of @NAME@_step.)
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "@NAME@.h"

#ifndef @NAME@_CHECK_MAIN
#define @NAME@_CHECK_MAIN main
#endif

typedef struct {
    int reset;
    double t, y, lib[3];
} line_t;

typedef struct {
    line_t *lines;
    long n;
    int dt_mode;
    double range[3];
} vectors_t;

static int read_vectors(const char *path, vectors_t *v)
{
    char buf[512];
    long cap = 0;
    FILE *f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "@NAME@_check: cannot open %s\n", path);
        return 0;
    }
    v->lines = NULL;
    v->n = 0;
    v->dt_mode = 0;
    v->range[0] = v->range[1] = v->range[2] = 1.0;
    while (fgets(buf, sizeof buf, f)) {
        line_t ln;
        if (buf[0] == '#' || buf[0] == '\n') {
            continue;
        }
        if (strncmp(buf, "mode ", 5) == 0) {
            v->dt_mode = strncmp(buf + 5, "dt", 2) == 0;
            continue;
        }
        if (strncmp(buf, "range ", 6) == 0) {
            if (sscanf(buf + 6, "%lf %lf %lf", &v->range[0], &v->range[1], &v->range[2]) != 3) {
                fprintf(stderr, "@NAME@_check: %s: bad range line\n", path);
                fclose(f);
                return 0;
            }
            continue;
        }
        memset(&ln, 0, sizeof ln);
        if (strncmp(buf, "reset", 5) == 0) {
            ln.reset = 1;
        } else if (sscanf(buf, "%lf %lf %lf %lf %lf", &ln.t, &ln.y, &ln.lib[0], &ln.lib[1],
                          &ln.lib[2]) != 5) {
            fprintf(stderr, "@NAME@_check: %s: bad line: %s", path, buf);
            fclose(f);
            return 0;
        }
        if (v->n == cap) {
            line_t *grown;
            cap = cap ? 2 * cap : 4096;
            grown = (line_t *)realloc(v->lines, (size_t)cap * sizeof(line_t));
            if (!grown) {
                fprintf(stderr, "@NAME@_check: out of memory\n");
                fclose(f);
                return 0;
            }
            v->lines = grown;
        }
        v->lines[v->n++] = ln;
    }
    fclose(f);
    return 1;
}

typedef struct {
    @NAME@_state s;
    double t_last;
    double worst[3];
    long mismatched; /* NaN on one side only */
    long flag_errors; /* a flag that does not say which outputs are NaN */
} run_t;

static void feed(run_t *r, const line_t *ln, int dt_mode)
{
    @NAME@_estimate e;
    double got[3];
    int flags, i, expect = 0;
    if (ln->reset) {
        @NAME@_reset(&r->s);
        return;
    }
    if (dt_mode) {
        flags = @NAME@_step_dt(&r->s, (@NAME@_real)ln->y, (@NAME@_real)(ln->t - r->t_last), &e);
    } else {
        flags = @NAME@_step(&r->s, (@NAME@_real)ln->y, &e);
    }
    r->t_last = ln->t;
    got[0] = e.position;
    got[1] = e.velocity;
    got[2] = e.acceleration;
    for (i = 0; i < 3; ++i) {
        if (isnan(got[i])) {
            expect |= 1 << i;
        }
        if (isnan(got[i]) != isnan(ln->lib[i])) {
            r->mismatched += 1;
        } else if (!isnan(got[i])) {
            double d = fabs(got[i] - ln->lib[i]);
            if (!(d <= r->worst[i])) {
                r->worst[i] = d;
            }
        }
    }
    if (flags != expect) {
        r->flag_errors += 1;
    }
}

#define LAG @LAG@

/* both instances over the file, the second LAG lines behind; the worst relative error */
static double check(const char *path, const vectors_t *v)
{
    run_t a, b;
    long k;
    int i;
    double worst = 0.0, rel[3];
    memset(&a, 0, sizeof a);
    memset(&b, 0, sizeof b);
    @NAME@_init(&a.s);
    @NAME@_init(&b.s);
    for (k = 0; k < v->n + LAG; ++k) {
        if (k < v->n) {
            feed(&a, &v->lines[k], v->dt_mode);
        }
        if (k >= LAG) {
            feed(&b, &v->lines[k - LAG], v->dt_mode);
        }
    }
    for (i = 0; i < 3; ++i) {
        double w = a.worst[i] > b.worst[i] ? a.worst[i] : b.worst[i];
        rel[i] = w / v->range[i];
        if (rel[i] > worst) {
            worst = rel[i];
        }
    }
    printf("@NAME@: %s: %ld lines (%s), largest difference / range: position %.3e, "
           "velocity %.3e, acceleration %.3e; NaN on one side only: %ld; wrong flags: %ld\n",
           path, v->n, v->dt_mode ? "step_dt" : "step", rel[0], rel[1], rel[2],
           a.mismatched + b.mismatched, a.flag_errors + b.flag_errors);
    if (a.mismatched + b.mismatched + a.flag_errors + b.flag_errors) {
        return INFINITY;
    }
    return worst;
}

/* ns per sample of @NAME@_step over the file's positions, repeated for at least 0.2 s */
static double time_per_sample(const vectors_t *v)
{
    @NAME@_state s;
    @NAME@_estimate e;
    volatile double sink = 0.0;
    long k, done = 0;
    clock_t start, now;
    @NAME@_init(&s);
    start = clock();
    do {
        for (k = 0; k < v->n; ++k) {
            if (!v->lines[k].reset) {
                @NAME@_step(&s, (@NAME@_real)v->lines[k].y, &e);
                sink += e.velocity;
                done += 1;
            }
        }
        now = clock();
    } while ((double)(now - start) < 0.2 * CLOCKS_PER_SEC);
    (void)sink;
    return 1e9 * (double)(now - start) / CLOCKS_PER_SEC / (double)done;
}

int @NAME@_CHECK_MAIN(int argc, char **argv)
{
    const char *defaults[] = {"@NAME@_vectors.txt", "@NAME@_vectors_dt.txt"};
    const char *paths[16];
    int npaths = 0, timing = 0, i, failed = 0;
    double tolerance = @TOL@, worst = 0.0, ns = -1.0;
    for (i = 1; i < argc; ++i) {
        if (strcmp(argv[i], "--tolerance") == 0 && i + 1 < argc) {
            tolerance = atof(argv[++i]);
        } else if (strcmp(argv[i], "--time") == 0) {
            timing = 1;
        } else if (npaths < 16) {
            paths[npaths++] = argv[i];
        }
    }
    if (npaths == 0) {
        paths[0] = defaults[0];
        paths[1] = defaults[1];
        npaths = 2;
    }
    for (i = 0; i < npaths; ++i) {
        vectors_t v;
        double w;
        if (!read_vectors(paths[i], &v)) {
            return 2;
        }
        w = check(paths[i], &v);
        if (w > worst) {
            worst = w;
        }
        if (timing && !v.dt_mode && ns < 0.0) {
            ns = time_per_sample(&v);
        }
        free(v.lines);
    }
    failed = !(worst <= tolerance);
    printf("@NAME@: result max_rel_diff %.6e tolerance %.1e state_bytes %lu "
           "ns_per_sample %.3f %s\n", worst, tolerance, (unsigned long)sizeof(@NAME@_state),
           ns, failed ? "FAIL" : "ok");
    return failed;
}
"""

TWO_INSTANCE_LAG = 7


def check_program(name: str, tolerance: float) -> str:
    """The C test program of ``name`` (stdio and stdlib: for the host or the target's
    test harness, not part of the exported method)."""
    return (
        CHECK_PROGRAM.replace("@NAME@", name)
        .replace("@TOL@", f"{tolerance:g}")
        .replace("@LAG@", str(TWO_INSTANCE_LAG))
    )
