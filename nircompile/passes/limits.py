"""Chip profiles and resource-limit checks.

A profile is a JSON file (``nircompile/profiles/loihi1.json``, ``loihi2.json``, or a user's
file given with ``--profile FILE``) with sections ``constants``, ``systems`` and ``energy``;
every entry is ``{"value": V, "source": "public source"}`` or
``{"value": V, "assumption": true, "note": "why"}``. :func:`load_profile` is
:func:`nircompile.profile.load_profile`, the one loader every target uses.

Checks (:func:`check_limits`, per population = LIF and per synapse group), with the
*smallest legal tile* of a population being one neuron (tiles may split channels and pixels):

* ``fan_in``: synapses per neuron (:func:`nircompile.geometry.fan_in`), summed over the
  population's groups (conv ``C_in/groups * kh * kw``; transposed conv
  ``C_in/groups * ceil(kh/sh) * ceil(kw/sw)``; linear ``N_in``; pooling ``kh * kw``) must
  not exceed ``input_axons_per_core``: each presynaptic neuron of the tile's receptive field
  arrives on its own input axon, so this is also the input axons the smallest tile needs
  (``input_axons``). With the optional
  ``population_axons`` (Loihi 2 profile) a conv, transposed-conv or pool group takes one
  axon per presynaptic pixel (the channel is the axon's atom): its input axons are its
  kernel taps per output pixel, not its fan-in.
* ``synapse_memory``: the smallest tile's synapses (``fan_in * weight_bits``) must fit
  ``synapse_memory_bits_per_core`` (same count with or without ``conv_weight_sharing``: one
  neuron uses one kernel slice).
* ``neurons_per_core``: reported per population as the minimum number of cores
  ``ceil(neurons / neurons_per_core)`` (a tile of one neuron always fits); the total is
  compared with ``usable_cores`` and the systems (information, not a violation).
* bit widths (quantized graphs): ``|weight_mant| <= 2**(weight_bits-1) - 1`` (and
  ``>= -2**(weight_bits-1)``), ``weight_exp_min <= weight_exp <= weight_exp_max``,
  ``0 < vth_mant < 2**vth_bits``, ``bias_mant`` within ``bias_mant_bits`` signed,
  ``0 <= bias_exp <= bias_exp_max``, ``du, dv < 2**decay_bits``, ``delay <= max_delay``.

All violations are returned at once; ``strict`` turns them into one :class:`UserError`.
"""

from __future__ import annotations

import numpy as np

from nircompile import profile as _core_profile
from nircompile.errors import UserError
from nircompile.geometry import fan_in, fan_in_text, taps_per_pixel
from nircompile.ir import Graph, Linear

# one loader for every target: validation lives in the core
Profile = _core_profile.Profile
load_profile = _core_profile.load_profile


def _ceil_div(a, b):
    return -(-a // b)


def group_input_axons(node, profile) -> int:
    """Input axons one target neuron's tile needs for one synapse group: its fan-in, or with
    ``population_axons`` for a conv, transposed conv or pool, its kernel taps (one axon per
    presynaptic pixel)."""
    if not profile.get("population_axons") or isinstance(node, Linear):
        return fan_in(node)
    return taps_per_pixel(node)


def check_limits(graph: Graph, profile: Profile) -> tuple[list[dict], dict]:
    """``(violations, per_population)`` for a lowered (optionally quantized) graph."""
    P = profile
    shapes = graph.infer_shapes()
    viol, pops = [], {}
    wmax = 2 ** (int(P["weight_bits"]) - 1) - 1
    wmin = -(2 ** (int(P["weight_bits"]) - 1))
    total_cores = 0

    def add(layer, check, value, limit, msg):
        viol.append({"layer": layer, "check": check, "value": value, "limit": limit,
                     "message": msg})

    for n in graph.lif_names():
        lif = graph.node(n)
        groups = [g for g in graph.inputs(n) if graph.node(g).is_synapse]
        fans = {g: fan_in(graph.node(g)) for g in groups}
        fan = sum(fans.values())
        axons = sum(group_input_axons(graph.node(g), P) for g in groups)
        neurons = int(np.prod(shapes[n]))
        cores = _ceil_div(neurons, int(P["neurons_per_core"]))
        total_cores += cores
        mem_bits = fan * int(P["weight_bits"])
        pops[n] = {"neurons": neurons, "fan_in": fan, "groups": fans,
                   "tile_input_axons": axons, "tile_synapse_bits": mem_bits,
                   "min_cores_by_neurons": cores}
        detail = " + ".join(f"{g} {fan_in_text(graph.node(g))}={fans[g]:,}" for g in groups)
        if axons > P["input_axons_per_core"]:
            add(n, "input_axons", axons, P["input_axons_per_core"],
                f"{n}: fan-in {fan:,} ({detail}) needs {axons:,} input axons for the smallest "
                f"tile (1 neuron) > input_axons_per_core {P['input_axons_per_core']:,}")
        if mem_bits > P["synapse_memory_bits_per_core"]:
            add(n, "synapse_memory", mem_bits, P["synapse_memory_bits_per_core"],
                f"{n}: smallest tile needs {mem_bits:,} synapse bits ({fan:,} x "
                f"{P['weight_bits']} bit) > synapse_memory_bits_per_core "
                f"{P['synapse_memory_bits_per_core']:,}")
        q = lif.quant
        if q is not None:
            vmax = 2 ** int(P["vth_bits"]) - 1
            vth = np.asarray(q.vth_mant)
            if vth.max() > vmax or vth.min() < 1:
                add(n, "vth_bits", int(vth.max()), vmax,
                    f"{n}: vth_mant in {int(vth.min())}..{int(vth.max())} outside 1..{vmax}")
            bm = np.asarray(q.bias_mant)
            bbits = int(P["bias_mant_bits"])
            bhi, blo = 2 ** (bbits - 1) - 1, -(2 ** (bbits - 1))
            if bm.size and (bm.max() > bhi or bm.min() < blo):
                add(n, "bias_mant_bits", int(np.abs(bm).max()), bhi,
                    f"{n}: bias_mant in {int(bm.min())}..{int(bm.max())} outside {blo}..{bhi}")
            if not 0 <= q.bias_exp <= P["bias_exp_max"]:
                add(n, "bias_exp", int(q.bias_exp), P["bias_exp_max"],
                    f"{n}: bias_exp {q.bias_exp} outside 0..{P['bias_exp_max']}")
            dmax = 2 ** int(P["decay_bits"]) - 1
            for k in ("du", "dv"):
                d = np.asarray(getattr(q, k))
                if d.size and not (0 <= d.min() and d.max() <= dmax):
                    add(n, "decay_bits", int(d.max()), dmax,
                        f"{n}: {k} {d.min()}..{d.max()} outside 0..{dmax}")
        for g in groups:
            node = graph.node(g)
            if node.delay > P["max_delay"] or node.delay >= 2 ** int(P["delay_bits"]):
                add(g, "delay", int(node.delay), P["max_delay"],
                    f"{g}: delay {node.delay} > max_delay {P['max_delay']}")
            if node.weight_mant is not None:
                wm = np.asarray(node.weight_mant)
                if wm.size and (wm.max() > wmax or wm.min() < wmin):
                    add(g, "weight_bits", int(np.abs(wm).max()), wmax,
                        f"{g}: weight_mant in {int(wm.min())}..{int(wm.max())} outside "
                        f"{wmin}..{wmax} ({P['weight_bits']} bit)")
                e = node.weight_exp
                if e is not None and not P["weight_exp_min"] <= e <= P["weight_exp_max"]:
                    add(g, "weight_exp", int(e), P["weight_exp_max"],
                        f"{g}: weight_exp {e} outside {P['weight_exp_min']}.."
                        f"{P['weight_exp_max']}")
    per_chip = int(P["usable_cores"])
    summary = {"min_cores_by_neurons": total_cores,
               "chips_by_neurons": _ceil_div(total_cores, per_chip),
               "fits_systems": {s: total_cores <= c * per_chip
                                for s, c in profile.systems.items()}}
    return viol, {"populations": pops, "summary": summary}


class CheckLimits:
    """Pass: record every limit violation (no graph change); ``strict`` raises UserError."""

    name = "check-limits"

    def __init__(self, profile: Profile | str = "loihi2", strict: bool = False):
        self.profile = profile if isinstance(profile, Profile) else load_profile(profile)
        self.strict = strict
        self.report: dict = {}
        self.violations: list[dict] = []

    def __call__(self, graph: Graph):
        viol, info = check_limits(graph, self.profile)
        self.violations = viol
        self.report = {"profile": self.profile.name, "profile_file": self.profile.path,
                       "violations": viol, **info}
        if viol and self.strict:
            raise UserError(f"{len(viol)} chip-limit violation(s) with profile "
                            f"{self.profile.name} (--strict): "
                            + "; ".join(v["message"] for v in viol))
        return graph, False
