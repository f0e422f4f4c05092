"""Load a model file (``.pt``) safely and trace it.

Three forms are accepted:

1. a checkpoint dict ``{"arch": "package.module:Class", "kwargs": {...}, "state_dict": {...},
   "input_shape": [C, H, W], "timesteps": T}``, loaded with ``torch.load(weights_only=True)``
   (no code runs while loading; ``arch`` names an importable class, which is then built);
2. a plain state dict plus ``--arch package.module:Class`` (and ``--arch-kwargs JSON``);
3. a fully pickled ``nn.Module``, only with ``--trust-pickle``: unpickling runs arbitrary code
   from the file, so it is refused by default.

What a file may make the tool do is bounded before anything runs: ``arch`` must resolve to a
subclass of ``torch.nn.Module`` (:func:`import_arch`), ``kwargs`` must be small plain JSON-like
data (:func:`check_kwargs`), the parameter count is taken from a build with the large tensors
on the meta device and checked against the memory limit before the real build, and every
message shows file data through :func:`bounded` reprs.
"""

from __future__ import annotations

import importlib
import json
import math
import pickle
import re
import reprlib
import sys
import warnings
from collections import OrderedDict
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import snntorch as snn
import torch
from torch import nn
from torch.nn.modules.utils import consume_prefix_in_state_dict_if_present
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

from nircompile.errors import UserError
from nircompile.ir import Graph, GraphError
from nircompile.resources import (PARAM_COPIES, ResourceError, check_bytes, fmt_bytes,
                                  memory_limit)

from .snntorch_fx import trace, uninitialised

CHECKPOINT_KEYS = ("arch", "kwargs", "state_dict", "input_shape", "timesteps")
MAX_ARCH_CHARS = 200
MAX_KWARGS_DEPTH = 16
MAX_KWARGS_ITEMS = 10_000
MAX_KWARGS_STR = 10_000
#: tensors above this many elements are made on the meta device while counting parameters
META_MIN_NUMEL = 1 << 16
_ARCH_RE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


class _BoundedRepr(reprlib.Repr):
    def repr_int(self, x, level):
        if x.bit_length() > 128:
            return f"<int of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_REPR = _BoundedRepr()
for _k, _v in dict(maxlevel=3, maxdict=6, maxlist=6, maxtuple=6, maxset=6, maxstring=60,
                   maxlong=40, maxother=60).items():
    setattr(_REPR, _k, _v)


@dataclass
class LoadedModel:
    """A traced model: its IR, the torch module it came from, and run facts."""

    graph: Graph
    module: nn.Module | None
    input_shape: tuple[int, ...]
    timesteps: int | None
    source: dict = field(default_factory=dict)


def import_arch(spec) -> type:
    """Resolve ``package.module:Class`` to a subclass of ``torch.nn.Module``.

    Nothing is called: the module is imported (its top-level code runs, as for any import
    from the Python path) and the attribute must be a class deriving from ``nn.Module``.
    Functions (``subprocess:run``, ``torch:load``), builtins, other classes, standard-library
    modules (which define no Modules) and dunder module names are refused with a UserError.
    """
    if not isinstance(spec, str) or len(spec) > MAX_ARCH_CHARS or not _ARCH_RE.fullmatch(spec):
        raise UserError(f"architecture {bounded(spec)} is not of the form "
                        "'package.module:Class'; fix the checkpoint's 'arch' or --arch")
    mod_name, _, cls_name = spec.partition(":")
    parts = mod_name.split(".")
    if parts[0] in sys.stdlib_module_names or any(p.startswith("__") for p in parts):
        raise UserError(f"architecture {spec!r} names module {mod_name!r}, which defines no "
                        "torch.nn.Module; nothing was imported or run. Name the model's class "
                        "('package.module:Class')")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise UserError(f"cannot import module {mod_name!r} for architecture {spec!r} "
                        f"({bounded(str(exc))}); install the package that defines it or fix "
                        "the name") from exc
    except Exception as exc:  # the module's own top-level code failed
        raise UserError(f"importing module {mod_name!r} for architecture {spec!r} failed "
                        f"({type(exc).__name__}: {first_line(exc)}); fix that module or the "
                        "name") from exc
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise UserError(f"module {mod_name!r} has no class {cls_name!r}; fix the architecture "
                        "name ('package.module:Class')")
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        kind = "a class" if isinstance(cls, type) else f"a {type(cls).__name__}"
        raise UserError(f"architecture {spec!r} is {kind}, not a subclass of torch.nn.Module; "
                        "nothing was called. Name the model's class ('package.module:Class')")
    return cls


def _declared_bytes(path: Path) -> int | None:
    """The uncompressed size the members of a zip-format ``torch.save`` file declare (what
    ``torch.load`` allocates for them), or None for another format."""
    try:
        with zipfile.ZipFile(path) as zf:
            return sum(max(0, i.file_size) for i in zf.infolist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return None


def _read(path: Path, trust_pickle: bool, limit: int | None = None):
    if not path.exists():
        raise UserError(f"model file {path} does not exist; check the path")
    if path.is_dir():
        raise UserError(f"model path {path} is a directory; pass a .pt or .nir file")
    if not path.is_file():
        raise UserError(f"model file {path} is not a regular file (a FIFO or device); pass a "
                        ".pt or .nir file")
    if path.stat().st_size == 0:
        raise UserError(f"model file {path} is empty; re-save the checkpoint")
    declared = _declared_bytes(path)
    if limit is not None and declared is not None and declared > limit:
        raise UserError(f"model file {path} declares {fmt_bytes(declared)} of tensor data "
                        f"once inflated, over the memory limit of {fmt_bytes(limit)}; nothing "
                        "was inflated. Pass a larger --max-memory if the model is that large")
    try:
        with warnings.catch_warnings():
            # torch's notes on pickle protocols are noise next to our own one-line verdict
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except pickle.UnpicklingError as exc:
        if not trust_pickle and "weights_only" in str(exc):
            raise UserError(
                f"{path} holds pickled Python objects, not only tensors; unpickling can run "
                "arbitrary code, so it was not loaded. Save a checkpoint dict "
                "(see README), or pass --trust-pickle if you trust the file's source") from exc
        raise UserError(f"{path} is not a readable PyTorch file ({exc}); re-save it "
                        "with torch.save") from exc
    except Exception as exc:  # torch.load signals a damaged file with many exception types
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UserError(f"{path} is truncated or corrupt and cannot be read as a PyTorch file "
                        f"({msg}); re-save it with torch.save") from exc


def _is_state_dict(obj) -> bool:
    return isinstance(obj, dict) and bool(obj) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


WRAPPER_PREFIXES = ("module.", "_orig_mod.")   # (Distributed)DataParallel, torch.compile


def _held_state_dict(obj, path: Path):
    """``(key, state dict)`` of a training checkpoint ``{"model": state_dict, "epoch": 3,
    "optimizer": {...}}``: its one value that is a state dict; None where it holds none;
    refused where it holds several (which one is the model is not said)."""
    if not isinstance(obj, dict) or _is_state_dict(obj):
        return None
    held = [k for k, v in obj.items() if _is_state_dict(v)]
    if len(held) > 1:
        raise UserError(f"{path} holds several state dicts ({bounded(held)}); save the one to "
                        "deploy by itself: torch.save(checkpoint[KEY], 'model.pt')")
    return (held[0], obj[held[0]]) if held else None


def _unwrapped(state_dict: dict, model: nn.Module) -> dict:
    """``state_dict`` without the key prefix a wrapper adds (``module.`` of DataParallel,
    ``_orig_mod.`` of ``torch.compile``) where every key has it and the model's own keys do
    not: the same tensors under the model's names (torch's
    ``consume_prefix_in_state_dict_if_present``)."""
    own = list(model.state_dict())
    for _ in range(len(WRAPPER_PREFIXES) * 2):
        prefix = next((p for p in WRAPPER_PREFIXES if state_dict and all(
            k.startswith(p) for k in state_dict) and not any(k.startswith(p) for k in own)),
                      None)
        if prefix is None:
            break
        copy = OrderedDict(state_dict)
        if (meta := getattr(state_dict, "_metadata", None)) is not None:
            copy._metadata = OrderedDict(meta)
        consume_prefix_in_state_dict_if_present(copy, prefix)
        state_dict = copy
    return state_dict


def _build(arch: str, kwargs: dict, state_dict: dict, path: Path, what: str,
           limit: int) -> nn.Module:
    """Build ``arch(**kwargs)`` and load ``state_dict``: first with every large tensor on the
    meta device to count the parameters (refused over ``limit``), then for real."""
    cls = import_arch(arch)
    bad = next((k for k, v in state_dict.items()
                if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if bad is not None:
        raise UserError(f"{path}: state_dict entry {bounded(bad)} is not a tensor; re-save "
                        "the checkpoint with model.state_dict()")
    bad = next((k for k, v in state_dict.items() if v.is_complex()), None)
    if bad is not None:
        raise UserError(f"{path}: state_dict entry {bounded(bad)} is complex "
                        f"({state_dict[bad].dtype}); weights must be real numbers")
    n = _count_on_meta(cls, kwargs, arch, what)
    if n is not None:
        check_bytes(PARAM_COPIES * 4 * n, limit,
                    f"building {arch} with {what} {bounded(kwargs)} ({n:,} parameters)",
                    f"fix {what}")
    model = _construct(cls, kwargs, arch, what)
    fix = "--arch / --arch-kwargs" if what.startswith("--") else \
        "the checkpoint's 'arch' and 'kwargs'"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # torch's dtype-cast notes: not our one line
            model.load_state_dict(_unwrapped(state_dict, model), strict=True)
    except Exception as exc:  # RuntimeError for missing keys / shapes; others for odd values
        raise UserError(f"the weights in {path} do not fit {arch}({bounded(kwargs)}): "
                        f"{_state_dict_problem(exc)}; check "
                        f"{fix}") from exc
    return model


def _state_dict_problem(exc: BaseException) -> str:
    """The first concrete problem of a ``load_state_dict`` error (torch's first line is only
    'Error(s) in loading state_dict for X:')."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    if len(lines) > 1 and lines[0].startswith("Error(s) in loading state_dict"):
        return bounded_text(lines[1], 240)
    return first_line(exc, 240)


def _forget_neurons_since(before: list) -> None:
    """snnTorch registers every neuron it builds in a class-level list that its reset helpers
    (``snntorch.utils.reset``) walk; neurons of a build that failed or was thrown away must not
    stay there, or a later reset in the same process fails on their missing state."""
    snn.SpikingNeuron.instances[:] = before


def _construct(cls, kwargs: dict, arch: str, what: str) -> nn.Module:
    before = list(snn.SpikingNeuron.instances)
    try:
        return cls(**kwargs)
    except MemoryError as exc:
        _forget_neurons_since(before)
        raise ResourceError(f"building {arch}({bounded(kwargs)}) ran out of memory; fix "
                            f"{what}") from exc
    except Exception as exc:  # the class's own constructor: anything it raises is bad input
        _forget_neurons_since(before)
        raise UserError(f"cannot build {arch} with {what} {bounded(kwargs)} "
                        f"({type(exc).__name__}: {first_line(exc)}); fix {what}") from exc


class _LargeOnMeta(TorchFunctionMode):
    """Tensor factories (``torch.empty``, ``zeros``, ...) with more than
    :data:`META_MIN_NUMEL` elements return meta tensors: a constructor runs without
    allocating its weights, and small tensors stay real so ``.item()`` still works."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _device_constructors() and kwargs.get("device") is None:
            meta = func(*args, **{**kwargs, "device": "meta"})
            if isinstance(meta, torch.Tensor) and meta.numel() > META_MIN_NUMEL:
                return meta
        return func(*args, **kwargs)


def _count_on_meta(cls, kwargs: dict, arch: str, what: str) -> int | None:
    """Parameters + buffers of ``cls(**kwargs)`` built with large tensors on meta; None when
    the constructor needs real values of a large tensor (then it is built for real)."""
    before = list(snn.SpikingNeuron.instances)
    try:
        with _LargeOnMeta():
            model = cls(**kwargs)
    except TypeError as exc:  # wrong kwargs: the same error the real build would give
        raise UserError(f"cannot build {arch} with {what} {bounded(kwargs)} "
                        f"({first_line(exc)}); fix {what}") from exc
    except Exception:  # a constructor that computes with large values: count it for real
        return None
    finally:
        _forget_neurons_since(before)   # the counting build is thrown away
    return sum(t.numel() for t in model.parameters()) + sum(t.numel() for t in model.buffers())


def check_kwargs(obj, what: str) -> dict:
    """``obj`` must be a dict of plain JSON-like data (str keys; str, int, float, bool,
    None, list, dict values) within :data:`MAX_KWARGS_DEPTH` levels and
    :data:`MAX_KWARGS_ITEMS` items in all (shared references count every time they are
    reached, so a reference bomb stops at the limit); ints within 64 bits, floats finite,
    strings at most :data:`MAX_KWARGS_STR` characters."""
    if not isinstance(obj, dict):
        raise UserError(f"{what} must be a dict of constructor arguments, not a "
                        f"{type(obj).__name__}")
    seen = 0
    stack = [(obj, 1)]
    while stack:
        v, depth = stack.pop()
        seen += 1
        if seen > MAX_KWARGS_ITEMS:
            raise UserError(f"{what} hold more than {MAX_KWARGS_ITEMS:,} values; constructor "
                            "arguments must be small plain data")
        if depth > MAX_KWARGS_DEPTH:
            raise UserError(f"{what} are nested more than {MAX_KWARGS_DEPTH} levels deep; "
                            "constructor arguments must be small plain data")
        if v is None or isinstance(v, bool):
            continue
        if isinstance(v, int):
            if abs(v) >= 1 << 63:
                raise UserError(f"{what} hold an integer of {v.bit_length()} bits; use values "
                                "that fit 64 bits")
        elif isinstance(v, float):
            if not math.isfinite(v):
                raise UserError(f"{what} hold a non-finite float ({v}); use finite numbers")
        elif isinstance(v, str):
            if len(v) > MAX_KWARGS_STR:
                raise UserError(f"{what} hold a string of {len(v):,} characters (limit "
                                f"{MAX_KWARGS_STR:,})")
        elif isinstance(v, (list, tuple)):
            stack.extend((x, depth + 1) for x in v[:MAX_KWARGS_ITEMS + 1])
        elif isinstance(v, dict):
            for k, x in list(v.items())[:MAX_KWARGS_ITEMS + 1]:
                if not isinstance(k, str):
                    raise UserError(f"{what} have a key {bounded(k)} that is not a string")
                stack.append((x, depth + 1))
        else:
            raise UserError(f"{what} hold a {type(v).__name__}; only str, int, float, bool, "
                            "None, lists and dicts are allowed")
    return obj


def bounded(obj, limit: int = 120) -> str:
    """A repr of at most ``limit`` characters, cheap on huge or self-sharing containers."""
    try:
        text = _REPR.repr(obj)
    except Exception:  # a value whose own repr fails
        text = f"<{type(obj).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def first_line(exc: BaseException, limit: int = 200) -> str:
    text = str(exc).strip()
    return bounded_text(text.splitlines()[0] if text else type(exc).__name__, limit)


def bounded_text(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def checkpoint_shape(value, what: str) -> tuple[int, ...]:
    """A per-sample input shape: 1 to 4 positive integers (no bools, no fractions)."""
    if isinstance(value, torch.Tensor) and value.ndim == 1 and value.numel() <= 4 and \
            not value.is_floating_point():
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= 4 or any(
            isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in value):
        raise UserError(f"{what} {bounded(value)} is not a shape; it must be 1 to 4 positive "
                        "integers such as [11, 320, 320]")
    return tuple(int(d) for d in value)


def checkpoint_timesteps(value, what: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_floating_point():
        value = int(value.item())
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"{what} {bounded(value)} is not a positive integer; fix it or pass "
                        "--timesteps T")
    return value


def _check_finite(model: nn.Module, path: Path) -> None:
    bad = [n for n, t in list(model.named_parameters()) + list(model.named_buffers())
           if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise UserError(f"{path} has NaN or Inf values in {', '.join(bad[:5])}"
                        f"{' and more' if len(bad) > 5 else ''}; retrain or repair the weights")


@contextmanager
def _library_warnings():
    """Python warnings the model's libraries raise while it is built and traced (e.g.
    snnTorch's deprecation notes), recorded instead of printed: :func:`_report_warnings`
    puts them into the report's warnings (a refused model has its one error line alone)."""
    with warnings.catch_warnings(record=True) as caught:
        yield caught


def _report_warnings(loaded: LoadedModel, caught: list) -> LoadedModel:
    """Each distinct recorded warning as one report warning line, naming where it came
    from."""
    for w in caught:
        text = bounded_text(str(w.message).strip().replace("\n", " "), 300)
        line = (f"while the model was built and traced, {w.category.__name__} "
                f"({Path(w.filename).name}:{w.lineno}): {text}")
        lines = loaded.source.setdefault("warnings", [])
        if line not in lines:
            lines.append(line)
    return loaded


def load_model(path: str | Path, arch: str | None = None, arch_kwargs: str | None = None,
               trust_pickle: bool = False, input_shape=None,
               timesteps: int | None = None, max_memory=None) -> LoadedModel:
    """Load, build and trace a model file. ``input_shape``/``timesteps`` override the file's.
    ``max_memory``: memory limit for the parameter estimate (see :mod:`nircompile.resources`;
    default: the memory available). Library warnings go into ``source["warnings"]``."""
    with _library_warnings() as caught:
        loaded = _load_model(Path(path), arch, arch_kwargs, trust_pickle, input_shape,
                             timesteps, max_memory)
    return _report_warnings(loaded, caught)


def _load_model(path: Path, arch, arch_kwargs, trust_pickle, input_shape, timesteps,
                max_memory) -> LoadedModel:
    limit = memory_limit(max_memory)
    obj = _read(path, trust_pickle, limit)
    shape, T, source = None, None, {"path": str(path)}
    shape_what = "the model's input_shape attribute"
    if isinstance(obj, nn.Module):
        model = obj
        source["format"] = "pickled-module"
    elif isinstance(obj, dict) and "state_dict" in obj and "arch" in obj:
        if arch is not None or arch_kwargs is not None:
            raise UserError(f"{path} is a checkpoint that names its architecture "
                            f"({bounded(obj['arch'])}); --arch and --arch-kwargs are only for "
                            "plain state dicts, drop them")
        kwargs = check_kwargs(obj.get("kwargs") or {}, "the checkpoint's 'kwargs'")
        if not isinstance(obj["state_dict"], dict):
            raise UserError(f"{path}: the checkpoint's 'state_dict' must be a dict of tensors, "
                            f"not a {type(obj['state_dict']).__name__}")
        import_arch(obj["arch"])           # refuse a bad arch before looking at anything else
        shape = obj.get("input_shape")
        if shape is not None:
            shape = checkpoint_shape(shape, "the checkpoint's 'input_shape'")
        T = checkpoint_timesteps(obj.get("timesteps"), "the checkpoint's 'timesteps'")
        shape_what = "the checkpoint's 'input_shape'"
        model = _build(obj["arch"], kwargs, obj["state_dict"], path,
                       "the checkpoint's 'kwargs'", limit)
        source.update(format="checkpoint", arch=obj["arch"], kwargs=kwargs)
    elif _is_state_dict(obj) or (arch is not None and _held_state_dict(obj, path)):
        obj = obj if _is_state_dict(obj) else _held_state_dict(obj, path)[1]
        if arch is None:
            raise UserError(f"{path} is a plain state dict without an architecture; pass "
                            "--arch package.module:Class (and --arch-kwargs if needed)")
        try:
            kwargs = json.loads(arch_kwargs) if arch_kwargs else {}
        except (json.JSONDecodeError, RecursionError) as exc:
            raise UserError(f"--arch-kwargs is not valid JSON ({first_line(exc)})") from exc
        kwargs = check_kwargs(kwargs, "--arch-kwargs")
        model = _build(arch, kwargs, obj, path, "--arch-kwargs", limit)
        source.update(format="state-dict", arch=arch, kwargs=kwargs)
    else:
        if held := _held_state_dict(obj, path):
            raise UserError(f"{path} is a training checkpoint holding the state dict "
                            f"{bounded(held[0])}; pass --arch package.module:Class (and "
                            "--arch-kwargs if needed) to build it")
        kind = type(obj).__name__
        raise UserError(f"{path} holds a {kind}, not a model; expected a checkpoint dict "
                        f"with keys {list(CHECKPOINT_KEYS)}, a state dict with --arch, or a "
                        "pickled module with --trust-pickle")
    return _traced(model, str(path), shape, T, input_shape, timesteps, source, shape_what)


def _traced(model: nn.Module, what: str, shape, T, input_shape, timesteps, source: dict,
            shape_what: str = "the model's input_shape attribute") -> LoadedModel:
    """Check, size and trace a built ``model``: ``shape``/``T`` from the file (or None) are
    overridden by ``input_shape``/``timesteps``, then taken from the model's attributes."""
    model = model.eval()
    if (lazy := uninitialised(model)):
        raise UserError(f"{what}: {lazy}")
    _check_finite(model, what)
    _refuse_hooks(model, what)
    if input_shape is not None:
        shape, shape_what = input_shape, "--input-shape"
    if shape is None:
        shape = getattr(model, "input_shape", None)
        if isinstance(shape, int) and not isinstance(shape, bool):
            shape = (getattr(model, "in_channels", 1), shape, shape)
        if shape is not None:
            shape = checkpoint_shape(shape, shape_what)
    if shape is None:
        raise UserError(f"{what} does not say its input shape; pass --input X.npy or "
                        "--input-shape C,H,W")
    shape = checkpoint_shape(tuple(shape), shape_what)
    T = timesteps if timesteps is not None else T
    if T is None:
        T = checkpoint_timesteps(getattr(model, "timesteps", None),
                                 "the model's timesteps attribute")
    try:
        graph = trace(model, shape)
    except GraphError as exc:
        raise UserError(f"the model does not accept {shape_what} {','.join(map(str, shape))}: "
                        f"{bounded_text(exc.problems[0])}; pass the C,H,W shape it was built "
                        "for (--input-shape)") from exc
    block_of = getattr(model, "block_of", None)
    graph.meta["blocks"] = {n: (block_of(n) if callable(block_of) else None) or n.split(".")[0]
                            for n in graph.names()}
    if steps := (graph.meta.get("time_loop") or {}).get("steps"):
        if T is None:   # the forward's own loop says how many steps it runs
            T = steps
        elif T != steps:
            source.setdefault("warnings", []).append(
                f"the forward loops over {steps} timesteps but the run takes {T}: its "
                f"outputs are the forward's first {min(T, steps)} steps"
                f"{', then continue past its end' if T > steps else ''}; pass --timesteps "
                f"{steps} for the forward's own length")
    graph.meta["timesteps"] = int(T) if T is not None else None
    for note in graph.meta.pop("float_order", []) + _precision_notes(model):
        source.setdefault("warnings", []).append(f"float reference: {note}")
    if (loop := graph.meta.get("time_loop") or {}).get("time_major"):
        read = loop.get("time_index") or "x[step]"
        kind = {"x[step]": "time-major", "x[:, step]": "batch-first"}.get(read, "time-last")
        source.setdefault("warnings", []).append(
            f"the forward's loop reads {read} ({kind} input): it is deployed as its one "
            "step, whose input is one frame, and every target feeds the same input frame at "
            "every timestep (not a sequence of frames)")
    graph.meta["source"] = source
    return LoadedModel(graph=graph, module=model, input_shape=shape, timesteps=T, source=source)


def _precision_notes(model: nn.Module) -> list[str]:
    """A parameter or buffer held in another float type than float32 (a ``beta`` made from
    a numpy float64 array, a ``model.double()``): torch then computes what reads it in
    that type (a neuron's membrane in float64), but every target computes float32."""
    neurons = {n for n, m in model.named_modules() if isinstance(m, snn.SpikingNeuron)}

    def computes_in(name: str, t: torch.Tensor) -> bool:
        # torch promotes a neuron's float16 parameter to its float32 membrane
        narrow = t.dtype in (torch.float16, torch.bfloat16) and name.rpartition(".")[0] in neurons
        return t.is_floating_point() and t.dtype != torch.float32 and not narrow
    other = [(n, t.dtype) for n, t in list(model.named_parameters()) +
             list(model.named_buffers()) if computes_in(n, t)]
    if not other:
        return []
    listed = ", ".join(f"{n} ({str(d).replace('torch.', '')})" for n, d in other[:3])
    more = f" and {len(other) - 3} more" if len(other) > 3 else ""
    return [f"{listed}{more} not float32: the model computes what reads them in that "
            "type, every target in float32 (values may differ by rounding, a spike where a "
            "membrane lies within rounding of its threshold); make them float32 "
            "(model.float(), torch.tensor(..., dtype=torch.float32)) for bit-exact parity"]


def _derived_weight_hooks() -> tuple[type, ...]:
    """The forward pre-hooks of ``torch.nn.utils`` that only recompute a weight from the
    module's own tensors (pruning ``orig * mask``, legacy weight norm ``g * v / |v|``,
    spectral norm without power iteration in eval mode)."""
    from torch.nn.utils.prune import BasePruningMethod
    from torch.nn.utils.spectral_norm import SpectralNorm
    from torch.nn.utils.weight_norm import WeightNorm
    return (BasePruningMethod, WeightNorm, SpectralNorm)


def _refuse_hooks(model: nn.Module, what: str) -> None:
    """Forward (pre-)hooks change what a module computes, but the traced graph holds only
    the modules' own operations: a model with any is refused, naming them. The exception:
    a weight-deriving pre-hook of ``torch.nn.utils`` (:func:`_derived_weight_hooks`) is run
    once, as the model's next forward would run it, so the traced layer reads the weight
    of the loaded tensors (after ``load_state_dict`` the stored one is the old weight)."""
    from torch.nn.modules import module as modmod
    found = []
    derived = _derived_weight_hooks()
    for name, m in model.named_modules():
        for attr in ("_forward_pre_hooks", "_forward_hooks"):
            for h in getattr(m, attr, {}).values():
                if attr == "_forward_pre_hooks" and isinstance(h, derived):
                    with torch.no_grad():
                        h(m, ())
                    attr_name = getattr(h, "_tensor_name", None) or getattr(h, "name", "")
                    w = getattr(m, attr_name, None)
                    if isinstance(w, torch.Tensor) and not torch.isfinite(w).all():
                        raise UserError(f"{what}: {name}.{attr_name}, computed by its "
                                        f"{type(h).__name__} hook, has NaN or Inf values; "
                                        "retrain or repair the weights")
                    continue
                found.append(f"{name or '(model)'}:{getattr(h, '__name__', type(h).__name__)}")
    for attr in ("_global_forward_pre_hooks", "_global_forward_hooks"):
        for h in getattr(modmod, attr, {}).values():
            found.append(f"(global):{getattr(h, '__name__', type(h).__name__)}")
    if found:
        listed = ", ".join(bounded_text(f, 60) for f in found[:4])
        more = f" and {len(found) - 4} more" if len(found) > 4 else ""
        raise UserError(f"{what} has forward hooks the compiler cannot see ({listed}{more}): "
                        "the compiled network would not be the model you run; remove them "
                        "(handle.remove()) or build their effect into the module")


def load_module(model: nn.Module, input_shape=None, timesteps: int | None = None) -> LoadedModel:
    """Trace an in-memory ``nn.Module`` (the Python API). ``input_shape`` (C, H, W) and
    ``timesteps`` default to the module's ``input_shape`` / ``timesteps`` attributes."""
    cls = type(model)
    source = {"format": "module", "class": f"{cls.__module__}:{cls.__qualname__}"}
    with _library_warnings() as caught:
        loaded = _traced(model, f"model {cls.__qualname__}", None, None, input_shape,
                         timesteps, source)
    return _report_warnings(loaded, caught)


def load_from_args(path, args) -> LoadedModel:
    """CLI entry: :func:`load_model` with the options of ``nircompile`` (see ``cli.py``)."""
    return load_model(path, arch=args.arch, arch_kwargs=args.arch_kwargs,
                      trust_pickle=args.trust_pickle, input_shape=args.input_shape,
                      timesteps=args.timesteps, max_memory=getattr(args, "max_memory", None))
