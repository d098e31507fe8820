"""Compiled (numba) LSTM recurrences of the batch-1 engines: one call per history layer or rollout.

A rollout step of :mod:`oipp_learn.fast_models` is two float32 matrix-vector products (the
floor: ~1 MB of weights read from the L2 cache, ~12 us) and two LSTM cells; as numpy calls
the cells cost a dozen ufunc calls of ~0.5 us each. Here each recurrence is one compiled
loop: the products stay BLAS calls (``np.dot`` into preallocated buffers), and each cell is
one vectorised pass over its units (~0.6 us at H = 128).

Conventions (those of :mod:`oipp_learn.fast_models`):

- a cell's pre-activations are ``[o | i | f | g]`` (4H,), the o, i and f blocks halved, so
  that ``sigmoid(a) = (1 + tanh(a / 2)) / 2`` needs only ``tanh``;
- the hidden state is kept doubled, ``h~ = 2 h = (1 + tanh(a_o / 2)) tanh(c)``, and every
  weight that reads it is halved;
- ``c' = ((1 + t_i) g + (1 + t_f) c) / 2``, a product and a sum possibly fused into one
  multiply-add (one rounding fewer than numpy's cell).

``tanh`` is Cephes' ``tanhf`` (its ``expf`` inlined, the power of two made by an integer
shift) written as branch-free float32 arithmetic that the compiler vectorises: at most
1.34 ulp from the exact tanh over every float32 (1.33 at x = 0.628; numpy's own float32
tanh: 1.37 on a sample). Results equal the numpy and torch cells to float32 round-off.

Compilation: the kernels have explicit signatures (C-contiguous float32 arrays, int64,
float64), so they are compiled when this module is imported (:mod:`oipp_learn.fast_models`
imports it: a fast predictor's load, never a tick) and never again at a call; arguments of
other types raise ``TypeError``. The machine code is cached on disk (``cache=True``): in
``NUMBA_CACHE_DIR`` when set, else next to this file (``__pycache__``), else, where the
package directory is read-only, in numba's user-wide cache (``~/.cache/numba``). The first
import compiles (~3.5 s on one core), later ones load the cache (~0.2 s). Where no cache
directory is writable at all, the kernels are compiled in memory at every import, with a
warning.
"""

from __future__ import annotations

import warnings

import numba
import numpy as np

F32 = np.float32
_ONE, _TWO, _HALF = F32(1.0), F32(2.0), F32(0.5)
_CLAMP = F32(9.5)
"""|x| above which tanh(x) rounds to +-1 in float32 (tanh(9.5) = 1 - 1.1e-8)."""
_SMALL = F32(0.625)
"""Below: the odd polynomial; at or above: ``1 - 2 / (exp(2|x|) + 1)``."""
_LOG2E, _LN2_HI, _LN2_LO = F32(1.44269504088896341), F32(0.693359375), F32(-2.12194440e-4)
_E0, _E1, _E2, _E3, _E4, _E5 = (F32(c) for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3,
                                                 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1))
_T0, _T1, _T2, _T3, _T4 = (F32(c) for c in (-5.70498872745e-3, 2.06390887954e-2, -5.37397155531e-2,
                                            1.33314422036e-1, -3.33332819422e-1))

_OPTIONS = dict(error_model="numpy", nogil=True, fastmath={"contract"})
"""numpy's error model: no division-by-zero branches, which would stop vectorisation;
``contract``: ``a * b + c`` may be one fused multiply-add (one rounding instead of two: 1.6x
faster cells); every other operation is IEEE float32 as written."""

_SEQUENCE = "void(float32[:, ::1], float32[:, ::1], int64, float32[:, ::1], float32[::1], float32[::1])"
_LOOP = ("int64(float32[::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], "
         "float32[:, ::1], int64, float64)")
_FEEDBACK = ("int64(float32[::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], float32[:, ::1], "
             "float32[:, ::1], float32[:, ::1], int64, float64)")


def _njit(*signature: str):
    """``numba.njit`` with :data:`_OPTIONS`, its machine code cached on disk where a cache directory is writable."""
    def wrap(fn):
        try:
            return numba.njit(*signature, cache=True, **_OPTIONS)(fn)
        except RuntimeError:  # no writable cache directory at all: compile in memory, at every import
            warnings.warn("numba finds no writable cache directory: the LSTM kernels are compiled at every import; "
                          "set NUMBA_CACHE_DIR to a writable directory", stacklevel=1)
            return numba.njit(*signature, **_OPTIONS)(fn)
    return wrap


@_njit()
def _tanh(x):
    """tanh of a float32 ``x`` (float32)."""
    a = min(abs(x), _CLAMP)
    w = a + a
    n = np.int32(w * _LOG2E + _HALF)  # round(w / ln 2): w >= 0, so truncation is floor
    fn = F32(n)
    r = w - fn * _LN2_HI - fn * _LN2_LO  # w = n ln 2 + r, |r| <= ln 2 / 2
    e = (((((_E0 * r + _E1) * r + _E2) * r + _E3) * r + _E4) * r + _E5) * (r * r) + r + _ONE  # exp(r)
    big = _ONE - _TWO / (e * F32(np.int32(1) << n) + _ONE)  # 1 - 2 / (exp(2a) + 1)
    z = x * x
    small = ((((_T0 * z + _T1) * z + _T2) * z + _T3) * z + _T4) * z * x + x
    return small if a < _SMALL else (big if x >= 0 else -big)


@_njit()
def _cell(gates, c, h):
    """One LSTM cell from its pre-activations ``gates (4H,)``: state ``c (H,)`` updated in place, doubled
    hidden state into ``h (H,)`` (three distinct buffers: then the loop is vectorised)."""
    H = h.size
    for k in range(H):
        o = _ONE + _tanh(gates[k])  # 2 sigmoid(a_o)
        i = _ONE + _tanh(gates[H + k])
        f = _ONE + _tanh(gates[2 * H + k])
        cn = (i * _tanh(gates[3 * H + k]) + f * c[k]) * _HALF
        c[k] = cn
        h[k] = o * _tanh(cn)


@_njit(_SEQUENCE)
def sequence(rows, out, col, w_hh, tmp, c):
    """One LSTM layer over L samples from the zero state, in place.

    Parameters
    ----------
    rows : (L, lead + 4H) float32
        Row k: ``[lead | pre-activations of sample k]``, the input projection ``W_ih x_k + b``
        on entry; the recurrent term is added in place.
    out : (L, >= col + H) float32
        h~_k is written into ``out[k, col : col + H]``.
    col : int
        First column of h~ in ``out``.
    w_hh : (H, lead + 4H) float32
        ``W_hh^T`` for the doubled state (halved), with ``lead`` leading columns that are ignored.
    tmp : (lead + 4H,) float32
        Scratch for the recurrent product.
    c : (H,) float32
        Cell state: the last sample's on return.
    """
    H = w_hh.shape[0]
    g0 = w_hh.shape[1] - 4 * H
    c[:] = 0.0
    for k in range(out.shape[0]):
        gates = rows[k, g0:]
        if k > 0:  # h~_{-1} = 0: no recurrent term for the first sample
            np.dot(out[k - 1, col : col + H], w_hh, tmp)
            for j in range(4 * H):
                gates[j] += tmp[g0 + j]
        _cell(gates, c, out[k, col : col + H])


@_njit(_LOOP)
def decoded_input_loop(u, w0, w1, dec, rows, gates, c, steps, zlim):
    """OIPP-NAE future loop (layer 0 reads the previous top state); returns the states made.

    Parameters
    ----------
    u : (2H + 1,) float32
        ``[h~top; 1; h~0]``, the input of both layers, updated in place (h~top, h~0 after the
        history pass on entry).
    w0 : (2H + 1, d + 4H) float32
        Layer 0 on ``u``, its first d columns the decoder of h~top (zero on h~0).
    w1 : (2H + 1, 4H) float32
        Layer 1 on ``u``.
    dec : (H + 1, d) float32
        The decoder on ``[h~top; 1]``: normalised state in columns 0-8.
    rows : (>= steps, d) float32
        Row n: ``z_n``, the normalised state n + 1 of the path (columns 0-8), written for every
        state made.
    gates : (2, d + 4H) float32
        Scratch: ``[z | pre-activations]`` of layer 0's product, the pre-activations of
        layer 1 (first 4H entries).
    c : (2, H) float32
        Cell states of layers 0 and 1, those of the history pass on entry; updated in place.
    steps : int
        Longest rollout, steps (>= 1).
    zlim : float
        Normalised height: the loop stops after the first state with ``z_n[2] <= zlim``
        (-inf: never).
    """
    H = w1.shape[1] // 4
    d = w0.shape[1] - 4 * H
    g0, g1 = gates[0], gates[1, : 4 * H]
    for n in range(steps - 1):
        np.dot(u, w0, g0)  # z_n = D(h~top) and layer 0's pre-activations
        rows[n] = g0[:d]
        if g0[2] <= zlim:
            return n + 1
        _cell(g0[d:], c[0], u[H + 1 :])
        np.dot(u, w1, g1)
        _cell(g1, c[1], u[:H])
    np.dot(u[: H + 1], dec, rows[steps - 1])
    return steps


@_njit(_FEEDBACK)
def feedback_loop(u, w0, w1, dec, enc, rows, gates, c, steps, zlim):
    """NAE future loop (layer 0 reads ``e = tanh(W_e s_hat + b_e)`` of the last decoded state); returns the states made.

    Parameters
    ----------
    u : (3H + 2,) float32
        ``[h~top; 1; h~0; e; 1]``, updated in place (h~top, h~0 after the history pass on
        entry): layer 1 reads ``[h~top; 1; h~0]``, layer 0 ``[h~0; e; 1]``, the decoder
        ``[h~top; 1]``.
    w0, w1 : (2H + 1, 4H) float32
        Layer 0 and layer 1 on their parts of ``u``.
    dec : (H + 1, d) float32
        The decoder: normalised state in columns 0-8, 1 in column 9.
    enc : (10, H) float32
        The encoder ``[W_e | b_e]^T`` on ``[z | 1]``.
    rows : (>= steps, d) float32
        Row n: ``[z_n | 1 | ...]``, written for every state made.
    gates : (2, 4H) float32
        Scratch for the pre-activations of layers 0 and 1.
    c : (2, H) float32
        Cell states of layers 0 and 1, those of the history pass on entry; updated in place.
    steps : int
        Longest rollout, steps (>= 1).
    zlim : float
        Normalised height: the loop stops after the first state with ``z_n[2] <= zlim``
        (-inf: never).
    """
    H = w1.shape[1] // 4
    m = enc.shape[0]
    e = u[2 * H + 1 : 3 * H + 1]
    np.dot(u[: H + 1], dec, rows[0])
    for n in range(1, steps):
        if rows[n - 1, 2] <= zlim:
            return n
        np.dot(rows[n - 1, :m], enc, e)
        for k in range(H):
            e[k] = _tanh(e[k])
        np.dot(u[H + 1 :], w0, gates[0])
        _cell(gates[0], c[0], u[H + 1 : 2 * H + 1])
        np.dot(u[: 2 * H + 1], w1, gates[1])
        _cell(gates[1], c[1], u[:H])
        np.dot(u[: H + 1], dec, rows[n])
    return steps
