"""Load a NIR file (``.nir``, HDF5) into the IR.

Node mapping (exact unless noted; ``docs/interop.md`` has the derivations):

=============  ===============================================================================
NIR            IR
=============  ===============================================================================
Input/Output   Input (per-sample shape: leading axes the consumers do not take, a batch or
               time axis, are dropped with a warning; a signal ``(C, L)`` is ``(C, 1, L)``)
               / Output (at least one)
Affine         Linear with bias;  Linear -> Linear
Scale          (N,): Linear with ``diag(scale)``; (C,H,W) constant over H,W (numpy
               broadcasting, e.g. ``(C,1,1)``): depthwise 1x1 Conv2d (groups=C); else the
               IR's elementwise Scale (float target; the integer targets refuse it by name)
Conv2d         Conv2d (``'same'``/``'valid'`` padding resolved to numbers; an even kernel's
               ``'same'``: one zero tap and a symmetric padding)
Conv1d         Conv2d with a ``1 x k`` kernel on the signal's ``(C, 1, L)``
SumPool2d      SumPool2d;  AvgPool2d -> AvgPool2d (count_include_pad=True); a padding below 0
               or over half the window: error (PyTorch defines neither; a conv's below 0 too)
Flatten        Flatten (dims of the node's own input type; a flatten to ``(N,)``; one that
               changes nothing: identity; nirtorch's batched reading when only it fits the
               consumers, warned; a partial flatten: error)
LIF            LIF, zero reset (or subtract when nircompile wrote it, metadata)
IF             LIF with beta = 1, input gain ``r dt`` (``r = 1``: gain 1, see below)
CubaLIF        LIF with ``alpha = 1 - dt/tau_syn`` (snnTorch ``Synaptic``; ``tau_syn == dt``:
               no current memory, a plain LIF); ``v_leak`` with a current memory: error
N -> W -> N    a neuron's own loop through one Affine/Linear/Conv2d/Conv1d/Scale ``W``: the LIF's
               ``recurrent`` synapse (previous step's spikes); ``W`` also read from other
               nodes (spyx): ``W`` feed-forward and its bias-free copy recurrent; an
               edge ``N -> N``: the loop through an identity (ones); other loops: error
NIRGraph       nested graphs are inlined (names ``sub.node``; snnTorch's RLeaky export)
Threshold      LIF with beta = 0, reset zero (a stateless Heaviside ``x > threshold``)
Delay          a whole number of steps ``delay / dt``, the same for every neuron: IR ``Delay``
               (float target and NIR export; the integer targets refuse it); zero: identity;
               per neuron (flat) or per channel: the masked sum of uniform delays
LI, I          a non-spiking readout (``LeakyReadout``; nircompile's files: the exact node from
               metadata, ``LIF`` with ``reset="none"`` or ``Readout``) read as a membrane by
               an Output (``MembraneOutput``; also through a Flatten read only by Outputs,
               in the population's shape); an input gain other than 1 is a ``Scale`` of
               its input; read only by one Threshold (spyx ``PSU_LIF``): a LIF with
               ``reset="none"`` spiking at that threshold (CubaLI: with its current); read by
               anything else: error.
               CubaLI: the same readout with its synaptic current (``alpha = 1 -
               dt/tau_syn``; ``v_leak != 0``: its drive through the current, from a
               start current, as for CubaLIF)
graph          a neuron reading the Input, a neuron or a Flatten directly: an identity
               synapse of ones in between; nodes no Output depends on: left out; an edge
               listed twice: one edge (each with a warning)
Output         ``MembraneOutput`` with ``nircompile.op = MembraneOutput`` (a spiking LIF's
               membrane, nircompile's metadata extension)
Conv2d meta    ``nircompile.kernel``: the non-square kernel the exporter squared;
               ``nircompile.op = Upsample``: nearest upsampling
=============  ===============================================================================

Per-neuron parameters (neurons, Threshold, Scale, Delay) broadcast to the population by numpy's
rules in NIR's coordinates (``nir_params.fit``: leading axes of size 1 or of copies
dropped, a signal's parameters read against ``(C, L)``, a parameter of one value fits any
population).

A neuron in snnTorch's export convention (``r = tau/dt``, ``v_reset = 0``) without
nircompile's ``nircompile.reset`` metadata adds a warning to the load (``source["warnings"]``):
snnTorch writes that reset-to-zero form also for its default subtract reset.

Several edges into one NIR node are summed: into a neuron they become the population's input
synapse groups, into any other node an explicit Add node ``<name>.sum`` is inserted.

Continuous-time neurons are discretised with forward Euler at step ``dt`` (graph metadata
``dt``, else snnTorch's ``1e-4``), which is what snnTorch's ``import_from_nir`` does:
``tau dv/dt = (v_leak - v) + r I`` gives ``v[t] = beta v[t-1] + g I[t] + (dt/tau) v_leak``
with ``beta = 1 - dt/tau`` and input gain ``g = r dt / tau``. The IR's LIF has gain 1, so
``v`` is rescaled by ``1/g``: ``threshold = v_threshold / g``, ``bias = v_leak / r``
(identical spikes in exact arithmetic; ``g`` within 1e-6 of 1 counts as exactly 1). IF
(``dv/dt = r I``) is ``v[t] = v[t-1] + r dt I[t]`` (spikingjelly writes ``r = 1/dt``);
``r = 1`` everywhere is read as ``v += I``, what the sinabs, norse and snnTorch exporters that
write it compute (a warning says so). ``dt``: the ``dt=`` argument (``--dt``), else the file's
``dt`` metadata (the top graph's, else a nested graph's; every nested graph's ``dt`` must agree
with it), else :data:`DEFAULT_DT`; a missing dt is a warning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nircompile.errors import UserError
from nircompile.ir import (LIF, Add, AvgPool2d, Conv2d, ConvTranspose2d, Delay, Flatten, Graph,
                           Input, Linear, MembraneOutput, Output, Scale, SumPool2d)

from .nir_inline import (MAX_NESTING, MAX_NODES, NEURON_TYPES,  # noqa: F401
                         RECURRENT_TYPES, UnsupportedNIR)
from .nir_inline import as_upsample as _as_upsample
from .nir_inline import crop_kernel as _crop_kernel
from .nir_inline import (conv1d_as_2d, drop_unused, flatten_reading, per_sample_shape,
                         threshold_readers)
from .nir_inline import flatten as _flatten
from .nir_inline import exporter_form_warnings
from .nir_inline import take_recurrent as _take_recurrent
from .nir_params import (arr as _arr, collapse as _collapse, fit as _fit,  # noqa: F401
                         meta as _meta,
                         meta_array as _meta_array, pair as _pair, text as _text,
                         same_padding, unbroadcast as _unbroadcast)
from .nir_neurons import (GAIN_RTOL, TAU_RTOL, _Fail, _full,  # noqa: F401
                          integrator, neuron)
from .nir_safety import check_nir_file
from .torch_file import LoadedModel

DEFAULT_DT = 1e-4  # snnTorch's convention (export_nir.py / import_nir.py)
MAX_IDENTITY = 2048   # largest flat population given an N x N identity synapse (16 MiB)


def _vector(b, n: int, what: str) -> np.ndarray:
    """A synapse's bias as a flat float32 vector: its axes other than those of size 1 must be
    ``[n]`` (``(n,)``, ``(1, n)``, ``(n, 1, 1)``) or none (one value); a ``_Fail`` otherwise
    (a ``(2, 4)`` bias of 8 outputs fits no reading of NIR's ``W x + b``; it was flattened).
    The IR's checks refuse a bias of the wrong size in one line."""
    b = np.asarray(b, np.float32)
    if [d for d in b.shape if d != 1] not in ([], [n]):
        raise _Fail(f"bias of shape {b.shape} does not fit {n} {what}s (one value per "
                    f"{what}: shape ({n},))")
    return b.reshape(-1)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def read_nir(path: str | Path):
    """``nir.read`` without NIR's own type inference (left to the IR's shape checks on
    conversion). Bad files raise a one-line UserError."""
    import h5py
    import nir
    path = Path(path)
    if not path.exists():
        raise UserError(f"NIR file {path} does not exist; check the path")
    if path.is_dir():
        raise UserError(f"NIR path {path} is a directory; pass a .nir file")
    if not h5py.is_hdf5(path):
        raise UserError(f"{path} is not an HDF5 file, so not a NIR graph (truncated or "
                        "corrupt?); re-export it with nir.write")
    check_nir_file(path)  # no links, external or virtual data, absurd sizes, non-finite values
    with h5py.File(path, "r") as f:
        if "node" not in f:
            raise UserError(f"{path} is an HDF5 file but not a NIR graph (it has no 'node' "
                            "group at its root, which nir.write writes); pass the NIR file "
                            "the model was exported to")
    # without nir's type inference, at every nesting level (it rejects some valid graphs,
    # e.g. a recurrent subgraph whose neuron has (1,) parameters for a population, and its
    # work grows with the square of the node count); the IR's shape checks follow on
    # conversion
    try:
        return _read_untyped(path)
    except Exception as exc:
        err = exc
    raise UserError(f"{path} is not a valid NIR graph ({type(err).__name__}: "
                    f"{_first_line(err)}); re-export it with nir.write") from err


def _read_untyped(path):
    """``nir.read(path, type_check=False)`` with the type check off in nested graphs too
    (``nir.read`` passes it to the top graph only; ``NIRGraph.from_dict`` builds the nested
    ones with ``type_check=True``), and a ``Conv1d``/``Conv2d`` without ``input_shape`` (a
    file of a nir version before 1.0, which added it for its type inference only) read
    with ``input_shape = None`` (unknown)."""
    import h5py
    import nir
    from nir.serialization import hdf2dict

    known = set(vars(nir.ir).get("__all_ir", ())) or \
        set(nir.ir.__all__) - {"NIRNode", "str2NIRNode", "dict2NIRNode"}

    def fill(d, where="the graph", node=True):
        if isinstance(d, dict):
            t = d.get("type")
            t = t.decode() if isinstance(t, bytes) else t
            if node and str(t) not in known:
                # (nir's reader says only "AssertionError" or "KeyError: 'type'")
                raise ValueError(f"{where} has type {str(t)[:40]!r}, which is not a NIR node "
                                 f"type (nir {getattr(nir, '__version__', '')} knows "
                                 f"{', '.join(sorted(known))})" if t is not None else
                                 f"{where} has no 'type' entry, so it is no NIR node")
            if t in ("Conv1d", "Conv2d") and "input_shape" not in d:
                d["input_shape"] = None
            if t == "NIRGraph":
                if "type_check" in d:
                    raise ValueError("a graph holds a 'type_check' entry, which nir.read "
                                     "refuses too")
                d["type_check"] = False
                if "edges" in d:   # node names as HDF5 keeps them: strings
                    d["edges"] = [_edge(e) for e in d["edges"]]
            for k, v in d.items():   # a graph's nodes are nodes; other entries are not
                if t == "NIRGraph" and k == "nodes" and isinstance(v, dict):
                    for name, n in v.items():
                        fill(n, f"node {str(name)!r}", True)
                else:
                    fill(v, where, False)
    with h5py.File(path, "r") as f:
        data = hdf2dict(f["node"])
    fill(data)
    return nir.dict2NIRNode(data)


def _edge(e) -> tuple[str, str]:
    """A stored edge as a pair of node names (:func:`_edge_end`)."""
    if isinstance(e, (str, bytes)) or np.ndim(e) != 1 or len(e) != 2:
        raise ValueError(f"edge {e!r} is not a pair of node names")
    return (_edge_end(e[0]), _edge_end(e[1]))


def _edge_end(v) -> str:
    """One end of a stored edge as the name of its node. HDF5 keeps node names as group
    keys (strings); ``nir.write`` stores the edges as given, so a graph whose nodes are
    keyed by integers (lava-dl's ``lava_to_nir`` in github:neuromorphs/NIR,
    ``docs/source/examples/lava/lava_to_nir.py``, numbers its layers) holds integer edges
    that name the nodes ``"0"``, ``"1"``, ... (``nir.read`` refuses them)."""
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).decode("utf8")
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    if isinstance(v, str):
        return str(v)
    raise TypeError(f"edge end {v!r} is not a node name")


class _Converter:
    def __init__(self, ng, dt: float, input_shape=None, dt_source: str = "default"):
        self.ng, self.dt = ng, float(dt)
        self.dt_source = dt_source                # "option", "file" or "default"
        self.if_unit_r: list[str] = []            # IF nodes read as v += I (r = 1, see _neuron)
        self.if_gain: dict[str, float] = {}       # IF nodes whose r * dt is not 1
        self.rockpool_form: dict[str, float] = {}  # neurons with r = tau e^(-d/tau) / d
        self.spyx_form: dict[str, float] = {}     # neurons with r = 1 - d/tau (spyx)
        self.graph = Graph()
        self.problems: list[str] = []
        self.out: dict[str, str | None] = {}      # NIR node -> IR name of its output
        self.shapes: dict[str, tuple] = {}        # IR name -> shape
        self.input_shape = input_shape
        self.lif_bias_hosts: dict[str, tuple] = {}  # IR synapse -> bias shape for its LIF
        self.recurrent: dict[str, tuple] = {}     # NIR neuron -> (NIR name, its recurrent node)
        self.snntorch_convention: list[str] = []  # neurons in snnTorch's reset-less form
        self.shifted_rest: list[str] = []         # neurons with v_reset != 0 (mem_init)
        self.integrators: set[str] = set()        # IR populations of NIR LI / I (membranes)
        self.through: dict[str, str | None] = {}  # NIR Output read by other nodes -> what
        #                                           its readers read (the value it receives)
        self.warnings: list[str] = []

    # helpers
    def _add(self, name, node, inputs):
        self.graph.add(name, node, inputs)
        try:
            msgs = node.check([self.shapes[i] for i in inputs]) if inputs else []
            if msgs:
                self.problems += [f"{name} ({node.op}): {m}" for m in msgs]
                return None
            shape = tuple(int(s) for s in node.output_shape([self.shapes[i] for i in inputs]))
        except Exception as exc:
            self.problems.append(f"{name} ({node.op}): cannot infer shape ({_first_line(exc)})")
            return None
        if shape and min(shape) < 1:
            # (an Affine of 0 outputs, a conv whose window is larger than its padded input):
            # every target needs at least one value per signal (the integer lowering raised
            # an internal error on a population of no neurons)
            self.problems.append(f"{name} ({node.op}): its output {list(shape)} holds no "
                                 "values (a layer of 0 units, or a window larger than its "
                                 "input); re-export the model with at least one unit per "
                                 "layer")
            return None
        self.shapes[name] = shape
        return name

    def _unique(self, base):
        """A name for a node the importer adds (``n.identity``, ``n.sum``, ...) that is
        neither in the graph yet nor the name of a file node converted later (a file may
        name its own nodes so)."""
        name, k = base, 0
        while name in self.graph.g or name in self.nodes:
            k += 1
            name = f"{base}.{k}"
        return name

    def run(self) -> Graph:
        import networkx as nx
        import nir
        dup: list[str] = []
        nodes, edges = _flatten(self.ng, self.problems, dup)
        if self.problems:
            raise UnsupportedNIR("NIR graph is malformed: " + "; ".join(self.problems[:8]))
        if not any(isinstance(n, nir.Output) for n in nodes.values()):
            raise UnsupportedNIR("NIR graph has no Output node, so nothing to compute; add "
                                 "nir.Output nodes reading the layers whose results you want")
        self.recurrent = _take_recurrent(nodes, edges)
        self._note("edge(s) listed twice, read once (as snnTorch's and spyx's importers do)",
                   dup)
        self._note("node(s) no Output depends on, left out (they change no output)",
                   drop_unused(nodes, edges))
        self.li_threshold = threshold_readers(nodes, edges)
        self.nodes = nodes
        self.post: dict[str, list[str]] = {}
        for a, b in edges:
            self.post.setdefault(a, []).append(b)
        self.succ = {k: self.post.get(k, []) for k, n in nodes.items() if isinstance(n, nir.Input)}
        preds: dict[str, list[str]] = {k: [] for k in nodes}
        dg = nx.DiGraph()
        dg.add_nodes_from(nodes)
        for a, b in edges:
            preds[b].append(a)
            dg.add_edge(a, b)
        if not nx.is_directed_acyclic_graph(dg):
            cyc = [e[0] for e in nx.find_cycle(dg)]
            raise UnsupportedNIR(f"NIR graph has a loop through {cyc} that is not a neuron's "
                                 "own recurrent synapse (neuron -> Affine/Linear/Conv2d/Conv1d/"
                                 "Scale -> same neuron, or neuron -> itself); nircompile "
                                 "supports only those loops")
        inputs = [k for k, n in nodes.items() if isinstance(n, nir.Input)]
        if len(inputs) != 1:
            raise UnsupportedNIR(f"NIR graph has {len(inputs)} Input nodes; nircompile needs "
                                 "exactly one")
        pos = {k: i for i, k in enumerate(nodes)}
        for name in nx.lexicographical_topological_sort(dg, key=lambda k: pos[k]):
            srcs = [self.through.get(p, self.out.get(p)) for p in preds[name]]
            if any(s is None for s in srcs):
                self.out[name] = None  # an input already failed
                continue
            try:
                self.out[name] = self._node(name, nodes[name], srcs)
            except _Fail as f:
                self.problems.append(f"{name} ({type(nodes[name]).__name__}): {f}")
                self.out[name] = None
        if self.problems:
            uniq = list(dict.fromkeys(self.problems))
            raise UnsupportedNIR(f"{len(uniq)} NIR node(s) cannot be imported exactly: "
                                 + "; ".join(uniq[:10])
                                 + (f" (+{len(uniq) - 10} more)" if len(uniq) > 10 else ""))
        self._restore_lif_biases()
        g = self.graph
        if self.snntorch_convention:
            n = self.snntorch_convention
            self.warnings.append(
                f"NIR import: {len(n)} neuron node(s) ({', '.join(n[:3])}"
                f"{' ...' if len(n) > 3 else ''}) follow snnTorch's export convention "
                "(r = tau/dt, v_reset = 0) without nircompile's reset metadata; snnTorch's "
                "exporter writes this reset-to-zero also for its default subtract reset, so if "
                "the model was trained with subtract reset the file disagrees with it (imported "
                "as the file says: reset to zero)")
        if self.shifted_rest:
            n = self.shifted_rest
            self.warnings.append(
                f"NIR import: {len(n)} neuron node(s) ({', '.join(n[:3])}"
                f"{' ...' if len(n) > 3 else ''}) have v_reset != 0: imported by NIR's "
                "equations, starting at v = 0 (a start state every target but lava holds; "
                "lava refuses it); spikingjelly's own neurons "
                "start at v = v_reset instead, so their steps before the first spike differ")
        self._dt_warnings()
        g.meta["import_warnings"] = list(self.warnings)
        g.meta["nir_dt"] = {"dt": self.dt, "source": self.dt_source}
        problems = g.verify()
        if problems:
            # (a form the conversion above does not know leaves the IR's invariants broken:
            # one line naming it, not an internal error)
            raise UnsupportedNIR("NIR graph has a structure nircompile cannot import: "
                                 + "; ".join(problems[:4])
                                 + (f" (+{len(problems) - 4} more)" if len(problems) > 4
                                    else ""))
        return g

    def _note(self, what: str, names: list[str]):
        if names:
            self.warnings.append(f"NIR import: {len(names)} {what}: {', '.join(names[:4])}"
                                 f"{' ...' if len(names) > 4 else ''}")

    def _dt_warnings(self):
        """What the file leaves open about time: a missing dt, IF inputs read as ``v += I``,
        IF gains ``r * dt`` other than 1."""
        import nir
        timed = [k for k, n in self.nodes.items()   # (the readouts' tau and r dt too)
                 if isinstance(n, (nir.LIF, nir.CubaLIF, nir.Delay, nir.LI, nir.CubaLI, nir.I))
                 or (isinstance(n, nir.IF) and k not in self.if_unit_r)]
        if self.dt_source == "default" and timed:
            self.warnings.append(
                f"NIR import: the file carries no dt; its time constants ({', '.join(timed[:3])}"
                f"{' ...' if len(timed) > 3 else ''}) are discretised with dt = {self.dt:g} "
                "(snnTorch's and spikingjelly's default; norse's exporter uses 1e-3, rockpool's "
                "its module dt): pass --dt with the step the model was trained at")
        if self.if_unit_r and self.dt != 1:
            n = self.if_unit_r
            self.warnings.append(
                f"NIR import: {len(n)} IF node(s) ({', '.join(n[:3])}{' ...' if len(n) > 3 else ''})"
                " have r = 1: read as v += I, as the sinabs, norse and snnTorch exporters that "
                "write r = 1 compute it; NIR's dv/dt = R I at this dt would give "
                f"v += {self.dt:g} I (a file meant that way: write r = 1/dt, as spikingjelly "
                "does)")
        self.warnings += exporter_form_warnings(self.spyx_form, self.rockpool_form, self.dt)
        for k, gn in list(self.if_gain.items())[:3]:
            self.warnings.append(
                f"NIR import: IF node {k}: input gain r * dt = {gn:g} (dt = {self.dt:g}, "
                f"{self.dt_source}); spikingjelly writes r = 1/dt, so a gain far from 1 means "
                "the file was written at another dt: pass that --dt")

    def _restore_lif_biases(self):
        """Biases nircompile's exporter moved from a LIF onto its input synapse go back."""
        g = self.graph
        for syn, shape in self.lif_bias_hosts.items():
            cons = g.consumers(syn)
            if len(cons) != 1 or not isinstance(g.node(cons[0]), LIF):
                continue
            lif, sn = g.node(cons[0]), g.node(syn)
            if lif.bias is not None or sn.bias is None:
                continue
            b = np.asarray(sn.bias, np.float32)
            if isinstance(sn, (Conv2d, ConvTranspose2d)):
                full = np.broadcast_to(b[:, None, None], self.shapes[cons[0]])
            else:
                full = b
            lif.bias = _unbroadcast(np.asarray(full, np.float32), shape)
            sn.bias = None

    def _summed(self, name, srcs):
        if len(srcs) <= 1:
            return srcs
        shapes = {self.shapes[s] for s in srcs}
        if len(shapes) > 1:
            raise _Fail(f"incoming edges disagree on shape {sorted(shapes)}")
        n = self._add(self._unique(f"{name}.sum"), Add(), srcs)
        if n is None:
            raise _Fail("cannot sum its inputs")
        return [n]

    def _one(self, srcs):
        if not srcs:
            raise _Fail("has no incoming edge")
        return srcs

    def _node(self, name, node, srcs):
        import nir
        meta = _meta(node)
        if isinstance(node, nir.Input):
            shape = np.asarray(node.input_type["input"]).astype(np.int64).ravel()
            shape = tuple(int(s) for s in shape)
            if self.input_shape is not None:
                shape = tuple(self.input_shape)
            else:
                ids = {id(v): k for k, v in self.nodes.items()}

                def readers(n):   # (a neuron's own loop through weights reads it too)
                    k = ids.get(id(n))
                    return [self.nodes[j] for j in self.post.get(k, [])] + [
                        w for _, w in self.recurrent.get(k, []) if not isinstance(w, nir.Scale)]
                per = per_sample_shape(
                    shape, [self.nodes[k] for k in self.succ.get(name, [])], readers)
                if per != shape:
                    self.warnings.append(
                        f"NIR import: the Input {name}'s type {list(shape)} has "
                        f"{len(shape) - len(per)} leading axis(es) its consumers do not take "
                        "(a batch or time axis, as nirtorch-based exporters write without "
                        f"ignore_dims): read as the per-sample shape {list(per)}; pass "
                        "--input-shape to override")
                    shape = per
            if not shape or min(shape) < 1:
                raise _Fail(f"input shape {list(shape)} is not a per-sample (C, H, W) or (N,); "
                            "pass the input's shape with --input-shape (e.g. 2,32,32 or 100)")
            if len(shape) == 2 and not any(isinstance(self.nodes[k], (nir.Affine, nir.Linear))
                                           for k in self.succ.get(name, [])):
                shape = (shape[0], 1, shape[1])   # a 1-d signal (C, L): the IR's (C, 1, L)
            self.shapes[name] = shape
            self.graph.add(name, Input(shape=shape))
            return name
        reads_membrane = [s for s in srcs if s in self.integrators]
        if isinstance(node, nir.Output):
            return self._output(name, srcs, meta, reads_membrane)
        if isinstance(node, nir.Flatten) and len(srcs) == 1 and \
                isinstance(self.graph.node(srcs[0]), LIF) and \
                self.post.get(name) and all(isinstance(self.nodes[k], nir.Output)
                                            for k in self.post[name]):
            # a population's spikes or membrane flattened for its Output(s) (sinabs'
            # DynapCNN-style nets end in conv -> IAF -> Flatten): the same values in C order,
            # so the Output reads the population itself (its output keeps that shape; the
            # integer targets read outputs from populations)
            kind, out_shape, _ = flatten_reading(node, self.shapes[srcs[0]], [])
            if kind != "partial":
                if len(self.shapes[srcs[0]]) > 1:
                    what = "the membrane" if reads_membrane else "the spikes of"
                    self.warnings.append(
                        f"NIR import: Flatten {name} of {what} {srcs[0]} is read only "
                        f"by Output(s): they read {srcs[0]} itself and return its values as "
                        f"{list(out_shape)} (the same values in C order)")
                    if tuple(out_shape) != tuple(self.shapes[srcs[0]]) and not reads_membrane:
                        flat = self.__dict__.setdefault("flat_outputs", {})
                        for k in self.post[name]:
                            flat[k] = tuple(int(v) for v in out_shape)
                return srcs[0]
        if reads_membrane:
            raise _Fail(f"reads the membrane of {reads_membrane[0]} (NIR LI/I); nircompile "
                        "passes spikes between populations, a membrane only to an Output")
        if isinstance(node, nir.Threshold) and name in self.li_threshold.values():
            return self._one(srcs)[0]        # the LI's population spikes at this threshold
        if isinstance(node, (nir.LIF, nir.IF, nir.CubaLIF, nir.Threshold)):
            return self._neuron(name, node, self._one(srcs), meta)
        if isinstance(node, (nir.LI, nir.I, nir.CubaLI)):
            return self._integrator(name, node, self._one(srcs), meta)
        srcs = self._summed(name, self._one(srcs))
        in_shape = self.shapes[srcs[0]]
        if isinstance(node, nir.Delay):
            return self._delay(name, node, srcs[0], in_shape)
        if isinstance(node, nir.Affine):
            w = np.asarray(node.weight, np.float32)
            if w.ndim != 2:
                raise _Fail(f"weight of shape {w.shape} is not a matrix")
            out = self._add(name, Linear(weight=w, bias=_vector(node.bias, w.shape[0],
                                                                "output"),
                                         float_op=_float_op(meta)), srcs)
            if out is not None and "nircompile.lif_bias_shape" in meta:
                from nircompile.ir.nir_forms import parse_shape
                self.lif_bias_hosts[out] = parse_shape(meta["nircompile.lif_bias_shape"])
            return out
        if isinstance(node, nir.Linear):
            w = np.asarray(node.weight, np.float32)
            if w.ndim != 2:
                raise _Fail(f"weight of shape {w.shape} is not a matrix")
            return self._add(name, Linear(weight=w, float_op=_float_op(meta)), srcs)
        if isinstance(node, nir.Scale):
            # NIR's x * scale: numpy broadcasting in NIR's coordinates, e.g. a (C, 1, 1)
            # scale per channel, a 1-d signal's (C, 1) or (C, L)
            s = _fit(np.asarray(node.scale, np.float32), in_shape)
            if s is None:
                raise _Fail(f"scale of shape {np.shape(node.scale)} does not match its input "
                            f"{in_shape}")
            s = np.array(s, np.float32)
            if len(in_shape) == 1:
                return self._add(name, Linear(weight=np.diag(s).astype(np.float32)), srcs)
            if len(in_shape) == 3 and np.array_equal(s, np.broadcast_to(s[:, :1, :1], s.shape)):
                c = in_shape[0]
                w = np.ascontiguousarray(s[:, :1, :1]).reshape(c, 1, 1, 1)
                return self._add(name, Conv2d(weight=w, groups=c), srcs)
            # varies within a channel: no synapse form, the IR's elementwise Scale (the
            # float target runs it; the integer lowering folds only scalar and per-channel
            # factors and refuses this one by name)
            return self._add(name, Scale(value=_collapse(s, in_shape)), srcs)
        if isinstance(node, nir.Conv2d):
            return self._conv(name, node, srcs, in_shape, meta)
        if isinstance(node, nir.Conv1d):
            try:
                c2 = conv1d_as_2d(node)
            except ValueError as e:
                raise _Fail(str(e)) from None
            if c2 is None:
                raise _Fail(f"weight of shape {np.shape(node.weight)} is not [C_out, "
                            "C_in/groups, k]")
            return self._conv(name, c2, srcs, in_shape, meta)
        if isinstance(node, (nir.SumPool2d, nir.AvgPool2d)):
            k = _pair(node.kernel_size, "kernel_size", name, self.problems)
            s = _pair(node.stride, "stride", name, self.problems)
            p = _pair(node.padding, "padding", name, self.problems)
            if None in (k, s, p):
                raise _Fail("bad pooling parameters")
            if min(p) < 0 or any(2 * p[a] > k[a] for a in (0, 1)):
                raise _Fail(f"padding {list(p)} of a {list(k)} window: a pool pads at most "
                            "half its window (PyTorch's rule; more pads windows that hold only "
                            "padding) and never by a negative amount; re-export with padding "
                            f"0..{k[0] // 2}, 0..{k[1] // 2}")
            cls = AvgPool2d if isinstance(node, nir.AvgPool2d) else SumPool2d
            return self._add(name, cls(kernel_size=k, stride=s, padding=p), srcs)
        if isinstance(node, nir.Flatten):
            kind, out, note = flatten_reading(node, in_shape,
                                              [self.nodes[k] for k in self.post.get(name, [])])
            if note:
                self.warnings.append(f"NIR import: Flatten {name} {note}")
            if kind == "partial":
                raise _Fail(f"flattens dims {int(node.start_dim)}..{int(node.end_dim)} of "
                            f"{list(in_shape)} into {list(out)}: the IR holds (C, H, W) or (N,) "
                            "signals, so only a flatten to (N,) or one that changes nothing "
                            "is exact")
            if kind == "same" or len(in_shape) == 1:
                return srcs[0]
            return self._add(name, Flatten(), srcs)
        if node is None:
            raise _Fail("is None, not a NIR node: its exporter could not map that module "
                        "(norse's to_nir writes None for torch.nn.Flatten); export without it")
        raise _Fail("node type not supported by nircompile")

    def _output(self, name, srcs, meta, reads_membrane):
        """A NIR Output: the IR Output of what it receives (summed), or a ``MembraneOutput``
        of a readout's (or nircompile's spiking LIF's) membrane. An Output that other nodes
        read too is, as every NIR edge, an identity for them: they read the value it
        receives (``self.through``; the IR's Outputs have no consumers); a membrane, which
        nircompile passes to Outputs only, is refused at its readers."""
        membrane = _text(meta.get("nircompile.op", "")) == "MembraneOutput" or reads_membrane
        readers = self.post.get(name, [])
        if membrane:
            (src,) = self._one(srcs) if len(srcs) == 1 else (None,)
            if src is None or not isinstance(self.graph.node(src), LIF):
                raise _Fail("a membrane output must read exactly one neuron population")
            if readers and src not in self.integrators:   # (a readout's: refused at its
                self.through[name] = None                   # reader, which reads it)
                raise _Fail(f"is the membrane of {src} and {readers[0]} reads it; nircompile "
                            "passes spikes between populations, a membrane only to an Output")
            if readers:
                self.through[name] = src
            return self._add(name, MembraneOutput(), [src])
        shape = getattr(self, "flat_outputs", {}).get(name)
        if len(srcs) == 1 and isinstance(self.graph.node(srcs[0]), Flatten) and not readers:
            (pop,) = self.graph.inputs(srcs[0])
            if isinstance(self.graph.node(pop), LIF):
                # spikes flattened for this Output and for a synapse too: the Output
                # reads the population itself (as for a Flatten read only by Outputs)
                self.warnings.append(
                    f"NIR import: Output {name} reads the Flatten {srcs[0]} of the spikes "
                    f"of {pop}: it reads {pop} itself and returns its values flat, "
                    f"{list(self.shapes[srcs[0]])} (the same values in C order)")
                shape = tuple(self.shapes[srcs[0]])
                srcs = [pop]
        srcs = self._summed(name, self._one(srcs))
        if readers:
            self.through[name] = srcs[0]
        return self._add(name, Output(shape=shape), srcs)

    def _delay(self, name, node, src, shape):
        """NIR ``Delay`` ``y_i(t) = x_i(t - delay_i)`` with every delay a whole number of
        steps ``dt``: one IR ``Delay`` when they are all equal (zero: the input itself);
        per-neuron delays of a flat ``(N,)`` signal (or per channel of ``(C, H, W)``) as the
        sum over the distinct delays ``k`` of ``Delay_k(m_k * x)``, ``m_k`` the 0/1 mask of
        the neurons delayed by ``k`` (a diagonal Linear, or a depthwise 1x1 Conv2d): each
        value is ``1 * x_i`` plus exact zeros, so exact in float."""
        d = _arr(node.delay)
        steps = d / self.dt
        whole = np.rint(steps)
        if np.any(~np.isfinite(steps)) or np.any(np.abs(steps - whole) > 1e-6 * np.maximum(
                1, np.abs(steps))) or np.any(whole < 0):
            raise _Fail(f"delay {np.unique(d).tolist()[:6]} is not a whole number of steps of "
                        f"dt = {self.dt:g} (pass --dt with the file's step)")
        ks = np.unique(whole).astype(int)
        if ks.size == 1:
            return src if ks[0] == 0 else self._add(name, Delay(steps=int(ks[0])), [src])
        full = _full(whole, shape, "delay")
        if len(shape) == 3 and not np.array_equal(full, np.broadcast_to(full[:, :1, :1], shape)):
            raise _Fail("delays that differ within a channel of a (C, H, W) signal have no "
                        "exact IR form (per neuron of a flat signal or per channel they do)")
        if len(shape) not in (1, 3):
            raise _Fail(f"per-neuron delays on a {shape} signal")
        parts = []
        for k in ks:
            m = (full == k).astype(np.float32)
            mask = Linear(weight=np.diag(m)) if len(shape) == 1 else Conv2d(
                weight=np.ascontiguousarray(m[:, :1, :1]).reshape(shape[0], 1, 1, 1),
                groups=shape[0])
            p = self._add(self._unique(f"{name}.mask{k}"), mask, [src])
            if p is not None and k:
                p = self._add(self._unique(f"{name}.delay{k}"), Delay(steps=int(k)), [p])
            parts.append(p)
        if None in parts:
            raise _Fail("cannot split its per-neuron delays")
        return self._add(name, Add(), parts)

    def _conv(self, name, node, srcs, in_shape, meta):
        w = np.asarray(node.weight, np.float32)
        if w.ndim != 4:
            raise _Fail(f"weight of shape {w.shape} is not [C_out, C_in/groups, kh, kw]")
        stride = _pair(node.stride, "stride", name, self.problems)
        dil = _pair(node.dilation, "dilation", name, self.problems)
        if None in (stride, dil):
            raise _Fail("bad convolution parameters")
        pad = node.padding
        if isinstance(pad, (str, bytes, np.str_)):
            pad = _text(pad)
            if pad == "valid":
                pad = (0, 0)
            elif pad == "same":
                if stride != (1, 1):
                    raise _Fail(f"padding 'same' with stride {list(stride)}: PyTorch defines "
                                "'same' for stride 1 only; write the padding as numbers")
                w, pad, dil = same_padding(w, dil)   # even kernels: a zero tap, symmetric
            else:
                raise _Fail(f"padding {pad!r}")
        else:
            pad = _pair(pad, "padding", name, self.problems)
            if pad is None:
                raise _Fail("bad padding")
        if min(pad) < 0:
            raise _Fail(f"padding {list(pad)} is negative: a convolution pads by 0 or more "
                        "(PyTorch's and NIR's); re-export it with padding 0 or more")
        bias = None if node.bias is None else _vector(node.bias, w.shape[0], "output channel")
        if _text(meta.get("nircompile.bias", "")) == "none" and bias is not None \
                and not np.any(bias):
            bias = None
        groups = int(np.asarray(node.groups))
        mg = int(np.asarray(meta.get("nircompile.groups", 1)))
        if groups == 1 and mg > 1:   # nircompile exports grouped convs block-diagonally
            from nircompile.ir.nir_forms import dense_to_grouped
            wg = dense_to_grouped(w, mg)
            if wg is not None:
                w, groups = wg, mg
        if "nircompile.kernel" in meta:   # nircompile squared a kh x kw kernel (nir's Conv2d
            w, pad = _crop_kernel(w, pad, dil, meta)  # types only square kernels right)
        if _text(meta.get("nircompile.op", "")) == "Upsample":
            up = _as_upsample(w, groups, meta, bias)
            if up is not None:
                return self._add(name, up, srcs)
        if _text(meta.get("nircompile.op", "")) in ("ConvTranspose2d", "Upsample"):
            from nircompile.ir.nir_forms import conv_to_transpose_weight
            tp = _pair(meta.get("nircompile.padding", (0, 0)), "padding", name, self.problems)
            ts = _pair(meta.get("nircompile.stride", (1, 1)), "stride", name, self.problems)
            op = _pair(meta.get("nircompile.output_padding", (0, 0)), "output_padding", name,
                       self.problems)
            if None in (tp, ts, op):
                raise _Fail("bad transposed-convolution metadata")
            ir = ConvTranspose2d(weight=conv_to_transpose_weight(w, groups), bias=bias,
                                 stride=ts, padding=tp, output_padding=op, dilation=dil,
                                 groups=groups)
        else:
            ir = Conv2d(weight=w, bias=bias, stride=stride, padding=pad, dilation=dil,
                        groups=groups)
        out = self._add(name, ir, srcs)
        if out is not None and "nircompile.lif_bias_shape" in meta:
            from nircompile.ir.nir_forms import parse_shape
            self.lif_bias_hosts[out] = parse_shape(meta["nircompile.lif_bias_shape"])
        return out

    def _synaptic(self, name, srcs):
        """``srcs`` with an identity synapse (a diagonal Linear of ones, or a depthwise 1x1
        Conv2d of ones) before each that is no synapse (the Input, a neuron, a Flatten): NIR
        lets a neuron read those directly, the lowered graph feeds a population synapse
        groups only. Exact: ``1 * x``. A flat source of more than :data:`MAX_IDENTITY`
        values is left as it is (its ``N x N`` matrix; the integer targets refuse it)."""
        out = []
        for s in srcs:
            shape = self.shapes[s]
            if self.graph.node(s).is_synapse or len(shape) not in (1, 3) or (
                    len(shape) == 1 and shape[0] > MAX_IDENTITY):
                out.append(s)
                continue
            ir = Linear(weight=np.eye(shape[0], dtype=np.float32)) if len(shape) == 1 else \
                Conv2d(weight=np.ones((shape[0], 1, 1, 1), np.float32), groups=shape[0])
            out.append(self._add(self._unique(f"{name}.identity"), ir, [s]))
        if None in out:
            raise _Fail("cannot feed it through an identity synapse")
        return out

    _neuron = neuron
    _integrator = integrator


def nir_to_graph(ng, dt: float | None = None, input_shape=None) -> Graph:
    """Convert a ``nir.NIRGraph`` to an IR graph (raises :class:`UnsupportedNIR`).

    ``dt`` (seconds): the time step of the discretisation; None: the file's ``dt`` metadata,
    else :data:`DEFAULT_DT`. Which one was used is in ``graph.meta["nir_dt"]``."""
    gmeta = _meta(ng)
    nested = _nested_dts(ng)
    if dt is not None:
        source = "option"
    elif "dt" in gmeta:
        dt, source = _one_number(gmeta["dt"], "dt"), "file"
    elif nested:
        dt, source = nested[0][1], "file"
    else:
        dt, source = DEFAULT_DT, "default"
    if source == "file":   # (one step for every node: the nested graphs' dt must agree)
        said = "the graph metadata" if "dt" in gmeta else f"the nested graph {nested[0][0]!r}"
        for where, d in nested:
            if not np.isclose(d, dt, rtol=1e-6, atol=0):
                raise UserError(f"the nested graph {where!r} says dt = {d:g}, {said} dt = "
                                f"{dt:g}: one time step holds for the whole graph; fix the "
                                "metadata, or pass --dt to choose one")
    dt = check_dt(dt)
    if source == "file" and _text(gmeta.get("nircompile.producer", "")).startswith("nircompile") \
            and _text(gmeta.get("nircompile.if_r", "")) != "1/dt":
        source = "default"   # nircompile's earlier files wrote IF with r = 1 (v += I)
    return _Converter(ng, dt, input_shape, source).run()


def _nested_dts(ng) -> list[tuple[str, float]]:
    """``(path, dt)`` of every nested graph whose metadata holds a ``dt`` (a graph put
    together from separately exported ones carries its step there), outermost first."""
    import nir
    out, todo = [], [(ng, "")]
    while todo:
        g, path = todo.pop(0)
        for k, n in g.nodes.items():
            if isinstance(n, nir.NIRGraph):
                p = f"{path}{k}"
                if "dt" in _meta(n):
                    out.append((p, _one_number(_meta(n)["dt"], f"dt of the nested graph {p}")))
                todo.append((n, p + "."))
    return out


def _one_number(v, key: str) -> float:
    """Graph metadata ``key`` as one number: a scalar or an array of one element (``[1e-4]``
    holds one step as well as ``1e-4``); a UserError naming the key otherwise."""
    try:
        a = np.asarray(v, dtype=np.float64)
        if a.size == 1:
            return float(a.reshape(-1)[0])
    except (TypeError, ValueError):
        pass
    raise UserError(f"the graph metadata {key!r} ({str(v)[:40]}) is not one number; fix it "
                    "or re-export the graph")


def check_dt(dt) -> float:
    """``dt`` as a positive finite float (a UserError naming the value otherwise)."""
    try:
        v = float(dt)
    except (TypeError, ValueError):
        raise UserError(f"--dt {dt!r} is not a number; pass the time step in seconds, e.g. "
                        "--dt 1e-4") from None
    if not np.isfinite(v) or v <= 0:
        raise UserError(f"--dt {dt!r} must be a positive number of seconds, e.g. --dt 1e-4")
    return v


def _float_op(meta: dict) -> str:
    """nircompile's ``nircompile.float_op`` metadata of an Affine / Linear: the memory order
    the source summed in (:attr:`~nircompile.ir.Linear.float_op`); ``"linear"`` without it.
    Anything but ``matmul`` or an einsum of one tensor and the weight is refused."""
    import re
    op = meta.get("nircompile.float_op", "linear")
    if op in ("linear", "matmul"):
        return op
    eq = str(op)[len("einsum "):] if str(op).startswith("einsum ") else None
    if eq is not None and re.fullmatch(r"(\.\.\.)?[a-zA-Z]+,[a-zA-Z]{2}->(\.\.\.)?[a-zA-Z]+|"
                                       r"[a-zA-Z]{2},(\.\.\.)?[a-zA-Z]+->(\.\.\.)?[a-zA-Z]+", eq):
        return f"einsum {eq}"
    raise _Fail(f"metadata nircompile.float_op {str(op)[:40]!r} (nircompile writes 'matmul' or "
                "'einsum <equation>')")


def load(path: str | Path, input_shape=None, timesteps: int | None = None,
         dt: float | None = None) -> LoadedModel:
    """Read and convert a NIR file. ``timesteps`` default: the file's metadata, else None."""
    ng = read_nir(path)
    import nir
    if not isinstance(ng, nir.NIRGraph):
        raise UserError(f"{path} holds a single NIR {type(ng).__name__}, not a graph")
    graph = nir_to_graph(ng, dt, input_shape)
    gmeta = _meta(ng)
    T = timesteps
    if T is None and "timesteps" in gmeta:
        T = int(_one_number(gmeta["timesteps"], "timesteps"))
    (inp,) = [graph.node(n) for n in graph.input_names()]
    source = {"path": str(path), "format": "nir",
              "producer": _text(gmeta.get("nircompile.producer", "unknown")),
              "dt": graph.meta.pop("nir_dt", None),
              "warnings": list(graph.meta.pop("import_warnings", []))}
    graph.meta["blocks"] = {n: n.split(".")[0] for n in graph.names()}
    graph.meta["timesteps"] = int(T) if T is not None else None
    graph.meta["source"] = source
    return LoadedModel(graph=graph, module=None, input_shape=tuple(inp.shape), timesteps=T,
                       source=source)


def load_from_args(path, args) -> LoadedModel:
    """CLI entry for ``.nir`` model files (``--input-shape``/``--timesteps`` override)."""
    return load(path, input_shape=getattr(args, "input_shape", None),
                timesteps=getattr(args, "timesteps", None), dt=getattr(args, "dt", None))
