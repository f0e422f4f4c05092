"""Checks on a ``.nir`` (HDF5) file before ``nir.read`` touches it.

HDF5 can make a reader fetch bytes from other files (external links, external raw storage,
virtual datasets) and can declare datasets far larger than the bytes it stores (unallocated
chunks, fill values). A NIR file written by ``nir.write`` uses none of that, so
:func:`check_nir_file` refuses, naming the HDF5 path:

* soft and external links, datasets with external storage, virtual datasets;
* datasets declaring more than :data:`MAX_EXPANSION` times the bytes they store (more than
  deflate can compress) or, together, more than the memory available;
* non-finite floating-point values (an infinite threshold would quantize to nothing), but
  ``+inf`` in a neuron's time constants and their gains (``tau = inf``: no leak);
  parameters that are not real numbers (text, complex) where NIR holds numbers;
* a graph metadata ``timesteps`` that is not a positive integer, a ``dt`` that is not a
  positive number; node ``stride`` / ``dilation`` / ``groups`` / ``kernel_size`` below 1;
  fractional node shapes;
* node shapes (``shape``, ``input_type``, ...) whose float32 population alone exceeds the
  memory available;
* more than :data:`MAX_OBJECTS` objects or :data:`MAX_DEPTH` levels of groups; more than
  :data:`MAX_NIR_NODES` NIR nodes (the refusal gives the estimated reading time).

Every dataset is read at most once, after its declared size passed these bounds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nircompile.errors import UserError
from nircompile.resources import check_bytes, fmt_bytes, memory_limit, numel

#: declared bytes / stored bytes above which a dataset is refused (deflate tops out ~1032x)
MAX_EXPANSION = 2048
#: datasets declaring at most this many bytes are not held to MAX_EXPANSION
SMALL_DATASET = 1 << 20
MAX_OBJECTS = 200_000
MAX_DEPTH = 64
#: NIR nodes (nested graphs' nodes included) a file may declare: reading costs ~5 ms of CPU
#: per node (h5py, one object at a time), so 5,000 nodes read in about 25 s
MAX_NIR_NODES = 5_000
READ_SECONDS_PER_NODE = 0.005
SHAPE_KEYS = ("shape", "input_shape", "input_type", "output_type")
#: integer node parameters that are counts or steps (>= 1)
POSITIVE_KEYS = ("stride", "dilation", "groups", "kernel_size")
#: node parameters that are numbers (a Conv's ``padding`` may be text: 'same', 'valid')
NUMERIC_KEYS = ("weight", "bias", "tau", "tau_mem", "tau_syn", "r", "v_leak", "v_threshold",
                "v_reset", "w_in", "threshold", "scale", "delay", "start_dim", "end_dim",
                ) + POSITIVE_KEYS + SHAPE_KEYS


class UnsafeNIR(UserError):
    """The NIR file uses an HDF5 feature that reads other files, or declares absurd data."""


def check_nir_file(path: str | Path, max_memory=None) -> None:
    """Refuse ``path`` (see module docstring) with an :class:`UnsafeNIR` naming the node.
    ``max_memory``: the limit for declared sizes (default: the memory available)."""
    import h5py
    path = Path(path)
    limit = memory_limit(max_memory)
    try:
        with h5py.File(path, "r") as f:
            _check_node_count(f, path)
            datasets = _walk(f, path)
            for name, ds in datasets:
                _check_expansion(name, ds, path)
            total = sum(d.size * d.dtype.itemsize for _, d in datasets)
            check_bytes(total, limit, f"{path} (its datasets together)",
                        "re-export a smaller graph", option=max_memory is not None)
            for name, ds in datasets:
                _check_dataset(name, ds, path, limit, max_memory is not None)
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        msg = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise UnsafeNIR(f"{path} cannot be read as HDF5 ({msg}); re-export it with "
                        "nir.write") from exc


def _check_node_count(f, path: Path) -> None:
    """Count the NIR nodes (groups under a ``nodes`` group, at any nesting) and refuse more
    than :data:`MAX_NIR_NODES` before anything is read."""
    import h5py
    count, stack = 0, [f]
    while stack:
        g = stack.pop()
        for key in g.keys():
            obj = g.get(key)
            if not isinstance(obj, h5py.Group):
                continue
            if key == "nodes":
                count += len(obj)
                if count > MAX_NIR_NODES:
                    break
            stack.append(obj)
        if count > MAX_NIR_NODES:
            raise UnsafeNIR(f"{path} declares more than {MAX_NIR_NODES:,} NIR nodes (at least "
                            f"{count:,}: ~{count * READ_SECONDS_PER_NODE:.0f} s or more to read "
                            f"alone); nircompile imports graphs of up to {MAX_NIR_NODES:,} nodes")


def _node_of(name: str) -> str:
    parts = name.strip("/").split("/")
    if len(parts) >= 3 and parts[:2] == ["node", "nodes"]:
        return f"node {parts[2]!r} ({'/'.join(parts[3:]) or 'group'})"
    return f"HDF5 object {('/' + '/'.join(parts))[:120]!r}"


def _walk(f, path: Path) -> list:
    """Every dataset reachable by hard links, refusing links and HDF5 indirections."""
    import h5py
    out, count = [], 0
    stack = [(f, "", 0)]
    while stack:
        group, prefix, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise UnsafeNIR(f"{path}: groups nest deeper than {MAX_DEPTH} levels at "
                            f"{prefix[:120]!r}; a NIR file does not")
        for key in group.keys():
            count += 1
            if count > MAX_OBJECTS:
                raise UnsafeNIR(f"{path} holds more than {MAX_OBJECTS:,} HDF5 objects; a NIR "
                                "graph of that size is not supported")
            name = f"{prefix}/{key}"
            link = group.get(key, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise UnsafeNIR(f"{path}: {_node_of(name)} is an HDF5 external link to "
                                f"{str(link.filename)[:120]!r}; a NIR file must not read "
                                "other files. Re-export the graph with nir.write")
            if isinstance(link, h5py.SoftLink):
                raise UnsafeNIR(f"{path}: {_node_of(name)} is an HDF5 soft link; NIR files "
                                "hold no links. Re-export the graph with nir.write")
            obj = group[key]
            if isinstance(obj, h5py.Group):
                stack.append((obj, name, depth + 1))
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    raise UnsafeNIR(f"{path}: {_node_of(name)} is an HDF5 virtual dataset "
                                    "(its data lives in other files); a NIR file must not "
                                    "read other files. Re-export the graph with nir.write")
                if obj.external:
                    raise UnsafeNIR(f"{path}: {_node_of(name)} keeps its data in external "
                                    f"file(s) ({str(obj.external[0][0])[:120]!r}); a NIR file "
                                    "must not read other files. Re-export it with nir.write")
                out.append((name, obj))
            else:
                raise UnsafeNIR(f"{path}: {_node_of(name)} is a {type(obj).__name__}, not a "
                                "group or dataset")
    return out


def _check_expansion(name: str, ds, path: Path) -> None:
    declared = ds.size * ds.dtype.itemsize
    stored = ds.id.get_storage_size()
    if declared > SMALL_DATASET and declared > MAX_EXPANSION * stored:
        raise UnsafeNIR(f"{path}: {_node_of(name)} declares {list(ds.shape)} "
                        f"({fmt_bytes(declared)}) but stores {fmt_bytes(stored)}; refusing a "
                        "dataset that expands beyond what compression can do")


#: neuron parameters that may be +inf (a time constant without leak and its gains)
TIME_CONSTANT_KEYS = frozenset({"tau", "tau_mem", "tau_syn", "r", "w_in"})


def _check_dataset(name: str, ds, path: Path, limit: int, option: bool) -> None:
    kind = ds.dtype.kind
    leaf = name.rsplit("/", 1)[-1]
    parts = name.strip("/").split("/")
    if parts[:2] == ["node", "nodes"] and "metadata" not in parts and (
            kind == "c" or (kind not in "biuf" and (
                leaf in NUMERIC_KEYS or parts[-2] in ("input_type", "output_type")))):
        # text where a number belongs raised an internal error on conversion; complex
        # numbers lost their imaginary part silently (NIR's parameters are real)
        what = "complex numbers" if kind == "c" else \
            f"{'text' if kind in 'SUO' else ds.dtype.str} values, not numbers"
        raise UnsafeNIR(f"{path}: {_node_of(name)} holds {what}; every NIR parameter is a "
                        "real number (an array of float or int). Fix the node and re-export")
    if kind == "f":
        a = ds[()]
        # +inf is a time constant without leak (lava-dl writes tau = dt / 0) and the gain
        # derived from it (r = tau/dt, w_in = tau_syn/dt): the neuron importer takes the limit
        # (frontends/nir_neurons.py _euler) or refuses the node by name
        ok = np.isfinite(a) | (np.isposinf(a) if leaf in TIME_CONSTANT_KEYS else False)
        if not ok.all():
            raise UnsafeNIR(f"{path}: {_node_of(name)} has non-finite values (NaN or Inf); "
                            "every NIR parameter must be a finite number. Fix the model and "
                            "re-export")
    if name.strip("/") == "node/metadata/timesteps":
        v = ds[()]
        if kind not in "iu" or np.size(v) != 1 or int(np.ravel(v)[0]) < 1:   # ([T]: T)
            raise UnsafeNIR(f"{path}: the graph metadata 'timesteps' ({str(v)[:40]}) is not a "
                            "positive integer; fix it or re-export the graph")
    if name.strip("/") == "node/metadata/dt":
        v = ds[()]
        if kind not in "fiu" or np.size(v) != 1 or not float(np.ravel(v)[0]) > 0:
            raise UnsafeNIR(f"{path}: the graph metadata 'dt' ({str(v)[:40]}) is not a "
                            "positive number of seconds; fix it or re-export the graph")
    if leaf in POSITIVE_KEYS and name.strip("/").startswith("node/nodes/"):
        v = np.asarray(ds[()])
        if kind not in "iuf" or v.size > 8 or (v < 1).any() or (v != np.round(v)).any():
            raise UnsafeNIR(f"{path}: {_node_of(name)} must be positive integers, not "
                            f"{str(v.tolist())[:60]}; fix the node and re-export")
    if leaf in SHAPE_KEYS and kind == "f" and ds.size <= 8:
        v = np.asarray(ds[()])
        if (v != np.round(v)).any():
            raise UnsafeNIR(f"{path}: {_node_of(name)} {str(v.tolist())[:60]} is not a shape "
                            "of whole numbers; fix the node and re-export")
    if leaf in SHAPE_KEYS and kind in "iuf" and ds.ndim == 1 and ds.size <= 8:
        shape = [int(d) for d in ds[()]]
        if all(d > 0 for d in shape):
            check_bytes(4 * numel(shape), limit,
                        f"{path}: {_node_of(name)} declares a population {shape} whose float32 "
                        "values alone", "re-export the graph with its real shape", option)
