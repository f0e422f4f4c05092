"""The neurons of the NIR importer (``frontends/nir_import.py``): :func:`neuron` (NIR
``LIF``, ``IF``, ``CubaLIF``, ``Threshold`` to the IR's ``LIF``) and :func:`integrator` (NIR
``LI``, ``I``, ``CubaLI``: non-spiking readouts). Both are methods of the importer's
converter (``self``); the derivations are in ``docs/interop.md``."""

from __future__ import annotations

import numpy as np

from nircompile.ir import LIF, LeakyReadout, Readout, Scale

from .nir_inline import rockpool_dt as _rockpool_dt
from .nir_inline import spyx_dt
from .nir_params import (arr as _arr, collapse as _collapse, fit, meta_array as _meta_array,
                         text as _text)
from .nir_recurrent import recurrent_synapse, summed_synapse

GAIN_RTOL = 1e-6
#: a time constant within float32 rounding of dt is dt (an exporter's ``dt / (1 - 0)``
#: in float32 can land a last bit below it): decay 0, not a refusal
TAU_RTOL = 1 - 1e-6


class _Fail(Exception):
    pass


_NORSE_TAU = ("forward Euler gives no decay factor in [0, 1] (norse's exporter writes tau = "
              "dt / tau_mem_inv, i.e. dt * tau_mem, not tau_mem: such a file lost tau; pass "
              "--dt if the file's step is smaller)")


def _full(a, shape, what: str) -> np.ndarray:
    """Parameter ``a`` broadcast to the population ``shape``; a :class:`_Fail` naming
    ``what`` when it does not fit."""
    full = fit(_arr(a), shape)    # NIR's numpy rules in its own coordinates (a signal's
    if full is None:              # (C, L) is the IR's (C, 1, L))
        raise _Fail(f"{what} of shape {np.shape(a)} does not fit the population "
                    f"{shape}")
    return full


def _euler(tau, r, dt: float, what: str, rname: str, note: str = "") -> tuple:
    """``(decay, gain, leak)`` of forward Euler of ``tau dv/dt = -v + r I (+ v_leak)`` at
    ``dt``: ``1 - dt/tau`` (0 where ``tau`` is dt), ``r dt/tau`` and ``dt/tau`` (the
    factor of ``v_leak``). ``tau = inf`` is the limit, no leak (lava-dl's ``lava_to_nir``
    writes ``tau = dt / decay`` and ``inf`` for ``decay = 0``, with ``r = tau/dt``):
    decay 1, leak factor 0, and the gain's limit ``r dt/tau = 1`` where ``r`` is infinite
    with it (``r = tau/dt``); a finite ``r`` there lets no input through (gain 0): a
    :class:`_Fail`, as any ``tau`` below ``dt`` or not a number."""
    tau = np.asarray(tau, np.float64)
    r = np.asarray(r, np.float64)
    inf = np.isposinf(tau)
    bad = np.isnan(tau) | np.isneginf(tau) | (~inf & (tau < dt * TAU_RTOL))
    if np.any(bad):
        raise _Fail(f"{what} {float(np.min(np.where(bad, tau, np.inf))):g} is below dt = "
                    f"{dt:g} (or not a number){note}")
    if np.any(inf & np.isfinite(r)):
        raise _Fail(f"{what} = inf (no leak) with a finite {rname}: NIR's {rname} dt/{what} "
                    f"is then 0 and no input reaches the neuron; write {rname} = {what}/dt "
                    "(inf, lava-dl's convention: an input gain of 1) or a finite "
                    f"{what}")
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(inf, 0.0, dt / np.where(inf, 1.0, tau))
        gain = np.where(inf, 1.0, r * dt / tau)
    return np.maximum(1.0 - f, 0.0), gain, f


def _times_syn_gain(gain, node, shape, dt: float):
    """``(alpha, gain * w_in dt/tau_syn)`` of a NIR current (``CubaLIF``/``CubaLI``), by
    :func:`_euler`'s rules (``tau_syn = inf``: ``alpha = 1``, ``w_in = inf`` its gain 1)."""
    tau_syn = _full(node.tau_syn, shape, "tau_syn")
    w_in = _full(node.w_in, shape, "w_in")
    alpha, _, _ = _euler(tau_syn, w_in, dt, "tau_syn", "w_in")
    with np.errstate(invalid="ignore", divide="ignore"):
        return alpha, np.where(np.isposinf(tau_syn), gain, gain * w_in * (dt / tau_syn))


def _inputs(self, name, srcs) -> tuple[list, tuple]:
    """``(sources, shape)`` of a neuron node's incoming edges, each read through a synapse
    (``self._synaptic``); their shapes must agree."""
    srcs = self._synaptic(name, srcs)
    shapes = {self.shapes[s] for s in srcs}
    if len(shapes) > 1:
        raise _Fail(f"incoming edges disagree on shape {sorted(shapes)}")
    return srcs, shapes.pop()


def neuron(self, name, node, srcs, meta):
    import nir
    srcs, shape = _inputs(self, name, srcs)
    dt = self.dt
    reset = _text(meta.get("nircompile.reset", "zero"))
    if reset not in ("zero", "subtract", "refractory", "none"):
        raise _Fail(f"metadata nircompile.reset={reset!r}")
    if isinstance(node, nir.Threshold):
        thr = _full(node.threshold, shape, "threshold")
        return self._add(name, LIF(beta=np.array(0, np.float32),
                                   threshold=_collapse(thr, shape), reset="zero"), srcs)
    # u = v - v_reset: NIR's reset to v_reset is the IR's zero reset of u, the threshold
    # v_threshold - v_reset, the leak target v_leak - v_reset; NIR starts at v = 0, which
    # is u = -v_reset: the IR's start state mem_init (docs/interop.md)
    v_reset = _full(node.v_reset if node.v_reset is not None else 0, shape,
                    "v_reset").astype(np.float64)
    shifted = bool(np.any(v_reset != 0))
    if shifted and reset != "zero":
        raise _Fail(f"v_reset != 0 with metadata nircompile.reset={reset!r}: only NIR's own "
                    "reset (to v_reset) has a shifted form; drop the metadata or write "
                    "v_reset = 0")
    if shifted:
        self.shifted_rest.append(name)
    v_thr = _full(node.v_threshold, shape, "v_threshold") - v_reset
    alpha = None
    if isinstance(node, nir.IF):
        r = _full(node.r, shape, "r")
        # NIR: dv/dt = R I, forward Euler: v[t] = v[t-1] + R dt I[t] (spikingjelly writes
        # r = 1/dt). sinabs', norse's and snnTorch's exporters write r = 1 for their
        # v += I neuron (whatever dt): r = 1 everywhere is read as they compute it.
        if np.all(r == 1):
            gain = r
            self.if_unit_r.append(name)
        else:
            gain = r * dt
            g = float(np.max(np.abs(gain - 1)))
            if g > 1e-3:
                self.if_gain[name] = float(np.median(gain))
        beta, bias = np.ones(shape), None
    else:
        tau = _full(node.tau if isinstance(node, nir.LIF) else node.tau_mem, shape, "tau")
        r = _full(node.r, shape, "r")
        v_leak = _full(node.v_leak, shape, "v_leak") - v_reset
        beta, gain, leak = _euler(tau, r, dt, "tau", "r", f"; {_NORSE_TAU}")
        if not np.allclose(gain, 1.0, rtol=1e-4) and np.all(np.isfinite(tau)) and (
                isinstance(node, nir.LIF) or np.all(_arr(node.w_in) == 1)):
            d = spyx_dt(tau, r)
            if d is not None:
                self.spyx_form.setdefault(name, d)
            else:
                d = _rockpool_dt(tau, r, dt if self.dt_source == "file" else None)
            if d is not None and name not in self.spyx_form:
                self.rockpool_form.setdefault(name, d)
        bias = None if not np.any(leak * v_leak) else leak * v_leak   # added per step
        if isinstance(node, nir.CubaLIF):
            alpha, gain = _times_syn_gain(gain, node, shape, dt)
            if np.all(np.abs(alpha) <= 1e-6):
                alpha = None             # no current memory: a plain LIF
    if np.any(~np.isfinite(gain)) or np.any(gain <= 0):
        raise _Fail("input gain r*dt/tau must be positive and finite")
    if np.allclose(gain, 1.0, rtol=GAIN_RTOL, atol=0):
        gain = np.ones(shape)
    thr = v_thr / gain
    if bias is not None:
        bias = bias / gain
    mem_init = -v_reset / gain if shifted else None
    if shifted:
        # the IR tests its start state at the first step (r[0] = mem_init > threshold); NIR
        # never tests v = 0 before the first update: the same only where it does not fire
        # or its decay forgets it at once
        early = (mem_init > thr) & (beta * mem_init != 0)
        if np.any(early):
            vt = float(np.min(_full(node.v_threshold, shape, "v_threshold")))
            raise _Fail(f"v_threshold {vt:g} < 0 with v_reset != 0: the start v = 0 lies "
                        "above the threshold "
                        "and the IR would reset it at the first step, NIR does not; use "
                        "v_threshold >= 0 or v_reset = 0")
    # nircompile's own exports carry the exact float32 beta / bias
    mb = _meta_array(meta, "nircompile.beta", "nircompile.beta_shape")
    beta32 = _collapse(beta, shape)
    if mb is not None:
        try:
            if np.allclose(np.broadcast_to(mb, shape), beta, rtol=1e-5, atol=1e-6):
                beta32 = mb
        except ValueError:
            pass
    bias32 = None if bias is None else _collapse(bias, shape)
    mbias = _meta_array(meta, "nircompile.bias", "nircompile.bias_shape")
    if mbias is not None and bias is not None:
        try:
            if np.allclose(np.broadcast_to(mbias, shape), bias, rtol=1e-4, atol=1e-6):
                bias32 = mbias
        except ValueError:
            pass
    if "nircompile.reset" not in meta and isinstance(node, (nir.LIF, nir.CubaLIF)) \
            and np.all(gain == 1) and not shifted:
        self.snntorch_convention.append(name)
    lif = LIF(beta=beta32, threshold=_collapse(thr, shape), reset=reset, bias=bias32,
              alpha=None if alpha is None else _collapse(alpha, shape),
              reset_delay=int(np.asarray(meta.get("nircompile.reset_delay", 1))) != 0,
              mem_init=None if mem_init is None else _collapse(mem_init, shape))
    ma = _meta_array(meta, "nircompile.alpha", "nircompile.alpha_shape")
    if ma is not None and alpha is not None:
        try:
            if np.allclose(np.broadcast_to(ma, shape), alpha, rtol=1e-5, atol=1e-6):
                lif.alpha = ma
        except ValueError:
            pass
    if alpha is not None and bias32 is not None:
        # v's constant drive b per step through the current: c[t] = alpha c[t-1] + I[t] +
        # b (1 - alpha) from c[-1] = b holds the bias part of c at b at every step
        b = np.asarray(bias32, np.float64)
        a = np.clip(np.asarray(lif.alpha, np.float64), 0, 1)
        lif.syn_init = np.asarray(bias32, np.float32)
        lif.bias = _collapse(b * (1 - a), shape)
    if name in self.recurrent:
        try:
            lif.recurrent = summed_synapse([recurrent_synapse(wn, w, shape, self.problems)
                                            for wn, w in self.recurrent[name]])
        except ValueError as e:
            raise _Fail(str(e)) from None
    return self._add(name, lif, srcs)

def integrator(self, name, node, srcs, meta):
    """NIR ``LI`` (``tau dv/dt = v_leak - v + r I``) or ``I`` (``dv/dt = r I``): a
    population that never spikes, read as its membrane. Forward Euler at ``dt``:
    ``v[t] = beta v[t-1] + g I[t] + (dt/tau) v_leak`` with ``beta = 1 - dt/tau``,
    ``g = r dt/tau`` (``I``: ``beta = 1``, ``g = r dt``). The IR keeps ``v`` (its gain is
    1), so a ``g`` other than 1 is an explicit ``Scale`` of the input (the output is the
    file's ``v``); nircompile's own files restore the exact node (``LIF`` with
    ``reset="none"``, ``LeakyReadout`` or ``Readout``) from the metadata.

    ``CubaLI`` (``tau_syn dI/dt = -I + w_in S``, ``tau_mem dv/dt = v_leak - v + r I``):
    the same with a current memory, ``c[t] = alpha c[t-1] + g S[t]``,
    ``v[t] = beta v[t-1] + c[t]``, ``alpha = 1 - dt/tau_syn``, ``beta = 1 - dt/tau_mem``,
    ``g = w_in dt/tau_syn * r dt/tau_mem`` (``c`` is the file's ``I`` times
    ``r dt/tau_mem``); ``v_leak != 0`` drives ``v`` by ``b = (dt/tau_mem) v_leak`` per
    step, which the IR's bias (added to the current) gives as ``b (1 - alpha)`` from the
    start current ``c[-1] = b``: a reset-free LIF with that ``syn_init`` (its readout,
    a ``LeakyReadout``, keeps it; Lava refuses a start state in one line)."""
    import nir
    srcs, shape = _inputs(self, name, srcs)
    dt = self.dt
    r = _full(node.r, shape, "r")
    alpha = None
    if isinstance(node, nir.I):
        beta, gain, bias = np.ones(shape), r * dt, None
    else:
        cuba = isinstance(node, nir.CubaLI)
        tau = _full(node.tau_mem if cuba else node.tau, shape, "tau")
        beta, gain, leak = _euler(tau, r, dt, "tau", "r", f"; {_NORSE_TAU}")
        v_leak = _full(node.v_leak, shape, "v_leak")
        bias = None if not np.any(leak * v_leak) else leak * v_leak
        if cuba:
            alpha, gain = _times_syn_gain(gain, node, shape, dt)
            if np.all(np.abs(alpha) <= 1e-6):
                alpha = None                 # no current memory: an LI
    if np.any(~np.isfinite(gain)) or np.any(gain <= 0):
        raise _Fail("input gain r*dt/tau must be positive and finite")
    thr_node = self.nodes.get(self.li_threshold.get(name, ""))
    if thr_node is not None:   # LI/CubaLI -> Threshold: s = v > threshold, v never reset; as
        g = 1.0 if np.allclose(gain, 1.0, rtol=GAIN_RTOL, atol=0) else gain  # for LIF, v/g
        thr = _full(thr_node.threshold, shape, "threshold") / g
        b = None if bias is None else bias / g
        lif = LIF(beta=_collapse(beta, shape), threshold=_collapse(thr, shape), reset="none",
                  bias=None if b is None else _collapse(b, shape),
                  alpha=None if alpha is None else _collapse(alpha, shape))
        if alpha is not None and b is not None:   # the drive through the current (below)
            lif.syn_init = _collapse(b, shape)
            lif.bias = _collapse(b * (1 - np.clip(alpha, 0, 1)), shape)
        return self._add(name, lif, srcs)
    if not np.allclose(gain, 1.0, rtol=GAIN_RTOL, atol=0):
        # the output is v itself, so the gain stays: an explicit Scale on the input
        srcs = self._summed(name, srcs)
        sc = self._add(self._unique(f"{name}.gain"), Scale(value=_collapse(gain, shape)),
                       srcs)
        if sc is None:
            raise _Fail("cannot scale its input")
        srcs = [sc]
    beta32 = _collapse(beta, shape)
    mb = _meta_array(meta, "nircompile.beta", "nircompile.beta_shape")
    if mb is not None and np.allclose(np.broadcast_to(mb, shape), beta, rtol=1e-5,
                                      atol=1e-6):
        beta32 = mb
    bias32 = None if bias is None else _collapse(bias, shape)
    mbias = _meta_array(meta, "nircompile.bias", "nircompile.bias_shape")
    if mbias is not None and bias is not None and np.allclose(
            np.broadcast_to(mbias, shape), bias, rtol=1e-4, atol=1e-6):
        bias32 = mbias
    op = _text(meta.get("nircompile.op", ""))
    syn_init = None
    if alpha is not None and bias32 is not None:
        # v's constant drive b per step through the current (as for a CubaLIF):
        # c[t] = alpha c[t-1] + I[t] + b (1 - alpha) from c[-1] = b keeps the bias part at b
        syn_init = np.asarray(bias32, np.float32)
        bias32 = _collapse(np.asarray(bias32, np.float64) * (1 - np.clip(alpha, 0, 1)), shape)
    alpha32 = None
    if alpha is not None:
        alpha32 = _collapse(alpha, shape)
        ma = _meta_array(meta, "nircompile.alpha", "nircompile.alpha_shape")
        if ma is not None and np.allclose(np.broadcast_to(ma, shape), alpha, rtol=1e-5,
                                          atol=1e-6):
            alpha32 = ma
    if op == "Readout" and np.all(beta32 == 1) and alpha is None and syn_init is None:
        ir = Readout(bias=bias32)
    elif op == "LIF" and _text(meta.get("nircompile.reset", "")) == "none":
        thr = _meta_array(meta, "nircompile.threshold", "nircompile.threshold_shape")
        ir = LIF(beta=beta32, bias=bias32, reset="none", alpha=alpha32,
                 threshold=np.asarray(np.inf, np.float32) if thr is None else thr,
                 syn_init=syn_init)
    elif syn_init is not None:   # (a LeakyReadout starts at 0: the same as a reset-free LIF)
        ir = LIF(beta=beta32, bias=bias32, reset="none", alpha=alpha32,
                 threshold=np.asarray(np.inf, np.float32), syn_init=syn_init)
    else:
        ir = LeakyReadout(beta=beta32, bias=bias32, alpha=alpha32)
    out = self._add(name, ir, srcs)
    if out is not None:
        self.integrators.add(out)
    return out
