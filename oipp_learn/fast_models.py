"""numpy engines of every learned model at batch 1: history pass, rollout, direct head.

The 120 Hz loop asks one prediction per tick. At batch 1 the torch models spend most of their
time in per-call overhead (module calls, small-tensor dispatch), so these engines run the
*same equations on the model's own float32 weights* in numpy, with preallocated buffers and
as few calls per step as the arithmetic allows; the LSTM recurrences (history pass and
rollout) are compiled loops (:mod:`oipp_learn.fused_lstm`). Results equal the torch model's
to float32 round-off: only the order of sums and the form of a few expressions differ (the
sigmoid through tanh, the drag and lift as one matrix, factors folded into weights).

- :class:`FastNAE`: heads ``"oipp-nae"`` (LSTM, FC or Transformer encoder) and ``"nae"``
  (FC encoder, the re-encoded prediction fed back), :meth:`~FastNAE.rollout` as
  :meth:`ImpactNet.rollout`;
- :class:`FastResidual`: head ``"residual"`` (physics prior plus learned acceleration);
- :class:`FastDirect`: DPE-type heads, :meth:`~FastDirect.direct` as :meth:`ImpactNet.direct`;
- :func:`fast_engine` picks one by the model's head.

LSTM cells (encoder, core, every step)
--------------------------------------
- Gate rows are reordered from torch's (i, f, g, o) to (o, i, f, g) and the o, i, f rows
  halved, so that one ``tanh`` covers all four gates: ``sigmoid(a) = (1 + tanh(a / 2)) / 2``.
- The hidden state is kept doubled, ``h~ = 2 h = (1 + tanh(a_o / 2)) tanh(c)``, and every
  weight that reads it is halved: both factors are powers of two, so the products are the
  same floats as with ``h`` (no extra rounding).
- The recurrences are compiled loops (:mod:`oipp_learn.fused_lstm`, numba): each cell is one
  fused pass over its units, ``c' = ([1 + t_i] g + [1 + t_f] c) / 2``, and the products stay
  BLAS calls into preallocated rows.
- History pass (layer by layer): the input projection of all L samples of a layer (bias
  included through a column of ones) is one matrix product written into per-sample rows;
  one compiled call then runs the recurrence, adding ``W_hh h~`` to each row.
- Future steps: both core layers read one buffer ``u = [h~top; 1; h~0]`` through
  ``[W | b]`` matrices, and each layer writes its new state straight into ``u`` (no copies).
  For OIPP-NAE-type heads the decoder of the previous top state rides along as 16 extra
  columns of layer 0's product (one product for both). A step is then two matrix-vector
  products (about 1 MB of weights at H = 128, read from the L2 cache: the floor of a step)
  and two fused cells; the whole rollout is one compiled call, which keeps only the decoded
  states per step (the gates live in one scratch row: a smaller working set).
- The history pass of a NAE-type model reads its core weights from the future loop's
  matrices (views, no second copy), and all arrays live in 64-byte aligned blocks backed by
  huge pages where the system has them (:class:`_Arena`): the working set of a prediction
  stays within one core's L2 cache.

Other parts
-----------
- FC and Transformer encoders run over the whole history in a few matrix products (the
  Transformer layer as torch's ``norm_first`` encoder layer: pre-norm causal self-attention
  and ReLU feed-forward).
- The residual head repeats :meth:`ImpactNet._physics_rollout` step by step in float32:
  the MLP's history part ``W_e e + b`` is computed once per query, the drag and lift of the
  identified coefficients form one 3 x 3 matrix ``M`` (``M v = c x v - k_d v``), and one
  product gives ``a = g + b_2 + W_2 tanh(.) + |v| M v``; the semi-implicit Euler update is
  the torch one, operation by operation.
- Rollouts stop where torch stops: the plane test of the decoded height is torch's float32
  ``z * std + mean <= plane``, turned into an exact threshold on the normalised ``z``.

Engines keep per-instance scratch buffers: one instance must not be used from two threads
at once.
"""

from __future__ import annotations

import math

import numpy as np
from torch import nn

from oipp_est.types import DT, GRAVITY
from oipp_learn import fused_lstm
from oipp_learn.models import ImpactNet

F32 = np.float32
DT32 = np.array(DT, dtype=F32)
"""The step as a 0-d float32 array (torch multiplies by it in float32), s."""
DEC = 16
"""Columns reserved for a decoded state (9 used): keeps the fused products' widths multiples of 16."""


class _Arena:
    """Float32 arrays carved, 64-byte aligned, from blocks that start on a 2 MiB boundary.

    numpy asks the kernel for transparent huge pages on allocations of 4 MiB and more; a
    block's weights then lie in physically contiguous 2 MiB pages, which spread evenly over
    the cache sets (4 KiB pages scattered at random can leave some sets oversubscribed and
    evict weights that the next step reads again). Cache lines matter too: matrix rows that
    straddle two lines make the products up to 1.5x slower. Pages of a block that no array
    uses are never touched and cost no memory. Without huge pages the arrays still work.
    """

    BLOCK = 4 << 20
    """Smallest block, bytes."""
    PAGE = 2 << 20
    """Alignment of a block's first array, bytes."""

    def __init__(self) -> None:
        self._block = np.empty(0, dtype=F32)
        self._pos = 0

    def array(self, shape: tuple[int, ...], fill: float = 0.0) -> np.ndarray:
        """A new C-contiguous array of ``shape`` filled with ``fill``."""
        n = int(np.prod(shape))
        size = -(-n // 16) * 16  # whole 64-byte lines
        if self._pos + size > self._block.size:
            self._block = np.empty((max(self.BLOCK, 4 * size) + self.PAGE) // 4, dtype=F32)
            self._pos = (-self._block.ctypes.data % self.PAGE) // 4
        out = self._block[self._pos : self._pos + n].reshape(shape)
        self._pos += size
        out[...] = fill
        return out

    def copy(self, x: np.ndarray) -> np.ndarray:
        """A new C-contiguous array holding ``x``."""
        out = self.array(x.shape)
        out[...] = x
        return out


def _np(t) -> np.ndarray:
    """A float32 numpy copy of a tensor."""
    return t.detach().cpu().numpy().astype(F32)


def _gates(w: np.ndarray, hidden: int) -> np.ndarray:
    """Torch's gate blocks (i, f, g, o) of ``w (4H, ...)`` as (o, i, f, g), the o, i, f blocks halved."""
    H = hidden
    order = np.r_[3 * H : 4 * H, 0:H, H : 2 * H, 2 * H : 3 * H]
    scale = np.ones(4 * H, dtype=F32)
    scale[: 3 * H] = 0.5  # exact: sigmoid(a) = (1 + tanh(a / 2)) / 2
    return w[order] * scale.reshape((-1,) + (1,) * (w.ndim - 1))


def _lstm_layer(lstm: nn.LSTM, layer: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Layer ``layer`` of ``lstm``: ``w_ih (4H, in)``, ``w_hh (4H, H)``, ``b (4H,)``, gates as :func:`_gates`."""
    H = lstm.hidden_size
    w_ih = _gates(_np(getattr(lstm, f"weight_ih_l{layer}")), H)
    w_hh = _gates(_np(getattr(lstm, f"weight_hh_l{layer}")), H)
    b = _gates(_np(getattr(lstm, f"bias_ih_l{layer}")) + _np(getattr(lstm, f"bias_hh_l{layer}")), H)
    return w_ih, w_hh, b


class _Layer:
    """The weights of one LSTM layer as its history pass reads them (often views of the future loop's matrices).

    Attributes
    ----------
    w_in : (in + 1, 4H) float32
        Input projection with its bias row, first (``ones_first``) or last; rows scaled for the
        scale of the input (0.5 for a doubled state h~).
    ones_first : bool
        Whether the bias row (and so the input's column of ones) comes first.
    w_hh : (H, lead + 4H) float32, C-contiguous
        ``W_hh^T`` for the layer's own doubled state (already halved).
    lead : int
        Columns before the gates in ``w_in`` and ``w_hh`` (the decoder columns of a fused
        matrix: their outputs are computed and ignored).
    """

    def __init__(self, w_in: np.ndarray, ones_first: bool, w_hh: np.ndarray, lead: int = 0) -> None:
        self.w_in, self.ones_first, self.w_hh, self.lead = w_in, ones_first, w_hh, lead

    @classmethod
    def own(cls, lstm: nn.LSTM, layer: int, in_scale: float, arena: _Arena) -> _Layer:
        """Layer ``layer`` of ``lstm`` copied into ``arena`` (bias row last; ``in_scale`` as for ``w_in``)."""
        w_ih, w_hh, b = _lstm_layer(lstm, layer)
        return cls(arena.copy(np.vstack([in_scale * w_ih.T, b])), False, arena.copy(0.5 * w_hh.T))


class _Sequence:
    """One LSTM layer over a history of ``length`` samples from the zero state, on preallocated rows.

    Row k of ``rows`` is ``[lead | gates of sample k]`` (the input projection, then the
    recurrence adds ``W_hh h~_{k-1}`` in place: :func:`oipp_learn.fused_lstm.sequence`).
    ``out`` holds ``[1 | h~_k | 1]`` per sample (``h~`` on a cache line): the next layer's
    projection reads ``[1 | h~]`` or ``[h~ | 1]``, whichever order its bias row has.

    Parameters
    ----------
    layer : _Layer
    length : int
        History length L, samples.
    arena : _Arena
        Where the buffers live.
    """

    def __init__(self, layer: _Layer, length: int, arena: _Arena) -> None:
        H, lead = layer.w_hh.shape[0], layer.lead
        self.hidden = H
        self.w_in, self.input_ones_first = layer.w_in, layer.ones_first
        self.w_hh = layer.w_hh  # (H, lead + 4H), C-contiguous
        self.rows = arena.array((length, lead + 4 * H))  # row k: [lead | o i f g]
        self.out = arena.array((length, 16 + H + 16), 1.0)  # [. | 1 | h~_k | 1 | .]
        self.ones_first, self.ones_last = self.out[:, 15 : 16 + H], self.out[:, 16 : 17 + H]  # (L, H + 1) views
        self.tmp = arena.array((lead + 4 * H,))  # W_hh h~ of one sample
        self.c = arena.array((H,))  # cell state

    @property
    def h_last(self) -> np.ndarray:
        """h~ of the last sample (H,)."""
        return self.out[-1, 16 : 16 + self.hidden]

    @property
    def c_last(self) -> np.ndarray:
        """Cell state after the last sample (H,)."""
        return self.c

    def run(self, x: np.ndarray) -> _Sequence:
        """Run over inputs ``x (L, in + 1)`` (with their column of ones where ``w_in`` has its bias row)."""
        np.matmul(x, self.w_in, out=self.rows)  # (L, lead + 4H): W_ih x_k + b, all samples at once
        fused_lstm.sequence(self.rows, self.out, 16, self.w_hh, self.tmp, self.c)
        return self


class _Transformer:
    """The Transformer encoder (FC + tanh, positional encoding, ``norm_first`` causal layers) in numpy.

    Parameters
    ----------
    encoder : oipp_learn.models.Encoder
        An encoder of kind ``"transformer"``.
    arena : _Arena
        Where the weights live.
    """

    def __init__(self, encoder: nn.Module, arena: _Arena) -> None:
        self.fc = arena.copy(np.vstack([_np(encoder.fc.weight).T, _np(encoder.fc.bias)]))  # (9 + 1, H): [W | b]^T
        self.pe = _np(encoder.pos.pe)  # (max_len, H)
        self._masks: dict[int, np.ndarray] = {}
        self.layers = []
        for layer in encoder.tf.layers:
            if not layer.norm_first or layer.activation_relu_or_gelu != 1:
                raise ValueError("the numpy Transformer runs norm_first layers with a ReLU feed-forward")
            att = layer.self_attn
            self.layers.append(dict(
                heads=att.num_heads,
                ln1=(_np(layer.norm1.weight), _np(layer.norm1.bias), F32(layer.norm1.eps)),
                ln2=(_np(layer.norm2.weight), _np(layer.norm2.bias), F32(layer.norm2.eps)),
                w_in=arena.copy(_np(att.in_proj_weight).T), b_in=_np(att.in_proj_bias),  # (H, 3H), (3H,)
                w_out=arena.copy(_np(att.out_proj.weight).T), b_out=_np(att.out_proj.bias),  # (H, H)
                w_1=arena.copy(_np(layer.linear1.weight).T), b_1=_np(layer.linear1.bias),  # (H, ff)
                w_2=arena.copy(_np(layer.linear2.weight).T), b_2=_np(layer.linear2.bias),  # (ff, H)
            ))

    @staticmethod
    def _norm(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: np.float32) -> np.ndarray:
        """LayerNorm over the last axis of ``x (L, H)`` (biased variance, as torch)."""
        add, n = np.add.reduce, F32(x.shape[1])
        d = x - add(x, axis=1, keepdims=True) / n  # (L, H)
        var = add(d * d, axis=1, keepdims=True) / n  # (L, 1)
        d /= np.sqrt(var + eps)
        d *= w
        d += b
        return d

    def _mask(self, length: int) -> np.ndarray:
        """Additive causal mask ``(L, L)``: 0 on and below the diagonal, -inf above (sample i sees samples <= i)."""
        mask = self._masks.get(length)
        if mask is None:
            mask = self._masks[length] = np.triu(np.full((length, length), -np.inf, dtype=F32), 1)
        return mask

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Representations ``e (L, H)`` of normalised inputs ``x (L, 9 + 1)`` (last column ones)."""
        L = x.shape[0]
        e = x @ self.fc  # (L, H)
        np.tanh(e, e)
        e += self.pe[:L]
        mask = self._mask(L)
        for p in self.layers:
            nh = p["heads"]
            H = e.shape[1]
            hd = H // nh
            qkv = self._norm(e, *p["ln1"]) @ p["w_in"]  # (L, 3H)
            qkv += p["b_in"]
            q, k, v = (qkv[:, j * H : (j + 1) * H].reshape(L, nh, hd).transpose(1, 0, 2)  # (nh, L, hd)
                       for j in range(3))
            s = q @ k.transpose(0, 2, 1)  # (nh, L, L)
            s *= F32(1.0 / math.sqrt(hd))
            s += mask
            s -= np.maximum.reduce(s, axis=2, keepdims=True)
            np.exp(s, s)
            s /= np.add.reduce(s, axis=2, keepdims=True)
            att = (s @ v).transpose(1, 0, 2).reshape(L, H) @ p["w_out"]  # (L, H)
            att += p["b_out"]
            e = e + att
            ff = self._norm(e, *p["ln2"]) @ p["w_1"]  # (L, ff)
            ff += p["b_1"]
            np.maximum(ff, F32(0.0), out=ff)
            ff = ff @ p["w_2"]  # (L, H)
            ff += p["b_2"]
            e += ff
        return e


class _History:
    """Encoder and core LSTM over a raw history, on preallocated buffers per history length.

    Parameters
    ----------
    model : ImpactNet
        Its encoder's weights are copied here.
    arena : _Arena
        Where weights and buffers live.
    core : list of _Layer
        The core layers to run after the encoder (none for the residual head).
    embed_scale : float
        Factor applied to an FC or Transformer embedding before the core reads it (2 where
        the core's input rows are halved for a doubled state; an LSTM encoder's output is
        doubled already).
    """

    def __init__(self, model: ImpactNet, arena: _Arena, core: list[_Layer], embed_scale: float = 1.0) -> None:
        spec = model.spec
        self.hidden = spec.hidden
        self.mean, self.std = _np(model.state_mean), _np(model.state_std)
        self.kind = spec.encoder
        enc = model.encoder
        if self.kind == "lstm":
            self.enc = _Layer.own(enc.lstm, 0, 1.0, arena)
        elif self.kind == "fc":
            self.fc = arena.copy(np.vstack([_np(enc.fc.weight).T, _np(enc.fc.bias)]))  # (9 + 1, H): [W | b]^T
        else:
            self.tf = _Transformer(enc, arena)
        self.embed_scale = F32(embed_scale)
        self.core = core
        self.arena = arena
        self._buffers: dict[int, tuple] = {}

    def buffers(self, length: int) -> tuple[np.ndarray, _Sequence | np.ndarray, list[_Sequence]]:
        """The buffers of histories of ``length`` samples (made on first use).

        Returns
        -------
        x : (L, 10) float32
            Input rows ``[normalised state | 1]``.
        enc : _Sequence or (L, 16 + H + 16) float32
            The encoder's sequence (LSTM) or its output rows ``[. | 1 | e | 1 | .]``.
        core : list of _Sequence
            The core layers' sequences.
        """
        got = self._buffers.get(length)
        if got is None:
            arena = self.arena
            x = arena.array((length, 10), 1.0)
            if self.kind == "lstm":
                enc = _Sequence(self.enc, length, arena)
            else:
                enc = arena.array((length, 16 + self.hidden + 16), 1.0)
            got = self._buffers[length] = (x, enc, [_Sequence(layer, length, arena) for layer in self.core])
        return got

    def run(self, hist: np.ndarray) -> list[_Sequence | None]:
        """Encoder and core over a raw window-frame history ``hist (L, 9)``.

        Returns
        -------
        list
            The stages, encoder first (its :class:`_Sequence`, or None for an FC or
            Transformer encoder), then the core layers: outputs and final states lie in
            their buffers until the next call.
        """
        H = self.hidden
        x, enc, core = self.buffers(hist.shape[0])
        xs = x[:, :9]
        np.subtract(hist, self.mean, out=xs)
        np.divide(xs, self.std, out=xs)
        if self.kind == "lstm":
            stages: list = [enc.run(x)]
            first, last = enc.ones_first, enc.ones_last
        else:
            e = enc[:, 16 : 16 + H]
            if self.kind == "fc":
                np.matmul(x, self.fc, out=e)
                np.tanh(e, e)
            else:
                e[...] = self.tf(x)
            if self.embed_scale != 1:
                e *= self.embed_scale
            stages = [None]
            first, last = enc[:, 15 : 16 + H], enc[:, 16 : 17 + H]
        for seq in core:
            stages.append(seq.run(first if seq.input_ones_first else last))
            first, last = seq.ones_first, seq.ones_last
        return stages


class _Engine:
    """Shared part of the engines: the model's spec and normalisation, and their arena."""

    history: _History

    def __init__(self, model: ImpactNet) -> None:
        self.spec = model.spec
        self.hidden = model.spec.hidden
        self.mean, self.std = _np(model.state_mean), _np(model.state_std)
        self.arena = _Arena()

    def prepare(self, length: int, steps: int = 1) -> None:
        """Make the buffers of histories of ``length`` samples and rollouts of up to ``steps`` steps now,
        not on first use (a real-time loop then allocates nothing per tick)."""
        self.history.buffers(length)
        self._buffers(steps)

    def _buffers(self, steps: int) -> object:
        """The rollout buffers for ``steps`` steps (none for a direct head)."""
        return None


class FastNAE(_Engine):
    """The numpy engine of a NAE-type :class:`~oipp_learn.models.ImpactNet` (rollout through the core LSTM).

    The history pass reads the core weights from the future loop's matrices (views, not
    copies): one copy of the weights keeps the working set of a whole prediction within
    one CPU core's L2 cache. The future loop is one compiled call
    (:func:`oipp_learn.fused_lstm.decoded_input_loop`, :func:`~oipp_learn.fused_lstm.feedback_loop`).

    Parameters
    ----------
    model : ImpactNet
        A model with head ``"oipp-nae"`` (any encoder) or ``"nae"`` (FC encoder) and two
        core layers (weights are copied; later changes to the model are not seen).
    """

    def __init__(self, model: ImpactNet) -> None:
        spec = model.spec
        if spec.head not in ("oipp-nae", "nae") or spec.core_layers != 2 or (
                spec.head == "nae" and spec.encoder != "fc"):
            raise ValueError(
                f"FastNAE runs heads 'oipp-nae' and 'nae' (FC encoder) with 2 core layers; {spec.name!r} has "
                f"head {spec.head!r}, encoder {spec.encoder!r}, {spec.core_layers} core layers"
            )
        super().__init__(model)
        H, arena = self.hidden, self.arena
        self.feedback = spec.head == "nae"  # NAE: the next input is E(s_hat), not h
        (wi0, wh0, b0), (wi1, wh1, b1) = (_lstm_layer(model.core, layer) for layer in range(2))
        w_d, b_d = _np(model.decoder.weight), _np(model.decoder.bias)  # (9, H), (9,)
        # u = [h~top | 1 | h~0 | e | 1]: layer 1 (and OIPP-NAE's layer 0) read [h~top; 1; h~0],
        # the decoder [h~top; 1], NAE's layer 0 [h~0; e; 1]; h~top starts a cache line
        u = self.u = arena.array((3 * H + 2,))
        u[H] = u[3 * H + 1] = 1.0
        self.h_top, self.h0 = u[:H], u[H + 1 : 2 * H + 1]
        self.w1 = arena.copy(np.vstack([0.5 * wh1.T, b1, 0.5 * wi1.T]))  # (2H + 1, 4H) on [h~top; 1; h~0]
        dec = self.dec = arena.array((H + 1, DEC))  # on [h~top; 1] -> [z | 1 | 0...]
        dec[:H, :9], dec[H, :9], dec[H, 9] = 0.5 * w_d.T, b_d, 1.0  # column 9: the one the encoder's bias reads
        if self.feedback:
            fc = model.encoder.fc
            self.enc = arena.copy(np.vstack([_np(fc.weight).T, _np(fc.bias)]))  # (10, H): on [z | 1]
            self.w0 = arena.copy(np.vstack([0.5 * wh0.T, wi0.T, b0]))  # (2H + 1, 4H) on [h~0; e; 1]
            layer0 = _Layer(self.w0[H:], False, self.w0[:H])  # history: [W_ih0 | b0] on [e | 1]
            embed_scale = 1.0
        else:  # layer 0 on [h~top; 1; h~0], with the decoder of h~top in its first DEC columns
            w0 = self.w0 = arena.array((2 * H + 1, DEC + 4 * H))
            w0[:, DEC:] = np.vstack([0.5 * wi0.T, b0, 0.5 * wh0.T])
            w0[: H + 1, :DEC] = dec
            layer0 = _Layer(w0[: H + 1], False, w0[H + 1 :], DEC)  # history: [W_ih0 / 2 | b0] on [2 e | 1]
            embed_scale = 2.0
        layer1 = _Layer(self.w1[H:], True, self.w1[:H])  # history: [b1 | W_ih1 / 2] on [1 | h~0]
        self.history = _History(model, arena, [layer0, layer1], embed_scale)
        self.gates = arena.array((2, self.w0.shape[1]))  # products of layers 0 and 1 (OIPP-NAE: [z | gates] in row 0)
        self.c = arena.array((2, H))  # cell states of layers 0 and 1
        self._rows = np.zeros((0, 0), dtype=F32)

    def _buffers(self, steps: int) -> np.ndarray:
        """Per-step rows for ``steps`` future states (made anew for a longer rollout)."""
        if self._rows.shape[0] < steps:
            self._rows = self.arena.array((steps, DEC))  # row k: [z_k | 1 (NAE) | 0...]
        return self._rows

    def _start(self, hist: np.ndarray) -> None:
        """History pass: load h~0, h~top into ``u`` and the cell states into ``c``."""
        _, l0, l1 = self.history.run(hist)
        self.h0[...] = l0.h_last
        self.h_top[...] = l1.h_last
        self.c[0], self.c[1] = l0.c_last, l1.c_last

    def rollout(self, hist: np.ndarray, steps: int, plane: float | None = None) -> np.ndarray:
        """:meth:`ImpactNet.rollout` at batch 1: future raw window-frame states ``(steps', 9)``.

        Parameters
        ----------
        hist : (L, 9) float
            Raw window-frame history.
        steps : int
            Longest rollout, steps.
        plane : float, optional
            Window-frame plane height, m: the loop stops after the first state at or below it.
        """
        rows = self._buffers(steps)
        self._start(np.asarray(hist, dtype=F32))
        zlim = -math.inf if plane is None else _norm_threshold(F32(plane), self.mean[2], self.std[2])
        if self.feedback:
            n = fused_lstm.feedback_loop(self.u, self.w0, self.w1, self.dec, self.enc, rows, self.gates, self.c,
                                         steps, zlim)
        else:
            n = fused_lstm.decoded_input_loop(self.u[: 2 * self.hidden + 1], self.w0, self.w1, self.dec, rows,
                                              self.gates, self.c, steps, zlim)
        return rows[:n, :9] * self.std + self.mean

    def impact(self, hist: np.ndarray, plane: float, max_future: int) -> tuple[np.ndarray, float, np.ndarray]:
        """Window-frame impact of one history, as ``oipp_learn.predictor.predict_windows`` at B = 1.

        Returns
        -------
        point : (3,) float
            Relative impact point, m (z = plane).
        steps : float
            Fractional steps from the last sample to the crossing (``M - 1`` without one).
        path : (M, 3) float
            Relative positions from the last sample (index 0) on, m.
        """
        return _impact(self.rollout(hist, max_future, plane), plane)


class FastResidual(_Engine):
    """The numpy engine of the residual model: drag-plus-lift rollout with the learned acceleration.

    Parameters
    ----------
    model : ImpactNet
        A model with head ``"residual"`` (LSTM encoder).
    """

    def __init__(self, model: ImpactNet) -> None:
        if model.spec.head != "residual" or model.spec.encoder != "lstm":
            raise ValueError(f"FastResidual runs head 'residual' with an LSTM encoder; got {model.spec.name!r}")
        super().__init__(model)
        H = self.hidden
        self.history = _History(model, self.arena, [])
        lin1, lin2 = model.residual[0], model.residual[2]
        w1, b1 = _np(lin1.weight), _np(lin1.bias)  # (H, H + 3), (H,)
        self.w1e = 0.5 * w1[:, :H].T  # (H, H): reads the encoder's h~ = 2 e
        self.b1 = b1
        self.w1 = self.arena.array((10, H))  # on a state row [p, v, a, 1]: W_v (v / v_scale) + (W_e e + b_1)
        self.w1[3:6] = (w1[:, H:] / self.std[3:6]).T
        self.k = self.arena.array((H + 4, 3))  # on [tanh(.); |v| v; 1]: W_2, M^T (per query), g + b_2
        self.k[:H] = _np(lin2.weight).T
        self.k[H + 3] = GRAVITY.astype(F32) + _np(lin2.bias)
        self.a_in = self.arena.array((H + 4,))  # [tanh(.) | |v| v | 1]
        self.a_in[-1] = 1.0
        self.tmp = self.arena.array((3,))
        self.speed = np.zeros((), dtype=F32)  # |v|, float32
        self.cfg = model.aero.config
        self._rows = np.zeros((0, 10), dtype=F32)
        self._row_views: list = []

    def _buffers(self, steps: int) -> tuple[np.ndarray, list]:
        """State rows ``[p, v, a, 1]`` (row 0: the last sample) and per-step views, grown on demand."""
        if self._rows.shape[0] < steps + 1:
            self._rows = rows = self.arena.array((steps + 1, 10), 1.0)
            self._row_views = [
                (rows[k - 1], rows[k - 1, 0:3], rows[k - 1, 3:6], rows[k, 0:3], rows[k, 3:6], rows[k, 6:9])
                for k in range(1, rows.shape[0])
            ]
        return self._rows, self._row_views

    def coefficients(self, v: np.ndarray, a: np.ndarray) -> tuple[np.float32, np.ndarray]:
        """:meth:`~oipp_learn.physics.AeroModel.identify` in float32: drag k_d (1/m) and lift vector c (3,) (1/m)."""
        cfg = self.cfg
        g = GRAVITY.astype(F32)
        speed = max(np.sqrt(np.dot(v, v)), F32(cfg.min_speed))
        unit = v / speed  # (3,)
        aero = a - g  # (3,)
        along = np.dot(aero, unit)
        drag = np.clip(-along / speed**2, F32(0.0), F32(cfg.max_drag))
        lift = np.cross(v, aero - along * unit) / speed**3  # (3,)
        norm = np.sqrt(np.dot(lift, lift))
        lift = lift * (min(norm, F32(cfg.max_lift)) / max(norm, F32(1e-9)))
        return F32(drag), lift.astype(F32)

    def rollout(self, hist: np.ndarray, steps: int, plane: float | None = None) -> np.ndarray:
        """:meth:`ImpactNet.rollout` at batch 1: future raw window-frame states ``(steps', 9)``."""
        H = self.hidden
        hist = np.asarray(hist, dtype=F32)
        rows, views = self._buffers(steps)
        e = self.history.run(hist)[0].h_last  # (H,): the encoder's h~ at the last sample
        self.w1[9] = e @ self.w1e + self.b1  # W_e e + b_1, once per query
        kd, c = self.coefficients(hist[-1, 3:6], hist[-1, 6:9])
        self.k[H : H + 3] = np.array([[-kd, c[2], -c[1]], [-c[2], -kd, c[0]], [c[1], -c[0], -kd]], dtype=F32)  # M^T
        rows[0, :9] = hist[-1]  # [p, v, a] of the last sample
        limit = -math.inf if plane is None else float(F32(plane))
        tanh, mul, add, dot, sqrt = np.tanh, np.multiply, np.add, np.dot, math.sqrt
        a_in, hid, sv, k, w1, tmp = self.a_in, self.a_in[:H], self.a_in[H : H + 3], self.k, self.w1, self.tmp
        speed = self.speed
        n = steps
        for i in range(steps):
            prev, p0, v0, p1, v1, a1 = views[i]
            dot(prev, w1, hid)  # W_1 [e; v / v_scale] + b_1
            tanh(hid, hid)
            speed[()] = sqrt(dot(v0, v0))
            mul(v0, speed, sv)  # |v| v
            dot(a_in, k, a1)  # a = g + b_2 + W_2 tanh(.) + M |v| v
            mul(a1, DT32, tmp)
            add(v0, tmp, v1)  # v' = v + DT a
            mul(v1, DT32, tmp)
            add(p0, tmp, p1)  # p' = p + DT v'
            if p1[2] <= limit:
                n = i + 1
                break
        return rows[1 : n + 1, :9].copy()

    def impact(self, hist: np.ndarray, plane: float, max_future: int) -> tuple[np.ndarray, float, np.ndarray]:
        """Window-frame impact of one history (see :meth:`FastNAE.impact`)."""
        return _impact(self.rollout(hist, max_future, plane), plane)


class FastDirect(_Engine):
    """The numpy engine of a DPE-type model: history pass and the direct impact head.

    Parameters
    ----------
    model : ImpactNet
        A model with head ``"dpe"``.
    """

    def __init__(self, model: ImpactNet) -> None:
        if model.spec.kind != "direct":
            raise ValueError(f"FastDirect runs DPE-type models; {model.spec.name!r} is a rollout model")
        super().__init__(model)
        scale = 0.5 if model.spec.encoder == "lstm" else 1.0  # an LSTM encoder's output is h~ = 2 e
        layers = []
        for layer in range(model.spec.core_layers):
            layers.append(_Layer.own(model.core, layer, scale, self.arena))
            scale = 0.5
        self.history = _History(model, self.arena, layers)
        self.head = self.arena.copy(np.vstack([0.5 * _np(model.impact_head.weight).T, _np(model.impact_head.bias)]))
        self.impact_mean, self.impact_std = _np(model.impact_mean), _np(model.impact_std)
        self.tti_stats = _np(model.tti_stats)

    def direct(self, hist: np.ndarray) -> tuple[np.ndarray, float]:
        """:meth:`ImpactNet.direct` at batch 1: raw relative impact point (3,) (m) and time to impact (s)."""
        hist = np.asarray(hist, dtype=F32)
        y = self.history.run(hist)[-1].ones_last[-1] @ self.head  # (4,): [h~_top | 1] of the last sample
        point = y[:3] * self.impact_std + self.impact_mean
        tti = y[3] * self.tti_stats[1] + self.tti_stats[0]
        return point.astype(float), float(tti)


def fast_engine(model: ImpactNet) -> FastNAE | FastResidual | FastDirect:
    """The numpy engine of any :class:`~oipp_learn.models.ImpactNet` (by its head)."""
    if model.spec.kind == "direct":
        return FastDirect(model)
    if model.spec.head == "residual":
        return FastResidual(model)
    return FastNAE(model)


def _norm_threshold(plane: np.float32, mean: np.float32, std: np.float32) -> float:
    """Largest float32 ``z`` with ``fl(fl(z * std) + mean) <= plane``, torch's stop test, as a float.

    The test is monotone in ``z`` (std > 0), so ``z <= threshold`` decides it exactly.
    """
    def below(z: np.float32) -> bool:
        return bool(z * std + mean <= plane)

    up, down = F32(np.inf), F32(-np.inf)
    z = F32((plane - mean) / std)
    if not np.isfinite(z):
        return float(z)
    if below(z):
        while below(np.nextafter(z, up)):
            z = np.nextafter(z, up)
    else:
        while not below(z) and np.isfinite(z):
            z = np.nextafter(z, down)
    return float(z)


def _impact(pred: np.ndarray, plane: float) -> tuple[np.ndarray, float, np.ndarray]:
    """Impact point (3,), fractional steps and path (M, 3) of a rolled-out raw path ``pred (M - 1, 9)``."""
    path = np.vstack([np.zeros((1, 3), dtype=F32), pred[:, :3]])  # (M, 3)
    point, steps = _crossing(path, F32(plane))
    return point.astype(float), float(steps), path.astype(float)


def _crossing(path: np.ndarray, plane: np.float32) -> tuple[np.ndarray, np.float32]:
    """First descending crossing of one float32 path (M, 3), as ``plane_crossing`` computes it."""
    z = path[:, 2]
    cross = (z[:-1] > plane) & (z[1:] <= plane) & (z[1:] < z[:-1])
    if z[0] <= plane and z[1] < z[0]:  # a descending start at or below the plane: crossed at the start
        point = path[0].copy()
        point[2] = plane
        return point, F32(0.0)
    if cross.any():
        j = int(np.argmax(cross)) + 1
        p0, p1 = path[j - 1], path[j]
        w = (p0[2] - plane) / (p0[2] - p1[2])
    else:
        j = path.shape[0] - 1
        p0, p1 = path[j - 1], path[j]
        w = F32(1.0)
    point = p0 + w * (p1 - p0)
    point[2] = plane
    return point, F32(j - 1) + w
