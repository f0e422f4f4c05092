"""Choice of the channel scales by the rounding error of the currents on calibration data.

The quantizer's scale ``S[c]`` (``nircompile/passes/quantize.py``) is the largest the
24-bit range allows, snapped so that the largest group's largest mantissa is 127. Any
``S' = f S`` with ``1/2 < f <= 1`` keeps every range (``S'`` only adds headroom) and the
group exponents ``e_g`` of ``S`` (every mantissa still fits, none is clipped): each weight is
still held within half a step, only the grid the weights are rounded to moves. This module
chooses ``f`` (per output channel; one for the population where the quantizer uses one
scale) among ``SEARCH_STEPS`` candidates ``f_j = 2**(-j / SEARCH_STEPS)`` by the error the
rounding adds to the synaptic current of each neuron, relative to its threshold, on the
calibration data. With ``dW = mant 2**e / (S' k) - W`` the rounding error of a weight in the
float model's units (``k = 1 / (2**b - 1)`` for the graded input) and ``mu``, ``var`` the
mean and variance of its input (spike rates of the source population measured by the
calibration run, per input channel or per input feature; mean and variance of the graded
frames per channel)::

    err[c] = sum_i dW_ci**2 var_i / thr[c]**2

the variance of the current error for independent inputs. (Adding the mean term
``T (sum_i dW_ci mu_i)**2`` was measured worse on the public zoo: mean spike agreement of
the three deepest cases 0.870 with it, 0.891 without.) ``f = 1`` is the
first candidate and wins ties, so the search never picks a scale with a larger estimated
error than the default. Cost: ``SEARCH_STEPS`` roundings of each weight tensor, no extra
float run (the spike rates come from the calibration run the quantizer already makes).
The estimate alone is not a reliable predictor of spike agreement (on the public zoo it
lowered three cases by up to 0.017), so the quantizer keeps it per channel only where the
teacher-forced spike agreement on the calibration frames confirms it
(``quantize.Quantize._select``).
"""

from __future__ import annotations

import numpy as np

from nircompile.ir import Conv2d, Linear, SumPool2d

SEARCH_STEPS = 32
#: uniform factors the quantizer also checks, besides 1 and the estimate, by the
#: teacher-forced agreement (``quantize.Quantize._select``)
CHECK_FACTORS = (2 ** -0.25, 2 ** -0.5, 2 ** -0.75)
SEARCH_SPAN = 1.0   #: octaves below f = 1 the candidates cover

SEARCH_METHOD = (f"per output channel (per population with a pooling group), the scale factor "
                 f"f in 2**(-j/{SEARCH_STEPS}), j < {SEARCH_STEPS}, that minimises the "
                 "calibration-weighted rounding error of the synaptic current against the "
                 "threshold: sum dW^2 var (group exponents fixed)")


def _per_channel(a: np.ndarray, C: int) -> np.ndarray:
    """A per-sample array ``(C, ...)`` or ``(C,)`` averaged to one value per channel."""
    a = np.asarray(a, np.float64)
    return a.reshape(C, -1).mean(axis=1) if a.size % C == 0 else np.full(C, float(a.mean()))


def _input_layout(node, mean: np.ndarray, var: np.ndarray, src_channels: int):
    """The input moments broadcast against the weight without its output axis:
    ``(Cout, Cin/groups, 1, 1)`` for a convolution, ``(1, Nin)`` for a dense layer,
    ``(C,)`` for a sum pool; None when the layout is not one of these."""
    if isinstance(node, SumPool2d):
        C = src_channels
        return _per_channel(mean, C), _per_channel(var, C)
    W = node.weight
    if isinstance(node, Linear):
        n_in = W.shape[1]
        if mean.size == n_in:
            return mean.reshape(1, -1), var.reshape(1, -1)
        mc, vc = _per_channel(mean, src_channels), _per_channel(var, src_channels)
        if n_in % src_channels:
            return np.full((1, n_in), mc.mean()), np.full((1, n_in), vc.mean())
        rep = n_in // src_channels
        return np.repeat(mc, rep)[None], np.repeat(vc, rep)[None]
    if isinstance(node, Conv2d):
        cout, cin_g = W.shape[:2]
        G = node.groups
        mc, vc = _per_channel(mean, src_channels), _per_channel(var, src_channels)
        if mc.size != cin_g * G:
            return None
        idx = (np.arange(cout)[:, None] // (cout // G)) * cin_g + np.arange(cin_g)[None]
        return mc[idx][..., None, None], vc[idx][..., None, None]
    return None


def search_scales(groups, nodes, ks, S: np.ndarray, norm: np.ndarray, moments,
                  per_population: bool, exps: dict, w_max: int):
    """``(S', factors)``: the chosen scales (module docstring). ``groups``/``nodes``: the
    population's synapse groups; ``ks[g]``: the input factor ``k`` of each; ``exps[g]``: the
    group exponents of ``S``; ``norm``: the threshold per channel (``(C,)``); ``moments[g]``:
    ``(mean, var, source channels)`` of the group's input or None (no search: ``S``)."""
    C = S.shape[0]
    f = 2.0 ** (-SEARCH_SPAN * np.arange(SEARCH_STEPS) / SEARCH_STEPS)
    layouts = {}
    for g in groups:
        if moments.get(g) is None:
            return S, np.ones(C)
        lay = _input_layout(nodes[g], *moments[g])
        if lay is None:
            return S, np.ones(C)
        layouts[g] = lay
    err = np.zeros((SEARCH_STEPS, C))
    for g in groups:
        node, k, step = nodes[g], ks[g], 2.0 ** exps[g]
        mu, var = layouts[g]
        for j, fj in enumerate(f):
            Sj = S * fj
            if isinstance(node, SumPool2d):
                tap = float(node.tap())
                t = tap * Sj[0] * k
                mant = np.clip(np.rint(t / step), -w_max - 1, w_max)
                dw = (mant * step - t) / (Sj[0] * k)
                taps = float(np.prod(node.kernel_size))
                var_err = dw * dw * taps * var
            else:
                W = node.weight.astype(np.float64)
                t = W * (Sj * k).reshape((-1,) + (1,) * (W.ndim - 1))
                mant = np.clip(np.rint(t / step), -w_max - 1, w_max)
                dw = (mant * step - t) / (Sj * k).reshape((-1,) + (1,) * (W.ndim - 1))
                axes = tuple(range(1, W.ndim))
                var_err = (dw * dw * var).sum(axis=axes)
            err[j] += var_err / norm ** 2
    if per_population:
        choice = np.full(C, int(np.argmin(err.sum(axis=1))))
    else:
        choice = np.argmin(err, axis=0)
    fac = f[choice]
    return S * fac, fac
