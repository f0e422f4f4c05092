"""Self-contained HTML report: ``write_html(report, path)``.

One file, no external resources: charts are PNGs (matplotlib, Agg backend) embedded as
base64 ``data:`` URIs, styles are inline. Every section of ``report.json`` that is present
is rendered; unknown or oddly shaped sections fall back to generic tables, so a report from
any target (float, loihi2-sim, loihi2, nir, onnx) renders:

* header (tool, target, model, timesteps, input) and warnings;
* ``layers``: the per-layer table, bar charts of ``firing_rate`` and ``synaptic_events``
  (and of any other numeric per-layer column named in ``_LAYER_CHARTS``);
* ``parity``: its scalars and verdict; per-layer agreement as a table and a bar chart;
* ``energy``: its scalars and a bar chart of every numeric breakdown;
* ``mapping``: its scalars, per-core table and a core-map picture (cores coloured by the
  layer they hold) when the section lists cores;
* every other section: a key/value table (nested values as compact JSON).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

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
    if isinstance(v, (dict, list)):
        text = json.dumps(v, default=str, sort_keys=True)
        return text if len(text) <= 160 else text[:157] + "..."
    return str(v)


def _cell(v) -> str:
    cls = ' class="num"' if _is_num(v) else ""
    return f"<td{cls}>{_esc(_fmt(v))}</td>"


def _kv_table(d: dict, cls="meta") -> str:
    rows = "".join(f"<tr><td>{_esc(k)}</td>{_cell(v)}</tr>" for k, v in d.items())
    return f'<table class="{cls}">{rows}</table>' if rows else ""


def _rows_table(rows: list[dict], scroll: bool = True) -> str:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    head = "".join(f"<th>{_esc(c)}</th>" for c in cols)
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
        ax.set_ylim(max(0.0, lo - (1.0 - lo) * 0.3 - 1e-4), 1.0)
    ax.grid(axis="y", alpha=.3)
    return _png(fig)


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
            else:
                out.append(_kv_table({k: x}))
        return "".join(out)
    if isinstance(v, list):
        if v and all(isinstance(r, dict) for r in v):
            return _rows_table(v)
        return "<ul>" + "".join(f"<li>{_esc(_fmt(x))}</li>" for x in v) + "</ul>"
    return f"<p>{_esc(_fmt(v))}</p>"


_SECTIONS = (("layers", "Per-layer statistics", _layers), ("parity", "Parity", _parity),
             ("energy", "Energy", _energy), ("mapping", "Mapping", _mapping))


def _safe(fn, value) -> str:
    try:
        return fn(value)
    except Exception as exc:  # a malformed section must not lose the rest of the report
        return (f'<p class="warn">could not render this section ({_esc(type(exc).__name__)}:'
                f' {_esc(exc)}); raw value below</p>' + _kv_table({"value": value}))


def render_html(report: dict) -> str:
    """The report as one self-contained HTML document (a string)."""
    report = report if isinstance(report, dict) else {"report": report}
    tool = report.get("tool") or {}
    title = f"nircompile report: {report.get('target', '')}"
    parts = [f"<h1>{_esc(title)}</h1>"]
    head = {}
    for k in _HEADER_KEYS:
        if k in report:
            head[k] = report[k]
    if head:
        parts.append(_kv_table({k: (v if not isinstance(v, dict) else
                                    ", ".join(f"{a}={_fmt(b)}" for a, b in v.items()))
                                for k, v in head.items()}))
    warns = report.get("warnings") or []
    if warns:
        parts.append("<h2>Warnings</h2>" + "".join(f'<div class="warn">{_esc(w)}</div>'
                                                   for w in warns))
    for key, heading, fn in _SECTIONS:
        if key in report:
            parts.append(f'<h2 id="{key}">{_esc(heading)}</h2>' + _safe(fn, report[key]))
    shown = {k for k, _, _ in _SECTIONS} | set(_HEADER_KEYS) | {"warnings"}
    for key, value in report.items():
        if key not in shown:
            parts.append(f'<h2 id="{_esc(key)}">{_esc(key)}</h2>' + _safe(_generic, value))
    version = tool.get("version", "") if isinstance(tool, dict) else ""
    parts.append(f"<footer>generated by nircompile {_esc(version)}; self-contained file, "
                 "charts embedded as PNG</footer>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(p for p in parts if p) + "\n</body></html>\n")


def write_html(report: dict, path) -> Path:
    """Write :func:`render_html` of ``report`` to ``path`` (atomic replace); returns it."""
    path = Path(path)
    text = render_html(report)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
