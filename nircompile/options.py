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

MAX_TIMESTEPS = 10_000
QUANT_MODES = ("per-channel", "per-population")
MAXPOOL_CURRENTS = ("refuse", "after-neuron")
SCHEDULES = ("aligned", "pipelined")
GN_ESTIMATORS = ("auto", "pooled", "per-timestep", "affine-mean")
PROFILES = ("loihi1", "loihi2", "loihi2-optimistic")
#: ``rates_from`` value that measures the rates with a loihi2-sim run of the same input.
SIMULATE = "simulate"


@dataclass(frozen=True)
class Option:
    """One option a target may accept, declared once: the API keyword and argparse dest
    ``name`` (flag ``--name-with-dashes``), its ``default``, the ``help`` sentence of
    ``--help`` and the option table, ``what`` it does (the clause of the refusal when a target
    does not use it: ``--fit searches what fits a loihi2 system, which --target nir does not
    use``), its value ``type`` (``bool``: a switch), ``choices`` and ``metavar``."""

    name: str
    default: object
    help: str
    what: str
    type: type = str
    choices: tuple[str, ...] | None = None
    metavar: str | None = None

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def help_text(self) -> str:
        """``help`` with the default appended (none for a switch or an unset default)."""
        if self.type is bool or self.default is None:
            return self.help
        return f"{self.help} (default {self.default})"

    def add_to(self, parser, help: str | None = None) -> None:
        """Add this option to an argparse parser (``help``: a command's own sentence)."""
        kw = {"dest": self.name, "default": self.default, "help": help or self.help_text()}
        if self.type is bool:
            kw["action"] = "store_true"
        else:
            if self.type is not str:
                kw["type"] = self.type
            if self.choices:
                kw["choices"] = list(self.choices)
            if self.metavar:
                kw["metavar"] = self.metavar
        parser.add_argument(self.flag, **kw)


def _declare(*opts: Option) -> dict[str, Option]:
    return {o.name: o for o in opts}


#: Every option whose use depends on the target, by name. A target accepts the options of
#: what it needs (:data:`PASS_OPTIONS`, :data:`QUANTIZER_OPTIONS`) and the ones it declares
#: (:class:`nircompile.target_contract.Target`); nothing else lists names or defaults.
OPTIONS: dict[str, Option] = _declare(
    Option("calib", None, ".npy calibration frames [N,C,H,W] for GroupNorm folding and "
           "quantization scales", "feeds the deployment passes"),
    Option("dump_ir", None, "write the IR after every pass to DIR",
           "dumps the deployment passes' IR", metavar="DIR"),
    Option("stop_after", None, "stop the pipeline after this pass", "stops the deployment "
           "passes", metavar="PASS"),
    Option("strict", False, "treat chip-limit violations as errors (exit 2)",
           "makes chip-limit violations errors", type=bool),
    Option("profile", "loihi2", f"chip profile: {', '.join(PROFILES)} or a JSON file",
           "sets the chip profile of the limit checks"),
    Option("gn_estimator", "auto", "GroupNorm statistics estimator: "
           + ", ".join(GN_ESTIMATORS), "sets GroupNorm folding"),
    Option("maxpool_currents", "refuse", "conv -> MaxPool2d -> LIF has no exact form: refuse "
           "it, or approximate it as conv -> LIF -> max pool of spikes (parity reported)",
           "sets how the deployment passes lower a max pool of synaptic currents",
           choices=MAXPOOL_CURRENTS),
    Option("quant_mode", "per-channel", "quantization scale granularity",
           "sets the quantization", choices=QUANT_MODES),
    Option("input_bits", 8, "bits of the graded input spikes (1..24)",
           "sets the quantized input", type=int),
    Option("save_spikes", False, "write OUTDIR/spikes.npz: LIF path -> uint8 [T,B,...]",
           "saves simulated spikes", type=bool),
    Option("schedule", "aligned", "loihi2-sim timing: aligned (snnTorch) or pipelined "
           "(hardware)", "sets the simulator's timing", choices=SCHEDULES),
    Option("device", "cpu", "torch device for simulation (cpu, cuda)",
           "picks where the simulation runs"),
    Option("firing_rates", None, "JSON of per-block firing rates for the paper's energy "
           "model", "feeds the energy model and the mapping"),
    Option("parity_threshold", None, "minimum spike agreement (0..1); below it the run "
           "exits with code 3", "gates the simulator's parity against the float model",
           type=float),
    Option("fit", None, "loihi2: find what fits this system (e.g. kapoho-point)",
           "searches what fits a loihi2 system"),
    Option("rates_from", None, "loihi2: firing rates for the time/energy estimate from a "
           "loihi2-sim run's report.json, or 'simulate' to run loihi2-sim on --input first",
           "feeds measured rates into the mapping", metavar="REPORT|simulate"),
)
#: the options of every target that runs the deployment passes
PASS_OPTIONS = tuple(OPTIONS[n] for n in ("calib", "dump_ir", "stop_after", "strict",
                                          "profile", "gn_estimator", "maxpool_currents"))
#: the options of every target that needs the quantized graph (in addition)
QUANTIZER_OPTIONS = tuple(OPTIONS[n] for n in ("quant_mode", "input_bits"))


def _d(name: str):
    return OPTIONS[name].default


@dataclass
class CompileOptions:
    """One compile run's options (the defaults of the target options are those of
    :data:`OPTIONS`; the target name is checked against the registry by the driver).

    Model loading: ``arch`` (``package.module:Class`` for a plain state dict), ``arch_kwargs``
    (JSON text of its constructor kwargs), ``trust_pickle``, ``input_shape`` (C, H, W),
    ``timesteps`` (T, 1..:data:`MAX_TIMESTEPS`; default from the model file), ``dt`` (NIR files:
    the time step in seconds that discretises NIR's continuous-time neurons; default the
    file's ``dt`` metadata, else 1e-4, ``docs/interop.md``).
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
    calib: str | Path | None = _d("calib")
    save_spikes: bool = _d("save_spikes")
    dump_ir: str | Path | None = _d("dump_ir")
    stop_after: str | None = _d("stop_after")
    strict: bool = _d("strict")
    profile: str | Path = _d("profile")
    gn_estimator: str = _d("gn_estimator")
    quant_mode: str = _d("quant_mode")
    input_bits: int = _d("input_bits")
    maxpool_currents: str = _d("maxpool_currents")
    schedule: str = _d("schedule")
    device: str = _d("device")
    firing_rates: str | Path | None = _d("firing_rates")
    rates_from: str | Path | None = _d("rates_from")
    parity_threshold: float | None = _d("parity_threshold")
    html: str | Path | None = None
    raster: str | list[str] | None = None
    fit: str | None = _d("fit")
    arch: str | None = None
    arch_kwargs: str | None = None
    trust_pickle: bool = False
    input_shape: tuple[int, ...] | None = None
    timesteps: int | None = None
    dt: float | None = None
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
        self.input_shape = parse_shape(self.input_shape)
        if self.timesteps is not None:
            self.timesteps = _integer(self.timesteps)
            if isinstance(self.timesteps, bool) or not isinstance(self.timesteps, int) or \
                    not 1 <= self.timesteps <= MAX_TIMESTEPS:
                raise OptionError("timesteps", self.timesteps,
                                  f"is out of range; use 1..{MAX_TIMESTEPS}")
        self.input_bits = _integer(self.input_bits)
        if self.dt is not None:
            try:
                dt = float(self.dt)
            except (TypeError, ValueError):
                dt = float("nan")
            if isinstance(self.dt, bool) or not (dt > 0 and dt < float("inf")):
                raise OptionError("dt", self.dt, "must be a positive number of seconds, e.g. "
                                  "1e-4")
            self.dt = dt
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
