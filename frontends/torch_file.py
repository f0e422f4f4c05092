"""Load a model file (``.pt``) safely and trace it.

Three forms are accepted:

1. a checkpoint dict ``{"arch": "package.module:Class", "kwargs": {...}, "state_dict": {...},
   "input_shape": [C, H, W], "timesteps": T}``, loaded with ``torch.load(weights_only=True)``
   (no code runs while loading; ``arch`` names an importable class, which is then built);
2. a plain state dict plus ``--arch package.module:Class`` (and ``--arch-kwargs JSON``);
3. a fully pickled ``nn.Module``, only with ``--trust-pickle``: unpickling runs arbitrary code
   from the file, so it is refused by default.
"""

from __future__ import annotations

import importlib
import json
import pickle
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from nircompile.errors import UserError
from nircompile.ir import Graph, GraphError

from .snntorch_fx import trace

CHECKPOINT_KEYS = ("arch", "kwargs", "state_dict", "input_shape", "timesteps")


@dataclass
class LoadedModel:
    """A traced model: its IR, the torch module it came from, and run facts."""

    graph: Graph
    module: nn.Module | None
    input_shape: tuple[int, ...]
    timesteps: int | None
    source: dict = field(default_factory=dict)


def import_arch(spec: str):
    """Resolve ``package.module:Class``; a clear UserError if it cannot be imported."""
    if not isinstance(spec, str) or ":" not in spec:
        raise UserError(f"architecture {spec!r} is not of the form 'package.module:Class'")
    mod_name, _, cls_name = spec.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise UserError(f"cannot import module {mod_name!r} for architecture {spec!r} ({exc}); "
                        "install the package that defines it or fix the name") from exc
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise UserError(f"module {mod_name!r} has no class {cls_name!r}; fix the architecture "
                        "name ('package.module:Class')")
    return cls


def _read(path: Path, trust_pickle: bool):
    if not path.exists():
        raise UserError(f"model file {path} does not exist; check the path")
    if path.is_dir():
        raise UserError(f"model path {path} is a directory; pass a .pt or .nir file")
    if path.stat().st_size == 0:
        raise UserError(f"model file {path} is empty; re-save the checkpoint")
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


def _build(arch: str, kwargs: dict, state_dict: dict, path: Path) -> nn.Module:
    cls = import_arch(arch)
    try:
        model = cls(**(kwargs or {}))
    except TypeError as exc:
        raise UserError(f"cannot build {arch} with kwargs {kwargs} ({exc}); fix the "
                        "checkpoint's 'kwargs' or --arch-kwargs") from exc
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise UserError(f"the weights in {path} do not fit {arch}({kwargs}): {first}; "
                        "check --arch / --arch-kwargs") from exc
    return model


def _check_finite(model: nn.Module, path: Path) -> None:
    bad = [n for n, t in list(model.named_parameters()) + list(model.named_buffers())
           if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise UserError(f"{path} has NaN or Inf values in {', '.join(bad[:5])}"
                        f"{' and more' if len(bad) > 5 else ''}; retrain or repair the weights")


def load_model(path: str | Path, arch: str | None = None, arch_kwargs: str | None = None,
               trust_pickle: bool = False, input_shape=None,
               timesteps: int | None = None) -> LoadedModel:
    """Load, build and trace a model file. ``input_shape``/``timesteps`` override the file's."""
    path = Path(path)
    obj = _read(path, trust_pickle)
    shape, T, source = None, None, {"path": str(path)}
    if isinstance(obj, nn.Module):
        model = obj
        source["format"] = "pickled-module"
    elif isinstance(obj, dict) and "state_dict" in obj and "arch" in obj:
        if arch is not None or arch_kwargs is not None:
            raise UserError(f"{path} is a checkpoint that names its architecture "
                            f"({obj['arch']}); --arch and --arch-kwargs are only for plain "
                            "state dicts, drop them")
        kwargs = obj.get("kwargs") or {}
        if not isinstance(kwargs, dict) or not isinstance(obj["state_dict"], dict):
            raise UserError(f"{path}: checkpoint 'kwargs' and 'state_dict' must be dicts")
        model = _build(obj["arch"], kwargs, obj["state_dict"], path)
        shape, T = obj.get("input_shape"), obj.get("timesteps")
        source.update(format="checkpoint", arch=obj["arch"], kwargs=kwargs)
    elif _is_state_dict(obj):
        if arch is None:
            raise UserError(f"{path} is a plain state dict without an architecture; pass "
                            "--arch package.module:Class (and --arch-kwargs if needed)")
        try:
            kwargs = json.loads(arch_kwargs) if arch_kwargs else {}
        except json.JSONDecodeError as exc:
            raise UserError(f"--arch-kwargs is not valid JSON ({exc})") from exc
        model = _build(arch, kwargs, obj, path)
        source.update(format="state-dict", arch=arch, kwargs=kwargs)
    else:
        kind = type(obj).__name__
        raise UserError(f"{path} holds a {kind}, not a model; expected a checkpoint dict "
                        f"with keys {list(CHECKPOINT_KEYS)}, a state dict with --arch, or a "
                        "pickled module with --trust-pickle")
    return _traced(model, str(path), shape, T, input_shape, timesteps, source)


def _traced(model: nn.Module, what: str, shape, T, input_shape, timesteps,
            source: dict) -> LoadedModel:
    """Check, size and trace a built ``model``: ``shape``/``T`` from the file (or None) are
    overridden by ``input_shape``/``timesteps``, then taken from the model's attributes."""
    model = model.eval()
    _check_finite(model, what)
    if input_shape is not None:
        shape = input_shape
    if shape is None:
        shape = getattr(model, "input_shape", None)
        if isinstance(shape, int):
            shape = (getattr(model, "in_channels", 1), shape, shape)
    if shape is None:
        raise UserError(f"{what} does not say its input shape; pass --input X.npy or "
                        "--input-shape C,H,W")
    shape = tuple(int(s) for s in shape)
    T = timesteps if timesteps is not None else T
    if T is None:
        T = getattr(model, "timesteps", None)
    try:
        graph = trace(model, shape)
    except GraphError as exc:
        if input_shape is None:
            raise                      # the checkpoint's own shape: a tracer problem
        raise UserError(f"the model does not accept --input-shape {','.join(map(str, shape))}: "
                        f"{exc.problems[0]}; pass the C,H,W shape it was built for") from exc
    block_of = getattr(model, "block_of", None)
    graph.meta["blocks"] = {n: (block_of(n) if callable(block_of) else None) or n.split(".")[0]
                            for n in graph.names()}
    graph.meta["timesteps"] = int(T) if T is not None else None
    graph.meta["source"] = source
    return LoadedModel(graph=graph, module=model, input_shape=shape, timesteps=T, source=source)


def load_module(model: nn.Module, input_shape=None, timesteps: int | None = None) -> LoadedModel:
    """Trace an in-memory ``nn.Module`` (the Python API). ``input_shape`` (C, H, W) and
    ``timesteps`` default to the module's ``input_shape`` / ``timesteps`` attributes."""
    cls = type(model)
    source = {"format": "module", "class": f"{cls.__module__}:{cls.__qualname__}"}
    return _traced(model, f"model {cls.__qualname__}", None, None, input_shape, timesteps,
                   source)


def finite_or_raise(x: np.ndarray, what: str) -> None:
    if not np.isfinite(x).all():
        raise UserError(f"{what} contains NaN or Inf values; clean the data")


def load_from_args(path, args) -> LoadedModel:
    """CLI entry: :func:`load_model` with the options of ``nircompile`` (see ``cli.py``)."""
    return load_model(path, arch=args.arch, arch_kwargs=args.arch_kwargs,
                      trust_pickle=args.trust_pickle, input_shape=args.input_shape,
                      timesteps=args.timesteps)
