"""Self-contained HTML report: ``write_html(report, path, spikes=None, images=None)``.

One file, no external resources: charts are PNGs (matplotlib, Agg backend) embedded as
base64 ``data:`` URIs, styles are inline. Sections, in this order, each present when the
report has what it needs (a report from any target renders; unknown or oddly shaped sections
fall back to generic tables):

1. **Check these first**: the run's warnings;
2. **Summary**: model, target, timesteps, input, and the headline figures (parity verdict,
   energy per frame, cores and chips, wall time);
3. **Does the chip match the float model?** (``parity``): verdict, agreement per reference,
   per-layer spike agreement bars for every reference, float vs chip firing rates;
4. **How active is each layer?** (``layers``): firing-rate and synaptic-event bars, table;
5. **Spike raster**: spikes over time of chosen populations (needs ``spikes``: the arrays of
   ``spikes.npz``; default populations: first, middle and output layers);
6. **Energy per frame** (``energy``);
7. **Where it sits on the chip** (``mapping``): the core map picture (``images["core_map"]``,
   PNG bytes of ``core_map.png``), totals, cores and utilisation per layer;
8. **What the compiler did** (``passes``): passes run, calibration, quantization, limits;
9. **Other report sections**: everything else as key/value tables.
"""

from __future__ import annotations

import base64
import html
import io
import math
import re
from pathlib import Path

import numpy as np

_LAYER_CHARTS = (("firing_rate", "Firing rate (spikes / neuron / step)"),
                 ("synaptic_events", "Synaptic events"),
                 ("spike_agreement", "Spike agreement"),
                 ("agreement", "Spike agreement"),
                 ("cores", "Cores"))
_HEADER_KEYS = ("tool", "target", "model", "timesteps", "input", "timing")
_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;
max-width:1200px;color:#1d232a;background:#fff;padding:0 16px}
h1{font-size:1.6em;margin:.2em 0}h2{font-size:1.25em;border-bottom:2px solid #d8dee4;
padding-bottom:4px;margin-top:1.6em}h3{font-size:1.05em;margin:1em 0 .4em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.86em}
th,td{border:1px solid #d8dee4;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f3f5f7}td.num{text-align:right;font-variant-numeric:tabular-nums}
tr:nth-child(even) td{background:#fafbfc}
.meta td:first-child{font-weight:600;background:#f3f5f7}
.warn{background:#fff8c5;border:1px solid #d4a72c;padding:6px 10px;border-radius:4px;
margin:4px 0}.ok{color:#1a7f37;font-weight:700}.bad{color:#cf222e;font-weight:700}
img{max-width:100%;height:auto;display:block;margin:.4em 0 1em}
.scroll{max-height:520px;overflow:auto;border:1px solid #eee;margin-bottom:1em}
.scroll table{margin:0}code{font-size:.85em}
ol.passes li{margin:.25em 0}ol.passes ul,td ul{margin:.1em 0;padding-left:1.2em}
footer{margin-top:2em;color:#6e7781;font-size:.8em}
"""


# formatting -----------------------------------------------------------------------------------
def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == 0:
            return "0"
        if abs(v) >= 1e6 or abs(v) < 1e-3:
            return f"{v:.4g}"
        if abs(v) >= 1000:
            return f"{v:,.1f}"
        return f"{v:,.4f}".rstrip("0").rstrip(".")
    if isinstance(v, int):
        return f"{v:,}"
    if v is None:
        return "–"
    if isinstance(v, list):
        return _list_text([_fmt(x) for x in v])
    if isinstance(v, dict):
        return _list_text([f"{k}: {_fmt(x)}" for k, x in v.items()], sep="; ")
    return str(v)


MAX_ITEMS = 24   # items of a list shown as text; the rest are counted


def _list_text(items: list[str], sep: str = ", ") -> str:
    """Items as text (module paths ``a.b, c.d``), the first :data:`MAX_ITEMS`, then a
    count of the rest (every item is in report.json)."""
    if not items:
        return "none"
    more = len(items) - MAX_ITEMS
    return sep.join(items[:MAX_ITEMS]) + (f"{sep}and {more} more" if more > 0 else "")


def _cell(v) -> str:
    cls = ' class="num"' if _is_num(v) else ""
    return f"<td{cls}>{_esc(_fmt(v))}</td>"


def _kv_table(d: dict, cls="meta") -> str:
    rows = "".join(f"<tr><td>{_esc(k)}</td>{_cell(v)}</tr>" for k, v in d.items())
    return f'<table class="{cls}">{rows}</table>' if rows else ""


#: columns in the order a person reads a per-layer table: what it is, how big, how active
_COLUMN_ORDER = ("name", "layer", "population", "block", "estimate", "reference", "bound",
                 "model", "metric", "op", "role", "shape", "neurons",
                 "firing_rate", "spikes", "synaptic_events", "macs_paper", "graded_macs",
                 "connections", "cores", "lower bound", "tile", "groups")


def _ordered(cols: list[str]) -> list[str]:
    """``cols`` with the known ones first, in :data:`_COLUMN_ORDER`, then the others in
    their order of appearance."""
    known = [c for c in _COLUMN_ORDER if c in cols]
    return known + [c for c in cols if c not in known]


def _rows_table(rows: list[dict], scroll: bool = True) -> str:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    cols = _ordered(cols)
    head = "".join(f"<th>{_esc(str(c).replace('_', ' '))}</th>" for c in cols)
    body = "".join("<tr>" + "".join(_cell(r.get(c)) for c in cols) + "</tr>" for r in rows)
    t = f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    return f'<div class="scroll">{t}</div>' if scroll and len(rows) > 20 else t


# charts -------------------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> str:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    plt.close(fig)
    b64 = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="chart" src="data:image/png;base64,{b64}">'


def _bar(labels: list[str], values: list[float], title: str, ylabel: str = "",
         log: bool = False) -> str:
    plt = _plt()
    n = len(values)
    width = min(16, max(6, 0.28 * n + 2))
    fig, ax = plt.subplots(figsize=(width, 3.6))
    ax.bar(range(n), values, color="#3b7dd8")
    ax.set_title(title, fontsize=11)
    ax.set_ylabel(ylabel)
    if log and any(v > 0 for v in values):
        ax.set_yscale("log")
    step = max(1, math.ceil(n / 60))
    ax.set_xticks(range(0, n, step))
    ax.set_xticklabels([labels[i] for i in range(0, n, step)], rotation=70, ha="right",
                       fontsize=7)
    ax.set_xlim(-0.6, n - 0.4)
    lo = min(values) if values else 0
    if values and not log and 0.5 < lo and max(values) <= 1.0:   # agreement-like: zoom in
        _zoom_to_one(ax, lo)
    ax.grid(axis="y", alpha=.3)
    return _png(fig)


def _zoom_to_one(ax, lo: float) -> None:
    """y from a little below the lowest value ``lo`` (at least 0.05 below 1) to 1, with
    plain tick labels (no offset such as ``1e-5+9.999e-1``)."""
    ax.set_ylim(max(0.0, min(lo - (1.0 - lo) * 0.3, 0.95)), 1.0)
    ax.ticklabel_format(axis="y", style="plain", useOffset=False)


def _hbar(items: dict[str, float], title: str, unit: str = "") -> str:
    plt = _plt()
    labels, values = list(items), [float(v) for v in items.values()]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(values) + 1.2))
    ax.barh(range(len(values)), values, color="#e07b39")
    ax.set_yticks(range(len(values)))
    ax.set_yticklabels(labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_title(title, fontsize=11)
    ax.set_xlabel(unit)
    ax.grid(axis="x", alpha=.3)
    return _png(fig)


# sections -----------------------------------------------------------------------------------
def _layer_label(r: dict, i: int) -> str:
    for k in ("name", "layer", "population", "block"):
        if k in r:
            return str(r[k])
    return str(i)


def _per_layer_charts(rows: list[dict], keys=_LAYER_CHARTS) -> str:
    out = []
    labels = [_layer_label(r, i) for i, r in enumerate(rows)]
    done = set()
    for key, title in keys:
        vals = [r.get(key) for r in rows]
        if key in done or not any(_is_num(v) for v in vals):
            continue
        done.add(key)
        nums = [float(v) if _is_num(v) else 0.0 for v in vals]
        spread = max(nums) / max(min(v for v in nums if v > 0), 1e-30) if any(
            v > 0 for v in nums) else 1
        out.append(_bar(labels, nums, title, log=key == "synaptic_events" and spread > 1e3))
    return "".join(out)


def _layers(rows) -> str:
    if not isinstance(rows, list) or not rows:
        return _generic(rows)
    rows = [r if isinstance(r, dict) else {"value": r} for r in rows]
    return _per_layer_charts(rows) + _rows_table(rows)


def _split(d: dict):
    scal = {k: v for k, v in d.items() if not isinstance(v, (dict, list))}
    rest = {k: v for k, v in d.items() if isinstance(v, (dict, list))}
    return scal, rest


def _verdict(d: dict) -> str:
    for k in ("verdict", "passed", "ok"):
        if k in d:
            v = d[k]
            good = v is True or (isinstance(v, str) and v.lower().startswith(("pass", "ok")))
            cls = "ok" if good else ("bad" if v is False or (isinstance(v, str) and v.lower()
                                                           .startswith("fail")) else "")
            return f'<p>Verdict: <span class="{cls}">{_esc(_fmt(v))}</span></p>'
    return ""


def _parity(p) -> str:
    if not isinstance(p, dict):
        return _generic(p)
    scal, rest = _split(p)
    out = [_verdict(p), _kv_table(scal)]
    for k, v in rest.items():
        out.append(f"<h3>{_esc(k)}</h3>")
        if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
            keys = [(c, f"{k}: {c}") for c in _numeric_cols(v)][:3]
            out.append(_per_layer_charts(v, keys) + _rows_table(v))
        elif isinstance(v, dict) and v and all(_is_num(x) for x in v.values()):
            out.append(_bar(list(v), [float(x) for x in v.values()], k) + _kv_table(v))
        elif isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
            rows = [{"name": n, **x} for n, x in v.items()]
            keys = [(c, f"{k}: {c}") for c in _numeric_cols(rows)][:3]
            out.append(_per_layer_charts(rows, keys) + _rows_table(rows))
        else:
            out.append(_generic(v))
    return "".join(out)


def _numeric_cols(rows: list[dict]) -> list[str]:
    cols = []
    for r in rows:
        for c, v in r.items():
            if _is_num(v) and c not in cols:
                cols.append(c)
    return cols


def _energy(e) -> str:
    if not isinstance(e, dict):
        return _generic(e)
    scal, rest = _split(e)
    out = [_kv_table(scal)]
    for k, v in rest.items():
        out.append(f"<h3>{_esc(k)}</h3>")
        if isinstance(v, dict) and v and all(_is_num(x) for x in v.values()):
            unit = next((u for u in ("pJ", "nJ", "uJ", "mJ", "J") if u in k), "")
            out.append(_hbar(v, f"energy: {k}", unit) + _kv_table(v))
        elif isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()):
            rows = [{"name": n, **x} for n, x in v.items()]
            cols = _numeric_cols(rows)
            if cols:
                out.append(_hbar({r["name"]: float(r.get(cols[0]) or 0) for r in rows},
                                 f"energy: {k} ({cols[0]})"))
            out.append(_rows_table(rows))
        elif isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
            cols = _numeric_cols(v)
            if cols:
                out.append(_hbar({_layer_label(r, i): float(r.get(cols[0]) or 0)
                                  for i, r in enumerate(v)}, f"energy: {k} ({cols[0]})"))
            out.append(_rows_table(v))
        else:
            out.append(_generic(v))
    return "".join(out)


def _core_rows(m: dict):
    for key in ("cores", "core_map", "placement", "core_table"):
        v = m.get(key)
        if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
            return key, v
        if isinstance(v, dict) and v and all(isinstance(r, dict) for r in v.values()):
            return key, [{"core": c, **r} for c, r in v.items()]
    return None, None


def _core_map(rows: list[dict], mesh=(8, 16)) -> str:
    """Cores as a mesh (x, y from the rows when given, else row-major), coloured by layer."""
    plt = _plt()
    from matplotlib.patches import Rectangle
    layer_of = []
    for r in rows:
        lay = r.get("layer", r.get("population", r.get("name", r.get("layers"))))
        if isinstance(lay, list):
            lay = lay[0] if len(lay) == 1 else f"{lay[0]} +{len(lay) - 1}"
        layer_of.append(str(lay))
    names = list(dict.fromkeys(layer_of))
    n = len(rows)
    cols = mesh[1] if n <= mesh[0] * mesh[1] else math.ceil(math.sqrt(n * 2))
    nrows = max(mesh[0], math.ceil(n / cols)) if n > mesh[0] * mesh[1] else mesh[0]
    cmap = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(min(14, 0.62 * cols + 1), 0.62 * nrows + 1.2))
    for i, r in enumerate(rows):
        x, y = r.get("x"), r.get("y")
        if not (_is_num(x) and _is_num(y)):
            idx = r.get("core", i)
            idx = idx if _is_num(idx) else i
            x, y = int(idx) % cols, int(idx) // cols
        color = cmap(names.index(layer_of[i]) % 20)
        ax.add_patch(Rectangle((x, y), 0.92, 0.92, color=color))
        ax.text(x + 0.46, y + 0.46, str(names.index(layer_of[i])), ha="center", va="center",
                fontsize=6)
    ax.set_xlim(-0.1, cols)
    ax.set_ylim(nrows, -0.1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"core map: {n} cores, {len(names)} layers (number = layer index)",
                 fontsize=10)
    out = _png(fig)
    legend = [{"index": k, "layer": nme, "cores": layer_of.count(nme)}
              for k, nme in enumerate(names)]
    return out + _rows_table(legend)


def _mapping(m) -> str:
    if not isinstance(m, dict):
        return _generic(m)
    scal, rest = _split(m)
    out = [_kv_table(scal)]
    key, cores = _core_rows(m)
    if cores:
        out.append("<h3>Core map</h3>" + _core_map(cores))
        out.append(f"<h3>{_esc(key)}</h3>" + _rows_table(cores))
    for k, v in rest.items():
        if k == key:
            continue
        out.append(f"<h3>{_esc(k)}</h3>")
        if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
            out.append(_rows_table(v))
        else:
            out.append(_generic(v))
    return "".join(out)


def _generic(v) -> str:
    if isinstance(v, dict):
        scal, rest = _split(v)
        out = [_kv_table(scal)]
        for k, x in rest.items():
            if isinstance(x, list) and x and all(isinstance(r, dict) for r in x):
                out.append(f"<h3>{_esc(k)}</h3>" + _rows_table(x))
            elif isinstance(x, dict):
                out.append(f"<h3>{_esc(_key_text(k))}</h3>" + _tree(x))
            else:
                out.append(_kv_table({k: x}))
        return "".join(out)
    if isinstance(v, list):
        if v and all(isinstance(r, dict) for r in v):
            return _rows_table(v)
        return "<ul>" + "".join(f"<li>{_esc(_fmt(x))}</li>" for x in v) + "</ul>"
    return f"<p>{_esc(_fmt(v))}</p>"


def _safe(fn, *args) -> str:
    try:
        return fn(*args)
    except Exception as exc:  # a malformed section must not lose the rest of the report
        return (f'<p class="warn">could not render this section ({_esc(type(exc).__name__)}:'
                f' {_esc(exc)}); raw value below</p>' + _kv_table({"value": args[0]}))


def _dig(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _summary(report: dict) -> str:
    model = report.get("model")
    rows = {}
    if isinstance(model, dict):
        rows["model"] = model.get("path") or model.get("class") or model.get("format")
        if model.get("arch"):
            rows["architecture"] = model["arch"]
    for k in ("target", "timesteps"):
        if k in report:
            rows[k] = report[k]
    inp = report.get("input")
    if isinstance(inp, dict):
        rows["input"] = f"{inp.get('shape')} ({inp.get('source')})"
    par = report.get("parity")
    if isinstance(par, dict) and "verdict" in par:
        rows["spike agreement with the float model"] = par.get("agreement")
        rows["parity verdict"] = par.get("verdict")
    tot = report.get("totals")
    if isinstance(tot, dict):
        for k in ("firing_rate", "synaptic_events", "populations"):
            if k in tot:
                rows[k.replace("_", " ")] = tot[k]
    pm = _dig(report, "energy", "paper_model")
    if isinstance(pm, dict):
        rows["energy per frame, paper model (uJ)"] = pm.get("e_snn_uj")
        rows["energy ratio E_CNN / E_SNN (paper model)"] = pm.get("ratio")
    mt = _dig(report, "mapping", "totals")
    if isinstance(mt, dict):
        rows["cores / chips"] = f"{_fmt(mt.get('cores'))} / {_fmt(mt.get('chips'))} on " \
                                f"{_dig(report, 'mapping', 'system')}"
    for key, label in (("lava_predicted", "cores / chips, predicted for Lava's compiler"),
                       ("own_best", "cores / chips, own partitioner")):
        e = _dig(report, "mapping", "estimates", key)
        if isinstance(e, dict):
            rows[label] = f"{_fmt(e.get('cores'))} / {_fmt(e.get('chips'))}"
    perf = _dig(report, "mapping", "performance")
    if isinstance(perf, dict):
        rows["frames per second (estimate)"] = perf.get("fps")
        rows["energy per frame, mapping estimate (uJ)"] = perf.get("energy_per_frame_uJ")
    for k in ("nir", "onnx"):
        if isinstance(report.get(k), dict):
            rows[f"{k} file"] = report[k].get("file")
    t = report.get("timing")
    if isinstance(t, dict) and "total_s" in t:
        rows["wall time (s)"] = t["total_s"]
    tool = report.get("tool")
    if isinstance(tool, dict):
        rows["tool"] = f"{tool.get('name', '')} {tool.get('version', '')}"
    return _kv_table(rows)


def _grouped_bars(labels: list[str], series: dict[str, list[float]], title: str,
                  ylabel: str = "") -> str:
    """Side-by-side bars per label, one colour per series (e.g. float vs chip)."""
    plt = _plt()
    n, k = len(labels), max(1, len(series))
    fig, ax = plt.subplots(figsize=(min(16, max(6, 0.32 * n * k / 1.5 + 2)), 3.8))
    w = 0.8 / k
    allv = [v for vs in series.values() for v in vs]
    for j, (name, vals) in enumerate(series.items()):
        ax.bar(np.arange(n) + (j - (k - 1) / 2) * w, vals, width=w, label=name)
    ax.set_xticks(range(n))
    ax.set_xticklabels(labels, rotation=70, ha="right", fontsize=7)
    ax.set_xlim(-0.6, n - 0.4)
    ax.set_title(title, fontsize=11)
    ax.set_ylabel(ylabel)
    lo = min(allv) if allv else 0
    if allv and 0.5 < lo and max(allv) <= 1.0:   # agreement-like: zoom in
        _zoom_to_one(ax, lo)
    ax.grid(axis="y", alpha=.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _network_order(report: dict, names) -> list[str]:
    """``names`` in the order of ``report["layers"]`` (the network's order; JSON sorts
    dict keys), the others after them."""
    order = [r.get("name") for r in report.get("layers") or [] if isinstance(r, dict)]
    names = list(names)
    return [n for n in order if n in names] + [n for n in names if n not in order]


def _parity_people(p, report: dict) -> str:
    refs = p.get("references") if isinstance(p, dict) else None
    if not isinstance(refs, dict) or not refs:
        return _parity(p)
    out = [_verdict(p), _kv_table({k: p.get(k) for k in ("agreement", "verdict_basis",
                                                         "threshold", "keypoint_layer")
                                   if k in p})]
    rows = []
    for name, r in refs.items():
        s = r.get("summary") or {}
        kp = r.get("keypoints") or {}
        rows.append({"reference": name, "mean agreement": s.get("mean_agreement"),
                     "worst layer": s.get("worst_layer"), "its agreement": s.get(
                         "min_agreement"), "output rate error": s.get("output_rate_mae"),
                     "keypoint F1": kp.get("f1")})
    out.append(_rows_table(rows))
    layers = []
    for r in refs.values():
        for n in (r.get("per_layer") or {}):
            if n not in layers:
                layers.append(n)
    layers = _network_order(report, layers)
    if layers:
        out.append(_grouped_bars(layers, {k: [float(_dig(r, "per_layer", n, "agreement") or 0)
                                              for n in layers] for k, r in refs.items()},
                                 "spike agreement per layer (1 = every spike identical)",
                                 "agreement"))
        basis = next(iter(refs.values()))
        if all(_is_num(_dig(basis, "per_layer", n, "rate_ref")) for n in layers):
            out.append(_grouped_bars(
                layers, {"float model": [basis["per_layer"][n]["rate_ref"] for n in layers],
                         "integer chip": [basis["per_layer"][n]["rate_test"] for n in layers]},
                f"firing rate per layer, float vs chip ({next(iter(refs))})",
                "spikes / neuron / step"))
    return "".join(out)


def _default_raster(report: dict, names: list[str]) -> list[str]:
    outs = [o.get("population") for o in (report.get("outputs") or {}).values()
            if isinstance(o, dict)] if isinstance(report.get("outputs"), dict) else []
    chosen = [names[0], names[len(names) // 2]] if names else []
    chosen += [o for o in outs if o in names]
    return list(dict.fromkeys(chosen))[:5]


def _raster(spikes: dict, report: dict, populations=None, max_neurons: int = 160) -> str:
    """One panel per population: neurons (an even sample of batch item 0) over timesteps."""
    plt = _plt()
    names = _network_order(report, spikes)
    chosen = list(populations) if populations else _default_raster(report, names)
    missing = [c for c in chosen if c not in spikes]
    chosen = [c for c in chosen if c in spikes]
    note = (f'<p class="warn">not in spikes.npz: {_esc(", ".join(missing))}</p>'
            if missing else "")
    if not chosen:
        return note + "<p>no population to draw</p>"
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen) + 0.6, 3.6),
                             squeeze=False)
    for ax, n in zip(axes[0], chosen):
        a = np.asarray(spikes[n])
        a = a.reshape(a.shape[0], a.shape[1], -1)[:, 0]          # [T, neurons]
        idx = np.linspace(0, a.shape[1] - 1, min(max_neurons, a.shape[1])).astype(int)
        ax.imshow(a[:, idx].T, aspect="auto", cmap="Greys", interpolation="nearest",
                  vmin=0, vmax=1, extent=(-0.5, a.shape[0] - 0.5, len(idx) - 0.5, -0.5))
        ax.set_title(f"{n}\n{len(idx)} of {a.shape[1]:,} neurons, rate {a.mean():.3f}",
                     fontsize=8)
        ax.set_xlabel("timestep")
    axes[0][0].set_ylabel("neuron (sample)")
    fig.tight_layout()
    return note + _png(fig) + (f"<p>black: a spike. Populations shown: "
                               f"{_esc(', '.join(chosen))}; all {len(names)} are in "
                               "spikes.npz.</p>")


def _img_bytes(png: bytes, alt: str) -> str:
    b64 = base64.b64encode(png).decode("ascii")
    return f'<img alt="{_esc(alt)}" src="data:image/png;base64,{b64}">'


def _mapping_people(m, images) -> str:
    if not isinstance(m, dict) or not isinstance(m.get("layers"), list):
        return _mapping(m)
    out = []
    png = (images or {}).get("core_map")
    if png:
        out.append("<h3>Core map</h3>" + _img_bytes(png, "core map: cores coloured by layer, "
                                                         "and their utilisation"))
    scal, _ = _split(m)
    out.append(_kv_table(scal))
    est = m.get("estimates")
    if isinstance(est, dict):
        order = ("lava_predicted", "own_best")
        if est.get("basis") != "lava":
            order = order[::-1]
        rows = [{"estimate": e.get("label"), "cores": e.get("cores"), "chips": e.get("chips")}
                for e in (est.get(k) for k in order) if isinstance(e, dict)]
        out.append("<h3>Core estimates (the totals below follow the first row)</h3>"
                   + _rows_table(rows))
    if isinstance(m.get("totals"), dict):
        out.append("<h3>Totals</h3>" + _kv_table(m["totals"]))
    rows = []
    for r in m["layers"]:
        if not isinstance(r, dict):
            continue
        u = r.get("utilisation") or {}
        rows.append({"name": r.get("name"), "cores": r.get("cores"),
                     "lower bound": r.get("lower_bound_cores"),
                     "binding": r.get("binding_resource"),
                     "max utilisation": max(u.values()) if u else None,
                     "rate": r.get("rate"), "tile": r.get("tile")})
    if rows:
        labels = [str(r["name"]) for r in rows]
        out.append(_bar(labels, [float(r["cores"] or 0) for r in rows], "cores per layer"))
        out.append(_bar(labels, [float(r["max utilisation"] or 0) for r in rows],
                        "utilisation per layer (its most used resource, mean over its cores)"))
        out.append("<h3>Layers</h3>" + _rows_table(rows))
    for k in ("performance", "traffic_per_step"):
        if isinstance(m.get(k), dict):
            out.append(f"<h3>{_esc(k.replace('_', ' '))}</h3>" + _generic(m[k]))
    return "".join(out)


def _key_text(k) -> str:
    """A report key as words (``heldout_frames`` -> ``heldout frames``); names with digits
    or dots (module paths such as ``ub1_2.conv``) stay as they are."""
    k = str(k)
    return k.replace("_", " ") if re.fullmatch(r"[a-z]+(_[a-z]+)+", k) else k


def _tree(v) -> str:
    """A nested value as HTML people read: a dict as a list of ``key: value`` items (a dict
    of several records as a table, its keys in a ``name`` column), a list of records as a
    table, a list of scalars as text."""
    if isinstance(v, dict):
        if len(v) > 3 and all(isinstance(x, dict) for x in v.values()):
            return _rows_table([{"name": k, **x} for k, x in v.items()])
        items = "".join(f"<li><strong>{_esc(_key_text(k))}</strong>: {_tree(x)}</li>"
                        for k, x in v.items())
        return f"<ul>{items}</ul>" if items else "none"
    if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
        return _rows_table(v)
    return _esc(_fmt(v))


def _pass_item(row: dict, details) -> str:
    """One pass run: its name, whether it changed the graph, its time, what it did."""
    name = row.get("name", "?")
    changed = row.get("changed")
    what = ("changed the graph" if changed else "no change") if changed is not None else ""
    it = row.get("iterations")
    if isinstance(it, int) and it > 1:
        what += f" ({it} iterations)"
    sec = row.get("seconds")
    head = f"<strong>{_esc(name)}</strong>" + (f": {_esc(what)}" if what else "") + (
        f", {_esc(_fmt(sec))} s" if _is_num(sec) else "")
    extra = {k: x for k, x in row.items() if k not in ("name", "changed", "iterations",
                                                       "seconds")}
    if isinstance(details, dict):
        extra.update(details)
    return f"<li>{head}{_tree(extra) if extra else ''}</li>"


def _passes_people(p) -> str:
    if not isinstance(p, dict) or not isinstance(p.get("passes"), list):
        return _generic(p)
    lowering = p.get("lowering") if isinstance(p.get("lowering"), dict) else {}
    items = "".join(_pass_item(r, lowering.get(r.get("name"))) if isinstance(r, dict)
                    else f"<li>{_esc(_fmt(r))}</li>" for r in p["passes"])
    scal = {k: v for k, v in p.items() if not isinstance(v, (dict, list))}
    out = [_kv_table(scal), "<h3>Passes run, in order</h3>", f'<ol class="passes">{items}</ol>']
    for k in ("calibration", "groupnorm", "quantization", "limits"):
        v = p.get(k)
        if v:
            out.append(f"<h3>{_esc(k)}</h3>" + _tree(v))
    rest = {k: v for k, v in lowering.items()
            if k not in {r.get("name") for r in p["passes"] if isinstance(r, dict)}}
    if rest:
        out.append("<h3>lowering</h3>" + _tree(rest))
    return "".join(out)


#: (report key, heading for people, renderer taking (value, report, extras))
_SECTIONS = (
    ("parity", "Does the chip match the float model?",
     lambda v, r, e: _parity_people(v, r)),
    ("layers", "How active is each layer?", lambda v, r, e: _layers(v)),
    ("energy", "Energy per frame", lambda v, r, e: _energy(v)),
    ("mapping", "Where it sits on the chip", lambda v, r, e: _mapping_people(v, e["images"])),
    ("passes", "What the compiler did", lambda v, r, e: _passes_people(v)),
)


def render_html(report: dict, spikes: dict | None = None, images: dict | None = None,
                raster: list[str] | None = None, advance=None) -> str:
    """The report as one self-contained HTML document (a string). ``spikes``: population ->
    uint8 ``[T, B, ...]`` for the raster; ``images``: name -> PNG bytes (``core_map``);
    ``raster``: populations to draw (default: first, middle and output layers);
    ``advance``: called once per section drawn (a progress bar's, :data:`PROGRESS_STEPS`
    calls in all)."""
    advance = advance or (lambda: None)
    report = report if isinstance(report, dict) else {"report": report}
    extras = {"images": images or {}}
    tool = report.get("tool") or {}
    model = report.get("model") if isinstance(report.get("model"), dict) else {}
    what = model.get("path") or model.get("class") or ""
    title = f"nircompile report: {report.get('target', '')}" + (f" of {what}" if what else "")
    parts = [f"<h1>{_esc(title)}</h1>"]
    nav = []
    warns = report.get("warnings") or []
    if warns:
        parts.append('<h2 id="warnings">Check these first: warnings</h2>'
                     + "".join(f'<div class="warn">{_esc(w)}</div>' for w in warns))
        nav.append(("warnings", "warnings"))
    parts.append('<h2 id="summary">Summary</h2>' + _safe(_summary, report))
    for key, heading, fn in _SECTIONS:
        if key in report:
            parts.append(f'<h2 id="{key}">{_esc(heading)}</h2>'
                         + _safe(fn, report[key], report, extras))
            nav.append((key, heading))
        advance()
        if key == "layers" and spikes:
            parts.append('<h2 id="raster">Spike raster</h2>'
                         + _safe(_raster, spikes, report, raster))
            nav.append(("raster", "spike raster"))
        if key == "layers":
            advance()
    if not spikes and report.get("target") in ("float", "loihi2-sim"):
        parts.append('<h2 id="raster">Spike raster</h2><p>run with --save-spikes '
                     '(save_spikes=True) to see spikes over time here.</p>')
    shown = {k for k, _, _ in _SECTIONS} | {"warnings", "tool", "target", "model",
                                             "timesteps", "input", "timing"}
    rest = [k for k in report if k not in shown]
    if rest:
        parts.append('<h2 id="other">Other report sections</h2>')
        for key in rest:
            parts.append(f'<h3 id="{_esc(key)}">{_esc(key)}</h3>'
                         + _safe(_generic, report[key]))
    if nav:
        parts.insert(1, "<p>" + " · ".join(f'<a href="#{_esc(k)}">{_esc(h)}</a>'
                                            for k, h in nav) + "</p>")
    version = tool.get("version", "") if isinstance(tool, dict) else ""
    parts.append(f"<footer>generated by nircompile {_esc(version)}; self-contained file, "
                 "charts embedded as PNG; every number is in report.json</footer>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(p for p in parts if p) + "\n</body></html>\n")


PROGRESS_STEPS = len(_SECTIONS) + 1   # render_html's advance() calls: sections and raster


def write_html(report: dict, path, spikes: dict | None = None, images: dict | None = None,
               raster: list[str] | None = None, console=None) -> Path:
    """Write :func:`render_html` to ``path`` (atomic replace); returns it. ``console``: a
    progress bar there while the charts are drawn (terminal only)."""
    from .progress import progress_bar
    path = Path(path)
    with progress_bar(console, "writing the HTML report", PROGRESS_STEPS) as advance:
        text = render_html(report, spikes, images, raster, advance=advance)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
