"""Causal FIR filtering of a sample stream by a few kernels at once.

Compiled loops for blocks of a few samples (a live rig's messages), the direct
sliding-window matrix product for medium blocks, FFT overlap-save for long ones; the
three agree to ~1e-15 of the output's scale (their sums run in different orders). A
window that holds any non-finite sample gives NaN, so a NaN leaves the output once it
leaves the window.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.fft as sfft
from numpy.lib.stride_tricks import as_strided, sliding_window_view

_DIRECT_MAX_WORK = 1 << 17  # samples * taps below which the direct product is used
_LOOP_MAX_SAMPLES = 32  # blocks up to this many samples are filtered by compiled loops


@numba.njit(cache=True)
def _direct_loops(ext, kernels, out):  # pragma: no cover - compiled
    """``out[j, t, c] = sum_i kernels[j, i] ext[t + m - 1 - i, c]``, NaN where the window
    holds a non-finite sample: a short block without array set-up (a 1-sample block is
    ~30x cheaper than the matrix product's views)."""
    k, m = kernels.shape
    for t in range(out.shape[1]):
        for ch in range(ext.shape[1]):
            bad = False
            for i in range(m):
                if not math.isfinite(ext[t + m - 1 - i, ch]):
                    bad = True
                    break
            for j in range(k):
                if bad:
                    out[j, t, ch] = np.nan
                    continue
                acc = 0.0
                for i in range(m):
                    acc += kernels[j, i] * ext[t + m - 1 - i, ch]
                out[j, t, ch] = acc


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
    if n <= _LOOP_MAX_SAMPLES:
        out = np.empty((k, n, c))
        _direct_loops(np.ascontiguousarray(ext), np.ascontiguousarray(kernels), out)
        return _warm(out, warmup)
    any_bad = not np.isfinite(ext).all()
    if any_bad:
        bad = ~np.isfinite(ext)
        clean = np.where(bad, 0.0, ext)
    else:
        clean = ext
    if n * m <= _DIRECT_MAX_WORK:
        # per channel, one (n, m) x (m, k) product (not n products of one row each; and
        # the same sums for a channel whatever the others, as a batched product is not)
        taps = kernels[:, ::-1].T
        out = np.empty((k, n, c))
        for ch in range(c):
            col = np.ascontiguousarray(clean[:, ch])
            (s0,) = col.strides  # windows, oldest..newest, without a copy
            win = as_strided(col, (n, m), (s0, s0), writeable=False)
            out[:, :, ch] = (win @ taps).T
    else:
        out = _overlap_save(clean, kernels, n)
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
