"""Train the spiking BEV detector on synthetic scenes (CPU, minutes at reduced size).

``python -m nircompile.examples.bev_detector.train --out examples/bev_detector/checkpoint.pt``
trains ``SpikingBEVDetector(width, input_size=size, timesteps=T)`` on a ``size x size`` BEV
grid of ``--cell`` metre cells (``x in (0, size*cell]`` forward, ``y`` symmetric) with Adam,
``CosineAnnealingWarmRestarts`` (stepped per batch; ``T_0`` = ``--restart`` epochs, 0: the
whole run) and gradient-norm clipping 1.0. Rates are clamped with ``--eps`` (0.01) before logs.

Loss per batch (spike readout, the paper's losses of :mod:`.losses`)::

    L = L_kp(two-point focal + epoch-gated masked Dice) + w_box L_box + w_rot L_rot
        + w_vkp FL(sigmoid(u_T^kp - theta), Y) + w_vrot CE(u_T^rot)
        + w_act sum_c relu(act_floor - rate_c)^2          (hidden head LIF channels)
        [+ w_vmem (L_box(v_T^box) + L_rot(v_T^rot))]

``u_T`` is a head's reset-free final membrane (what the vmem readout uses, see :mod:`.decode`);
the two ``u_T`` terms train the vmem readout and give the keypoint / rotation heads gradients
that do not pass through their own output-spike surrogates. The bracketed auxiliary term
(``--vmem-weight``, default 0) is off: with subtractive reset, asking ``v_T`` itself to equal log10
dims (0.2-0.7, below the unit threshold) silences the box and rotation spiking heads. The
vmem readout instead uses the reset-free potential and a fitted affine box map (:mod:`.decode`).

After training, :func:`calibrate_vmem` fits the affine vmem box readout on training-seed scenes.
The checkpoint (``torch.save``, loadable with ``weights_only=True``) holds ``arch``, ``kwargs``,
``state_dict``, ``input_shape``, ``timesteps``, ``bev`` (grid), ``scene`` (scene-config
overrides), ``vmem_readout`` and ``training`` (command, seed, epochs, final losses, time, ...).
The head convolutions are rescaled once before training (:func:`init_heads`).
Optionally writes ``--sample-input`` (one validation-seed frame ``[1, 11, H, W]``) and
``--calib-frames`` (``[N, 11, H, W]`` from :data:`evaluate.CALIB_SEED`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shlex
import sys
import time

import numpy as np
import torch
from torch.nn.utils.parametrize import cached

from . import losses as L
from .bev import BEVConfig, reduced_bev
from .evaluate import CALIB_SEED, TUNE_SEED, VAL_SEED
from .model import SpikingBEVDetector
from .synthetic import SceneConfig, SyntheticBEVDataset, collate

ARCH = "nircompile.examples.bev_detector.model:SpikingBEVDetector"


@torch.no_grad()
def init_heads(model, x, T: int, target_std: float = 1.0, kp_bias: float = -0.5,
               rot_bias: float = 0.3, rot_std: float = 0.2) -> dict:
    """Data-driven (LSUV-style) rescaling of the head convolutions, which have no normalisation:
    with the default init their binary inputs give pre-activations far below the unit threshold,
    every head LIF stays silent and no surrogate gradient reaches them. Each head conv (``a``
    then ``b``) is rescaled so that its output over batch ``x`` (all ``T`` steps) has standard
    deviation ``target_std`` and mean 0 (keypoint ``b``: mean ``kp_bias``, rotation ``b``:
    ``rot_bias`` with a small std ``rot_std``: the 31 rotation outputs start nearly equal, so CE is
    not lowered fastest by silencing the rotation head's hidden layer, and firing, so their
    surrogate gradients do not vanish). Together with the activity floor (``--act-floor``) on
    the heads' hidden LIFs this keeps the 3-channel rotation hidden layer (width 0.25) alive. Returns the new head firing
    rates."""
    stats = {}

    def hook(name):
        def f(mod, inp, out):
            stats.setdefault(name, []).append(out.detach())
        return f

    for head in ("kp", "box", "rot"):
        for part in ("a", "b"):
            conv = getattr(getattr(model, head), part).conv
            stats.clear()
            h = conv.register_forward_hook(hook("o"))
            model(x, T)
            h.remove()
            o = torch.cat(stats["o"])
            std = rot_std if (head, part) == ("rot", "b") else target_std
            conv.weight.mul_(std / max(float(o.std()), 1e-6))
            conv.bias.zero_()
            stats.clear()
            h = conv.register_forward_hook(hook("o"))
            model(x, T)
            h.remove()
            mean = float(torch.cat(stats["o"]).mean())
            target = {("kp", "b"): kp_bias, ("rot", "b"): rot_bias}.get((head, part), 0.0)
            conv.bias.add_(target - mean)
    spikes, _ = model(x, T)
    return {k: round(float(s.float().mean()), 4) for k, s in zip(("kp", "box", "rot"), spikes)}


@torch.no_grad()
def calibrate_vmem(model, ds, T: int, batch: int = 8) -> dict:
    """Fit the vmem box readout on (training) dataset ``ds``: per channel least squares
    ``log10 dim ~ scale * pop(u_T) + offset`` at keypoint pixels, with ``u_T`` the reset-free
    head membrane (:func:`decode.no_reset_potential`) and ``pop`` the k x k population mean used
    by the decoder. Returns ``{"box_scale": [3], "box_offset": [3], "pixels": n}``."""
    from .decode import head_lif_params, no_reset_potential

    model.eval()
    beta, th = head_lif_params(model)[1]
    xs, ys = [], []
    for i in range(0, len(ds), batch):
        x, tg = collate([ds[j] for j in range(i, min(len(ds), i + batch))])
        (kp, box, rot), (mk, mb, mr) = model(x, T)
        u = L.population(no_reset_potential(box, mb, beta, th), 3)
        m = tg["mask"]
        xs.append(u.permute(0, 2, 3, 1)[m])
        ys.append(tg["box"].permute(0, 2, 3, 1)[m])
    X, Y = torch.cat(xs).double(), torch.cat(ys).double()
    scale, offset = [], []
    for c in range(3):
        A = torch.stack([X[:, c], torch.ones_like(X[:, c])], 1)
        sol = torch.linalg.lstsq(A, Y[:, c:c + 1]).solution[:, 0]
        scale.append(float(sol[0]))
        offset.append(float(sol[1]))
    return {"box_scale": scale, "box_offset": offset, "pixels": int(len(X))}


def compute_losses(spikes, mems, tg, epoch: int, a, lif_params=None) -> dict:
    """All loss terms (tensors) for one batch; ``a``: options with weights (see ``parse``).

    ``vkp`` (``--vkp-weight``): focal loss of the vmem keypoint score ``sigmoid(u_T - theta)``
    (reset-free membrane of the keypoint head, :func:`decode.no_reset_potential`), i.e. the
    vmem readout's score; it does not conflict with the spike readout (both want the centre
    neurons driven above threshold and the background below it). ``vrot_u``
    (``--vrot-weight``): the rotation CE on the reset-free rotation membranes ``u_T`` (the vmem
    rotation readout); it gives the rotation head a gradient that does not pass through the
    surrogate of its output spikes (with rates alone that head tends to fall silent, where CE
    stays at log 31), and it agrees with the rate readout (more input current, more spikes)."""
    from .decode import no_reset_potential

    kp_s, box_s, rot_s = spikes
    kp_m, box_m, rot_m = mems
    heat, mask = tg["heatmap"], tg["mask"]
    out = {
        "kp": L.keypoint_loss(kp_s, heat, epoch, e_gate=a.e_gate, lambda_d=a.lambda_d,
                              alpha_t=a.alpha_t, w_e=a.w_e, w_f=a.w_f, eps=a.eps),
        "box": L.box_loss(box_s.mean(0), tg["box"], mask, k=a.pop_k),
        "rot": L.rotation_loss(rot_s.mean(0), tg["rot"], mask, scale=a.rot_scale),
    }
    if a.vkp_weight > 0:
        beta, th = lif_params[0]
        u = no_reset_potential(kp_s, kp_m, beta.clamp(0, 1), th)
        out["vkp"] = L.focal_loss(torch.sigmoid(u - th), heat, eps=a.eps)
    if a.vrot_weight > 0:
        beta, th = lif_params[2]
        u = no_reset_potential(rot_s, rot_m, beta.clamp(0, 1), th)
        out["vrot_u"] = L.rotation_loss(u, tg["rot"], mask)
    if a.vmem_weight > 0:
        out["vbox"] = L.box_loss(box_m[-1], tg["box"], mask, k=a.pop_k)
        out["vrot"] = L.rotation_loss(rot_m[-1], tg["rot"], mask)
    w = {"kp": 1.0, "box": a.box_weight, "rot": a.rot_weight, "vkp": a.vkp_weight,
         "vrot_u": a.vrot_weight,
         "vbox": a.vmem_weight * a.box_weight, "vrot": a.vmem_weight * a.rot_weight}
    out["total"] = sum(w[k] * v for k, v in out.items())
    return out


def parse(argv=None):
    p = argparse.ArgumentParser(description="train the spiking BEV detector on synthetic scenes")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--size", type=int, default=64, help="BEV cells per side (multiple of 16)")
    p.add_argument("--cell", type=float, default=0.5, help="BEV cell size, metres")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--timesteps", type=int, default=4)
    p.add_argument("--scenes", type=int, default=400, help="training scenes per epoch")
    p.add_argument("--resample", action="store_true",
                   help="draw fresh training scenes every epoch (seed, epoch)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--restart", type=int, default=0, help="T_0 of the warm restarts, epochs "
                   "(0: the whole run, i.e. one cosine cycle)")
    p.add_argument("--max-cars", type=int, default=5)
    p.add_argument("--yaw-mode", default="uniform", choices=["uniform", "road"],
                   help="car heading distribution of the synthetic scenes")
    p.add_argument("--e-gate", type=int, default=-1, help="Dice gate epoch (-1: 20%% of epochs)")
    p.add_argument("--lambda-d", type=float, default=0.1)
    p.add_argument("--alpha-t", type=float, default=0.5)
    p.add_argument("--w-e", type=float, default=0.3)
    p.add_argument("--w-f", type=float, default=0.7)
    p.add_argument("--pop-k", type=int, default=3)
    p.add_argument("--box-weight", type=float, default=1.0)
    p.add_argument("--rot-weight", type=float, default=1.0)
    p.add_argument("--rot-scale", type=float, default=1.0)
    p.add_argument("--vmem-weight", type=float, default=0.0,
                   help="auxiliary box/rotation loss on v_T (silences those spiking heads)")
    p.add_argument("--vkp-weight", type=float, default=0.5,
                   help="auxiliary focal loss on the vmem keypoint score")
    p.add_argument("--vrot-weight", type=float, default=0.5,
                   help="auxiliary rotation CE on the reset-free rotation-head membrane u_T")
    p.add_argument("--rot-bias", type=float, default=0.3,
                   help="initial mean input of the rotation output LIFs (init_heads)")
    p.add_argument("--rot-std", type=float, default=0.2,
                   help="initial input std of the rotation output LIFs (init_heads)")
    p.add_argument("--act-floor", type=float, default=0.05,
                   help="minimum mean firing rate per hidden head channel (0: off)")
    p.add_argument("--act-weight", type=float, default=100.0)
    p.add_argument("--eps", type=float, default=0.01, help="rate clamp before the logs")
    p.add_argument("--calib-scenes", type=int, default=64,
                   help="training-seed scenes to fit the vmem box readout on")
    p.add_argument("--init-from", default=None,
                   help="start from this checkpoint's weights (fine-tuning; no init_heads)")
    p.add_argument("--deployable", default=None, metavar="CALIB.npy",
                   help="deployment-aware fine-tuning (nircompile.finetune.deployable): train "
                        "the network the compiler deploys with these calibration frames "
                        "(GroupNorm folded, weights/thresholds/decays fake-quantized, graded "
                        "input); needs --init-from; writes the folded form (gn_groups=0)")
    p.add_argument("--refresh-every", type=int, default=10,
                   help="with --deployable: recompute the quantization grid every N batches")
    p.add_argument("--input-bits", type=int, default=8, help="with --deployable: graded input bits")
    p.add_argument("--vmem-only", action="store_true",
                   help="no training: copy --init-from to --out with the vmem box readout "
                        "fitted (for a per-epoch checkpoint, which has none)")
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop after this (0: no cap)")
    p.add_argument("--sample-input", default=None)
    p.add_argument("--calib-frames", default=None)
    p.add_argument("--n-calib", type=int, default=8)
    a = p.parse_args(argv)
    if a.vmem_only and not a.init_from:
        p.error("--vmem-only needs --init-from CHECKPOINT")
    if a.deployable and not a.init_from:
        p.error("--deployable fine-tunes a trained model: give --init-from CHECKPOINT")
    if a.e_gate < 0:
        a.e_gate = max(1, int(0.2 * a.epochs))
    return a


def _save(a, argv, model, kwargs, cfg, scene_over, vmem_map, history, epochs_done, train_s,
          parent=None, dm=None):
    """Write the checkpoint dict to ``a.out`` (also after every epoch, vmem_readout None).
    ``parent``: the ``training`` dict of the ``--init-from`` checkpoint (fine-tuning), kept
    under ``training["parent"]`` so the whole training history stays in the checkpoint."""
    ck = {
        "arch": ARCH,
        "kwargs": kwargs,
        "state_dict": model.state_dict() if dm is None else dm.state_dict(),
        "input_shape": [11, cfg.H, cfg.W],
        "timesteps": a.timesteps,
        "bev": cfg.to_dict(),
        "scene": scene_over,
        "vmem_readout": vmem_map,
        "training": {
            "command": "python -m nircompile.examples.bev_detector.train " +
                       " ".join(shlex.quote(s) for s in (argv if argv is not None else sys.argv[1:])),
            "seed": a.seed, "epochs": epochs_done, "epochs_requested": a.epochs,
            "scenes_per_epoch": a.scenes, "resample": bool(a.resample), "batch": a.batch,
            "lr": a.lr, "train_seconds": round(train_s, 1),
            "final_losses": history[-1] if history else {},
            "loss_history_total": [h["total"] for h in history],
            "options": {k: v for k, v in vars(a).items()
                        if isinstance(v, (int, float, str)) and v is not None},
            "torch": str(torch.__version__), "val_seed": VAL_SEED, "calib_seed": CALIB_SEED,
        },
    }
    if dm is not None:
        ck["training"]["deployable"] = {
            "calib": str(a.deployable), "input_bits": a.input_bits,
            "refresh_every": a.refresh_every, "refreshes": dm.report.get("refreshes"),
            "groupnorm_estimator": dm.report["folded"].get("estimator"),
            "groupnorm_folded": sorted(dm.report["folded"]["groupnorm"])}
    if parent is not None:
        ck["training"]["init_from"] = str(a.init_from)
        ck["training"]["parent"] = parent
    torch.save(ck, a.out)
    return ck


def refit_vmem(a) -> dict:
    """``--vmem-only``: the ``--init-from`` checkpoint with ``vmem_readout`` fitted on
    ``--calib-scenes`` scenes of its own training seed, written to ``--out``."""
    from .evaluate import load_checkpoint
    model, ck = load_checkpoint(a.init_from)
    seed = int(ck["training"]["seed"])
    cfg = BEVConfig.from_dict(ck["bev"])
    over = dict(ck.get("scene", {}))
    if "cars" in over:
        over["cars"] = tuple(over["cars"])
    vmem_map = calibrate_vmem(model, SyntheticBEVDataset(a.calib_scenes, seed, cfg,
                                                         SceneConfig.for_bev(cfg, **over)),
                              int(ck["timesteps"]))
    vmem_map["fit_seed"], vmem_map["fit_scenes"] = seed, a.calib_scenes
    ck["vmem_readout"] = vmem_map
    torch.save(ck, a.out)
    print("vmem box readout:", vmem_map, f"-> {a.out}", flush=True)
    return ck


def main(argv=None):
    a = parse(argv)
    torch.set_num_threads(1)
    if a.vmem_only:
        return refit_vmem(a)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    cfg = reduced_bev(a.size, a.cell)
    train_seeds = {a.seed} | ({a.seed * 1000 + e + 1 for e in range(a.epochs)} if a.resample else set())
    if train_seeds & {VAL_SEED, CALIB_SEED, TUNE_SEED}:
        raise ValueError("training scenes would overlap the validation/calibration/tuning seeds")
    scene_over = {"cars": [1, a.max_cars], "yaw_mode": a.yaw_mode}
    scene = SceneConfig.for_bev(cfg, cars=(1, a.max_cars), yaw_mode=a.yaw_mode)
    kwargs = {"width": a.width, "in_channels": 11, "input_size": a.size,
              "timesteps": a.timesteps, "gn_groups": 8, "variant": "spike"}
    parent, dm = None, None
    if a.init_from:
        prev = torch.load(a.init_from, map_location="cpu", weights_only=True)
        if a.deployable:
            kwargs["gn_groups"] = prev["kwargs"].get("gn_groups", 8)
        model = SpikingBEVDetector(**kwargs)
        model.load_state_dict(prev["state_dict"])
        parent = prev.get("training")
    else:
        model = SpikingBEVDetector(**kwargs)
    if a.deployable:
        from nircompile.finetune import deployable
        dm = deployable(model, np.load(a.deployable), a.timesteps, input_bits=a.input_bits)
        model = dm.model
        kwargs["gn_groups"] = 0   # the folded form is what the checkpoint holds
        print("deployable:", {k: dm.report["folded"].get(k) for k in ("estimator",)},
              f"{dm.report['populations']} populations", flush=True)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    ds = SyntheticBEVDataset(a.scenes, a.seed, cfg, scene, flip=True)
    steps_per_epoch = math.ceil(len(ds) / a.batch)
    t0_steps = steps_per_epoch * (a.restart if a.restart > 0 else a.epochs)
    sched = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(opt, T_0=t0_steps,
                                                                 eta_min=a.lr * 0.02)
    gen = torch.Generator().manual_seed(a.seed)
    x0, _ = collate([ds[j] for j in range(min(len(ds), 16))])
    if not a.init_from:
        print("head firing after init:", init_heads(model, x0, a.timesteps, rot_bias=a.rot_bias,
                                                        rot_std=a.rot_std),
              flush=True)
    hidden = {}

    def keep(name):
        def f(mod, inp, out):
            hidden.setdefault(name, []).append(out)
        return f

    for name in ("kp", "box", "rot"):
        getattr(model, name).a.lif.register_forward_hook(keep(name))
    t_start = time.time()
    history, epochs_done = [], 0
    for epoch in range(a.epochs):
        if a.resample and epoch > 0:
            ds = SyntheticBEVDataset(a.scenes, a.seed * 1000 + epoch + 1, cfg, scene, flip=True)
        model.train()
        perm = torch.randperm(len(ds), generator=gen).tolist()
        sums, nb = {}, 0
        for i in range(0, len(perm), a.batch):
            x, tg = collate([ds[j] for j in perm[i:i + a.batch]])
            # fake-quantized values are computed once per batch, not at every timestep
            with cached() if dm is not None else contextlib.nullcontext():
                spikes, mems = model(x, a.timesteps)
                lifs = [(lif.beta, lif.threshold) for lif in model.head_lifs()]
                ls = compute_losses(spikes, mems, tg, epoch, a, lifs)
            if a.act_floor > 0:
                # activity floor on the heads' hidden LIFs: per channel mean rate >= act_floor
                act = sum((torch.relu(a.act_floor - torch.stack(v).mean((0, 1, 3, 4))) ** 2).sum()
                          for v in hidden.values())
                ls["act"] = act
                ls["total"] = ls["total"] + a.act_weight * act
            hidden.clear()
            opt.zero_grad()
            ls["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            if dm is not None and (nb + 1) % a.refresh_every == 0:
                dm.refresh()
            for k, v in ls.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            nb += 1
        epochs_done = epoch + 1
        mean = {k: round(v / nb, 5) for k, v in sums.items()}
        history.append(mean)
        el = time.time() - t_start
        print(f"epoch {epoch + 1}/{a.epochs}  {el / 60:.1f} min  " +
              "  ".join(f"{k}={v:.4f}" for k, v in mean.items()), flush=True)
        if a.max_minutes and el > 60 * a.max_minutes:
            print("time cap reached", flush=True)
            break
        if dm is not None:
            dm.refresh()
        _save(a, argv, model, kwargs, cfg, scene_over, None, history, epochs_done,
              time.time() - t_start, parent, dm)
    train_s = time.time() - t_start
    if dm is not None:
        dm.refresh()   # the grid of the final weights: the module is now what compiles
    cal_ds = SyntheticBEVDataset(a.calib_scenes, a.seed, cfg, scene)   # training-seed scenes
    vmem_map = calibrate_vmem(model, cal_ds, a.timesteps)
    vmem_map["fit_seed"], vmem_map["fit_scenes"] = a.seed, a.calib_scenes
    print("vmem box readout:", vmem_map, flush=True)
    ck = _save(a, argv, model, kwargs, cfg, scene_over, vmem_map, history, epochs_done, train_s,
               parent, dm)
    print(f"saved {a.out}  ({train_s / 60:.1f} min training)")
    if a.sample_input:
        v = SyntheticBEVDataset(1, VAL_SEED, cfg, scene)
        np.save(a.sample_input, v.frames[0].numpy()[None].astype(np.float32))
    if a.calib_frames:
        c = SyntheticBEVDataset(a.n_calib, CALIB_SEED, cfg, scene)
        np.save(a.calib_frames, torch.stack(c.frames).numpy().astype(np.float32))
    return ck


if __name__ == "__main__":
    main()
