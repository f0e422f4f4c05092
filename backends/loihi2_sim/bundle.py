"""Compiled bundle: ``network.json`` + ``weights.npz`` (format in ``docs/bundle.md``).

:func:`write_bundle` writes both deterministically (sorted keys, fixed zip timestamps), so
the same graph gives byte-identical files; :func:`load_bundle` rebuilds the integer network
as a lowered IR graph that simulates bit for bit like the original. ``network.json`` holds
the bit widths the network was quantized for (``bit_widths``, the fields of
:class:`nircompile.intsem.BitWidths`; a bundle without them has the loihi2 widths); weight
mantissas are stored in the smallest signed integer type that holds ``weight_bits``.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from nircompile.errors import UserError
from nircompile.intsem import BitWidths, input_levels
from nircompile.ir import (LIF, AvgPool2d, Conv2d, ConvTranspose2d, Flatten, Graph, Input,
                           Linear, LIFQuant, Output, SumPool2d)

from nircompile.lowered import WIDTHS_META, build_network

FORMAT = "nircompile-loihi2-bundle"
VERSION = 1
#: weight mantissa dtype per ``weight_bits`` (at most 8, 16, 32)
_WEIGHT_DTYPES = ((8, "int8"), (16, "int16"), (32, "int32"))
_LAYOUT = {
    "Conv2d": "torch Conv2d [C_out, C_in/groups, kh, kw]",
    "ConvTranspose2d": "torch ConvTranspose2d [C_in, C_out/groups, kh, kw]",
    "Linear": "torch Linear [N_out, N_in] (inputs flattened C-order from (C, H, W))",
    "SumPool2d": "scalar: every tap has this mantissa",
    "AvgPool2d": "scalar: every tap has this mantissa",
}


def _decay_json(d):
    """A decay constant for network.json: an int, or a list per channel."""
    a = np.asarray(d, np.int64).reshape(-1)
    return int(a[0]) if a.size == 1 else [int(v) for v in a]


def _decay_arr(d):
    return int(d) if not isinstance(d, list) else np.asarray(d, np.int64)


def _weight_dtype(weight_bits: int) -> str:
    for bits, name in _WEIGHT_DTYPES:
        if weight_bits <= bits:
            return name
    raise UserError(f"bundle: weight_bits {weight_bits} exceeds 32; use a profile with "
                    "weight_bits <= 32")


def _input_scale(v) -> float:
    """A bundle's input ``scale``: a power of two between 2**-64 and 2**64."""
    import math
    try:
        s = float(v)
        ok = math.isfinite(s) and s > 0 and math.frexp(s)[0] == 0.5 and abs(math.log2(s)) <= 64
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"bundle: input encoding scale {v!r} is not a power of two; "
                        "recompile the model")
    return s


def bundle_dicts(graph: Graph) -> tuple[dict, dict[str, np.ndarray]]:
    """``(network.json content, weights.npz arrays)``."""
    net = build_network(graph)
    wdt = _weight_dtype(net.bits.weight_bits)
    arrays: dict[str, np.ndarray] = {}
    pops, groups = [], []
    for i, (n, p) in enumerate(net.pops.items()):
        q = p.q
        key = f"p{i:03d}"
        arrays[f"{key}.vth_mant"] = np.asarray(q.vth_mant, np.int32).reshape(-1)
        arrays[f"{key}.bias_mant"] = np.asarray(q.bias_mant, np.int32).reshape(-1)
        arrays[f"{key}.scale"] = np.asarray(q.scale, np.float32).reshape(-1)
        pops.append({
            "name": n, "shape": list(p.shape), "neurons": int(np.prod(p.shape)),
            "du": _decay_json(q.du), "dv": _decay_json(q.dv), "vth_mant": f"{key}.vth_mant",
            "bias_mant": f"{key}.bias_mant", "bias_exp": int(q.bias_exp),
            "scale": f"{key}.scale", "reset": p.node.reset,
            "start_offset": int(p.start_offset), "synapse_groups": list(p.groups),
            "block": net.block_of(n),
        })
        if getattr(q, "bias_to_u", False):
            pops[-1]["bias_to_u"] = True          # docs/semantics.md: bias added to u
        if not getattr(p.node, "reset_delay", True):
            pops[-1]["reset_delay"] = False       # immediate reset
        for k in ("v_init", "u_init"):          # only when set: the start state
            a = getattr(q, k, None)
            if a is not None and np.any(np.asarray(a)):
                arrays[f"{key}.{k}"] = np.asarray(a, np.int32).reshape(-1)
                pops[-1][k] = f"{key}.{k}"
    flat_of = {}
    for gname, grp in net.groups.items():
        if grp.recurrent:
            continue
        src = graph.inputs(gname)[0]
        if isinstance(graph.node(src), Flatten):
            flat_of[gname] = src
    for j, (gname, g) in enumerate(net.groups.items()):
        node = g.node
        key = f"g{j:03d}.weight_mant"
        arrays[key] = np.asarray(node.weight_mant, wdt)
        row = {"name": gname, "source": g.src, "target": g.target, "kind": g.kind,
               "flatten": flat_of.get(gname), "in_shape": list(g.in_shape),
               "out_shape": list(g.out_shape),
               "weight": {"key": key, "layout": _LAYOUT[g.kind], "dtype": wdt,
                          "shape": list(np.shape(node.weight_mant))},
               "weight_exp": int(node.weight_exp), "delay": int(node.delay or 0),
               "graded_input": g.graded, "block": net.block_of(gname)}
        if g.recurrent:
            row["recurrent"] = True   # reads its own population's spikes of the previous step
        if isinstance(node, (Conv2d, ConvTranspose2d)):
            row.update(kernel=list(np.shape(node.weight_mant)[2:]), stride=list(node.stride),
                       padding=list(node.padding), dilation=list(node.dilation),
                       groups=int(node.groups))
            if isinstance(node, ConvTranspose2d):
                row["output_padding"] = list(node.output_padding)
        elif isinstance(node, (SumPool2d, AvgPool2d)):
            row.update(kernel=list(node.kernel_size), stride=list(node.stride),
                       padding=list(node.padding))
        groups.append(row)
    top = input_levels(net.encoding_bits)
    s = net.input_scale
    frame = "x" if s == 1 else f"x / {s:g}"
    doc = {
        "format": FORMAT, "version": VERSION,
        "semantics": "nircompile loihi2-sim integer model v1 (docs/semantics.md)",
        "bit_widths": net.bits.as_dict(),
        "input": {"name": net.input, "shape": list(net.input_shape),
                  "encoding": {"kind": "graded", "bits": net.encoding_bits, "scale": s,
                               "signed": net.input_signed,
                               "formula": f"q = clip(round({frame} * {top}), "
                                          f"{-top if net.input_signed else 0}, {top}), the "
                                          "same frame at every timestep"}},
        "populations": pops, "synapse_groups": groups,
        "outputs": [{"name": o, "population": l, **(
            {"shape": list(net.output_shape(o))} if net.output_shape(o) else {})}
            for o, l in net.outputs.items()],
        "blocks": {k: v for k, v in sorted(net.blocks.items())
                   if k in net.pops or k in net.groups},
        "totals": {"populations": len(pops), "synapse_groups": len(groups),
                   "neurons": int(sum(p["neurons"] for p in pops)),
                   "synapse_mantissas": int(sum(np.size(v) for k, v in arrays.items()
                                                if k.endswith("weight_mant")))},
    }
    return doc, arrays


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A ``.npz`` (readable by ``numpy.load``) with fixed timestamps and sorted members,
    stored without compression, as ``numpy.savez`` does: quantized weights hardly compress
    (the full-width detector's 14.39 MB of arrays deflated to 14.395 MB, in 0.69 s on a
    2-core AMD EPYC)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for k in sorted(arrays):
            a = io.BytesIO()
            np.lib.format.write_array(a, np.ascontiguousarray(arrays[k]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def write_bundle(graph: Graph, out) -> list[Path]:
    """Write ``network.json`` and ``weights.npz`` for a lowered, quantized graph. ``out``: an
    :class:`nircompile.outputs.OutputDir` (files are staged and committed by the CLI) or a
    directory path."""
    doc, arrays = bundle_dicts(graph)
    text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
    blob = npz_bytes(arrays)
    if hasattr(out, "file"):
        p1, p2 = out.file("network.json"), out.file("weights.npz")
    else:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        p1, p2 = d / "network.json", d / "weights.npz"
    p1.write_text(text)
    p2.write_bytes(blob)
    return [p1, p2]


def load_bundle(path) -> Graph:
    """Rebuild the lowered integer graph of a bundle directory (with its ``bit_widths`` in
    ``graph.meta``). Float fields are derived: synapse ``weight = weight_mant * 2**weight_exp``
    (integer units of the target population), LIF ``beta = 1 - dv/2**decay_bits``,
    ``threshold = vth_mant / scale``."""
    d = Path(path)
    try:
        doc = json.loads((d / "network.json").read_text())
        with np.load(d / "weights.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        raise UserError(f"{d} is not a readable loihi2 bundle ({exc})") from exc
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise UserError(f"{d}/network.json is not a {FORMAT} v{VERSION} file")
    raw_widths = doc.get("bit_widths", {})
    known = set(BitWidths().as_dict())
    if not isinstance(raw_widths, dict) or any(
            k not in known or isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 64
            for k, v in raw_widths.items()):
        raise UserError(f"{d}/network.json: bit_widths must map {', '.join(sorted(known))} to "
                        "integers in 0..64")
    widths = BitWidths.from_profile(raw_widths)
    wdt = _weight_dtype(widths.weight_bits)
    one = widths.decay_one
    g = Graph(meta={"blocks": dict(doc.get("blocks", {})), "source": {"bundle": str(d)},
                    WIDTHS_META: widths.as_dict()})
    inp = doc["input"]
    g.add(inp["name"], Input(shape=tuple(inp["shape"]),
                             encoding_bits=int(inp["encoding"]["bits"]),
                             scale=_input_scale(inp["encoding"].get("scale", 1.0)),
                             signed=inp["encoding"].get("signed", False) is True))
    groups = {r["name"]: r for r in doc["synapse_groups"]}
    for p in doc["populations"]:
        recurrent = None
        for gname in p["synapse_groups"]:
            r = groups[gname]
            wm = arrays[r["weight"]["key"]].astype(wdt).reshape(r["weight"]["shape"])
            e = int(r["weight_exp"])
            wf = (wm.astype(np.float64) * 2.0 ** e).astype(np.float32)
            kind = r["kind"]
            common = dict(weight_mant=wm, weight_exp=e, delay=int(r["delay"]))
            if kind == "Conv2d":
                node = Conv2d(weight=wf, stride=r["stride"], padding=r["padding"],
                              dilation=r["dilation"], groups=r["groups"], **common)
            elif kind == "ConvTranspose2d":
                node = ConvTranspose2d(weight=wf, stride=r["stride"], padding=r["padding"],
                                       output_padding=r["output_padding"],
                                       dilation=r["dilation"], groups=r["groups"], **common)
            elif kind == "Linear":
                node = Linear(weight=wf, **common)
            elif kind in ("SumPool2d", "AvgPool2d"):
                cls = SumPool2d if kind == "SumPool2d" else AvgPool2d
                node = cls(kernel_size=r["kernel"], stride=r["stride"], padding=r["padding"],
                           **common)
            else:
                raise UserError(f"bundle synapse group {gname}: unknown kind {kind!r}")
            if r.get("recurrent"):
                recurrent = node
                continue
            src = r["source"]
            if r.get("flatten"):
                if r["flatten"] not in g:
                    g.add(r["flatten"], Flatten(), [src])
                src = r["flatten"]
            g.add(gname, node, [src])
        shape = tuple(p["shape"])
        c = shape[0]
        bc = (-1,) + (1,) * (len(shape) - 1)

        def shaped(a):   # a per-neuron array back in the population's shape
            a = np.asarray(a)
            return a.reshape(shape) if a.size == int(np.prod(shape)) and a.size != c else a

        vth = shaped(arrays[p["vth_mant"]].astype(np.int64))
        scale = arrays[p["scale"]].astype(np.float32)
        du, dv = _decay_arr(p["du"]), _decay_arr(p["dv"])
        du = shaped(du) if isinstance(du, np.ndarray) else du
        dv = shaped(dv) if isinstance(dv, np.ndarray) else dv
        q = LIFQuant(du=du, dv=dv, vth_mant=vth,
                     bias_mant=shaped(arrays[p["bias_mant"]].astype(np.int64)),
                     bias_exp=int(p["bias_exp"]), scale=scale,
                     bias_to_u=bool(p.get("bias_to_u", False)))
        start = {}
        for k, fk in (("v_init", "mem_init"), ("u_init", "syn_init")):
            if k in p:
                a = arrays[p[k]].astype(np.int64)
                if np.any(np.abs(a) > widths.v_max):
                    raise UserError(f"{d}/network.json: {p['name']} {k} is outside the "
                                    f"{widths.state_bits}-bit state range")
                setattr(q, k, shaped(a))
                start[fk] = shaped(a)

        def param(a):    # a float parameter: scalar, (C, 1, 1) or per neuron
            a = np.asarray(a, np.float32)
            if a.shape == shape and a.size != c:
                return a
            return a.reshape(bc) if a.size > 1 else a.reshape(())

        S = np.maximum(scale, 1e-30)
        thr = (vth / (S.reshape(bc) if vth.shape == shape and vth.size != c else S))
        thr = np.asarray(thr, np.float32)
        if thr.size != c and not (thr.shape == shape):
            thr = np.float32(thr.reshape(-1)[0])
        unit = float(1 << widths.state_shift)
        for fk, a in start.items():   # the float start state: v_init / (64 S)
            per = a.shape == shape and a.size != c
            start[fk] = param(np.asarray(a / (unit * (S.reshape(bc) if per else S)),
                                         np.float32))
        beta = np.asarray(1 - np.asarray(dv, np.float64) / one, np.float32)
        alpha = np.asarray((one - 1 - np.asarray(du, np.float64)) / one, np.float32)
        g.add(p["name"], LIF(beta=param(beta), threshold=param(thr),
                             reset=p["reset"], quant=q, start_offset=int(p["start_offset"]),
                             alpha=None if np.all(np.asarray(du) == one - 1) else param(alpha),
                             recurrent=recurrent, reset_delay=bool(p.get("reset_delay", True)),
                             **start),
              [n for n in p["synapse_groups"] if not groups[n].get("recurrent")])
    for o in doc["outputs"]:
        g.add(o["name"], Output(), [o["population"]])
    g.check()
    return g
