"""Typed compile options: what the CLI fills from argparse and the Python API from keywords.

Every field of :class:`CompileOptions` is one ``nircompile`` option (field ``quant_mode`` is
``--quant-mode``); :meth:`CompileOptions.check` validates them and raises
:class:`~nircompile.errors.OptionError`, whose message names the keyword; the CLI shows the
flag instead (:meth:`OptionError.cli_message`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from .errors import OptionError

TARGETS = ("float", "loihi2-sim", "loihi2", "nir", "onnx")
MAX_TIMESTEPS = 10_000
QUANT_MODES = ("per-channel", "per-population")
MAXPOOL_CURRENTS = ("refuse", "after-neuron")
SCHEDULES = ("aligned", "pipelined")
GN_ESTIMATORS = ("auto", "pooled", "per-timestep", "affine-mean")
#: ``rates_from`` value that measures the rates with a loihi2-sim run of the same input.
SIMULATE = "simulate"


@dataclass
class CompileOptions:
    """One compile run's options (defaults are the CLI's).

    Model loading: ``arch`` (``package.module:Class`` for a plain state dict), ``arch_kwargs``
    (JSON text of its constructor kwargs), ``trust_pickle``, ``input_shape`` (C, H, W),
    ``timesteps`` (T, 1..:data:`MAX_TIMESTEPS`; default from the model file).
    Data: ``input`` / ``calib`` are ``.npy`` paths (the API also takes arrays, see
    :func:`nircompile.compile`). Passes: ``profile``, ``gn_estimator``, ``quant_mode``,
    ``input_bits`` (1..24), ``maxpool_currents`` (``"refuse"`` a conv -> MaxPool2d -> LIF, or
    the opt-in approximation ``"after-neuron"``), ``dump_ir``, ``stop_after``, ``strict``. Targets: ``schedule``,
    ``device``, ``firing_rates`` (JSON file, block -> spikes/neuron/step), ``rates_from``
    (a loihi2-sim ``report.json`` or ``"simulate"``; ``--target loihi2`` only),
    ``parity_threshold`` (0..1), ``fit``. Output: ``outdir``, ``save_spikes``, ``html``,
    ``raster`` (populations for the HTML report's spike raster, a list or comma-separated; needs
    ``save_spikes``), ``json`` (report as JSON on stdout, no tables or progress bars),
    ``debug``, ``max_memory`` (memory limit of the size estimates made before anything is
    built, e.g. ``"64G"``; default the memory available, :mod:`nircompile.resources`).
    """

    target: str = "float"
    outdir: str | Path | None = "nircompile-out"
    input: str | Path | None = None
    calib: str | Path | None = None
    save_spikes: bool = False
    dump_ir: str | Path | None = None
    stop_after: str | None = None
    strict: bool = False
    profile: str | Path = "loihi2"
    gn_estimator: str = "auto"
    quant_mode: str = "per-channel"
    input_bits: int = 8
    maxpool_currents: str = "refuse"
    schedule: str = "aligned"
    device: str = "cpu"
    firing_rates: str | Path | None = None
    rates_from: str | Path | None = None
    parity_threshold: float | None = None
    html: str | Path | None = None
    raster: str | list[str] | None = None
    fit: str | None = None
    arch: str | None = None
    arch_kwargs: str | None = None
    trust_pickle: bool = False
    input_shape: tuple[int, ...] | None = None
    timesteps: int | None = None
    json: bool = False
    debug: bool = False
    max_memory: str | int | None = None

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_namespace(cls, ns) -> "CompileOptions":
        """From an argparse Namespace (fields the parser does not define keep defaults)."""
        return cls(**{k: v for k, v in vars(ns).items() if k in cls.names()})

    def check(self) -> "CompileOptions":
        """Validate every field; returns self. Raises :class:`OptionError`."""
        if self.target not in TARGETS:
            raise OptionError("target", self.target, f"is not a target; use one of "
                              f"{', '.join(TARGETS)}")
        self.input_shape = parse_shape(self.input_shape)
        if self.timesteps is not None:
            self.timesteps = _integer(self.timesteps)
            if isinstance(self.timesteps, bool) or not isinstance(self.timesteps, int) or \
                    not 1 <= self.timesteps <= MAX_TIMESTEPS:
                raise OptionError("timesteps", self.timesteps,
                                  f"is out of range; use 1..{MAX_TIMESTEPS}")
        self.input_bits = _integer(self.input_bits)
        if not isinstance(self.input_bits, int) or not 1 <= self.input_bits <= 24:
            raise OptionError("input_bits", self.input_bits, "is out of range; use 1..24")
        if self.parity_threshold is not None and not 0.0 <= float(self.parity_threshold) <= 1.0:
            raise OptionError("parity_threshold", self.parity_threshold,
                              "is out of range; it is a spike agreement, use 0..1")
        for name, allowed in (("quant_mode", QUANT_MODES), ("schedule", SCHEDULES),
                              ("maxpool_currents", MAXPOOL_CURRENTS)):
            if getattr(self, name) not in allowed:
                raise OptionError(name, getattr(self, name),
                                  f"is not one of {', '.join(allowed)}")
        if self.target == "float" and (self.stop_after or self.dump_ir):
            raise OptionError("stop_after" if self.stop_after else "dump_ir",
                              self.stop_after or self.dump_ir,
                              "applies to the deployment passes, which target float does not "
                              "run; use target loihi2-sim (or loihi2, nir, onnx)")
        if self.rates_from is not None and self.target != "loihi2":
            raise OptionError("rates_from", self.rates_from,
                              "feeds measured firing rates into the loihi2 mapping; use it "
                              "with target loihi2")
        if self.rates_from is not None and self.firing_rates is not None:
            raise OptionError("rates_from", self.rates_from,
                              "and firing_rates both set the mapping's rates; give one")
        if isinstance(self.raster, str):
            self.raster = [r.strip() for r in self.raster.split(",") if r.strip()]
        if self.raster and not (self.html and self.save_spikes):
            raise OptionError("raster", ",".join(self.raster), "draws spikes in the HTML "
                              "report; use it with html and save_spikes")
        check_device(self.device)
        return self


def parse_shape(value) -> tuple[int, ...] | None:
    """``"11,320,320"``, ``"11x320x320"`` or a sequence of ints -> a tuple (None stays)."""
    if value is None:
        return None
    try:
        if isinstance(value, str):
            shape = tuple(int(s) for s in value.replace("x", ",").split(",") if s.strip())
        else:
            shape = tuple(int(s) for s in value)
    except (TypeError, ValueError):
        raise OptionError("input_shape", value, "is not a list of integers like 11,320,320") \
            from None
    if not shape or min(shape) < 1:
        raise OptionError("input_shape", value, "must be positive integers like 11,320,320")
    return shape


def check_device(name: str) -> None:
    """A torch device this torch build can use (cpu, or cuda with a visible GPU)."""
    import torch
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise OptionError("device", name, "is not a torch device; use cpu or cuda") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise OptionError("device", name, "is not usable: this torch build sees no CUDA "
                          "device; use cpu, or install a CUDA build of torch on a machine "
                          "with a GPU")
    if dev.type not in ("cpu", "cuda"):
        raise OptionError("device", name, "is not supported; use cpu or cuda")


def _integer(v):
    """A numpy integer (``np.int64(4)``) as a Python int; anything else unchanged."""
    import numbers
    if isinstance(v, numbers.Integral) and not isinstance(v, (bool, int)) and \
            type(v).__module__ == "numpy":
        return int(v)
    return v
