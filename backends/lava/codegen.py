"""The Lava network of a lowered, quantized network: ``lava_net.py`` + ``lava_net.npz``.

:func:`lava_spec` chooses, for every population and synapse group of
:class:`nircompile.lowered.Network` (balanced for the pipelined schedule), the Lava process
that runs it bit for bit like ``loihi2-sim --schedule pipelined``, and collects the integer
arrays. :func:`write_lava` writes the runtime (``lava_net.py`` of this package, copied
verbatim from ``lava_net.py.in``: numpy + lava-nc 0.10 only, no nircompile import) and the weights file (a JSON description under the key
``__spec__`` plus the arrays). The choices (checked against lava-nc 0.10's
``lava/proc/*/models.py``):

* population -> ``LIFReset`` (Lava's ``PyLifResetModelBitAcc``) when it is Lava's LIF exactly:
  zero reset with ``reset_delay``, bias into ``v``, one ``vth``/``du``/``dv`` for all
  neurons (Lava's LIF has one per process), the loihi2 widths (Lava: 24-bit state, 12-bit
  decays, 6-bit shift), a current that cannot reach the 24-bit wrap (Lava wraps ``u`` once
  by a different rule, :func:`_current_fits`), no recurrent group (Lava integrates the bias
  before the reset offset; its spikes before the offset reach only populations that are
  still held, except through a recurrence); else ``NcLIF``;
* Linear group -> ``Dense`` / ``DelayDense`` (``weights = 2 w``, ``weight_exp = e - 1``, sign
  mode MIXED whatever the signs) when
  the mantissas fit 8 bits and Lava's int32 arithmetic holds every sum (``2 * bound * 2**max(e,
  0) < 2**31``), and for ``DelayDense`` its per-step delay-weight matrix stays small; else
  ``NcSynapse``;
* Conv2d group with exponent 0, no delay, ``bound < 2**23``, geometry and groups up to 127
  (Lava's CPU ``Conv`` ignores ``weight_exp``, wraps its sum at 24 bits, has no delay, holds
  its geometry in int8) -> ``Conv``;
* every other group -> ``NcSynapse`` (exact int64 sums through float64 BLAS below 2**53).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nircompile.errors import UserError
from nircompile.intsem import LOIHI2, input_levels
from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d
from nircompile.lowered import Network, group_bound, refuse_start_states

RUNTIME = Path(__file__).with_name("lava_net.py.in")
#: DelayDense builds a (delay + 1) * out x in matrix every step; above this many entries the
#: group runs as NcSynapse (same result)
DELAY_DENSE_MAX = 1 << 22
#: DelayDense takes delays 0..63 (6 bits); a profile with a longer delay runs it as NcSynapse
LAVA_MAX_DELAY = 63
#: Lava's Conv model holds kernel size, stride, padding, dilation and groups in int8 (a
#: depthwise conv of 128 channels wraps its groups to -128)
INT8_MAX = 127
#: NcSynapse sums in float64: exact below 2**53
FLOAT64_EXACT = 1 << 53


def pipelined_latency(net: Network) -> dict[str, int]:
    """Step offset of every population in the pipelined schedule (``lat(src) + 1 + delay``,
    recurrent groups left out): its step ``t + lat`` is aligned step ``t``."""
    lat = {net.input: 0}
    for n, p in net.pops.items():
        lat[n] = max(lat[net.groups[g].src] + 1 + net.groups[g].delay for g in p.groups
                     if not net.groups[g].recurrent)
    lat.pop(net.input)
    return lat


def _uniform(a) -> int | None:
    a = np.asarray(a).reshape(-1)
    return int(a[0]) if a.size and (a == a[0]).all() else None


def _current_fits(net: Network, p, du: int) -> bool:
    """Whether ``|u|`` stays below ``2**(state_bits - 1)`` whatever the input: ``|a| <= A``
    (the sum of the groups' bounds after their exponents) gives ``|u| <= A * 2**k * D /
    (du + 1)``. Only then is Lava's LIF exact: it wraps ``u`` once, by ``> 2**23`` and
    ``<= -2**23`` (not modulo ``2**24`` into ``[-2**23, 2**23)``), after adding the shifted
    input in int32."""
    w = net.bits
    A = 0
    for gname in p.groups:
        g = net.groups[gname]
        b = group_bound(g, net.encoding_bits)
        A += b << g.exp if g.exp >= 0 else -((-b) >> -g.exp)     # ceil for a right shift
    return A * (1 << (w.state_shift + w.decay_bits)) < (1 << (w.state_bits - 1)) * (du + 1)


def _compact(p, a) -> np.ndarray:
    """A neuron parameter as the runtime reads it: ``(C,)`` when it is one value per channel
    (or per population), else one value per neuron in the population's shape (C order)."""
    return p.neuron_param(a).reshape(p.shape) if p.per_neuron(a) else p.channel_param(a)


def _pop_entry(net: Network, name: str, lat: int, arrays: dict) -> dict:
    p = net.pops[name]
    q = p.q
    w = net.bits
    du, dv, vth = (_compact(p, q.du), _compact(p, q.dv), _compact(p, q.vth_mant))
    bias = _compact(p, q.bias_mant)
    bias_to_u = bool(getattr(q, "bias_to_u", False))
    reset_delay = bool(getattr(p.node, "reset_delay", True))
    recurrent = any(net.groups[g].recurrent for g in p.groups)
    why = []
    if p.node.reset != "zero":
        why.append(f"reset {p.node.reset}")
    if not reset_delay:
        why.append("immediate reset")
    if bias_to_u:
        why.append("bias into u")
    for label, a in (("thresholds", vth), ("du", du), ("dv", dv)):
        if _uniform(a) is None:
            why.append(f"per-{'neuron' if p.per_neuron(a) else 'channel'} {label}")
    if any(getattr(w, k) != getattr(LOIHI2, k) for k in
           ("state_bits", "decay_bits", "state_shift")):
        why.append("bit widths other than Lava's (24-bit state, 12-bit decays, shift 6)")
    if recurrent:
        why.append("recurrent group")
    if int(q.bias_exp) < 0:
        why.append("negative bias exponent")
    if not recurrent and _uniform(du) is not None and not _current_fits(net, p, _uniform(du)):
        why.append("current can reach the 24-bit wrap (Lava's LIF wraps it differently)")
    base = {"name": name, "shape": list(p.shape), "latency": int(lat),
            "start_offset": int(p.start_offset)}
    if not why:
        arrays[f"{name}.bias_mant"] = np.broadcast_to(
            p.neuron_param(q.bias_mant), p.shape).reshape(-1).copy()
        return {**base, "kind": "LIFReset", "du": _uniform(du), "dv": _uniform(dv),
                "vth": _uniform(vth), "bias_mant": f"{name}.bias_mant",
                "bias_exp": int(q.bias_exp), "reason": "Lava's LIF"}
    k = w.state_shift
    arrays[f"{name}.du"], arrays[f"{name}.dv"] = du, dv
    arrays[f"{name}.theta"] = vth << k
    arrays[f"{name}.bias"] = bias << int(q.bias_exp) if int(q.bias_exp) >= 0 else \
        bias >> -int(q.bias_exp)
    params = {"start_offset": int(p.start_offset), "reset": str(p.node.reset),
              "reset_delay": reset_delay, "bias_to_u": bias_to_u,
              "decay_bits": w.decay_bits, "state_bits": w.state_bits, "state_shift": k}
    return {**base, "kind": "NcLIF", "du": f"{name}.du", "dv": f"{name}.dv",
            "theta": f"{name}.theta", "bias": f"{name}.bias", "params": params,
            "reason": ", ".join(why)}


def _group_entry(net: Network, name: str, arrays: dict) -> dict:
    g = net.groups[name]
    node = g.node
    mant = np.asarray(g.mant()).astype(np.int64)
    bound = group_bound(g, net.encoding_bits)
    entry = {"name": name, "src": g.src, "target": g.target, "exp": g.exp, "delay": g.delay,
             "graded": bool(g.graded), "src_shape": list(g.src_shape),
             "in_shape": list(g.src_shape), "out_shape": list(g.out_shape)}
    if bound >= FLOAT64_EXACT:
        raise UserError(f"{name}: its synaptic sum can reach {bound}, beyond the exact range "
                        "of the Lava network's arithmetic (2**53); lower --input-bits")
    arrays[f"{name}.w"] = mant
    entry["weight"] = f"{name}.w"
    if isinstance(node, Linear):
        entry["op"] = "linear"
        fits8 = mant.size == 0 or (mant.min() >= -128 and mant.max() <= 127)
        exact32 = 2 * bound * (1 << max(g.exp, 0)) < (1 << 31)
        small = mant.size * (g.delay + 1) <= DELAY_DENSE_MAX
        if fits8 and exact32 and (g.delay == 0 or (small and g.delay <= LAVA_MAX_DELAY)):
            return {**entry, "kind": "DelayDense" if g.delay else "Dense",
                    "reason": "Lava's Dense (weights 2w, weight_exp e-1)"}
        why = ("mantissas wider than 8 bits" if not fits8 else
               "sums beyond Lava's int32 Dense" if not exact32 else
               f"delay beyond DelayDense's {LAVA_MAX_DELAY}" if g.delay > LAVA_MAX_DELAY else
               "delay-weight matrix too large for DelayDense")
        return {**entry, "kind": "NcSynapse", "reason": why}
    if isinstance(node, Conv2d):
        entry.update(op="conv", stride=list(node.stride), padding=list(node.padding),
                     dilation=list(node.dilation), groups=int(node.groups))
        geometry = (*node.stride, *node.padding, *node.dilation, *mant.shape[2:],
                    int(node.groups))
        int8 = max(geometry) <= INT8_MAX
        if g.exp == 0 and g.delay == 0 and bound < (1 << (LOIHI2.state_bits - 1)) and int8:
            return {**entry, "kind": "Conv", "reason": "Lava's Conv (exponent 0, no delay)"}
        why = ("Lava's CPU Conv ignores weight_exp" if g.exp else
               "Lava's Conv has no delay" if g.delay else
               "sum beyond Lava's 24-bit Conv" if int8 else
               "groups, kernel, stride, padding or dilation beyond Lava's int8 Conv fields")
    elif isinstance(node, ConvTranspose2d):
        entry.update(op="convt", stride=list(node.stride), padding=list(node.padding),
                     output_padding=list(node.output_padding), dilation=list(node.dilation),
                     groups=int(node.groups))
        why = "Lava has no transposed convolution"
    elif isinstance(node, (SumPool2d, AvgPool2d)):
        entry.update(op="sumpool", kernel=list(node.kernel_size), stride=list(node.stride),
                     padding=list(node.padding), dilation=[1, 1], groups=1)
        why = "pooling with one tap mantissa"
    else:
        raise UserError(f"{name} ({node.op}): no Lava process for this synapse")
    return {**entry, "kind": "NcSynapse", "reason": why}


def lava_spec(net: Network, timesteps: int) -> tuple[dict, dict[str, np.ndarray]]:
    """``(spec, arrays)`` of the Lava network: populations and groups in topological order,
    ``depth`` and the default ``steps`` (``timesteps + depth``) of the pipelined run."""
    lat = pipelined_latency(net)
    depth = max(lat.values(), default=0)
    arrays: dict[str, np.ndarray] = {}
    pops = [_pop_entry(net, n, lat[n], arrays) for n in net.pops]
    groups = [_group_entry(net, n, arrays) for n in net.groups]
    spec = {"format": "nircompile-lava-1", "lava": "lava-nc 0.10",
            "input": {"name": net.input, "shape": list(net.input_shape),
                      "bits": int(net.encoding_bits), "scale": net.input_scale,
                      "signed": net.input_signed,
                      "levels": input_levels(net.encoding_bits)},
            "timesteps": int(timesteps), "depth": int(depth), "steps": int(timesteps) + depth,
            "outputs": dict(net.outputs), "pops": pops, "groups": groups,
            # an Output returning its population's values reshaped (C order): that shape
            "output_shapes": {o: list(net.output_shape(o)) for o in net.outputs
                              if net.output_shape(o) is not None},
            "bit_widths": net.bits.as_dict()}
    return spec, arrays


def write_lava(net: Network, out, timesteps: int) -> dict:
    """Write ``lava_net.py`` and ``lava_net.npz`` through ``out`` (an
    :class:`nircompile.outputs.OutputDir`); returns the report section."""
    refuse_start_states(net, "lava")   # its processes start at u = v = 0
    spec, arrays = lava_spec(net, timesteps)
    out.file("lava_net.py").write_text(RUNTIME.read_text())
    out.write_npz("lava_net.npz", {"__spec__": np.array(json.dumps(spec)),
                                   **{k: np.ascontiguousarray(v) for k, v in arrays.items()}})
    count = {}
    for e in spec["pops"] + spec["groups"]:
        count[e["kind"]] = count.get(e["kind"], 0) + 1
    return {"files": ["lava_net.py", "lava_net.npz"], "lava": spec["lava"],
            "depth": spec["depth"], "steps": spec["steps"], "processes": count,
            "populations": {p["name"]: {"process": p["kind"], "why": p["reason"]}
                            for p in spec["pops"]},
            "groups": {g["name"]: {"process": g["kind"], "why": g["reason"]}
                       for g in spec["groups"]}}
