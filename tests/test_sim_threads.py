"""The simulator's thread count follows the idle cores (never more threads than can run)."""

import pytest

from nircompile.backends.loihi2_sim import threads


@pytest.mark.parametrize("idle, default, expected", [
    (2.0, 2, 2), (1.8, 2, 2), (1.0, 2, 1), (1.5, 2, 1), (0.0, 2, 1), (7.9, 4, 4), (None, 3, 3)])
def test_threads_never_exceed_idle_cores(monkeypatch, idle, default, expected):
    monkeypatch.setattr(threads, "idle_cpus", lambda sample_s=0: idle)
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: set(range(8)),
                        raising=False)
    assert threads.choose_threads(default) == expected


def test_idle_cpus_is_a_core_count():
    idle = threads.idle_cpus(0.02)
    assert idle is None or 0.0 <= idle <= (threads.os.cpu_count() or 1) + 1e-9


def test_run_restores_torch_threads():
    import torch

    from nircompile.backends.loihi2_sim import build_network
    from nircompile.backends.loihi2_sim.fast import FastSimulator
    from helpers.synth import random_frame, random_graph
    g = random_graph(0)
    before = torch.get_num_threads()
    sim = FastSimulator(build_network(g))
    sim.run(random_frame(g, 1), 2)
    assert 1 <= sim.threads <= before and torch.get_num_threads() == before
