"""A spiking network for Intel's Lava (lava-nc 0.10), written by ``nircompile --target lava``.

Standalone: it needs numpy and lava-nc 0.10 only (Python 3.10), never nircompile. The network
(``lava_net.npz`` beside this file: a JSON description plus the integer arrays) runs on
``Loihi2SimCfg(select_tag="fixed_pt")`` bit for bit like ``nircompile --target loihi2-sim
--schedule pipelined`` (spikes and membranes), one sample at a time.

As a script::

    python lava_net.py --input X.npy [--steps S] --out SPIKES.npz [--membranes V.npz]
                       [--run-cfg sim|hw]

``X.npy``: float frames ``[B, *input_shape]`` (or one frame ``input_shape``), encoded as the
compiler's graded input ``q = clip(rint(x * (2**b - 1)), 0, 2**b - 1)``, the same ``q`` at
every step. ``SPIKES.npz``: population name -> uint8 ``[S - depth, B, *shape]``, the steps
of each population that correspond to aligned steps ``0 .. S - depth - 1`` (the arrays
``--target loihi2-sim --save-spikes`` writes); ``S`` defaults to ``timesteps + depth``.
``--membranes``: population name -> int32 ``v`` after each of those steps (Lava's ``v``
variable: after the step's reset), read with ``Var.get()`` step by step (slower).

In a program of your own: ``net = build(q)`` (``q`` = :func:`encode`'d frame) returns a
:class:`LavaNet` whose ``pops`` (name -> LIF-like process, ``s_out``/``a_in`` ports, ``v``
variable) you can connect to; run it with :func:`run_config`.

What is expressed how (``SPEC["pops"][*]["kind"]``, ``SPEC["groups"][*]["kind"]``):

* input: ``lava.proc.io.source.RingBuffer`` (int32, one column: the same ``q`` every step);
* a population with one threshold and one ``du``/``dv``, zero reset, bias into ``v``:
  ``LIFReset(reset_interval=2**30, reset_offset=start_offset + 1)`` (held at rest until its
  first valid input; Lava's ``time_step`` counts from 1); anything else (per-channel
  thresholds or decays, subtract / refractory / no reset, bias into ``u``, recurrence, other
  bit widths): :class:`NcLIF`, the same update with per-neuron constants;
* a Linear group: ``Dense`` (``DelayDense(delays=d)`` for a delay ``d``) with ``weights =
  2 * mantissa`` and ``weight_exp = exponent - 1`` (exact: Lava's 8-bit MIXED sign mode keeps
  only even weights and shifts ``floor(sum * 2**weight_exp)``), ``num_message_bits = 24`` when
  it reads the graded input;
* a 2-D group (convolution, transposed convolution, sum/average pooling) or a group outside
  the stock models' exact range: :class:`NcSynapse` (Lava's CPU ``Conv`` model ignores
  ``weight_exp`` and has no delay);
* recording: :class:`NcRecorder` sinks write every step's spikes of a population into a
  memory-mapped file in one piece (no per-item ``Monitor`` messages).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

try:
    from lava.magma.core.decorator import implements, requires, tag
    from lava.magma.core.model.py.model import PyLoihiProcessModel
    from lava.magma.core.model.py.ports import PyInPort, PyOutPort
    from lava.magma.core.model.py.type import LavaPyType
    from lava.magma.core.process.ports.ports import InPort, OutPort
    from lava.magma.core.process.process import AbstractProcess
    from lava.magma.core.process.variable import Var
    from lava.magma.core.resources import CPU
    from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
except ImportError:     # one line, not a traceback
    print("lava_net.py needs Intel's Lava: pip install lava-nc==0.10.0 (Python 3.10)",
          file=sys.stderr)
    sys.exit(2)

HERE = Path(__file__).resolve().parent
WEIGHTS = HERE / "lava_net.npz"


def load_spec(path=WEIGHTS):
    """``(spec, arrays)`` from the weights file: the JSON description and its arrays."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    spec = json.loads(str(arrays.pop("__spec__")))
    return spec, arrays


def encode(x, bits: int) -> np.ndarray:
    """Graded input of a float frame: ``clip(rint(x * (2**bits - 1)), 0, 2**bits - 1)``."""
    top = 2 ** int(bits) - 1
    x = np.asarray(np.asarray(x, np.float32), np.float64)
    return np.clip(np.rint(x * top), 0, top).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# integer arithmetic shared by the custom models (docs/semantics.md of nircompile)

def _shift(a, e: int):
    return a << e if e >= 0 else a >> (-e)


def _decay(x, f: np.ndarray, bits: int):
    return np.sign(x) * ((np.abs(x) * f) >> bits)


def _wrap(x, bits: int):
    half = 1 << (bits - 1)
    return ((x + half) % (2 * half)) - half


def _matmul(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Exact integer ``w @ x`` through float64 BLAS: every product and partial sum is an integer
    below 2**53 (the compiler checked the group's bound), so no rounding occurs."""
    return (w @ x).astype(np.int64)


def synapse_sum(g: dict, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_i w_i x_i`` (before the exponent) of group ``g`` on one sample ``x`` (its source's
    shape); ``w`` float64 mantissas; int64 result of the target's shape. PyTorch index rules,
    zero padding."""
    op = g["op"]
    xf = x.astype(np.float64)
    if op == "linear":
        return _matmul(w, xf.reshape(-1))
    if op in ("conv", "sumpool"):
        sh, sw = g["stride"]
        ph, pw = g["padding"]
        dh, dw = g["dilation"]
        groups = g["groups"]
        co, ho, wo = g["out_shape"]
        if op == "sumpool":
            xp = np.pad(xf, ((0, 0), (ph, ph), (pw, pw)))
            out = np.zeros((co, ho, wo))
            kh, kw = g["kernel"]
            for m in range(kh):
                for n in range(kw):
                    out += xp[:, m:m + sh * (ho - 1) + 1:sh, n:n + sw * (wo - 1) + 1:sw]
            return (out * float(w.reshape(-1)[0])).astype(np.int64)
        ci = xf.shape[0]
        kh, kw = w.shape[2:]
        xp = np.pad(xf, ((0, 0), (ph, ph), (pw, pw)))
        out = np.zeros((co, ho * wo))
        cig, cog = ci // groups, co // groups
        for gi in range(groups):
            for m in range(kh):
                for n in range(kw):
                    r0, c0 = dh * m, dw * n
                    patch = xp[gi * cig:(gi + 1) * cig,
                               r0:r0 + sh * (ho - 1) + 1:sh, c0:c0 + sw * (wo - 1) + 1:sw]
                    out[gi * cog:(gi + 1) * cog] += \
                        w[gi * cog:(gi + 1) * cog, :, m, n] @ patch.reshape(cig, -1)
        return out.reshape(co, ho, wo).astype(np.int64)
    if op == "convt":
        sh, sw = g["stride"]
        ph, pw = g["padding"]
        oph, opw = g["output_padding"]
        dh, dw = g["dilation"]
        groups = g["groups"]
        ci, h, wd = xf.shape
        cog = w.shape[1]
        co = cog * groups
        kh, kw = w.shape[2:]
        full = ((h - 1) * sh + dh * (kh - 1) + 1 + oph, (wd - 1) * sw + dw * (kw - 1) + 1 + opw)
        big = np.zeros((co,) + full)
        cig = ci // groups
        for gi in range(groups):
            xs = xf[gi * cig:(gi + 1) * cig].reshape(cig, -1)
            for m in range(kh):
                for n in range(kw):
                    contrib = (w[gi * cig:(gi + 1) * cig, :, m, n].T @ xs).reshape(cog, h, wd)
                    r0, c0 = dh * m, dw * n
                    big[gi * cog:(gi + 1) * cog, r0:r0 + sh * (h - 1) + 1:sh,
                        c0:c0 + sw * (wd - 1) + 1:sw] += contrib
        _, ho, wo = g["out_shape"]
        return big[:, ph:ph + ho, pw:pw + wo].astype(np.int64)
    raise ValueError(f"unknown synapse op {op!r}")


# ---------------------------------------------------------------------------------------------
# Lava processes and their fixed-point models


class NcLIF(AbstractProcess):
    """CUBA LIF with per-neuron ``du``, ``dv``, ``theta`` (already ``vth << shift``) and
    ``bias`` (already ``mant << exp``), ``reset`` zero / subtract / refractory / none,
    bias into ``u`` or ``v``, immediate or delayed reset, held at rest while
    ``time_step - 1 < start_offset``; widths ``decay_bits``, ``state_bits``,
    ``state_shift``."""

    def __init__(self, *, shape, du, dv, theta, bias, params, name=None):
        super().__init__(shape=shape, du=du, dv=dv, theta=theta, bias=bias,
                         params=params, name=name)
        self.a_in = InPort(shape=shape)
        self.s_out = OutPort(shape=shape)
        self.u = Var(shape=shape, init=0)
        self.v = Var(shape=shape, init=0)
        self.s = Var(shape=shape, init=0)
        self.du = Var(shape=shape, init=du)
        self.dv = Var(shape=shape, init=dv)
        self.theta = Var(shape=shape, init=theta)
        self.bias = Var(shape=shape, init=bias)

@implements(proc=NcLIF, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyNcLIFModel(PyLoihiProcessModel):
    a_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int64)
    s_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32, precision=24)
    u: np.ndarray = LavaPyType(np.ndarray, np.int64)
    v: np.ndarray = LavaPyType(np.ndarray, np.int64)
    s: np.ndarray = LavaPyType(np.ndarray, np.int64)
    du: np.ndarray = LavaPyType(np.ndarray, np.int64)
    dv: np.ndarray = LavaPyType(np.ndarray, np.int64)
    theta: np.ndarray = LavaPyType(np.ndarray, np.int64)
    bias: np.ndarray = LavaPyType(np.ndarray, np.int64)

    def run_spk(self):
        a = np.asarray(self.a_in.recv()).astype(np.int64)
        p = self.proc_params["params"]
        if self.time_step - 1 < p["start_offset"]:     # held at rest
            self.u[:] = 0
            self.v[:] = 0
            self.s[:] = 0
            self.s_out.send(np.zeros(self.s.shape, np.int32))
            return
        db, sb, k = p["decay_bits"], p["state_bits"], p["state_shift"]
        v_max = (1 << (sb - 1)) - 1
        one = 1 << db
        u, v, s_prev = self.u.astype(np.int64), self.v.astype(np.int64), \
            self.s.astype(np.int64)
        theta, bias = self.theta.astype(np.int64), self.bias.astype(np.int64)
        r = s_prev if p["reset_delay"] else (v > theta).astype(np.int64)
        pre_u = _decay(u, one - (self.du.astype(np.int64) + 1), db) + (a << k)
        if p["bias_to_u"]:
            pre_u = pre_u + bias
        u = _wrap(pre_u, sb)
        pre_v = _decay(v, one - self.dv.astype(np.int64), db) + u
        if not p["bias_to_u"]:
            pre_v = pre_v + bias
        if p["reset"] == "subtract":
            pre_v = pre_v - theta * r
        v_fire = np.clip(pre_v, -v_max, v_max)
        if p["reset"] == "refractory":
            v_fire = np.where(s_prev > 0, 0, v_fire)
        s = (v_fire > theta).astype(np.int64)
        v = np.where(s > 0, 0, v_fire) if p["reset"] == "zero" else v_fire
        if not p["reset_delay"]:
            v = np.clip(v - (s - r) * theta, -v_max, v_max)
        self.u[:] = u
        self.v[:] = v
        self.s[:] = s
        self.s_out.send(s.astype(np.int32))

class NcSynapse(AbstractProcess):
    """One synapse group: ``a[t] = shift(sum_i w_i s_i[t - 1 - delay], exponent)`` (int64,
    exact), the op and its geometry in ``group``."""

    def __init__(self, *, in_shape, out_shape, weight, group, name=None):
        super().__init__(in_shape=in_shape, out_shape=out_shape, weight=weight,
                         group=group, name=name)
        self.s_in = InPort(shape=in_shape)
        self.a_out = OutPort(shape=out_shape)

@implements(proc=NcSynapse, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyNcSynapseModel(PyLoihiProcessModel):
    s_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int64)
    a_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int64)

    def __init__(self, proc_params):
        super().__init__(proc_params)
        self.g = proc_params["group"]
        self.w = np.asarray(proc_params["weight"], np.float64)
        zero = np.zeros(tuple(proc_params["out_shape"]), np.int64)
        self.buf = [zero] * (int(self.g["delay"]) + 1)
        self.zero = zero

    def run_spk(self):
        self.a_out.send(self.buf.pop(0))
        x = np.asarray(self.s_in.recv())
        if x.any():
            a = _shift(synapse_sum(self.g, self.w, x), int(self.g["exp"]))
        else:
            a = self.zero
        self.buf.append(a)

class NcRecorder(AbstractProcess):
    """Sink: writes the vector it receives at every step into row ``time_step - 1`` of the
    ``.npy`` file ``path`` (``[steps, *shape]``, created beforehand)."""

    def __init__(self, *, shape, path, name=None):
        super().__init__(shape=shape, path=path, name=name)
        self.s_in = InPort(shape=shape)

@implements(proc=NcRecorder, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyNcRecorderModel(PyLoihiProcessModel):
    s_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32)

    def __init__(self, proc_params):
        super().__init__(proc_params)
        self.out = np.lib.format.open_memmap(proc_params["path"], mode="r+")

    def run_spk(self):
        x = self.s_in.recv()
        t = self.time_step - 1
        if t < self.out.shape[0]:
            self.out[t] = x
            self.out.flush()


def custom_models() -> dict:
    """Process -> model for the processes defined here (``exception_proc_model_map``)."""
    return {NcLIF: PyNcLIFModel, NcSynapse: PyNcSynapseModel, NcRecorder: PyNcRecorderModel}


def run_config(kind: str = "sim"):
    """``sim``: ``Loihi2SimCfg(select_tag="fixed_pt")``; ``hw``: ``Loihi2HwCfg`` (needs
    lava-loihi; the custom processes run on the host CPU)."""
    if kind == "hw":
        import importlib.util
        if importlib.util.find_spec("lava.magma.core.model.nc") is None:
            raise SystemExit("--run-cfg hw needs Intel's lava-loihi extension (Loihi 2 "
                             "access through the Intel Neuromorphic Research Community); it is "
                             "not importable here, so run with --run-cfg sim")
        from lava.magma.core.run_configs import Loihi2HwCfg
        return Loihi2HwCfg(exception_proc_model_map=custom_models())
    from lava.magma.core.run_configs import Loihi2SimCfg
    return Loihi2SimCfg(select_tag="fixed_pt", exception_proc_model_map=custom_models())


# ---------------------------------------------------------------------------------------------
# building the network

class LavaNet:
    """The built processes: ``input`` (RingBuffer), ``pops`` and ``groups`` (name -> process),
    ``recorders`` (population -> (NcRecorder, file)), ``spec``."""

    def __init__(self, spec):
        self.spec = spec
        self.input = None
        self.pops: dict = {}
        self.groups: dict = {}
        self.recorders: dict = {}

    def run(self, steps: int, cfg):
        from lava.magma.core.run_conditions import RunSteps
        first = next(iter(self.pops.values()))
        first.run(condition=RunSteps(num_steps=int(steps)), run_cfg=cfg)

    def stop(self):
        next(iter(self.pops.values())).stop()


def _pop_process(p: dict, arrays: dict):
    from lava.proc.lif.process import LIFReset
    shape = tuple(p["shape"])
    if p["kind"] == "LIFReset":
        return LIFReset(shape=shape, du=int(p["du"]), dv=int(p["dv"]), vth=int(p["vth"]),
                        bias_mant=arrays[p["bias_mant"]].astype(np.int32).reshape(shape),
                        bias_exp=np.full(shape, int(p["bias_exp"]), np.int32),
                        reset_interval=2 ** 30, reset_offset=int(p["start_offset"]) + 1,
                        name=p["name"])

    def full(key):
        return np.broadcast_to(arrays[key].astype(np.int64).reshape(
            (-1,) + (1,) * (len(shape) - 1)), shape).copy()
    return NcLIF(shape=shape, du=full(p["du"]), dv=full(p["dv"]), theta=full(p["theta"]),
                 bias=full(p["bias"]), params=p["params"], name=p["name"])


def _group_process(g: dict, arrays: dict):
    w = arrays[g["weight"]]
    if g["kind"] in ("Dense", "DelayDense"):
        kw = dict(weights=2 * w.astype(np.int32), weight_exp=int(g["exp"]) - 1,
                  num_message_bits=24 if g["graded"] else 0, name=g["name"])
        if g["kind"] == "DelayDense":
            from lava.proc.dense.process import DelayDense
            return DelayDense(delays=int(g["delay"]), **kw)
        from lava.proc.dense.process import Dense
        return Dense(**kw)
    return NcSynapse(in_shape=tuple(g["in_shape"]), out_shape=tuple(g["out_shape"]),
                     weight=w, group=g, name=g["name"])


def build(q=None, x=None, spec=None, arrays=None, record=None, record_dir=None,
          steps: int | None = None) -> LavaNet:
    """The network for one sample: ``q`` its graded input (``input_shape``, ints) or ``x`` a
    float frame (encoded with :func:`encode`). ``record``: populations whose spikes are written
    by :class:`NcRecorder` sinks into ``record_dir`` (``steps`` rows each)."""
    from lava.proc.io.source import RingBuffer
    if spec is None:
        spec, arrays = load_spec()
    inp = spec["input"]
    if q is None:
        q = encode(x, inp["bits"])
    q = np.asarray(q).reshape(tuple(inp["shape"]))
    net = LavaNet(spec)
    net.input = RingBuffer(data=q.astype(np.int32)[..., None])
    for p in spec["pops"]:
        net.pops[p["name"]] = _pop_process(p, arrays)
    for g in spec["groups"]:
        proc = _group_process(g, arrays)
        net.groups[g["name"]] = proc
        src = net.input.s_out if g["src"] == inp["name"] else net.pops[g["src"]].s_out
        if g["kind"] in ("Dense", "DelayDense") and len(g["src_shape"]) > 1:
            src = src.flatten()
        src.connect(proc.s_in)
        proc.a_out.connect(net.pops[g["target"]].a_in)
    for name in record or []:
        shape = tuple(net.pops[name].s_out.shape)
        path = os.path.join(record_dir, f"{len(net.recorders)}.npy")
        np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8,
                                  shape=(int(steps),) + shape).flush()
        rec = NcRecorder(shape=shape, path=path)
        net.pops[name].s_out.connect(rec.s_in)
        net.recorders[name] = (rec, path)
    return net


def simulate(frames, steps: int | None = None, run_cfg: str = "sim", membranes: bool = False,
             spec=None, arrays=None):
    """Run every frame of ``frames`` ``[B, *input_shape]`` (float) for ``steps`` steps
    (default ``timesteps + depth``). Returns ``(spikes, vmem)``: population -> uint8 / int32
    ``[steps - depth, B, *shape]`` (aligned steps), ``vmem`` None unless ``membranes``."""
    if spec is None:
        spec, arrays = load_spec()
    depth = int(spec["depth"])
    steps = int(spec["steps"]) if steps is None else int(steps)
    T = steps - depth
    if T < 1:
        raise SystemExit(f"--steps {steps} does not reach the output: this network has depth "
                         f"{depth}, so give at least {depth + 1} steps")
    frames = np.asarray(frames, np.float32)
    if tuple(frames.shape) == tuple(spec["input"]["shape"]):
        frames = frames[None]
    if tuple(frames.shape[1:]) != tuple(spec["input"]["shape"]):
        raise SystemExit(f"the input has shape {tuple(frames.shape)}; this network takes "
                         f"[B, {', '.join(map(str, spec['input']['shape']))}] frames")
    names = [p["name"] for p in spec["pops"]]
    lat = {p["name"]: int(p["latency"]) for p in spec["pops"]}
    spikes = {n: [] for n in names}
    vmem = {n: [] for n in names} if membranes else None
    cfg = run_config(run_cfg)
    for frame in frames:
        with tempfile.TemporaryDirectory(prefix="lava_net-") as tmp:
            net = build(x=frame, spec=spec, arrays=arrays, record=names, record_dir=tmp,
                        steps=steps)
            try:
                if membranes:
                    vs = {n: [] for n in names}
                    for _ in range(steps):
                        net.run(1, cfg)
                        for n in names:
                            vs[n].append(np.asarray(net.pops[n].v.get()).astype(np.int32))
                    for n in names:
                        vmem[n].append(np.stack(vs[n])[lat[n]:lat[n] + T])
                else:
                    net.run(steps, cfg)
            finally:
                net.stop()
            for n in names:
                a = np.load(net.recorders[n][1])
                spikes[n].append(np.array(a[lat[n]:lat[n] + T], np.uint8))
    spikes = {n: np.stack(v, axis=1) for n, v in spikes.items()}
    if membranes:
        vmem = {n: np.stack(v, axis=1) for n, v in vmem.items()}
    return spikes, vmem


def _save(path, arrays):
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", required=True, help="float frames [B, *input_shape] (.npy)")
    ap.add_argument("--steps", type=int, default=None,
                    help="steps to run (default: timesteps + depth, as loihi2-sim pipelined)")
    ap.add_argument("--out", required=True, help="spikes .npz (population -> uint8 [T, B, ...])")
    ap.add_argument("--membranes", default=None, help="also write v per step to this .npz")
    ap.add_argument("--run-cfg", choices=("sim", "hw"), default="sim")
    a = ap.parse_args(argv)
    try:
        x = np.load(a.input, allow_pickle=False)
    except (OSError, ValueError) as exc:
        print(f"lava_net: cannot read --input {a.input} ({exc}); give a .npy of float frames",
              file=sys.stderr)
        return 2
    try:
        spikes, vmem = simulate(x, a.steps, a.run_cfg, membranes=a.membranes is not None)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(f"lava_net: {exc.code}", file=sys.stderr)
            return 2
        raise
    _save(a.out, spikes)
    if a.membranes:
        _save(a.membranes, vmem)
    return 0


if __name__ == "__main__":
    sys.exit(main())
