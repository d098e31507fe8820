"""numpy fast path of an OIPP-NAE-type model at batch 1: history pass, rollout to the plane, crossing.

The 120 Hz loop asks one prediction per tick. At batch 1 the torch model spends most of a
rollout step in per-call overhead (module calls, small-tensor dispatch), so this module runs
the *same equations on the model's own float32 weights* in numpy, with preallocated buffers
and as few calls per step as the LSTM allows:

- each LSTM layer's gates come from one matrix-vector product of
  ``[W_ih | W_hh | b_ih + b_hh]`` with ``[x; h; 1]``; the gate rows are reordered from
  torch's (i, f, g, o) to (o, i, f, g), and the o, i, f rows halved, so that one ``tanh``
  call covers all gates (``sigmoid(a) = 0.5 + 0.5 tanh(a / 2)``) and the cell update is one
  product and one sum; in the future loop both core layers and the
  decoder read one shared buffer, so no hidden state is ever copied;
- the history pass runs layer by layer, with the input projection of all L samples of a
  layer in one matrix product and only ``W_hh h`` inside the recurrence;
- the future loop decodes each state (one small product) and checks its height against the
  plane in Python floats;
- the first descending crossing is interpolated as :func:`oipp_learn.losses.plane_crossing`
  does (float32, linear), and a path that never crosses gets the same fallback.

Results equal the torch model's (``ImpactNet.rollout`` and ``LearnedPredictor.predict``)
to float32 round-off; the tests hold paths and impact points to 1e-4 m. Supported: head
``"oipp-nae"`` with an ``"lstm"`` or ``"fc"`` encoder (OIPP-NAE, OIPP-NAE-FC); other models
raise ``ValueError``. ``FastNAEPredictor.predict_many`` (many queries) stays on the
batched torch path, which is the faster one there.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torch import nn

from oipp_est.types import DT, ImpactBatch, ImpactEstimate, Observation, Query
from oipp_learn.models import ImpactNet
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import history_from_states

SUPPORTED_ENCODERS = ("lstm", "fc")
"""Encoders of the models this fast path runs."""


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32)


class _LSTMLayer:
    """One torch LSTM layer's weights with the gates reordered to (o, i, f, g).

    ``fused_xh`` is ``[W_ih | W_hh | b]^T`` for an input ``[x; h; 1]`` and ``fused_hx`` is
    ``[W_hh | W_ih | b]^T`` for ``[h; x; 1]`` (``b = b_ih + b_hh``). All matrices are stored
    transposed, inputs as rows: ``u @ W^T`` is the faster matrix-vector product here.
    """

    def __init__(self, lstm: nn.LSTM, layer: int) -> None:
        H = lstm.hidden_size
        order = np.r_[3 * H : 4 * H, 0:H, H : 2 * H, 2 * H : 3 * H]  # torch (i, f, g, o) -> (o, i, f, g)
        w_ih = _np(getattr(lstm, f"weight_ih_l{layer}"))[order]  # (4H, in)
        w_hh = _np(getattr(lstm, f"weight_hh_l{layer}"))[order]  # (4H, H)
        b = (_np(getattr(lstm, f"bias_ih_l{layer}")) + _np(getattr(lstm, f"bias_hh_l{layer}")))[order]  # (4H,)
        half = np.ones(4 * H, dtype=np.float32)
        half[: 3 * H] = 0.5  # sigmoid(a) = 0.5 + 0.5 tanh(a / 2): the o, i, f rows are halved (exactly)
        w_ih, w_hh, b = w_ih * half[:, None], w_hh * half[:, None], b * half
        self.hidden = H
        self.w_ih_t = np.ascontiguousarray(w_ih.T)  # (in, 4H): whole-sequence input projection
        self.w_hh_t = np.ascontiguousarray(w_hh.T)  # (H, 4H)
        self.b = b
        self.fused_xh = np.ascontiguousarray(np.hstack([w_ih, w_hh, b[:, None]]).T)  # (in + H + 1, 4H)
        self.fused_hx = np.ascontiguousarray(np.hstack([w_hh, w_ih, b[:, None]]).T)  # (H + in + 1, 4H)

    def sequence(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run over ``x (L, in)`` from the zero state: outputs (L, H), last h (H,), last c (H,)."""
        proj = x @ self.w_ih_t + self.b  # (L, 4H)
        out = np.zeros((x.shape[0] + 1, self.hidden), dtype=np.float32)  # row 0: the zero initial h
        cell = _Cell(self.hidden)
        for k in range(x.shape[0]):
            np.dot(out[k], self.w_hh_t, out=cell.gates)
            cell.gates += proj[k]
            cell.step(out[k + 1])
        return out[1:], out[-1].copy(), cell.c.copy()


class _Cell:
    """Buffers of one LSTM cell: pre-activation gates (o, i, f, g) followed by the cell state.

    The layout ``[o | i | f | g | c]`` puts ``[i, f]`` and ``[g, c]`` side by side, so that
    ``c' = f c + i g`` is one product and one sum. The o, i, f pre-activations arrive halved
    (see :class:`_LSTMLayer`), so one ``tanh`` over all four gates and ``0.5 + 0.5 t`` on the
    first three give the sigmoids.
    """

    def __init__(self, H: int, c: np.ndarray | None = None) -> None:
        self.buf = np.zeros(5 * H, dtype=np.float32)
        if c is not None:
            self.buf[4 * H :] = c
        b = self.buf
        self.gates, self.sig = b[: 4 * H], b[: 3 * H]
        self.o, self.i_f, self.g_c, self.c = b[:H], b[H : 3 * H], b[3 * H :], b[4 * H :]
        self.prod = np.empty(2 * H, dtype=np.float32)
        self.prod_a, self.prod_b = self.prod[:H], self.prod[H:]
        self.tmp = np.empty(H, dtype=np.float32)

    def step(self, h_out: np.ndarray) -> None:
        """Apply the gates in ``gates`` to the cell state; write the new hidden state to ``h_out``."""
        np.tanh(self.gates, out=self.gates)
        self.sig *= 0.5
        self.sig += 0.5
        np.multiply(self.i_f, self.g_c, out=self.prod)  # [i g, f c]
        np.add(self.prod_a, self.prod_b, out=self.c)
        np.tanh(self.c, out=self.tmp)
        np.multiply(self.o, self.tmp, out=h_out)


class FastNAE:
    """The numpy fast path of one OIPP-NAE-type :class:`~oipp_learn.models.ImpactNet`.

    Parameters
    ----------
    model : ImpactNet
        A model with head ``"oipp-nae"``, encoder ``"lstm"`` or ``"fc"`` and a 2-layer core
        (weights are copied; later changes to the model are not seen).
    """

    def __init__(self, model: ImpactNet) -> None:
        spec = model.spec
        if spec.head != "oipp-nae" or spec.encoder not in SUPPORTED_ENCODERS or spec.core_layers != 2:
            raise ValueError(
                f"FastNAE runs head 'oipp-nae' with encoder {SUPPORTED_ENCODERS} and 2 core layers; "
                f"{spec.name!r} has head {spec.head!r}, encoder {spec.encoder!r}, {spec.core_layers} layers"
            )
        self.spec = spec
        self.mean = _np(model.state_mean)
        self.std = _np(model.state_std)
        enc = model.encoder
        if spec.encoder == "lstm":
            self.enc_lstm: _LSTMLayer | None = _LSTMLayer(enc.lstm, 0)
        else:
            self.enc_lstm = None
            self.enc_w_t, self.enc_b = np.ascontiguousarray(_np(enc.fc.weight).T), _np(enc.fc.bias)
        self.core = [_LSTMLayer(model.core, layer) for layer in range(spec.core_layers)]
        self.dec_fused = np.ascontiguousarray(
            np.hstack([_np(model.decoder.weight), _np(model.decoder.bias)[:, None]]).T
        )  # (H + 1, 9): [W_d | b_d]^T
        self.hidden = spec.hidden

    def history_pass(self, hist: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Encoder and core over a raw window-frame history ``(L, 9)``.

        Returns
        -------
        h_next : (H,) float32
            Top core output at the last sample, h_{t+1}.
        hs, cs : list of (H,) float32
            Final hidden and cell state of each core layer.
        """
        x = (np.asarray(hist, dtype=np.float32) - self.mean) / self.std  # (L, 9)
        if self.enc_lstm is not None:
            e = self.enc_lstm.sequence(x)[0]
        else:
            e = np.tanh(x @ self.enc_w_t + self.enc_b)
        hs, cs = [], []
        for layer in self.core:
            e, h, c = layer.sequence(e)
            hs.append(h)
            cs.append(c)
        return e[-1].copy(), hs, cs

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

        Notes
        -----
        Both core layers read one buffer ``u = [h0; h_top; 1]``: layer 0 (input h_top, state
        h0) through ``[W_hh | W_ih | b]``, layer 1 (input the new h0, state h_top) through
        ``[W_ih | W_hh | b]``, and the decoder through ``[W_d | b_d]`` on ``[h_top; 1]``.
        Each layer writes its new hidden state straight into the buffer.
        """
        H = self.hidden
        top, hs, cs = self.history_pass(hist)
        l0, l1 = self.core
        cell0, cell1 = _Cell(H, cs[0]), _Cell(H, cs[1])
        u = np.concatenate([hs[0], top, [1.0]]).astype(np.float32)
        h0, h_top, h_top1 = u[:H], u[H : 2 * H], u[H:]
        out = np.empty((steps, 9), dtype=np.float32)  # normalised decoded states
        np.dot(h_top1, self.dec_fused, out=out[0])
        limit = -np.inf if plane is None else float(np.float32(plane))
        z_std, z_mean = float(self.std[2]), float(self.mean[2])
        n = 1
        while n < steps and float(out[n - 1, 2]) * z_std + z_mean > limit:
            np.dot(u, l0.fused_hx, out=cell0.gates)
            cell0.step(h0)
            np.dot(u, l1.fused_xh, out=cell1.gates)
            cell1.step(h_top)
            np.dot(h_top1, self.dec_fused, out=out[n])
            n += 1
        return out[:n] * self.std + self.mean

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
        pred = self.rollout(hist, max_future, plane)
        path = np.vstack([np.zeros((1, 3), dtype=np.float32), pred[:, :3]])  # (M, 3)
        point, steps = _crossing(path, np.float32(plane))
        return point.astype(float), float(steps), path.astype(float)


def _crossing(path: np.ndarray, plane: np.float32) -> tuple[np.ndarray, np.float32]:
    """First descending crossing of one float32 path (M, 3), as ``plane_crossing`` computes it."""
    z = path[:, 2]
    cross = (z[:-1] > plane) & (z[1:] <= plane) & (z[1:] < z[:-1])
    if z[0] <= plane and z[1] < z[0]:  # a descending start at or below the plane: crossed at the start
        point = path[0].copy()
        point[2] = plane
        return point, np.float32(0.0)
    if cross.any():
        j = int(np.argmax(cross)) + 1
        p0, p1 = path[j - 1], path[j]
        w = (p0[2] - plane) / (p0[2] - p1[2])
    else:
        j = path.shape[0] - 1
        p0, p1 = path[j - 1], path[j]
        w = np.float32(1.0)
    point = p0 + w * (p1 - p0)
    point[2] = plane
    return point, np.float32(j - 1) + w


class FastNAEPredictor:
    """A learned OIPP-NAE-type predictor whose single-query :meth:`predict` runs :class:`FastNAE`.

    Parameters
    ----------
    learned : LearnedPredictor
        The torch predictor (its window geometry and name are kept; ``predict_many`` uses it).
    """

    def __init__(self, learned: LearnedPredictor) -> None:
        self.learned = learned
        self.window = learned.window
        self.name = learned.name
        self.fast = FastNAE(learned.model)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """One estimate with its predicted path up to the crossing (equal to the torch predictor's)."""
        states = np.asarray(obs.states)
        hist = history_from_states(states, end, self.window.history)
        origin = np.asarray(states[end, :3], dtype=float)
        point, steps, path = self.fast.impact(hist, plane_height - origin[2], self.window.max_future)
        point = point + origin
        point[2] = plane_height
        tti = steps * DT
        return ImpactEstimate(point, tti, (path + origin)[: int(np.ceil(tti / DT)) + 1])

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Many queries in one batched torch pass (``LearnedPredictor.predict_many``)."""
        return self.learned.predict_many(queries, plane_height)


def load_fast_predictor(name_or_path: str = "oipp-nae") -> FastNAEPredictor:
    """:func:`oipp_learn.predictor.load_predictor` wrapped in :class:`FastNAEPredictor`."""
    return FastNAEPredictor(load_predictor(name_or_path))
