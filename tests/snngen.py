"""Random snnTorch models as Python source, for the torch frontend's fuzzer.

A hypothesis strategy (:func:`torch_models`) builds the source of one module, ``class
Net(nn.Module)``, in the forms people write with snnTorch: a time loop inside ``forward``
(``mem = lif.init_leaky()``, ``for step in range(self.num_steps)``, ``spk_rec`` stacked) or
one step per call with ``init_hidden=True``. Its layers are drawn from a grammar that keeps
every shape valid: ``Conv1d`` / ``Conv2d`` / ``Linear`` (with and without bias),
``BatchNorm1d`` / ``BatchNorm2d``, average, max and adaptive pools, nearest ``Upsample`` /
``F.interpolate``, ``ConvTranspose2d``, ``Flatten`` / ``view`` / ``reshape`` /
``torch.flatten``, ``Dropout`` / ``Identity``, ``torch.cat`` of two branches (or of the
spikes and an earlier population of the same size), a residual add and a scalar factor; its
neurons ``snn.Leaky`` / ``Synaptic`` / ``Lapicque`` / ``Alpha`` / ``RLeaky`` (linear and
convolutional recurrence) with scalar, per-channel and per-neuron ``beta`` / ``threshold``,
``learn_beta`` / ``learn_threshold``, every ``reset_mechanism``, ``output=True``, and a
final leaky-integrator readout (``reset_mechanism="none"``, its membrane returned).

Source, not a module object: the failing example is printed as code one can paste into a
regression test, and it is importable by name (:func:`load`), so the CLI can load its
checkpoint (``arch="<module>:Net"``).
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

#: steps the loop models run (and the runs of the step models)
T = 5


@dataclass
class ModelSpec:
    """One generated model: its source, per-sample input shape and form."""

    source: str
    input_shape: tuple
    loop: bool            # forward loops ``T`` steps itself and returns the stacked steps
    timesteps: int = T
    #: how a loop reads its input: ``"loop"`` (the same frame every step), ``"x[step]"``
    #: (time-major ``[T, B, ...]``) or ``"x[:, step]"`` (batch-first ``[B, T, ...]``); the
    #: layouts of ``helpers.snn.loop_reference``
    layout: str = "loop"

    def frame_twin(self) -> "ModelSpec":
        """The same model reading one frame every step (its rates are tuned on it)."""
        src = self.source.replace("x[:, step]", "x").replace("x[step]", "x")
        return ModelSpec(src, self.input_shape, self.loop, self.timesteps)

    @property
    def name(self) -> str:
        return "fz_" + hashlib.sha1(self.source.encode()).hexdigest()[:12]

    def __repr__(self) -> str:   # what hypothesis prints for a failing example
        return (f"ModelSpec(input_shape={self.input_shape}, loop={self.loop}, "
                f"layout={self.layout!r})\n"
                f"{self.source}")


def load(spec: ModelSpec, folder: Path | None = None):
    """The module of ``spec`` (written to ``folder`` when given, importable as
    ``spec.name`` while the process runs) and a new ``Net`` of it."""
    if spec.name not in sys.modules:
        if folder is not None:
            path = Path(folder) / f"{spec.name}.py"
            path.write_text(spec.source)
            mspec = importlib.util.spec_from_file_location(spec.name, path)
            mod = importlib.util.module_from_spec(mspec)
            sys.modules[spec.name] = mod
            mspec.loader.exec_module(mod)
        else:
            import types
            mod = types.ModuleType(spec.name)
            exec(compile(spec.source, f"<{spec.name}>", "exec"), mod.__dict__)
            sys.modules[spec.name] = mod
    return sys.modules[spec.name].Net()


HEADER = """import snntorch as snn
import torch
import torch.nn.functional as F
from torch import nn


class Net(nn.Module):
"""


class _Gen:
    """One model: ``draw`` decides the structure, ``rng`` the numbers."""

    def __init__(self, draw, seed: int, loop: bool):
        self.draw = draw
        self.rng = np.random.default_rng(seed)
        self.loop = loop
        self.init: list[str] = []       # __init__ body lines
        self.pre: list[str] = []        # forward lines before the loop (state init)
        self.body: list[str] = []       # per-step lines
        self.outs: list[tuple[str, str]] = []   # (per-step variable, record name)
        self.pops: list[tuple[str, tuple]] = []  # (spike variable, shape) of populations
        self.k = 0

    def pick(self, options):
        return self.draw(st.sampled_from(options))

    def flag(self, p=0.5):
        return self.draw(st.integers(0, 99)) < int(p * 100)

    def n(self, base):
        self.k += 1
        return f"{base}{self.k}"

    def num(self, lo, hi) -> str:
        return f"{self.rng.uniform(lo, hi):.4f}"

    def tensor(self, shape, lo, hi) -> str:
        vals = self.rng.uniform(lo, hi, shape).round(4)
        return f"torch.tensor({vals.tolist()!r})"

    def mod(self, base, ctor) -> str:
        name = self.n(base)
        self.init.append(f"self.{name} = {ctor}")
        return name

    def line(self, s: str):
        self.body.append(s)

    # --- synapses -----------------------------------------------------------------------
    def geometry(self, shape):
        """``(k, stride, padding, output size)`` of a 2-d convolution of ``shape``."""
        c, h, w = shape
        k = self.pick([1, 3, 3, 2])
        stride = self.pick([1, 1, 2]) if min(h, w) >= 4 else 1
        pad = self.pick([0, k // 2, k // 2])
        oh, ow = ((d + 2 * pad - k) // stride + 1 for d in (h, w))
        if min(oh, ow) < 1:
            return 1, 1, 0, (h, w)
        return k, stride, pad, (oh, ow)

    def conv2d(self, shape, cout=None, geom=None):
        k, stride, pad, out = geom or self.geometry(shape)
        cout = cout or self.draw(st.integers(1, 4))
        bias = self.flag(0.7)
        m = self.mod("conv", f"nn.Conv2d({shape[0]}, {cout}, {k}, stride={stride}, "
                     f"padding={pad}{'' if bias else ', bias=False'})")
        return m, (cout,) + out

    def conv1d(self, shape):
        c, L = shape
        k = self.pick([1, 3, 3, 2])
        pad = self.pick([0, k // 2])
        stride = self.pick([1, 1, 2]) if L >= 6 else 1
        out = (L + 2 * pad - k) // stride + 1
        if out < 1:
            k, pad, stride, out = 1, 0, 1, L
        cout = self.draw(st.integers(1, 4))
        bias = self.flag(0.7)
        m = self.mod("conv", f"nn.Conv1d({c}, {cout}, {k}, stride={stride}, padding={pad}"
                     f"{'' if bias else ', bias=False'})")
        return m, (cout, out)

    def linear(self, shape, nout=None):
        nout = nout or self.draw(st.integers(2, 8))
        bias = self.flag(0.7)
        m = self.mod("fc", f"nn.Linear({shape[0]}, {nout}{'' if bias else ', bias=False'})")
        return m, (nout,)

    def flatten(self, v, shape) -> tuple[str, tuple]:
        n = int(np.prod(shape))
        form = self.pick(["module", "view", "reshape", "torch", "view_size"])
        if form == "module":
            m = self.mod("flat", "nn.Flatten()")
            return f"self.{m}({v})", (n,)
        return {"view": f"{v}.view({v}.size(0), -1)",
                "view_size": f"{v}.view(-1, {n})",
                "reshape": f"{v}.reshape({v}.shape[0], -1)",
                "torch": f"torch.flatten({v}, 1)"}[form], (n,)

    def synapse(self, v: str, shape: tuple, spiking_in: bool) -> tuple[str, tuple]:
        """An expression of ``v`` (lines may be emitted before it) ending in a weighted
        sum: the neuron's input current, and its shape."""
        if len(shape) == 3:
            return self._syn_img(v, shape, spiking_in)
        if len(shape) == 2:
            return self._syn_sig(v, shape)
        return self._syn_flat(v, shape)

    def _maybe_passthrough(self, e: str) -> str:
        r = self.draw(st.integers(0, 9))
        if r == 0:
            return f"self.{self.mod('drop', 'nn.Dropout(0.2)')}({e})"
        if r == 1:
            return f"self.{self.mod('ident', 'nn.Identity()')}({e})"
        return e

    def _syn_img(self, v, shape, spiking_in):
        c, h, w = shape
        choice = self.pick(["conv", "conv", "conv", "pool_conv", "conv_pool", "up_conv",
                            "tconv", "cat2", "res", "flat_fc", "conv_bn", "scale_conv",
                            "adaptive", "bn_conv", "conv_up", "scaled_in", "same", "sub",
                            "tconv_bn", "conv_conv"])
        if choice in ("up_conv", "conv_up") and max(h, w) > 6:
            choice = "conv"
        if choice == "tconv" and max(h, w) > 5:
            choice = "conv"
        if choice in ("pool_conv", "conv_pool") and min(h, w) < 2:
            choice = "conv"
        e = self._maybe_passthrough(v)
        if choice == "conv":
            m, shp = self.conv2d(shape)
            return f"self.{m}({e})", shp
        if choice == "conv_bn":
            m, shp = self.conv2d(shape)
            bn = self.mod("bn", f"nn.BatchNorm2d({shp[0]})")
            return f"self.{bn}(self.{m}({e}))", shp
        if choice == "bn_conv":   # a norm of the input or of spikes, then a conv
            bn = self.mod("bn", f"nn.BatchNorm2d({c})")
            m, shp = self.conv2d(shape)
            return f"self.{m}(self.{bn}({e}))", shp
        if choice == "conv_up":   # an upsampled current
            m, shp = self.conv2d(shape)
            return f"F.interpolate(self.{m}({e}), scale_factor=2)", (shp[0], 2 * shp[1],
                                                                       2 * shp[2])
        if choice == "scaled_in":   # graded spikes (or a scaled input) into a conv
            m, shp = self.conv2d(shape)
            return f"self.{m}({e} * {self.pick(['0.5', '2.0', '0.3'])})", shp
        if choice == "same":
            m = self.mod("conv", f"nn.Conv2d({c}, {self.draw(st.integers(1, 4))}, "
                         f"{self.pick([3, 5, 2])}, padding='same')")
            return f"self.{m}({e})", (int(self.init[-1].split(", ")[1]), h, w)
        if choice == "sub":
            a, sa = self._same_conv(shape)
            b = self.mod("conv", f"nn.Conv2d({c}, {sa[0]}, 1)")
            return f"self.{a}({e}) - self.{b}({v})", sa
        if choice == "tconv_bn":
            cout = self.draw(st.integers(1, 3))
            m = self.mod("tconv", f"nn.ConvTranspose2d({c}, {cout}, 2, stride=2)")
            bn = self.mod("bn", f"nn.BatchNorm2d({cout})")
            if max(h, w) > 5:
                m2, shp = self.conv2d(shape)
                return f"self.{m2}({e})", shp
            return f"self.{bn}(self.{m}({e}))", (cout, 2 * h, 2 * w)
        if choice == "conv_conv":   # two convolutions with no neuron between them
            m, shp = self.conv2d(shape)
            m2, shp2 = self.conv2d(shp)
            return f"self.{m2}(self.{m}({e}))", shp2
        if choice == "scale_conv":
            m, shp = self.conv2d(shape)
            f = self.pick(["0.5", "2.0", "1.5", "-1.0"])
            return (f"{f} * self.{m}({e})" if self.flag() else f"self.{m}({e}) * {f}"), shp
        if choice == "pool_conv":   # a pool of spikes (or of the input), then a conv
            p = self._pool(e, shape)
            return self._conv_of(p)
        if choice == "conv_pool":   # a pool of currents
            m, shp = self.conv2d(shape)
            return self._pool(f"self.{m}({e})", shp)
        if choice == "up_conv":
            form = self.pick(["module", "functional"])
            if form == "module":
                u = self.mod("up", "nn.Upsample(scale_factor=2, mode='nearest')")
                ue = f"self.{u}({e})"
            else:
                ue = f"F.interpolate({e}, scale_factor=2, mode='nearest')"
            m, shp = self.conv2d((c, 2 * h, 2 * w))
            return f"self.{m}({ue})", shp
        if choice == "tconv":
            cout = self.draw(st.integers(1, 3))
            k, s, p, op = self.pick([(2, 2, 0, 0), (3, 2, 1, 1), (3, 1, 1, 0)])
            bias = self.flag(0.6)
            m = self.mod("tconv", f"nn.ConvTranspose2d({c}, {cout}, {k}, stride={s}, "
                         f"padding={p}, output_padding={op}{'' if bias else ', bias=False'})")
            oh, ow = ((d - 1) * s - 2 * p + k + op for d in (h, w))
            return f"self.{m}({e})", (cout, oh, ow)
        if choice == "cat2":
            geom = self.geometry(shape)
            a, sa = self.conv2d(shape, geom=geom)
            b, sb = self.conv2d(shape, cout=self.draw(st.integers(1, 3)), geom=geom)
            cat = self.n("cat")
            self.line(f"{cat} = torch.cat([self.{a}({e}), self.{b}({e})], dim=1)")
            return cat, (sa[0] + sb[0],) + sa[1:]
        if choice == "res":   # two weighted sums added (a residual of the input or spikes)
            a, sa = self.conv2d(shape, cout=c) if self.flag() else self._same_conv(shape)
            if sa == tuple(shape) and spiking_in and self.flag():
                return f"self.{a}({e}) + {v}", sa
            b = self.mod("conv", f"nn.Conv2d({c}, {sa[0]}, 1, bias=False)")
            if sa[1:] != tuple(shape[1:]):
                return f"self.{a}({e})", sa
            return f"self.{a}({e}) + self.{b}({v})", sa
        if choice == "adaptive":
            m, shp = self.conv2d(shape)
            o = self.draw(st.integers(1, max(1, min(shp[1:]))))
            cls = self.pick(["AdaptiveAvgPool2d", "AdaptiveAvgPool2d", "AdaptiveMaxPool2d"])
            a = self.mod("apool", f"nn.{cls}({o})")
            return f"self.{a}(self.{m}({e}))", (shp[0], o, o)
        # flat_fc
        f, shp = self.flatten(e, shape)
        m, shp = self.linear(shp)
        return f"self.{m}({f})", shp

    def _same_conv(self, shape):
        return self.conv2d(shape, geom=(3, 1, 1, tuple(shape[1:])))

    def _conv_of(self, pooled):
        e, shp = pooled
        m, shp2 = self.conv2d(shp)
        return f"self.{m}({e})", shp2

    def _pool(self, e, shape):
        c, h, w = shape
        kind = self.pick(["avg", "max", "favg", "fmax"])
        k = 2 if min(h, w) >= 2 else 1
        s = self.pick([k, k, 1])
        oh, ow = ((d - k) // s + 1 for d in (h, w))
        if kind in ("avg", "max"):
            cls = "AvgPool2d" if kind == "avg" else "MaxPool2d"
            p = self.mod("pool", f"nn.{cls}({k}, stride={s})")
            return f"self.{p}({e})", (c, oh, ow)
        fn = "avg_pool2d" if kind == "favg" else "max_pool2d"
        return f"F.{fn}({e}, {k}, {s})", (c, oh, ow)

    def _syn_sig(self, v, shape):
        c, L = shape
        choice = self.pick(["conv", "conv", "conv_bn", "pool_conv", "flat_fc"])
        e = self._maybe_passthrough(v)
        if choice == "conv":
            m, shp = self.conv1d(shape)
            return f"self.{m}({e})", shp
        if choice == "conv_bn":
            m, shp = self.conv1d(shape)
            bn = self.mod("bn", f"nn.BatchNorm1d({shp[0]})")
            return f"self.{bn}(self.{m}({e}))", shp
        if choice == "pool_conv" and L >= 2:
            cls = self.pick(["AvgPool1d", "MaxPool1d"])
            p = self.mod("pool", f"nn.{cls}(2)")
            m, shp = self.conv1d((c, L // 2))
            return f"self.{m}(self.{p}({e}))", shp
        f, shp = self.flatten(e, shape)
        m, shp = self.linear(shp)
        return f"self.{m}({f})", shp

    def _syn_flat(self, v, shape):
        choice = self.pick(["fc", "fc", "fc_bn", "scale_fc", "cat2", "res", "fc_fc",
                            "bn_fc"])
        e = self._maybe_passthrough(v)
        if choice == "bn_fc":
            bn = self.mod("bn", f"nn.BatchNorm1d({shape[0]})")
            e = f"self.{bn}({e})"
        m, shp = self.linear(shape)
        if choice == "fc_fc":
            m2, shp2 = self.linear(shp)
            return f"self.{m2}(self.{m}({e}))", shp2
        if choice == "fc_bn":
            bn = self.mod("bn", f"nn.BatchNorm1d({shp[0]})")
            return f"self.{bn}(self.{m}({e}))", shp
        if choice == "scale_fc":
            return f"{self.pick(['0.5', '2.0', '3.0'])} * self.{m}({e})", shp
        if choice == "cat2":
            b, sb = self.linear(shape)
            cat = self.n("cat")
            self.line(f"{cat} = torch.cat((self.{m}({e}), self.{b}({e})), 1)")
            return cat, (shp[0] + sb[0],)
        if choice == "res":
            b = self.mod("fc", f"nn.Linear({shape[0]}, {shp[0]}, bias=False)")
            return f"self.{m}({e}) + self.{b}({v})", shp
        return f"self.{m}({e})", shp

    # --- neurons ------------------------------------------------------------------------
    def param(self, shape, lo, hi) -> str:
        form = self.pick(["scalar", "scalar", "channel", "neuron"])
        if form == "scalar" or (form == "channel" and len(shape) == 1):
            return self.num(lo, hi)
        if form == "channel":
            return self.tensor((shape[0],) + (1,) * (len(shape) - 1), lo, hi)
        return self.tensor(shape, lo, hi)

    def neuron(self, cur: str, shape: tuple, readout: bool = False):
        """Emit the neuron reading ``cur``; return its spike variable (or the membrane of
        a readout)."""
        kind = self.pick(["Leaky", "Leaky", "Synaptic"]) if readout else self.pick(
            ["Leaky"] * 6 + ["Synaptic"] * 4 + ["Lapicque"] * 2 + ["RLeaky"] * 4 + ["Alpha"])
        args = []
        if kind == "Lapicque":
            R, C = self.pick([(1.0, 0.01), (5.0, 0.002), (2.0, 0.01)])
            args += [f"R={R}", f"C={C}", "time_step=0.01"]
        elif kind == "Alpha":
            args += ["alpha=0.9", "beta=0.8"]
        else:
            args.append(f"beta={self.param(shape, 0.5, 0.97)}")
        if kind == "Synaptic":
            args.append(f"alpha={self.param(shape, 0.3, 0.9)}")
        if kind == "RLeaky":
            if len(shape) == 3 and self.flag(0.6):
                args += [f"conv2d_channels={shape[0]}", "kernel_size=3"]
            elif len(shape) == 1:
                args.append(f"linear_features={shape[0]}")
            else:
                args.append("all_to_all=False")
        if not readout and kind != "Alpha":
            args.append(f"threshold={self.param(shape, 0.4, 1.2)}")
        reset = "none" if readout else self.pick(["subtract"] * 5 + ["zero"] * 3 + ["none"])
        if reset != "subtract":
            args.append(f"reset_mechanism={reset!r}")
        if kind not in ("Alpha", "Lapicque") and self.flag(0.2):
            args.append("learn_beta=True")
        if not readout and self.flag(0.2):
            args.append("learn_threshold=True")
        output = readout or self.flag(0.3)
        if not self.loop:
            args.append("init_hidden=True")
            if output:
                args.append("output=True")
        lif = self.mod("lif" if not readout else "out", f"snn.{kind}({', '.join(args)})")
        k = self.k
        spk, mem = f"spk{k}", f"mem{k}"
        if self.loop:
            states = {"Leaky": ["mem"], "Lapicque": ["mem"], "Synaptic": ["syn", "mem"],
                      "RLeaky": ["spk", "mem"], "Alpha": ["syn_exc", "syn_inh", "mem"]}[kind]
            init = {"Leaky": "init_leaky", "Lapicque": "init_lapicque",
                    "Synaptic": "init_synaptic", "RLeaky": "init_rleaky",
                    "Alpha": "init_alpha"}[kind]
            names = [f"{s}{k}" for s in states]
            self.pre.append(f"{', '.join(names)} = self.{lif}.{init}()")
            outs = names if kind == "RLeaky" else [spk] + names
            self.line(f"{', '.join(outs)} = self.{lif}({cur}, {', '.join(names)})")
        elif output:
            mids = {"Synaptic": [f"syn{k}"], "Alpha": [f"se{k}", f"si{k}"]}.get(kind, [])
            self.line(f"{', '.join([spk] + mids + [mem])} = self.{lif}({cur})")
        else:
            self.line(f"{spk} = self.{lif}({cur})")
        return (mem if readout else spk), (mem if (output or self.loop) else None)


@st.composite
def torch_models(draw) -> ModelSpec:
    """A random snnTorch model (:class:`ModelSpec`)."""
    loop = draw(st.booleans())
    g = _Gen(draw, draw(st.integers(0, 2**31 - 1)), loop)
    kind = draw(st.sampled_from(["img", "img", "img", "flat", "sig"]))
    if kind == "img":
        # now and then an image of height 1 or 2 (a (C, 1, W) map is not a 1-d signal)
        h = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 4, 5, 6]))
        shape = (draw(st.integers(1, 3)), h, draw(st.integers(3, 7)))
    elif kind == "sig":
        shape = (draw(st.integers(1, 3)), draw(st.integers(5, 10)))
    else:
        shape = (draw(st.integers(3, 10)),)
    input_shape = shape
    layout = draw(st.sampled_from(["loop", "loop", "x[step]", "x[:, step]"])) if loop \
        else "loop"
    v = {"loop": "x", "x[step]": "x[step]", "x[:, step]": "x[:, step]"}[layout]
    spiking, last_mem = False, None
    for _ in range(draw(st.integers(1, 3))):
        cur, shape = g.synapse(v, shape, spiking)
        # a skip: concatenate the spikes with an earlier population of the same size
        v, last_mem = g.neuron(cur, shape)
        spiking = True
        same = [p for p in g.pops if p[1][1:] == shape[1:] and len(shape) == 3]
        if same and g.flag(0.25):
            other, oshape = same[-1]
            cat = g.n("skip")
            g.line(f"{cat} = torch.cat([{v}, {other}], dim=1)")
            g.pops.append((v, shape))
            v, shape = cat, (shape[0] + oshape[0],) + shape[1:]
        else:
            g.pops.append((v, shape))
    end = draw(st.sampled_from(["spikes", "spikes_mem", "readout", "readout", "two"]))
    outs = []
    if end == "readout":
        if len(shape) > 1 and g.flag(0.7):
            f, shape = g.flatten(v, shape)
            cur, shape = g._syn_flat(f, shape)
        else:
            cur, shape = g.synapse(v, shape, True)
        mem, _ = g.neuron(cur, shape, readout=True)
        outs = [mem]
    elif end == "spikes_mem" and last_mem is not None:
        outs = [v, last_mem]
    elif end == "two" and len(g.pops) > 1:
        outs = [v, g.pops[0][0]]
    else:
        outs = [v]
    src = [HEADER, "    def __init__(self):", "        super().__init__()"]
    if loop:
        src.append(f"        self.num_steps = {T}")
    src += [f"        {s}" for s in g.init]
    src += ["", "    def forward(self, x):"]
    if loop:
        src += [f"        {s}" for s in g.pre]
        recs = [f"rec{i}" for i in range(len(outs))]
        src.append(f"        {', '.join(recs)} = {', '.join('[]' for _ in recs)}"
                   if len(recs) > 1 else "        rec0 = []")
        src.append("        for step in range(self.num_steps):")
        src += [f"            {s}" for s in g.body]
        src += [f"            {r}.append({o})" for r, o in zip(recs, outs)]
        stack = draw(st.sampled_from(["torch.stack({}, dim=0)", "torch.stack({})",
                                      "torch.stack({}, 0)"]))
        stacks = [stack.format(r) for r in recs]
        src.append(f"        return {', '.join(stacks)}")
    else:
        src += [f"        {s}" for s in g.body]
        src.append(f"        return {', '.join(outs)}")
    return ModelSpec(source="\n".join(src) + "\n", input_shape=tuple(input_shape), loop=loop,
                     layout=layout)
