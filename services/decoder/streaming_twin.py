"""The twin networks as a per-robot stream: the torch twin's output, to float32
rounding (fast-math sums, a rational tanh: ~6e-6 apart), at a fraction of its cost.

The live service needs both networks' estimate for every robot every 50 Hz step; torch spends
~5 ms per robot on one 50-step window, mostly per-op overhead on tiny tensors. This is the
same computation (same window, same weights, float32), restructured for one window at a time:

* the window normalisation is a per-step affine map and a GRU's input weights are linear, so
  each step's input projection ``W_ih x_t + b_ih`` is computed once, when the step arrives, and
  kept in a ring buffer for as long as the step sits in the window (a padded step's normalised
  input is zero, so its projection is ``b_ih``);
* the recurrences still restart from a zero hidden state at the window start every step, as
  the batch model does, in numba-compiled code (one call per network, attention and heads
  included) with Eigen's float32 rational tanh (libm ``exp``/``tanh`` per element cost more
  than the matrix products);
* attention has one query (the last state), so the key and value projections fold into that
  query: ``q.(W_k s + b_k) = (W_k^T q).s + const`` (softmax ignores the constant) and
  ``sum a_t (W_v s_t + b_v) = W_v (sum a_t s_t) + b_v`` as the weights sum to one.

Only single-layer GRUs and the attention layout :class:`PhysicalDecoder` builds are handled; any
other configuration raises ``ValueError`` so the service falls back to the torch twin.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import NamedTuple

import numba
import numpy as np
import torch
from torch import nn

from services.decoder.physical_decoder import PhysicalDecoder, RecurrentPath
from services.decoder.twin_estimator import TwinEstimate, check_twin

log = logging.getLogger(__name__)

# Eigen's float32 rational tanh (ptanh_float): odd numerator x*P(x^2) over Q(x^2), clamped where
# it reaches +-1 in float32.
_TANH_CLAMP = np.float32(7.90531110763549805)
_P13, _P11, _P9, _P7, _P5, _P3, _P1 = (
    np.float32(c)
    for c in (
        -2.76076847742355e-16,
        2.00018790482477e-13,
        -8.60467152213735e-11,
        5.12229709037114e-08,
        1.48572235717979e-05,
        6.37261928875436e-04,
        4.89352455891786e-03,
    )
)
_Q6, _Q4, _Q2, _Q0 = (
    np.float32(c) for c in (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03)
)
_HALF = np.float32(0.5)
_ONE = np.float32(1.0)

# fastmath lets the sums reassociate (vectorised products); numpy's error model divides without
# Python's ZeroDivisionError branch, which would keep every loop with a division scalar.
_JIT_OPTIONS = {"fastmath": True, "error_model": "numpy"}


def _jit(fn):
    """``numba.njit``, cached on disk: in NUMBA_CACHE_DIR if set, else next to this file, else (a
    read-only install) in ~/.cache/numba; with none of them writable, compiled in every process."""
    try:
        return numba.njit(fn, cache=True, **_JIT_OPTIONS)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        _warn_uncached()
        return numba.njit(fn, **_JIT_OPTIONS)


@functools.cache
def _warn_uncached() -> None:
    log.warning("no writable numba cache directory (set NUMBA_CACHE_DIR): the twin compiles at every start")


@_jit
def _tanh(x):
    x = min(max(x, -_TANH_CLAMP), _TANH_CLAMP)
    x2 = x * x
    p = x * ((((((_P13 * x2 + _P11) * x2 + _P9) * x2 + _P7) * x2 + _P5) * x2 + _P3) * x2 + _P1)
    q = ((_Q6 * x2 + _Q4) * x2 + _Q2) * x2 + _Q0
    return p / q


@_jit
def _sigmoid(x):
    return _HALF + _HALF * _tanh(_HALF * x)


@_jit
def _dot(a, b):
    total = np.float32(0.0)
    for i in range(a.shape[0]):
        total += a[i] * b[i]
    return total


@_jit
def _add_matvec_t(w_t, x, y):
    """``y += w_t.T @ x`` for ``w_t`` (in, out): contiguous rows vectorise, and taking four input
    rows per pass loads and stores ``y`` a quarter as often."""
    inputs, outputs = w_t.shape
    i = 0
    while i + 4 <= inputs:
        x0, x1, x2, x3 = x[i], x[i + 1], x[i + 2], x[i + 3]
        w0, w1, w2, w3 = w_t[i], w_t[i + 1], w_t[i + 2], w_t[i + 3]
        for j in range(outputs):
            y[j] += w0[j] * x0 + w1[j] * x1 + w2[j] * x2 + w3[j] * x3
        i += 4
    for k in range(i, inputs):
        xk, wk = x[k], w_t[k]
        for j in range(outputs):
            y[j] += wk[j] * xk


@_jit
def _gru_states(projections, newest, first_valid, b_ih, w_hh_t, b_hh):
    """(T, H) GRU states from a zero hidden state over the window ending at ring row ``newest`` of
    ``projections`` (T, 3H); steps before ``first_valid`` are padding, whose projection is b_ih."""
    history, gates = projections.shape
    hidden = gates // 3
    states = np.empty((history, hidden), np.float32)
    h = np.zeros(hidden, np.float32)
    gh = np.empty(gates, np.float32)
    for t in range(history):
        gi = b_ih if t < first_valid else projections[(newest + 1 + t) % history]
        gh[:] = b_hh
        _add_matvec_t(w_hh_t, h, gh)
        for j in range(hidden):  # torch's gate order: r, z, n
            r = _sigmoid(gi[j] + gh[j])
            z = _sigmoid(gi[hidden + j] + gh[hidden + j])
            n = _tanh(gi[2 * hidden + j] + r * gh[2 * hidden + j])
            h[j] = (_ONE - z) * n + z * h[j]
        states[t] = h
    return states


@_jit
def _attend_last(states, first_valid, heads, w_q_t, b_q, w_k, w_v_t, b_v, w_o_t, b_o):
    """``last + MultiheadAttention(last, states, states)`` over the valid steps, the last state the
    only query; keys and values fold into the query (module docstring)."""
    history, hidden = states.shape
    head_dim = hidden // heads
    scale = np.float32(1.0 / math.sqrt(head_dim))
    last = states[history - 1]
    query = b_q.copy()
    _add_matvec_t(w_q_t, last, query)
    mixed = np.empty(hidden, np.float32)  # per head: the attention-weighted mean of the states
    weights = np.empty(history, np.float32)
    values = np.empty(hidden, np.float32)
    for head in range(heads):
        lo, hi = head * head_dim, (head + 1) * head_dim
        key = np.zeros(hidden, np.float32)  # W_k^T q of this head
        _add_matvec_t(w_k[lo:hi], query[lo:hi], key)
        for t in range(first_valid, history):
            weights[t] = scale * _dot(key, states[t])
        top = weights[first_valid:].max()
        for t in range(first_valid, history):
            weights[t] = np.exp(weights[t] - top)
        weights[first_valid:] /= weights[first_valid:].sum()
        mixed[:] = 0.0
        _add_matvec_t(states[first_valid:], weights[first_valid:], mixed)
        values[lo:hi] = b_v[lo:hi]
        _add_matvec_t(w_v_t[:, lo:hi], mixed, values[lo:hi])
    feature = last + b_o
    _add_matvec_t(w_o_t, values, feature)
    return feature


@_jit
def _mlp(x, layers):
    """``physical_decoder.mlp``: Linear layers with LeakyReLU between."""
    depth = len(layers.weights_t)
    for k in range(depth):
        y = layers.biases[k].copy()
        _add_matvec_t(layers.weights_t[k], x, y)
        if k < depth - 1:
            for j in range(y.shape[0]):
                if y[j] < 0:
                    y[j] *= layers.slope
        x = y
    return x


@_jit
def _decode(projections, newest, n_valid, paths, heads):
    """One PhysicalDecoder on the window ending at ring row ``newest`` of ``projections`` (2, T, 3H),
    the last ``n_valid`` steps real: denormalised prediction and gate, (outputs,) each."""
    history = projections.shape[1]
    first_valid = history - n_valid
    hidden = paths.b_hh.shape[1] // 3
    features = np.empty((2, hidden), np.float32)  # (f_p, f_pg): row-major, so ravel() is their concatenation
    for p in range(2):
        states = _gru_states(projections[p], newest, first_valid, paths.b_ih[p], paths.w_hh_t[p], paths.b_hh[p])
        features[p] = _attend_last(
            states,
            first_valid,
            paths.heads,
            paths.w_q_t[p],
            paths.b_q[p],
            paths.w_k[p],
            paths.w_v_t[p],
            paths.b_v[p],
            paths.w_o_t[p],
            paths.b_o[p],
        )
    gate = _ONE / (_ONE + np.exp(-_mlp(features.ravel(), heads.gate)))
    y = gate * _mlp(features[0], heads.proprio) + (_ONE - gate) * _mlp(features[1], heads.fused)
    return y * heads.label_std + heads.label_mean, gate


def _float32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float32).numpy())


def _transposed(t: torch.Tensor) -> np.ndarray:
    """A weight (out, in) as the (in, out) that ``_add_matvec_t`` takes."""
    return np.ascontiguousarray(_float32(t).T)


def _check_path(path: RecurrentPath) -> None:
    gru, attention = path.gru, path.attention
    if gru.num_layers != 1 or gru.bidirectional or not gru.bias or gru.proj_size:
        raise ValueError(f"only a single-layer, unidirectional GRU with biases streams; got {gru}")
    if (
        attention is None
        or not attention._qkv_same_embed_dim
        or attention.in_proj_bias is None
        or attention.bias_k is not None
        or attention.add_zero_attn
    ):
        raise ValueError(f"only attention with packed, biased projections streams; got {attention}")


class _PathWeights(NamedTuple):
    """Both recurrent paths of a decoder (0: proprioception, 1: fused) stacked on axis 0; ``_t``
    weights are transposed to (in, out)."""

    b_ih: np.ndarray  # (2, 3H)
    w_hh_t: np.ndarray  # (2, H, 3H)
    b_hh: np.ndarray
    w_q_t: np.ndarray  # (2, H, H)
    b_q: np.ndarray  # (2, H)
    w_k: np.ndarray  # (2, H, H) as torch's (out, in): only its transpose product is taken
    w_v_t: np.ndarray
    b_v: np.ndarray
    w_o_t: np.ndarray
    b_o: np.ndarray
    heads: int

    @classmethod
    def of(cls, paths: tuple[RecurrentPath, RecurrentPath]) -> _PathWeights:
        arrays = []
        for path in paths:
            _check_path(path)
            gru, attention = path.gru, path.attention
            w_q, w_k, w_v = attention.in_proj_weight.chunk(3)
            b_q, _, b_v = attention.in_proj_bias.chunk(3)  # the key bias shifts every score alike
            arrays.append(
                {
                    "b_ih": _float32(gru.bias_ih_l0),
                    "w_hh_t": _transposed(gru.weight_hh_l0),
                    "b_hh": _float32(gru.bias_hh_l0),
                    "w_q_t": _transposed(w_q),
                    "b_q": _float32(b_q),
                    "w_k": _float32(w_k),
                    "w_v_t": _transposed(w_v),
                    "b_v": _float32(b_v),
                    "w_o_t": _transposed(attention.out_proj.weight),
                    "b_o": _float32(attention.out_proj.bias),
                }
            )
        return cls(
            **{name: np.stack([a[name] for a in arrays]) for name in arrays[0]}, heads=paths[0].attention.num_heads
        )


class _MLPWeights(NamedTuple):
    weights_t: tuple[np.ndarray, ...]  # (in, out) per Linear
    biases: tuple[np.ndarray, ...]
    slope: float

    @classmethod
    def of(cls, seq: nn.Sequential) -> _MLPWeights:
        linear, activations = list(seq)[::2], list(seq)[1::2]
        if not (
            all(isinstance(m, nn.Linear) for m in linear)
            and all(isinstance(m, nn.LeakyReLU) for m in activations)
            and len(linear) == len(activations) + 1
            and len({m.negative_slope for m in activations}) <= 1
        ):
            raise ValueError(f"only Linear layers with the same LeakyReLU between stream; got {seq}")
        return cls(
            tuple(_transposed(m.weight) for m in linear),
            tuple(_float32(m.bias) for m in linear),
            float(activations[0].negative_slope) if activations else 0.0,
        )


class _HeadWeights(NamedTuple):
    proprio: _MLPWeights
    fused: _MLPWeights
    gate: _MLPWeights
    label_mean: np.ndarray  # the label RunningNorm's statistics, float32 as torch applies them
    label_std: np.ndarray


class _CompiledDecoder:
    """One PhysicalDecoder's weights, copied out of torch in the kernels' layout."""

    def __init__(self, net: PhysicalDecoder):
        paths = (net.proprio_path, net.fused_path)
        self.hidden = net.cfg.hidden
        self.paths = _PathWeights.of(paths)
        self.heads = _HeadWeights(
            _MLPWeights.of(net.proprio_head),
            _MLPWeights.of(net.fused_head),
            _MLPWeights.of(net.gate),
            _float32(net.label_norm.mean),
            _float32(net.label_norm.std),
        )
        # RunningNorm.normalize's statistics as the float32 it applies them in.
        self.input_mean = np.concatenate((_float32(net.proprio_norm.mean), _float32(net.extero_norm.mean)))
        self.input_std = np.concatenate((_float32(net.proprio_norm.std), _float32(net.extero_norm.std)))
        self.proprio_dim = net.cfg.proprio_dim
        self.w_ih = [_float32(p.gru.weight_ih_l0) for p in paths]

    def project(self, observation: np.ndarray, out: np.ndarray) -> None:
        """One arriving step's input projections ``W_ih x + b_ih``, both paths, into ``out`` (2, 3H);
        ``observation`` is the raw [o^p, o^g]."""
        x = (observation - self.input_mean) / self.input_std
        out[0] = self.w_ih[0] @ x[: self.proprio_dim] + self.paths.b_ih[0]
        out[1] = self.w_ih[1] @ x + self.paths.b_ih[1]

    def predict(self, projections: np.ndarray, newest: int, n_valid: int) -> tuple[np.ndarray, np.ndarray]:
        return _decode(projections, newest, n_valid, self.paths, self.heads)


class StreamingTwin:
    """Both networks, compiled; :meth:`stream` gives one robot's streaming state."""

    def __init__(self, friction: PhysicalDecoder, stiffness: PhysicalDecoder, height_pattern: np.ndarray | None = None):
        check_twin(friction, stiffness)
        self.height_pattern = height_pattern  # as TwinEstimator's: the one the networks were trained on
        fc = friction.cfg
        self.friction, self.stiffness = _CompiledDecoder(friction), _CompiledDecoder(stiffness)
        self.history, self.proprio_dim, self.extero_dim = fc.history, fc.proprio_dim, fc.extero_dim
        # Compile (or load from numba's cache) now, not on the first live step.
        warm_up = self.stream()
        warm_up.push(np.zeros(self.proprio_dim, np.float32), np.zeros(self.extero_dim, np.float32))
        warm_up.estimate()

    def stream(self) -> TwinStream:
        return TwinStream(self)


class TwinStream:
    """One robot's window as ring buffers of input projections. The caller pushes every step its
    history window admits and resets where that window restarts."""

    def __init__(self, twin: StreamingTwin):
        self.history = twin.history
        self.nets = (twin.friction, twin.stiffness)
        self.projections = [np.zeros((2, twin.history, 3 * net.hidden), np.float32) for net in self.nets]
        self.newest = -1  # ring row of the newest step
        self.count = 0  # steps since the last reset

    def __len__(self) -> int:
        return min(self.count, self.history)

    def reset(self) -> None:
        self.count = 0

    def push(self, proprio: np.ndarray, extero: np.ndarray) -> None:
        self.newest = (self.newest + 1) % self.history
        observation = np.concatenate((proprio, extero))
        for net, projections in zip(self.nets, self.projections, strict=True):
            net.project(observation, projections[:, self.newest])
        self.count += 1

    def estimate(self) -> TwinEstimate:
        """The batch twin's estimate (batch of one) on the current window."""
        if not self.count:
            raise ValueError("the window is empty: push a step first")
        (friction, gate_f), (stiffness, gate_s) = (
            net.predict(projections, self.newest, len(self))
            for net, projections in zip(self.nets, self.projections, strict=True)
        )
        return TwinEstimate.clamped(friction[None], stiffness[None], gate_f[None], gate_s[None])
