"""Activation functions in float32 exactly as the exported C computes them.

The Python look-ahead (ADP), the golden data and the C generator share these, so the
controller evaluated in Python takes the decisions the exported C takes, bit for bit.
"""

from __future__ import annotations

import numpy as np

#: The generated sigmoid, 1 / (1 + e^-x) in float: e^y (y = -x clamped to [-87, 87], beyond
#: which the float sigmoid is 1 or below 1.7e-38 either way) by range reduction y = k ln2 + r,
#: |r| <= ln2 / 2 (Cody-Waite: k * LN2_HI is exact), Cephes' degree-5 minimax polynomial
#: for expf (about 1 ulp) and an exact power of two (a table). Only + - * / and integer
#: conversions: the same bits on every IEEE-754 target without libm, within a few float ulps
#: of the exact sigmoid (onnxruntime's own is an approximation too), at about two thirds of
#: the instructions of a double exp call.
SIGMOID_CLAMP = 87.0
LOG2E = 1.44269504
LN2_HI = 0.693359375
LN2_LO = -2.12194440e-4
#: the range of k = floor(t log2 e + 0.5) over t in [-SIGMOID_CLAMP, SIGMOID_CLAMP], in float32
#: arithmetic as the C computes it (-126 .. 126: 2^k stays a normal float)
K_MIN, K_MAX = (
    int(np.float32(t) * np.float32(LOG2E) + np.float32(128.5)) - 128
    for t in (-SIGMOID_CLAMP, SIGMOID_CLAMP)
)
EXP_POLY = (
    1.9875691500e-4,
    1.3981999507e-3,
    8.3334519073e-3,
    4.1665795894e-2,
    1.6666665459e-1,
    5.0000001201e-1,
)


def sigmoid_c(x: np.ndarray) -> np.ndarray:
    """The generated C's sigmoid in numpy float32, operation for operation."""
    f = np.float32
    y = -np.asarray(x, dtype=f)
    clamp = f(SIGMOID_CLAMP)
    t = np.where(y > -clamp, np.where(y < clamp, y, clamp), -clamp).astype(f)
    k = (t * f(LOG2E) + f(128.5)).astype(np.int32) - 128  # the sum is > 0: truncation floors
    kf = k.astype(f)
    r = (t - kf * f(LN2_HI)) - kf * f(LN2_LO)
    p = np.full_like(r, f(EXP_POLY[0]))
    for c in EXP_POLY[1:]:
        p = p * r + f(c)
    e = (p * (r * r) + r) + f(1.0)
    two_k = np.ldexp(f(1.0), k).astype(f)  # exact: k in [K_MIN, K_MAX]
    s = f(1.0) / (f(1.0) + e * two_k)
    return np.where(np.isnan(y), y, s).astype(f)


def tanh_c(x: np.ndarray) -> np.ndarray:
    """The generated C's tanh: in double, rounded once to float."""
    return np.tanh(np.asarray(x, dtype=np.float32).astype(np.float64)).astype(np.float32)


def relu_c(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, np.float32(0.0))
