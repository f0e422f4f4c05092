"""Chip profile for the mapper: every constant with its value and its source (or assumption).

Constants come from the chip profile (``nircompile/profiles/<name>.json`` or a JSON file
given as ``--profile FILE``), loaded and validated by :func:`nircompile.profile.load_profile`,
the loader every target uses (this module adds no validation of its own). Keys the profile
lacks are taken from this package's ``data/constants.json`` (each entry documented there with
its source or ``assumption: true``).

``partitioner`` says which tiling drives cores, chips, placement, latency and energy:
``lava`` (the built-in ``loihi2``) predicts what Lava's Loihi 2 compiler does, from the
``lava_*`` cost-database constants (:mod:`.lava`); ``search`` (``loihi2-optimistic``,
``loihi1``, and a profile that does not say) is this project's own partitioner under the
hardware limits (:mod:`.partition`). Both figures are reported either way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from nircompile.profile import load_profile

DATA = Path(__file__).with_name("data") / "constants.json"

#: the constants the mapper reads, by the profile's own names (one spelling each: the core
#: loader refuses any other); ``mesh`` is built from ``mesh_rows`` and ``mesh_cols``
KEYS = ("cores_per_chip", "usable_cores", "mesh", "neurons_per_core", "input_axons_per_core",
        "output_axons_per_core", "synapse_memory_bits_per_core", "memory_bits_per_core",
        "weight_bits", "delay_bits", "conv_weight_sharing", "synapse_entry_overhead_bits",
        "neuron_state_bits", "input_axon_bits", "output_axon_bits",
        "dendrite_accumulator_bits", "graded_payload_bits", "population_axons", "partitioner",
        "lava_neurons_per_core", "lava_neuron_groups_per_core", "lava_input_axons_per_core",
        "lava_axon_map_entries_per_core", "lava_synapse_memory_units_per_core",
        "lava_dense_units_per_synapse", "lava_conv_units_per_weight")


#: mapper op-figure key -> profile "energy" key
OPS_ALIASES = {"synop_pJ": "e_synop_pj", "synop_ns": "t_synop_ns",
               "neuron_inactive_pJ": "e_neuron_update_inactive_pj",
               "neuron_active_pJ": "e_neuron_update_active_pj",
               "neuron_inactive_ns": "t_neuron_update_min_ns",
               "neuron_active_ns": "t_neuron_update_max_ns",
               "spike_in_tile_pJ": "e_spike_in_tile_pj", "spike_in_tile_ns": "t_spike_in_tile_ns",
               "hop_ew_pJ": "e_hop_ew_pj", "hop_ns_pJ": "e_hop_ns_pj",
               "hop_ew_ns": "t_hop_ew_ns", "hop_ns_ns": "t_hop_ns_ns",
               "barrier_min_ns": "t_barrier_min_ns", "barrier_max_ns": "t_barrier_max_ns"}


@lru_cache(maxsize=1)
def supplementary() -> dict:
    return json.loads(DATA.read_text())


def _entry(v) -> dict:
    if isinstance(v, dict) and "value" in v:
        return v
    return {"value": v, "source": "profile file"}


def _load_raw(name_or_path: str) -> tuple[str, dict, str, str]:
    """``(name, raw dict, where, family)``: the profile as validated by the core loader
    (built-in name or JSON file; every bad value is a UserError there)."""
    prof = load_profile(name_or_path)
    return (prof.name, dict(prof.raw), f"nircompile.profile.load_profile ({prof.path})",
            prof.family)


def _find(raw: dict, key: str):
    """Look ``key`` up in the profile, also one level down (sections)."""
    if key in raw:
        return raw[key]
    for sect in raw.values():
        if isinstance(sect, dict) and "value" not in sect and key in sect:
            return sect[key]
    return None


@dataclass
class ChipProfile:
    name: str
    family: str  # loihi1 | loihi2: the profile's family (nircompile.profile), the supplementary set
    where: str
    constants: dict = field(default_factory=dict)  # key -> {"value", "source"|"assumption"}
    systems: dict = field(default_factory=dict)     # name -> {"chips", "grid", "source"}
    ops: dict = field(default_factory=dict)         # per-op figures, labeled

    def __getattr__(self, key):
        c = self.__dict__.get("constants", {})
        if key in c:
            return c[key]["value"]
        raise AttributeError(key)

    def op(self, key: str) -> float:
        return float(self.ops[key]["value"])

    def limits(self) -> dict[str, int]:
        """Per-core resource limits the partitioner enforces (None: not limited)."""
        return {"neurons": self.neurons_per_core,
                "input_axons": self.input_axons_per_core,
                "output_axons": self.output_axons_per_core,
                "synapse_bits": self.synapse_memory_bits_per_core,
                "memory_bits": self.memory_bits_per_core}

    def to_json(self) -> dict:
        return {"name": self.name, "family": self.family, "loaded_from": self.where,
                "constants": self.constants, "systems": self.systems, "ops": self.ops}


def load(name_or_path: str = "loihi2") -> ChipProfile:
    name, raw, where, fam = _load_raw(name_or_path)
    sup = supplementary()
    consts = {}
    for key in KEYS:
        v = _find(raw, key)
        if key == "mesh" and v is None and _find(raw, "mesh_rows") is not None:
            r, c = _entry(_find(raw, "mesh_rows")), _entry(_find(raw, "mesh_cols"))
            v = {"value": [r["value"], c["value"]],
                 "source": r.get("source") or r.get("note", "chip profile"),
                 **({"assumption": True} if r.get("assumption") else {})}
        if v is not None:
            e = dict(_entry(v))
            if not e.get("source"):
                e["source"] = e.get("note") or e.get("reason") or "chip profile"
            e["from"] = "profile"
        else:
            e = dict(sup[fam][key])
            e["from"] = "loihi2_map/data/constants.json"
        if key == "mesh" and e["value"] is not None:
            e["value"] = [int(x) for x in e["value"]]
        consts[key] = e
    systems = {k: dict(v) for k, v in sup["systems"].items()}
    rs = raw.get("systems")
    if isinstance(rs, dict):
        for k, v in rs.items():
            chips = v.get("chips", v.get("value")) if isinstance(v, dict) else v
            if isinstance(chips, dict):
                chips = chips.get("value")
            s = systems.setdefault(k, {"grid": None, "source": "chip profile"})
            s["chips"] = int(chips)
            s["from"] = "profile"
    for k, s in systems.items():
        if not s.get("grid"):
            n = s["chips"]
            a = int(n ** 0.5)
            while n % a:
                a -= 1
            s["grid"] = [a, n // a]
    ops = dict(sup["ops"])
    en = raw.get("energy") or {}
    for mine, theirs in OPS_ALIASES.items():  # the profile's figures win where present
        if theirs in en:
            ops[mine] = dict(_entry(en[theirs]), **{"from": "profile"})
    return ChipProfile(name=name, family=fam, where=where, constants=consts, systems=systems,
                       ops=ops)


def default_rate() -> float:
    return float(supplementary()["default_firing_rate"]["value"])
