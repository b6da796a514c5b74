"""Causal FIR filtering of a sample stream by a few kernels at once.

Compiled loops for blocks up to :data:`_DIRECT_MAX_WORK` samples times taps (a live
rig's messages, a worker's merged segments), FFT overlap-save for longer ones. The loops
sum every output in one order (the newest sample's tap first), whatever the block: a
stream cut into blocks within that bound is filtered bit for bit as in any other such
cut; the FFT agrees with them to ~1e-15 of the output's scale (its sums run in another
order). A window that holds any non-finite sample gives NaN, so a NaN leaves the output
once it leaves the window.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.fft as sfft
from numpy.lib.stride_tricks import sliding_window_view

_DIRECT_MAX_WORK = 1 << 17  # samples * taps up to which the compiled loops filter
_PER_OUTPUT_MAX = 4  # blocks up to this many samples: one output at a time (no set-up)


@numba.njit(cache=True)
def _direct_loops(ext, kernels, out):  # pragma: no cover - compiled
    """``out[j, t, c] = sum_i kernels[j, i] ext[t + m - 1 - i, c]``, summed from ``i = 0``
    up, NaN where the window holds a non-finite sample. A block of a few samples one
    output at a time; a longer one tap by tap over a channel's whole block (the inner
    loop runs over samples and vectorises), the same sums in the same order."""
    k, m = kernels.shape
    n = out.shape[1]
    rows = ext.shape[0]
    if n <= _PER_OUTPUT_MAX:
        for t in range(n):
            for ch in range(ext.shape[1]):
                for j in range(k):
                    acc = 0.0
                    for i in range(m):
                        acc += kernels[j, i] * ext[t + m - 1 - i, ch]
                    out[j, t, ch] = acc
    else:
        col = np.empty(rows)
        acc = np.empty(n)
        for ch in range(ext.shape[1]):
            for r in range(rows):
                col[r] = ext[r, ch]
            for j in range(k):
                acc[:] = 0.0
                for i in range(m):
                    w = kernels[j, i]
                    base = m - 1 - i
                    for t in range(n):
                        acc[t] += w * col[base + t]
                for t in range(n):
                    out[j, t, ch] = acc[t]
    for ch in range(ext.shape[1]):  # NaN where the window [t, t + m) holds a bad sample
        last_bad = -1
        for r in range(rows):
            if not math.isfinite(ext[r, ch]):
                last_bad = r
            t = r - (m - 1)
            if t >= 0 and last_bad >= t:
                for j in range(k):
                    out[j, t, ch] = np.nan


def fir_filter(ext: np.ndarray, kernels: np.ndarray, warmup: int | np.ndarray = 0) -> np.ndarray:
    """Filter ``ext`` (shape ``(m + n - 1, c)``, its first ``m - 1`` rows history) by
    ``kernels`` (shape ``(k, m)``, tap ``i`` multiplies the sample ``i`` steps back).

    Returns shape ``(k, n, c)``: ``out[j, t] = sum_i kernels[j, i] * ext[t + m - 1 - i]``;
    the first ``warmup`` rows (windows reaching back before the first sample; one count
    per channel, or one for all) are NaN. Each channel's output is bit for bit what
    filtering that channel alone gives.
    """
    k, m = kernels.shape
    n = ext.shape[0] - (m - 1)
    c = ext.shape[1]
    if n <= 0:
        return np.empty((k, 0, c))
    if n * m <= _DIRECT_MAX_WORK:
        out = np.empty((k, n, c))
        _direct_loops(np.ascontiguousarray(ext), np.ascontiguousarray(kernels), out)
        return _warm(out, warmup)
    bad = ~np.isfinite(ext)
    any_bad = bad.any()
    out = _overlap_save(np.where(bad, 0.0, ext) if any_bad else ext, kernels, n)
    if any_bad:
        cs = np.concatenate((np.zeros((1, c), dtype=np.int64), np.cumsum(bad, axis=0)))
        hit = (cs[m:] - cs[:-m]) > 0  # (n, c): window [t, t + m) holds a bad sample
        out[:, hit] = np.nan
    return _warm(out, warmup)


def _warm(out: np.ndarray, warmup: int | np.ndarray) -> np.ndarray:
    """``out`` (``(k, n, c)``) with its first ``warmup`` rows NaN (per channel if an array)."""
    if np.ndim(warmup) == 0:
        out[:, : int(warmup)] = np.nan
    elif np.any(warmup):
        out[:, np.arange(out.shape[1])[:, None] < np.asarray(warmup)[None, :]] = np.nan
    return out


def _overlap_save(x: np.ndarray, kernels: np.ndarray, n: int) -> np.ndarray:
    k, m = kernels.shape
    c = x.shape[1]
    nfft = sfft.next_fast_len(max(8 * m, 512), real=True)
    step = nfft - (m - 1)
    nblocks = -(-n // step)
    padded = np.zeros((c, nblocks * step + m - 1))
    padded[:, : x.shape[0]] = x.T
    blocks = sliding_window_view(padded, nfft, axis=1)[:, ::step][:, :nblocks]  # (c, nb, nfft)
    spec = sfft.rfft(blocks, axis=-1, workers=-1)
    kspec = sfft.rfft(kernels, n=nfft, axis=-1)  # (k, nfft//2+1)
    out = np.empty((k, n, c))
    for j in range(k):  # one kernel at a time keeps the peak memory at one block spectrum
        yj = sfft.irfft(spec * kspec[j], n=nfft, axis=-1, workers=-1)[..., m - 1 :]
        out[j] = yj.reshape(c, nblocks * step)[:, :n].T
    return out
