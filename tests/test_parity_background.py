"""The float reference runs of loihi2-sim's parity run on threads of their own, beside the
passes and the simulation (``backends/loihi2_sim/reference_run.py``): the report is the one
the references give when run one after the other, and a failed run leaves no thread."""

import json
import threading

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint
from helpers.untimed import TIMED, untimed

from nircompile.backends.loihi2_sim import reference_run
from nircompile.backends.loihi2_sim.parity import (StepCompare, compare_reference,
                                                    readout_errors)
from nircompile.backends.loihi2_sim.reference_run import ParityRuns, ReferenceRun
from nircompile.cli import main
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.fidelity import SpikeTally, compare_spikes


def _strip(d):
    """A report without wall-clock figures, thread counts and the simulation section."""
    return untimed(d, TIMED + ("simulation",))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("bgparity")
    torch.manual_seed(0)
    return save_checkpoint(zoo.ConvLinear().eval(), d / "m.pt", (2, 8, 8), 4,
                           arch="zoo:ConvLinear")


def _threads():
    return [t for t in threading.enumerate() if t.name == "nircompile-reference"]


def test_background_report_equals_the_sequential_one(ckpt, tmp_path, monkeypatch):
    a, b = tmp_path / "bg", tmp_path / "seq"
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 2)
    assert main([str(ckpt), "--target", "loihi2-sim", "-o", str(a), "--json"]) == 0
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 1)  # no background runs
    assert main([str(ckpt), "--target", "loihi2-sim", "-o", str(b), "--json"]) == 0
    ra, rb = (json.loads((p / "report.json").read_text()) for p in (a, b))
    assert _strip(ra["parity"]) == _strip(rb["parity"])
    assert _strip(ra["layers"]) == _strip(rb["layers"])
    bg = ra["timing"]["background"]
    assert set(bg) == {"float reference run float_groupnorm", "float reference run float_folded"}
    assert "background" not in rb["timing"] or set(rb["timing"]["background"]) == set(bg)
    assert not _threads()


def test_a_failed_run_stops_its_reference_thread(ckpt, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 2)
    started = []
    orig = ReferenceRun.start

    def spy(self, *a, **kw):
        started.append(self)
        return orig(self, *a, **kw)
    monkeypatch.setattr(ReferenceRun, "start", spy)
    # --stop-after before balance-delays: the target refuses after the pipeline ran
    code = main([str(ckpt), "--target", "loihi2-sim", "--schedule", "pipelined",
                 "--stop-after", "quantize", "-o", str(tmp_path / "x")])
    assert code == 2 and "balance-delays" in capsys.readouterr().err
    assert started and not any(r.running for r in started)
    assert not _threads() and not (tmp_path / "x").exists()


def test_recorded_spikes_and_values_equal_a_float_run():
    torch.manual_seed(1)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.random.default_rng(0).random((2, 2, 8, 8), dtype=np.float32)
    ref = ReferenceRun(g, x, 5).start().join()
    fr = run_float(g, x, 5)
    for n, s in fr.spikes.items():
        got = np.stack([ref.spikes(n, t) for t in range(5)])
        assert got.dtype == np.uint8 and np.array_equal(got, s), n
    # compared with itself: agreement 1, the same figures as compare_spikes
    rep = compare_reference(ref, fr.spikes, list(fr.spikes)[-1:], None)
    assert all(v["agreement"] == 1.0 for v in rep["per_layer"].values())
    assert rep["per_layer"] == compare_spikes(fr.spikes, fr.spikes)
    assert readout_errors({}, {}) == {}


def test_first_steps_kept_for_the_trace_check_equal_a_float_run():
    """The early steps a started run keeps (every Output's values, every LIF's spikes) are
    run_float's of the same graph and frame, bit for bit; asked for more steps than it keeps,
    or of a run cancelled before them, it answers None."""
    torch.manual_seed(2)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.random.default_rng(3).random((1, 2, 8, 8), dtype=np.float32)
    ref = ReferenceRun(g, x, 5, early=2).start()
    got = ref.first_steps(2)
    fr = run_float(g, x, 2)
    assert set(got.outputs) == set(fr.outputs) and set(got.spikes) == set(fr.spikes)
    for n, v in fr.outputs.items():
        assert got.outputs[n].dtype == v.dtype and np.array_equal(got.outputs[n], v), n
    for n, v in fr.spikes.items():
        assert got.spikes[n].dtype == v.dtype and np.array_equal(got.spikes[n], v), n
    assert ref.first_steps(3) is None
    ref.join()
    cancelled = ReferenceRun(g, x, 5, early=2)
    cancelled._cancel.set()
    assert cancelled.start().first_steps(2) is None


def test_parity_runs_share_the_traced_run_with_the_check_for_one_frame_only():
    torch.manual_seed(2)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    one = np.random.default_rng(3).random((1, 2, 8, 8), dtype=np.float32)
    runs = ParityRuns(one, 4, "cpu", check_steps=2)
    runs.enabled = True
    runs.start("float_groupnorm", g)
    assert runs.traced_steps(2) is not None
    runs.close()
    two = np.concatenate([one, one])
    runs = ParityRuns(two, 4, "cpu", check_steps=2)
    runs.enabled = True
    runs.start("float_groupnorm", g)
    assert runs.traced_steps(2) is None     # a batch is not the check's single frame
    runs.close()


def test_a_compare_attached_to_a_running_reference_equals_the_one_after_it():
    """Steps compared as they come (by the reference's thread, and by this one catching up
    on the steps done before it attached) give the report of comparing the finished run."""
    torch.manual_seed(4)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.random.default_rng(5).random((2, 2, 8, 8), dtype=np.float32)
    T = 40
    other = run_float(trace(zoo.ConvLinear().eval(), (2, 8, 8)), x, T).spikes  # other weights
    class Slow:                         # each step takes at least 2 ms
        @staticmethod
        def step(cancel):
            import contextlib
            import time

            @contextlib.contextmanager
            def cm():
                time.sleep(0.002)
                yield
            return cm()
    ref = ReferenceRun(g, x, T).start(slots=Slow())
    while ref.steps_done < 3:
        threading.Event().wait(0.001)
    cmp = StepCompare(ref, other, list(other)[-1:])
    by = []
    add = cmp.tally.add

    def spy(name, r, t):
        by.append(threading.current_thread().name)
        add(name, r, t)
    cmp.tally.add = spy
    cmp.attach()
    ref.join()
    cmp.feed()
    streamed = cmp.result()
    assert cmp.next == T
    assert {"MainThread", "nircompile-reference"} <= set(by)
    assert streamed == compare_reference(ref, other, list(other)[-1:], None)
    assert any(v["agreement"] < 1.0 for v in streamed["per_layer"].values())


def test_a_channels_last_reference_records_the_spikes_of_an_nchw_float_run():
    """Packed in memory order (channels-last), read back in the IR's axis order."""
    torch.manual_seed(6)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.random.default_rng(7).random((2, 2, 8, 8), dtype=np.float32)
    ref = ReferenceRun(g, x, 4, channels_last=True).run()
    fr = run_float(g, x, 4)
    assert any(o != tuple(range(len(o))) for o in ref.orders.values())
    for n, s in fr.spikes.items():
        got = np.stack([ref.spikes(n, t) for t in range(4)])
        # channels-last sums differ from NCHW ones only within rounding: spikes are the same
        # on this model, and the read-back axes are the IR's
        assert got.shape == s.shape and np.array_equal(got, s), n


@pytest.mark.parametrize("ref_cl,test_cl", [(False, False), (False, True), (True, True),
                                            (True, False)])
def test_tally_of_channels_last_views_equals_contiguous_arrays(ref_cl, test_cl):
    """Whatever the memory order of either step's arrays, the tally is the one of their
    C-order copies (the simulator's trains and a channels-last reference's spikes are
    channels-last views)."""
    rng = np.random.default_rng(8)

    def view(a, cl):
        return np.moveaxis(np.ascontiguousarray(np.moveaxis(a, 1, -1)), -1, 1) if cl else a
    steps = [((rng.random((2, 5, 7, 3)) < 0.3).astype(np.uint8),
              (rng.random((2, 5, 7, 3)) < 0.3).astype(np.uint8)) for _ in range(4)]
    got, want = SpikeTally(), SpikeTally()
    for r, t in steps:
        got.add("p", view(r, ref_cl), view(t, test_cl))
        want.add("p", r, t)
    assert got.result() == want.result()
    assert np.array_equal(got.diff["p"], want.diff["p"])


def test_tally_count_differences_widen_before_they_overflow():
    """The per-neuron count difference starts as int8 and is widened as steps pass 127."""
    r, t = np.ones((1, 2, 3, 3), np.uint8), np.zeros((1, 2, 3, 3), np.uint8)
    tally = SpikeTally()
    for _ in range(300):
        tally.add("p", r, t)
        tally.add("q", t, r)
    assert tally.diff["p"].dtype == np.int16 and (tally.diff["p"] == 300).all()
    assert (tally.diff["q"] == -300).all()
    assert tally.result()["p"]["rate_mae"] == 1.0


def test_parity_runs_close_cancels_and_free_cores(monkeypatch):
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 2)
    torch.manual_seed(2)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.zeros((1, 2, 8, 8), np.float32)
    runs = ParityRuns(x, 10_000)
    runs.start("float_groupnorm", g)
    assert runs.active() == 1 and runs.free_cores() == 1
    runs.close()
    assert runs.active() == 0 and runs.free_cores() == 2 and not _threads()
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 1)
    assert not ParityRuns(x, 3).enabled


def test_tally_kernel_equals_numpy(monkeypatch):
    from nircompile.passes import fidelity
    rng = np.random.default_rng(3)
    r = (rng.random((2, 3, 17, 9)) < 0.4).astype(np.uint8)
    t = (rng.random((2, 3, 17, 9)) < 0.4).astype(np.uint8)
    fast = SpikeTally()
    for _ in range(4):
        fast.add("p", r, t)
    assert fidelity._tally() is not None                  # numba is a dependency
    monkeypatch.setattr(fidelity, "_tally", lambda: None)
    slow = SpikeTally()
    for _ in range(4):
        slow.add("p", r, t)
    assert fast.result() == slow.result()
    assert np.array_equal(fast.diff["p"], slow.diff["p"])


def test_no_background_run_without_room_in_memory(ckpt, monkeypatch):
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 2)
    torch.manual_seed(2)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.zeros((1, 2, 8, 8), np.float32)
    assert ParityRuns(x, 3, graph=g).enabled
    from nircompile.resources import graph_bytes
    need = 2 * graph_bytes(g, 1, 3)
    assert not ParityRuns(x, 3, graph=g, max_memory=need - 1).enabled
    assert ParityRuns(x, 3, graph=g, max_memory=need).enabled
    one = graph_bytes(g, 1, 3)
    assert not ParityRuns(x, 3, graph=g, max_memory=3 * one - 1).both_beside
    assert ParityRuns(x, 3, graph=g, max_memory=3 * one).both_beside


def test_step_slots_take_turns_in_order_and_wake_on_cancel():
    """Two runs on one lent core alternate step by step; a grown capacity lets both run; a
    cancelled waiter stops waiting."""
    from nircompile.backends.loihi2_sim.reference_run import StepSlots
    cap = [1]
    slots = StepSlots(lambda: cap[0])
    order, inside, most = [], [0], [0]
    lock = threading.Lock()
    go = threading.Barrier(2)

    def worker(name, steps):
        go.wait()
        for _ in range(steps):
            with slots.step():
                with lock:
                    inside[0] += 1
                    most[0] = max(most[0], inside[0])
                    order.append(name)
                threading.Event().wait(0.01)
                with lock:
                    inside[0] -= 1

    ts = [threading.Thread(target=worker, args=(n, 6)) for n in "ab"]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert most[0] == 1 and sorted(order) == ["a"] * 6 + ["b"] * 6
    assert sum(x != y for x, y in zip(order, order[1:])) >= 9    # they take turns
    cap[0] = 2
    slots.wake()
    order.clear(), go.reset()
    most[0] = 0
    ts = [threading.Thread(target=worker, args=(n, 4)) for n in "ab"]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert most[0] == 2
    cap[0] = 1
    cancel, waited = threading.Event(), []
    with slots.step():
        t = threading.Thread(target=lambda: waited.append(
            slots.step(cancel).__enter__() is None))
        t.start()
        cancel.set()
        slots.wake()
        t.join(5)
        assert not t.is_alive() and waited == [True]
