"""Chip profiles: the one loader and validator every target uses.

A profile is a JSON object (a built-in ``nircompile/profiles/<name>.json`` or a user's file
given with ``--profile FILE``) with sections ``constants``, ``systems`` and ``energy``; every
entry is ``{"value": V, "source": "public source"}`` or
``{"value": V, "assumption": true, "note": "why"}``.

:func:`load_profile` validates every value once, whichever target reads the profile
(``loihi2-sim`` through the passes, ``loihi2`` through the mapper): counts are positive
integers within a sane range, bit widths and exponents are integers in a range, booleans are
``true``/``false``, choices are one of their words, energy figures are finite non-negative
numbers. Keys this module does not know must be finite numbers, booleans or short strings.
A bad value is a :class:`~nircompile.errors.UserError` with one line naming the key and the
fix. Files larger than :data:`MAX_BYTES`, nesting deeper than JSON allows Python to parse and
integers with thousands of digits are refused the same way (no RecursionError, OverflowError
or ValueError escapes).
"""

from __future__ import annotations

import difflib

import json
import math
from importlib import resources
from pathlib import Path

from nircompile.errors import UserError

#: built-in profile names (``nircompile/profiles/<name>.json``)
BUILTIN = ("loihi1", "loihi2", "loihi2-optimistic")
#: chip families (``"family"`` of a profile; default loihi2, or that of the built-in profile
#: its ``"base"`` names): which set of supplementary constants fills what a profile lacks
FAMILIES = ("loihi1", "loihi2")
MAX_BYTES = 1 << 20
SECTIONS = ("constants", "systems", "energy")
#: top-level keys that hold text (everything else at top level must be a section)
TEXT_KEYS = ("name", "description", "family", "base", "_doc")

REQUIRED = {
    "constants": ["cores_per_chip", "usable_cores", "mesh_rows", "mesh_cols",
                  "neurons_per_core", "input_axons_per_core", "output_axons_per_core",
                  "synapse_memory_bits_per_core", "weight_bits", "weight_exp_min",
                  "weight_exp_max", "vth_bits", "bias_mant_bits", "bias_exp_max", "decay_bits",
                  "delay_bits", "max_delay", "conv_weight_sharing"],
    "systems": ["oheo-gulch", "kapoho-point", "hala-point"],
}

# kind: ("int", lo, hi) integers in [lo, hi]; ("count", hi) integers in [1, hi];
# ("count_or_null", hi); ("bool",); ("number", lo, hi) finite numbers; ("choice", words)
_C = {
    **{k: ("count", 1 << 16) for k in (
        "cores_per_chip", "usable_cores", "mesh_rows", "mesh_cols")},
    **{k: ("count", 1 << 24) for k in (
        "neurons_per_core", "input_axons_per_core", "output_axons_per_core",
        "lava_neurons_per_core", "lava_neuron_groups_per_core", "lava_input_axons_per_core",
        "lava_axon_map_entries_per_core", "lava_synapse_memory_units_per_core")},
    **{k: ("count", 1 << 40) for k in ("synapse_memory_bits_per_core", "synapses_per_chip")},
    "memory_bits_per_core": ("count_or_null", 1 << 40),
    **{k: ("int", 1, 32) for k in ("weight_bits", "vth_bits", "bias_mant_bits", "decay_bits")},
    "delay_bits": ("int", 1, 16),
    "state_bits": ("int", 1, 64),
    "weight_exp_min": ("int", -64, 64),
    "weight_exp_max": ("int", -64, 64),
    "bias_exp_max": ("int", 0, 64),
    "max_delay": ("int", 0, 1 << 16),
    **{k: ("int", 0, 1 << 12) for k in (
        "synapse_entry_overhead_bits", "neuron_state_bits", "input_axon_bits",
        "output_axon_bits", "dendrite_accumulator_bits")},
    "graded_payload_bits": ("int", 0, 64),
    **{k: ("bool",) for k in ("conv_weight_sharing", "population_axons")},
    "partitioner": ("choice", ("lava", "search")),
    **{k: ("number", 1e-6, 64.0) for k in ("lava_dense_units_per_synapse",
                                           "lava_conv_units_per_weight")},
}
KINDS = {"constants": _C}
MAX_TEXT = 4096


class Profile(dict):
    """A validated profile: ``p["neurons_per_core"]`` is the checked value of a constant,
    ``p.raw`` the file's entries (sources and notes), ``p.systems`` chips per system."""

    def __init__(self, name: str, values: dict, raw: dict, path: str, family: str = "loihi2"):
        super().__init__(values)
        self.name, self.raw, self.path, self.family = name, raw, path, family

    @property
    def systems(self) -> dict[str, int]:
        return {k: v["value"] for k, v in self.raw.get("systems", {}).items()}


def _fail(where: str, key: str, problem: str, fix: str):
    raise UserError(f"profile {where}: {key} {problem}; {fix}")


def _short(v) -> str:
    r = repr(v) if isinstance(v, (bool, int, float, str, type(None))) else type(v).__name__
    return r if len(r) <= 40 else r[:37] + "..."


def _key(k) -> str:
    """A key for a message: control characters (newlines, ANSI escapes) escaped, at most 40
    characters."""
    k = str(k)
    if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in k):
        k = repr(k)[1:-1]
    return k if len(k) <= 40 else k[:37] + "..."


def _printable(text: str) -> str:
    """``text`` with control characters (newlines, ANSI escapes) shown as Python escapes."""
    text = str(text)
    return repr(text)[1:-1] if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in text) else text


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs):
    """``object_pairs_hook``: a JSON object naming a key twice is refused (json keeps the
    last silently, so ``neurons_per_core`` 0 then 8192 would read as 8192)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _as_int(v):
    """``v`` as an int when it is an integral number (not a bool), else None."""
    if isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    if isinstance(v, float) and math.isfinite(v) and v.is_integer() and abs(v) <= 2 ** 53:
        return int(v)
    return None


def check_value(where: str, full: str, key: str, v, kind):
    """The validated value of one entry (raises UserError naming ``full``)."""
    k = kind[0]
    if k == "bool":
        if not isinstance(v, bool):
            _fail(where, full, f"is {_short(v)}, not true/false", "use true or false")
        return v
    if k == "choice":
        if v not in kind[1]:
            _fail(where, full, f"is {_short(v)}, not one of {', '.join(kind[1])}",
                  f"use one of {', '.join(kind[1])}")
        return v
    if k == "count_or_null" and v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or \
            (isinstance(v, float) and not math.isfinite(v)):
        _fail(where, full, f"is {_short(v)}, not a number", "use a number")
    if v < 0 and not (k == "int" and kind[1] < 0) and not (k == "number" and kind[1] < 0):
        _fail(where, full, f"is negative ({_short(v)})",
              "use a positive integer" if k.startswith("count") else "use a value >= 0")
    if k == "number":
        lo, hi = kind[1], kind[2]
        if not lo <= v <= hi:
            _fail(where, full, f"is {_short(v)}, outside {lo:g}..{hi:g}",
                  f"use a number in {lo:g}..{hi:g}")
        return float(v)
    lo, hi = (1, kind[1]) if k in ("count", "count_or_null") else (kind[1], kind[2])
    iv = _as_int(v)
    if iv is None:
        _fail(where, full, f"is {_short(v)}, not an integer", "use a whole number")
    if not lo <= iv <= hi:
        what = "a positive integer" if lo == 1 else "an integer"
        _fail(where, full, f"is {_short(v)}, outside {lo:,}..{hi:,}",
              f"use {what} in {lo:,}..{hi:,}")
    return iv


def _check_other(where: str, full: str, v):
    """Keys without a declared kind: finite numbers, booleans or short text."""
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, str):
        if len(v) > MAX_TEXT:
            _fail(where, full, "is a string over 4,096 characters", "shorten it")
        return v
    if isinstance(v, int) and not isinstance(v, bool):
        if abs(v) > 2 ** 63:
            _fail(where, full, f"is {_short(v)}, too large", "use a value below 2**63")
        return v
    if isinstance(v, float):
        if not math.isfinite(v) or abs(v) > 1e15:
            _fail(where, full, f"is {_short(v)}, not a finite number below 1e15",
                  "use a finite number")
        return v
    if isinstance(v, list) and len(v) <= 8 and all(_as_int(x) is not None for x in v):
        return [check_value(where, full, "", x, ("count", 1 << 16)) for x in v]
    _fail(where, full, f"is a {type(v).__name__}, not a number", "use a number")


def _read(name: str) -> tuple[str, str]:
    if name in BUILTIN:
        text = resources.files("nircompile").joinpath(f"profiles/{name}.json").read_text()
        return text, f"{name} (built-in)"
    p = Path(name)
    if not p.is_file():
        raise UserError(f"--profile {name!r} is neither a built-in profile "
                        f"({', '.join(BUILTIN)}) nor an existing JSON file; check the name")
    try:
        size = p.stat().st_size
        if size > MAX_BYTES:
            raise UserError(f"profile {p}: file is {size:,} bytes (over {MAX_BYTES:,}); a "
                            "chip profile is a small JSON object")
        return p.read_text(encoding="utf-8"), _printable(str(p))
    except UnicodeDecodeError as exc:
        raise UserError(f"profile {p} is not UTF-8 text ({exc.reason}); fix the file") from exc
    except OSError as exc:
        raise UserError(f"profile {p} cannot be read ({exc.strerror}); check the path") from exc


def load_profile(name_or_path: str | Path = "loihi2") -> Profile:
    """Load and validate a built-in profile (:data:`BUILTIN`) or a JSON file."""
    name = str(name_or_path)
    text, where = _read(name)
    try:
        raw = json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise UserError(f"profile {where} names the key {_key(exc.args[0])} twice; keep one "
                        "entry per key") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"profile {where} is not valid JSON ({exc}); fix the file") from exc
    except RecursionError:
        raise UserError(f"profile {where} nests too deeply to be a chip profile; write "
                        "sections of {name: {value, source}} entries") from None
    except ValueError as exc:   # e.g. an integer literal with thousands of digits
        raise UserError(f"profile {where} holds a number Python refuses to read "
                        f"({str(exc)[:80]}); use ordinary numbers") from None
    if not isinstance(raw, dict):
        raise UserError(f"profile {where} must be a JSON object with 'constants' and 'systems'")
    for key, v in raw.items():
        if key in SECTIONS:
            continue
        if key not in TEXT_KEYS:
            _fail(where, f"top-level key {_key(key)}", "is not a profile section",
                  f"use only {', '.join(SECTIONS)} (and {', '.join(TEXT_KEYS[:4])})")
        if not isinstance(v, str) or len(v) > MAX_TEXT:
            _fail(where, key, "is not a short string", "write text")
    values = {}
    for section in SECTIONS:
        entries = raw.get(section, {})
        if not isinstance(entries, dict):
            _fail(where, f"'{section}'", "is not an object", "make it {name: {value, source}}")
        kinds = KINDS.get(section, {})
        for key in entries:
            if section == "constants" and key not in kinds:   # one spelling per constant
                close = difflib.get_close_matches(str(key), list(kinds), n=1, cutoff=0.6)
                _fail(where, f"{section}.{_key(key)}", "is not a constant nircompile knows",
                      (f"did you mean {close[0]}? " if close else "") +
                      "use the names of nircompile/profiles/loihi2.json")
        for key in REQUIRED.get(section, []):
            if key not in entries:
                _fail(where, f"{section}.{key}", "is missing",
                      f'add "{key}": {{"value": ..., "source": "..."}} or mark it '
                      '"assumption": true')
        kinds = KINDS.get(section, {})
        for key, e in entries.items():
            full = f"{section}.{_key(key)}"
            if not isinstance(e, dict) or "value" not in e:
                _fail(where, full, "has no 'value'", 'write {"value": V, "source": "..."}')
            if not (isinstance(e.get("source"), str) and e["source"].strip()) and \
                    e.get("assumption") is not True:
                _fail(where, full, "names no source", 'add "source": "..." or '
                      '"assumption": true')
            for k2, v2 in e.items():
                if k2 != "value" and not isinstance(v2, (str, bool)):
                    _fail(where, f"{full}.{_key(k2)}", "is not text or true/false",
                          "keep notes as strings")
            v = e["value"]
            if section == "systems":
                e_val = check_value(where, full, key, v, ("count", 1 << 20))
            elif section == "energy":
                e_val = check_value(where, full, key, v, ("number", 0.0, 1e12))
            elif key in kinds:
                e_val = check_value(where, full, key, v, kinds[key])
            else:
                e_val = _check_other(where, full, v)
            if section == "constants":
                values[key] = e_val
    _cross_checks(where, values)
    return Profile(_printable(raw.get("name", Path(name).stem)), values, raw, where,
                   _family(where, raw))


def _family(where: str, raw: dict) -> str:
    """The profile's chip family: its ``family``, else that of the built-in profile its
    ``base`` names, else loihi2 (never guessed from a name)."""
    fam = raw.get("family")
    if fam is None and raw.get("base") in BUILTIN and raw.get("base") != raw.get("name"):
        fam = load_profile(raw["base"]).family
    fam = fam or "loihi2"
    if fam not in FAMILIES:
        _fail(where, "family", f"is {_short(fam)}, not a chip family", f"use one of "
              f"{', '.join(FAMILIES)}")
    return fam


def _cross_checks(where: str, c: dict) -> None:
    if c["weight_exp_min"] > c["weight_exp_max"]:
        _fail(where, "constants.weight_exp_min", f"({c['weight_exp_min']}) exceeds "
              f"weight_exp_max ({c['weight_exp_max']})", "swap or fix them")
    if c["usable_cores"] > c["cores_per_chip"]:
        _fail(where, "constants.usable_cores", f"({c['usable_cores']:,}) exceeds "
              f"cores_per_chip ({c['cores_per_chip']:,})", "lower it")
    if c["usable_cores"] > c["mesh_rows"] * c["mesh_cols"]:
        _fail(where, "constants.usable_cores", f"({c['usable_cores']:,}) exceeds the "
              f"{c['mesh_rows']} x {c['mesh_cols']} mesh", "fix mesh_rows/mesh_cols")
    if c["max_delay"] >= 2 ** c["delay_bits"]:
        _fail(where, "constants.max_delay", f"({c['max_delay']}) does not fit "
              f"delay_bits ({c['delay_bits']})", "lower max_delay or raise delay_bits")
