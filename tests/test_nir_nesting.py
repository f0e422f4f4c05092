"""Nested NIR graphs: any depth up to a bound, names unique by path, size bounded before
reading (frontends/nir_import.py ``_flatten``, frontends/nir_safety.py)."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest

import nir
from nircompile.executor import run_float
from nircompile.frontends import nir_inline, nir_safety
from nircompile.frontends.nir_import import UnsupportedNIR, load, nir_to_graph

N, T = 3, 6


def _lif(th=0.5):
    return nir.LIF(tau=np.full(N, 2e-4), r=np.full(N, 2.0), v_leak=np.zeros(N),
                   v_threshold=np.full(N, th))


def _io(inner: dict, edges: list):
    nodes = {"input": nir.Input(input_type=np.array([N])), **inner,
             "output": nir.Output(output_type=np.array([N]))}
    return nir.NIRGraph(nodes=nodes, edges=edges, type_check=False)


def _aff(s=1.5):
    return nir.Affine(weight=np.eye(N, dtype=np.float32) * s, bias=np.zeros(N, np.float32))


def _nested(depth: int):
    g = _io({"lif": _lif()}, [("input", "lif"), ("lif", "output")])
    for k in range(depth):
        g = _io({f"s{k}": g}, [("input", f"s{k}"), (f"s{k}", "output")])
    return _io({"aff": _aff(), "sub": g}, [("input", "aff"), ("aff", "sub"), ("sub", "output")])


def _flat():
    return _io({"aff": _aff(), "lif": _lif()}, [("input", "aff"), ("aff", "lif"),
                                               ("lif", "output")])


def _spikes(g, x):
    r = run_float(g, x, T).spikes
    (n,) = r
    return r[n]


@pytest.mark.parametrize("depth", [1, 2, 5])
def test_nesting_of_any_depth_equals_the_flat_graph(depth):
    x = np.random.default_rng(0).random((2, N), dtype=np.float32)
    g = nir_to_graph(_nested(depth))
    (lif,) = g.lif_names()
    assert lif == ".".join(["sub"] + [f"s{k}" for k in reversed(range(depth))] + ["lif"])
    ref = _spikes(nir_to_graph(_flat()), x)
    np.testing.assert_array_equal(_spikes(g, x), ref)
    assert ref.sum() > 0


def test_nesting_beyond_the_bound_is_refused(monkeypatch):
    monkeypatch.setattr(nir_inline, "MAX_NESTING", 3)
    nir_to_graph(_nested(2))          # sub.s1.s0: three levels
    with pytest.raises(UnsupportedNIR, match="nests subgraphs 4 levels deep.*up to 3"):
        nir_to_graph(_nested(3))


def test_outer_dotted_name_beside_a_subgraph_is_not_merged():
    """An outer node ``sub.lif`` next to a subgraph ``sub`` holding ``lif``: two neurons, in
    series, as in the file (they used to merge into one node and a loop)."""
    sub = _io({"lif": _lif(0.5)}, [("input", "lif"), ("lif", "output")])
    top = _io({"aff": _aff(), "sub": sub, "sub.lif": _lif(0.3)},
              [("input", "aff"), ("aff", "sub"), ("sub", "sub.lif"), ("sub.lif", "output")])
    g = nir_to_graph(top)
    lifs = g.lif_names()
    assert len(lifs) == 2 and "sub.lif" in lifs
    other = [n for n in lifs if n != "sub.lif"][0]
    (src,) = g.inputs("sub.lif")    # the subgraph's neuron feeds the outer one (through an
    assert g.inputs(src) == [other] and g.node(src).is_synapse   # identity synapse)
    assert float(g.node("sub.lif").threshold) == pytest.approx(0.3 / (2.0 * 1e-4 / 2e-4))
    # the same numbers as the graph written without nesting
    flat = _io({"aff": _aff(), "a": _lif(0.5), "b": _lif(0.3)},
               [("input", "aff"), ("aff", "a"), ("a", "b"), ("b", "output")])
    x = np.random.default_rng(1).random((2, N), dtype=np.float32)
    ra, rb = run_float(g, x, T).spikes, run_float(nir_to_graph(flat), x, T).spikes
    np.testing.assert_array_equal(ra[other], rb["a"])
    np.testing.assert_array_equal(ra["sub.lif"], rb["b"])
    assert rb["b"].sum() > 0


def test_nested_file_round_trip(tmp_path):
    nir.write(tmp_path / "n.nir", _nested(2))
    x = np.random.default_rng(0).random((1, N), dtype=np.float32)
    np.testing.assert_array_equal(_spikes(load(tmp_path / "n.nir").graph, x),
                                  _spikes(nir_to_graph(_flat()), x))


def test_a_file_declaring_too_many_nodes_is_refused_before_reading(tmp_path, monkeypatch):
    """The node count is read from the HDF5 layout first: exit 2, one line with the estimate
    (a 20,000-node chain is refused in seconds instead of reading for minutes)."""
    p = tmp_path / "big.nir"
    with h5py.File(p, "w") as f:
        nodes = f.create_group("node").create_group("nodes")
        for i in range(nir_safety.MAX_NIR_NODES + 1):
            nodes.create_group(f"n{i}")
    r = subprocess.run([sys.executable, "-c", "import sys; from nircompile.cli import main; "
                        "sys.exit(main(sys.argv[1:]))", str(p), "--target", "float", "-o",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "5,001" in lines[0] and "s or more to read" in lines[0]
    assert not (tmp_path / "o").exists()
