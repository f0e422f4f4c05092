"""JSON form of a :class:`Graph`, one generic serializer keyed by node type name.

Layout::

    {"format": "nircompile-ir", "version": 1, "meta": {...},
     "nodes": [{"name": "db1.c1.conv", "op": "Conv2d", "inputs": ["stem.lif"],
                "attrs": {"stride": [1, 1], "weight": {"__array__": ...}, ...}}, ...]}

Arrays are stored exactly: ``{"__array__": {"dtype": "float32", "shape": [...],
"b64": base64 of the C-order bytes}}``; nested dataclasses (``LIFQuant``) as
``{"__dataclass__": "LIFQuant", "fields": {...}}``. Node order is the graph's insertion order,
so ``from_json(to_json(g))`` rebuilds the same graph.
"""

from __future__ import annotations

import base64
import dataclasses
import json

import numpy as np

from .graph import Graph, GraphError
from .nodes import NODE_TYPES, LIFQuant

FORMAT = "nircompile-ir"
VERSION = 1
_DATACLASSES = {"LIFQuant": LIFQuant, **NODE_TYPES}  # LIF.recurrent holds a node


def _encode(v):
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        return {"__array__": {"dtype": str(a.dtype), "shape": list(a.shape),
                              "b64": base64.b64encode(a.tobytes()).decode("ascii")}}
    if dataclasses.is_dataclass(v):
        return {"__dataclass__": type(v).__name__,
                "fields": {f.name: _encode(getattr(v, f.name)) for f in dataclasses.fields(v)}}
    if isinstance(v, (tuple, list)):
        return [_encode(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _encode(x) for k, x in v.items()}
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def _decode(v):
    if isinstance(v, dict):
        if "__array__" in v:
            a = v["__array__"]
            buf = base64.b64decode(a["b64"])
            return np.frombuffer(buf, dtype=np.dtype(a["dtype"])).reshape(a["shape"]).copy()
        if "__dataclass__" in v:
            cls = _DATACLASSES[v["__dataclass__"]]
            return cls(**{k: _decode(x) for k, x in v["fields"].items()})
        return {k: _decode(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_decode(x) for x in v]
    return v


def to_dict(graph: Graph) -> dict:
    nodes = []
    for name in graph.g.nodes:
        node = graph.node(name)
        attrs = {f.name: _encode(getattr(node, f.name)) for f in dataclasses.fields(node)}
        nodes.append({"name": name, "op": node.op, "inputs": graph.inputs(name), "attrs": attrs})
    return {"format": FORMAT, "version": VERSION, "meta": _encode(graph.meta), "nodes": nodes}


def from_dict(data: dict) -> Graph:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise GraphError([f"not a {FORMAT} document"])
    graph = Graph(meta=_decode(data.get("meta", {})))
    pending = []
    for entry in data["nodes"]:
        cls = NODE_TYPES.get(entry["op"])
        if cls is None:
            raise GraphError([f"{entry['name']}: unknown node type {entry['op']!r}"])
        attrs = {k: _decode(v) for k, v in entry["attrs"].items()}
        for k, v in attrs.items():
            if isinstance(v, list) and all(isinstance(x, int) for x in v):
                attrs[k] = tuple(v)
        graph.g.add_node(entry["name"], node=cls(**attrs), inputs=[])
        pending.append((entry["name"], entry["inputs"]))
    for name, inputs in pending:
        graph.set_inputs(name, inputs)
    return graph


def to_json(graph: Graph, indent: int | None = None) -> str:
    return json.dumps(to_dict(graph), indent=indent, sort_keys=False)


def from_json(text: str) -> Graph:
    return from_dict(json.loads(text))
