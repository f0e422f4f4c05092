"""Method choice of the fast engine: timed choices cached per CPU and group geometry."""

import json

import numpy as np

from nircompile.backends.loihi2_sim import build_network, methods, simulate
from nircompile.backends.loihi2_sim.fast import FastSimulator
from helpers.synth import random_frame, random_graph

T = 4


def test_cached_choices_are_reused_and_exact(tmp_path, monkeypatch):
    """A build times its groups and stores the choices; a second build with the same cache
    file times nothing (every timed group is a cache hit) and picks the same methods; both
    runs equal the reference bit for bit."""
    monkeypatch.setattr(methods, "AUTO_MEASURE_MACS", 0)     # time every group
    g = random_graph(3)
    x = random_frame(g, batch=2, seed=3)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    cache = tmp_path / "choices.json"
    first = FastSimulator(build_network(g), method_cache=str(cache))
    timed = [n for n, i in first.method_info.items() if i.get("times_s")]
    assert timed and cache.is_file()
    data = json.loads(cache.read_text())
    assert data["cpu"] == methods.cpu_identity() and len(data["choices"]) >= len(timed)
    second = FastSimulator(build_network(g), method_cache=str(cache))
    assert all(second.method_info[n].get("cached") for n in timed)
    assert not any(i.get("times_s") for i in second.method_info.values())
    assert {n: k.method for n, k in second.kernels.items()} == \
        {n: k.method for n, k in first.kernels.items()}
    for sim in (first, second):
        res = sim.run(x, T, record_vmem=True)
        for n in ref.spikes:
            np.testing.assert_array_equal(ref.spikes[n], res.spikes[n], err_msg=n)
            np.testing.assert_array_equal(ref.vmem[n], res.vmem[n], err_msg=n)


def test_cache_of_another_cpu_or_broken_file_is_ignored(tmp_path, monkeypatch):
    """Choices stored for another CPU identity, or a file that is not JSON, are not used;
    the build times its groups again and writes the file for this CPU."""
    monkeypatch.setattr(methods, "AUTO_MEASURE_MACS", 0)
    g = random_graph(3)
    cache = tmp_path / "choices.json"
    first = FastSimulator(build_network(g), method_cache=str(cache))
    data = json.loads(cache.read_text())
    for text in (json.dumps({"cpu": "another CPU", "choices": data["choices"]}), "{broken"):
        cache.write_text(text)
        sim = FastSimulator(build_network(g), method_cache=str(cache))
        assert not any(i.get("cached") for i in sim.method_info.values())
        assert json.loads(cache.read_text())["cpu"] == methods.cpu_identity()
    assert first.method_info


def test_no_cache_times_every_build(tmp_path, monkeypatch):
    monkeypatch.setattr(methods, "AUTO_MEASURE_MACS", 0)
    g = random_graph(3)
    for _ in range(2):
        sim = FastSimulator(build_network(g), method_cache=False)
        assert any(i.get("times_s") for i in sim.method_info.values())
        assert not any(i.get("cached") for i in sim.method_info.values())
