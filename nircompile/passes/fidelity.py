"""Fidelity metrics between two spiking runs of (versions of) the same network.

All functions take spike trains as ``{layer name: uint8 array [T, B, ...]}`` (what
``nircompile.executor.run_float(...).spikes`` returns) and are reused by every pass that
reports fidelity (GroupNorm folding, quantization) and by other targets.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.ir import LIF


class SpikeTally:
    """:func:`compare_spikes`, accumulated one timestep at a time (so that neither run's whole
    spike history has to be kept): :meth:`add` each layer's ``[B, ...]`` 0/1 spikes of both
    runs per step, then :meth:`result`.

    Per neuron it keeps only the difference of the two spike counts (int8, widened to int16 and int32
    before it could overflow), since ``|rate_ref - rate_test| = |count_ref - count_test| /
    steps``; the mean rates come from the total counts."""

    def __init__(self):
        self.equal: dict[str, int] = {}
        self.size: dict[str, int] = {}
        self.steps: dict[str, int] = {}
        self.spikes_ref: dict[str, int] = {}
        self.spikes_test: dict[str, int] = {}
        self.diff: dict[str, np.ndarray] = {}

    def add(self, name: str, ref: np.ndarray, test: np.ndarray) -> None:
        """Tally one step. The arrays may be views of memory in another axis order (a
        channels-last run's ``[B, C, H, W]`` spikes): the comparison then runs in memory
        order, and the per-neuron count differences are kept in the first step's order."""
        test = same_neurons(name, ref, test)
        r8, t8 = ref.astype(np.uint8, copy=False), test.astype(np.uint8, copy=False)
        if name not in self.equal:
            self.equal[name] = self.size[name] = self.steps[name] = 0
            self.spikes_ref[name] = self.spikes_test[name] = 0
            self.diff[name] = np.zeros_like(r8, np.int8)      # r8's memory order
        d = self.diff[name]
        if self.steps[name] == np.iinfo(d.dtype).max:
            d = self.diff[name] = d.astype(np.int16 if d.dtype == np.int8 else np.int32)
        step = _tally() if r8.shape == d.shape else None
        perm = memory_order(d)
        if step is not None and perm is not None and all(
                a.transpose(perm).flags.c_contiguous for a in (r8, t8)):
            eq, nr, nt = step(*(a.transpose(perm).reshape(-1) for a in (r8, t8, d)))
        elif step is not None and r8.ndim == 4 and perm == (0, 1, 2, 3) \
                and r8.flags.c_contiguous and t8.transpose(0, 2, 3, 1).flags.c_contiguous:
            eq, nr, nt = _tally_mixed()(r8, t8.transpose(0, 2, 3, 1), d)
        else:
            eq, nr, nt = (np.count_nonzero(r8 == t8), np.count_nonzero(r8),
                          np.count_nonzero(t8))
            np.add(d, r8, out=d, casting="unsafe")
            np.subtract(d, t8, out=d, casting="unsafe")
        self.equal[name] += int(eq)
        self.size[name] += r8.size
        self.steps[name] += 1
        self.spikes_ref[name] += int(nr)
        self.spikes_test[name] += int(nt)

    def result(self) -> dict[str, dict]:
        out = {}
        for name in self.equal:
            steps, n = float(self.steps[name]), self.size[name] / self.steps[name]
            out[name] = {"agreement": self.equal[name] / self.size[name],
                         "rate_mae": float(np.abs(self.diff[name]).mean(dtype=np.float64))
                         / steps,
                         "rate_ref": self.spikes_ref[name] / steps / n,
                         "rate_test": self.spikes_test[name] / steps / n}
        return out


def _tally_kernel(r, t, d):
    """One pass over a step's 0/1 spikes ``r`` (reference) and ``t`` (test), flat uint8:
    ``(equal, spikes of r, spikes of t)``, and ``d += r - t`` (d int8, int16 or int32, as numpy's
    unsafe-cast add and subtract would leave it)."""
    eq = 0
    nr = 0
    nt = 0
    for i in range(r.size):
        a = r[i]
        b = t[i]
        eq += a == b
        nr += a != 0
        nt += b != 0
        d[i] += np.int32(a) - np.int32(b)
    return eq, nr, nt


def _tally_mixed_kernel(r, t, d):
    """:func:`_tally_kernel` of ``[B, C, H, W]`` ``r`` and ``d`` (C order) against ``t``
    given channels-last, ``[B, H, W, C]``: row by row, so that the ``W * C`` bytes of a row
    of ``t`` stay in cache while its channels are read (instead of a transposed copy)."""
    B, C, H, W = r.shape
    eq = 0
    nr = 0
    nt = 0
    for b in range(B):
        for h in range(H):
            for c in range(C):
                for w in range(W):
                    a = r[b, c, h, w]
                    x = t[b, h, w, c]
                    eq += a == x
                    nr += a != 0
                    nt += x != 0
                    d[b, c, h, w] += np.int32(a) - np.int32(x)
    return eq, nr, nt


_TALLY: dict = {}


def _compiled(f):
    """``f`` compiled (numba imported and the kernel loaded on first use, not when the
    module is imported), or None without numba."""
    if f.__name__ not in _TALLY:
        from nircompile.jit import kernel, numba
        _TALLY[f.__name__] = kernel(f) if numba is not None else None
    return _TALLY[f.__name__]


def _tally():
    """The compiled :func:`_tally_kernel`, or None without numba."""
    return _compiled(_tally_kernel)


def _tally_mixed():
    """The compiled :func:`_tally_mixed_kernel` (only asked for where :func:`_tally` is
    not None)."""
    return _compiled(_tally_mixed_kernel)


def memory_order(a: np.ndarray) -> tuple | None:
    """The axis order ``p`` in which ``a.transpose(p)`` is C-contiguous (a's memory order:
    ``(0, 2, 3, 1)`` for a channels-last ``[B, C, H, W]`` view), or None if there is none."""
    p = tuple(int(i) for i in np.argsort([-st for st in a.strides], kind="stable"))
    return p if a.transpose(p).flags.c_contiguous else None


def same_neurons(name: str, ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    """``test`` in the shape of ``ref``: equal, or a population that ``compose-dense`` made
    flat (the same neurons in C order, the leading axis the same); else ValueError."""
    if ref.shape == test.shape:
        return test
    if ref.size == test.size and ref.shape[:1] == test.shape[:1]:
        return test.reshape(ref.shape)
    raise ValueError(f"{name}: spike shapes differ {ref.shape} vs {test.shape}")


def compare_spikes(ref: dict[str, np.ndarray], test: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per layer present in both: ``agreement`` (fraction of identical spikes over all
    timesteps, samples and neurons), ``rate_mae`` (mean over neurons of |rate_ref - rate_test|,
    rates = spike count / T), ``rate_ref`` and ``rate_test`` (mean firing rates)."""
    tally = SpikeTally()
    for name, r in ref.items():
        if name not in test:
            continue
        t = same_neurons(name, r, test[name])
        for step in range(r.shape[0]):
            tally.add(name, r[step], t[step])
    return tally.result()


def summarize(per_layer: dict[str, dict], output_layers: list[str] | None = None) -> dict:
    """Mean / min agreement over layers and the firing-rate MAE of the output layers."""
    if not per_layer:
        return {"mean_agreement": None, "min_agreement": None, "output_rate_mae": None}
    ag = {k: v["agreement"] for k, v in per_layer.items()}
    worst = min(ag, key=ag.get)
    outs = [k for k in (output_layers or []) if k in per_layer]
    return {"mean_agreement": float(np.mean(list(ag.values()))),
            "min_agreement": ag[worst], "worst_layer": worst,
            "output_rate_mae": (float(np.mean([per_layer[k]["rate_mae"] for k in outs]))
                                if outs else None)}


def keypoint_peaks(spikes: np.ndarray, min_rate: float = 0.3,
                   max_peaks: int = 100) -> list[list[tuple[int, int]]]:
    """Peaks of the keypoint heatmap per sample.

    ``spikes``: ``[T, B, 1, H, W]`` (or ``[T, B, H, W]``). The heatmap is the mean firing
    rate over T; a pixel is a peak where it equals the 3x3 max-pooled heatmap (max-pool
    suppression, as CenterNet decoding) and its rate is at least ``min_rate``; at most
    ``max_peaks`` strongest per sample. Returns per sample a list of ``(row, col)``.
    """
    s = np.asarray(spikes, dtype=np.float32)
    if s.ndim == 5:
        s = s[:, :, 0]
    rate = torch.from_numpy(s.mean(axis=0))[:, None]  # [B, 1, H, W]
    pooled = F.max_pool2d(rate, 3, stride=1, padding=1)
    keep = (rate == pooled) & (rate >= min_rate)
    out = []
    for b in range(rate.shape[0]):
        idx = torch.nonzero(keep[b, 0])
        vals = rate[b, 0][keep[b, 0]]
        order = torch.argsort(vals, descending=True, stable=True)[:max_peaks]
        out.append([(int(i), int(j)) for i, j in idx[order].tolist()])
    return out


def match_peaks(ref: list[tuple[int, int]], test: list[tuple[int, int]],
                radius: int = 1) -> int:
    """Greedy one-to-one matches with Chebyshev distance <= ``radius``."""
    used = set()
    n = 0
    for (i, j) in ref:
        for k, (a, b) in enumerate(test):
            if k not in used and abs(a - i) <= radius and abs(b - j) <= radius:
                used.add(k)
                n += 1
                break
    return n


def keypoint_agreement(ref: np.ndarray, test: np.ndarray, min_rate: float = 0.3,
                       radius: int = 1, max_peaks: int = 100) -> dict:
    """Agreement of decoded keypoints (see :func:`keypoint_peaks`) of two keypoint-output
    spike trains: precision/recall/F1 of test peaks against reference peaks, matched within
    ``radius`` pixels. With no peaks on either side all three are 1.0."""
    rp = keypoint_peaks(ref, min_rate, max_peaks)
    tp = keypoint_peaks(test, min_rate, max_peaks)
    n_ref = sum(len(p) for p in rp)
    n_test = sum(len(p) for p in tp)
    matched = sum(match_peaks(r, t, radius) for r, t in zip(rp, tp))
    prec = matched / n_test if n_test else (1.0 if n_ref == 0 else 0.0)
    rec = matched / n_ref if n_ref else (1.0 if n_test == 0 else 0.0)
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"precision": prec, "recall": rec, "f1": f1, "ref_peaks": n_ref,
            "test_peaks": n_test, "matched": matched, "min_rate": min_rate, "radius": radius}


def keypoint_layer(graph) -> str | None:
    """The LIF read by the first Output the model marked as a peak heatmap
    (``graph.meta["output_roles"][output] == "heatmap"``, set by the frontend from the
    model's ``output_roles``) when it is a one-channel ``(1, H, W)`` spike map; None when no
    output has that role."""
    roles = graph.meta.get("output_roles") or {}
    shapes = None
    for o in graph.output_names():
        if roles.get(o) != "heatmap":
            continue
        (src,) = graph.inputs(o)
        shapes = shapes or graph.infer_shapes()
        if isinstance(graph.node(src), LIF) and len(shapes[src]) == 3 and shapes[src][0] == 1:
            return src
    return None


def fidelity_report(ref: dict[str, np.ndarray], test: dict[str, np.ndarray],
                    output_layers: list[str], kp_layer: str | None) -> dict:
    """Per-layer comparison + summary + keypoint agreement (when ``kp_layer``)."""
    kp = (ref[kp_layer], test[kp_layer]) if kp_layer and kp_layer in ref and kp_layer in test \
        else None
    return fidelity_from(compare_spikes(ref, test), output_layers, kp)


def fidelity_from(per_layer: dict[str, dict], output_layers: list[str], kp=None) -> dict:
    """:func:`fidelity_report` from per-layer results (:class:`SpikeTally`) and, for the
    keypoint agreement, the keypoint layer's ``(ref, test)`` trains."""
    rep = {"summary": summarize(per_layer, output_layers), "per_layer": per_layer}
    if kp is not None:
        rep["keypoints"] = keypoint_agreement(*kp)
    return rep
