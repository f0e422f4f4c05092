"""Predicted cores against Lava's Loihi 2 compiler on every public network.

Lava's compiler prints its per-core distribution in five lava-dl notebooks (repository
``lava-nc/lava-dl``, ``tutorials/lava/lib/dl/netx/``):

* ``pilotnet_snn/benchmark.ipynb``: PilotNet LIF, input layer 200 x 66 x 3 on chip, five 3x3
  convs, dense 2,560-100-50-10-1; 74 cores;
* ``pilotnet_sdnn/benchmark.ipynb``: PilotNet SDNN, the same layers without the input
  layer; 61 cores;
* ``yolo_kp/run.ipynb``: YOLO-KP SDNN on 448 x 448 x 3, ten convs; 574 cores;
* ``oxford/run.ipynb``: dense 200-256-200; 5 cores;
* ``mnist/run.ipynb``: dense 784-128-64-10; 5 cores.

This script rebuilds each network's layer shapes from the notebook's layer table (the
``nircompile.backends.loihi2_map`` network view: populations and synapse groups, no weights)
and prints, per network and per layer: Lava's tile (W x H x C) and cores, the tile and cores
predicted by the ``lava`` partitioner of the chosen profile (default ``loihi2``), the binding
Lava budget, and the cores this project's own partitioner reaches at the hardware limits
(profile ``loihi2-optimistic``). The pass criterion: within 10 % of Lava's cores
or within 1 core, per network and in total. The last line is ``max error: X%`` over the
networks and the total.
"""

from __future__ import annotations

import argparse
import time

from nircompile.backends.loihi2_map import lava, partition, profile
from nircompile.backends.loihi2_map.network import Axis, TiledGroup, TilingView, TiledPopulation

#: network -> [(layer, Lava's tile (W, H, C), Lava's cores)], in layer order, from the tables
LAVA = {
    "PilotNet LIF": [("input", (16, 66, 3), 13), ("conv1", (4, 32, 24), 25),
                     ("conv2", (4, 15, 36), 13), ("conv3", (8, 7, 48), 3),
                     ("conv4", (8, 4, 64), 3), ("conv5", (16, 2, 64), 2),
                     ("dense1", (1, 1, 8), 12), ("dense2", (1, 1, 50), 1),
                     ("dense3", (1, 1, 10), 1), ("dense4", (1, 1, 1), 1)],
    "PilotNet SDNN": [("conv1", (4, 32, 24), 25), ("conv2", (4, 15, 36), 13),
                      ("conv3", (8, 7, 48), 3), ("conv4", (8, 4, 64), 3),
                      ("conv5", (16, 2, 64), 2), ("dense1", (1, 1, 8), 12),
                      ("dense2", (1, 1, 50), 1), ("dense3", (1, 1, 10), 1),
                      ("dense4", (1, 1, 1), 1)],
    "YOLO-KP SDNN": [("conv1", (8, 28, 16), 224), ("conv2", (8, 14, 32), 112),
                     ("conv3", (4, 14, 64), 56), ("conv4", (4, 7, 128), 28),
                     ("conv5", (4, 7, 128), 56), ("conv6", (8, 7, 64), 16),
                     ("conv7", (8, 7, 64), 32), ("conv8", (2, 7, 256), 14),
                     ("conv9", (8, 7, 64), 32), ("conv10", (4, 14, 48), 4)],
    "Oxford 200-256-200": [("dense1", (1, 1, 85), 3), ("dense2", (1, 1, 100), 2)],
    "MNIST 784-128-64-10": [("dense1", (1, 1, 50), 3), ("dense2", (1, 1, 64), 1),
                            ("dense3", (1, 1, 10), 1)],
}
SOURCE = {
    "PilotNet LIF": "pilotnet_snn/benchmark.ipynb",
    "PilotNet SDNN": "pilotnet_sdnn/benchmark.ipynb",
    "YOLO-KP SDNN": "yolo_kp/run.ipynb", "Oxford 200-256-200": "oxford/run.ipynb",
    "MNIST 784-128-64-10": "mnist/run.ipynb",
}


class Builder:
    """Populations in topological order; each layer reads the previous one."""

    def __init__(self, shape):
        self.pops = {"in": TiledPopulation("in", tuple(shape), role="input")}
        self.last = "in"

    def _add(self, name, shape, g):
        self.pops[name] = TiledPopulation(name, shape, groups=[g], block=name)
        self.last = name

    def conv(self, name, c_out, k, s=(1, 1), p=(0, 0)):
        c, h, w = self.pops[self.last].shape
        ho, wo = (h + 2 * p[0] - k) // s[0] + 1, (w + 2 * p[1] - k) // s[1] + 1
        g = TiledGroup(f"{name}.w", "conv", self.last, 0, c, c_out, 1,
                  Axis(h, ho, k, s[0], p[0]), Axis(w, wo, k, s[1], p[1]))
        self._add(name, (c_out, ho, wo), g)

    def relay(self, name):
        """An on-chip copy of the previous layer (Lava's input layer): depthwise 1x1."""
        c, h, w = self.pops[self.last].shape
        self._add(name, (c, h, w), TiledGroup(f"{name}.w", "pool", self.last, 0, c, c, c,
                                         Axis(h, h), Axis(w, w)))

    def dense(self, name, n):
        c, h, w = self.pops[self.last].shape
        self._add(name, (n, 1, 1), TiledGroup(f"{name}.w", "linear", self.last, 0, c, n, 1,
                                         Axis(h, 1, h), Axis(w, 1, w)))

    def network(self) -> TilingView:
        return TilingView(pops=self.pops, outputs=[self.last])


def _pilotnet(with_input: bool) -> TilingView:
    b = Builder((3, 66, 200))
    if with_input:
        b.relay("input")
    b.conv("conv1", 24, 3, (2, 2))
    b.conv("conv2", 36, 3, (2, 2))
    b.conv("conv3", 48, 3, (2, 2))
    b.conv("conv4", 64, 3, (2, 1), (1, 0))
    b.conv("conv5", 64, 3)
    for i, n in enumerate((100, 50, 10, 1), 1):
        b.dense(f"dense{i}", n)
    return b.network()


def _yolo() -> TilingView:
    b = Builder((3, 448, 448))
    for i, (c, k, s) in enumerate([(16, 3, 2), (32, 3, 2), (64, 3, 2), (128, 3, 2),
                                   (256, 3, 1), (256, 3, 2), (512, 3, 1), (256, 1, 1),
                                   (512, 3, 1), (48, 1, 1)], 1):
        b.conv(f"conv{i}", c, k, (s, s), (k // 2, k // 2))
    return b.network()


def _dense(sizes) -> TilingView:
    b = Builder((sizes[0], 1, 1))
    for i, n in enumerate(sizes[1:], 1):
        b.dense(f"dense{i}", n)
    return b.network()


NETWORKS = {
    "PilotNet LIF": lambda: _pilotnet(True), "PilotNet SDNN": lambda: _pilotnet(False),
    "YOLO-KP SDNN": _yolo, "Oxford 200-256-200": lambda: _dense((200, 256, 200)),
    "MNIST 784-128-64-10": lambda: _dense((784, 128, 64, 10)),
}


def error(pred: int, ref: int) -> float:
    return abs(pred - ref) / ref


def passes(pred: int, ref: int) -> bool:
    """The criterion: within 10 % or within 1 core."""
    return error(pred, ref) <= 0.10 or abs(pred - ref) <= 1


def run(prof, best_prof, own: bool = True, order: str = "width") -> list[dict]:
    rows = []
    for net_name, layers in LAVA.items():
        net = NETWORKS[net_name]()
        tilings, info = lava.partition(net, prof, order)
        best = {}
        if own:
            best = partition.partition(NETWORKS[net_name](), best_prof, relays="off")
        per_layer = []
        for layer, tile, cores in layers:
            i = info[layer]
            per_layer.append({"layer": layer, "shape": net.pops[layer].shape,
                              "lava_tile": tile, "lava_cores": cores,
                              "tile": tuple(i["tile_whc"]), "cores": i["cores"],
                              "binding": i["binding"],
                              "own": best[layer].n_tiles if own else None})
        rows.append({"network": net_name, "layers": per_layer,
                     "lava": sum(r["lava_cores"] for r in per_layer),
                     "predicted": sum(r["cores"] for r in per_layer),
                     "own": sum(r["own"] for r in per_layer) if own else None})
    return rows


def _detector(prof, profile_arg: str) -> None:
    """Lava-predicted cores of the full-width detector's lowered network (the network
    ``nircompile FULL.pt --target loihi2`` maps; compiled by the shared pipeline with a cheap
    calibration, :func:`nircompile.backends.loihi2_map.fit.lower_member`), both orders."""
    from nircompile.backends.loihi2_map.fit import lower_member
    from nircompile.backends.loihi2_map.network import from_lowered
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    net = from_lowered(lower_member(trace(SpikingBEVDetector().eval(), (11, 320, 320)),
                                    profile_arg))
    for order in lava.ORDERS:
        t0 = time.perf_counter()
        t, _ = lava.partition(net, prof, order)
        n = sum(x.n_tiles for x in t.values())
        print(f"full-width detector 320 x 320, order {order}: {n:,} predicted cores = "
              f"{-(-n // prof.usable_cores):,} chips ({time.perf_counter() - t0:.2f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="loihi2", help="profile of the prediction")
    ap.add_argument("--best-profile", default="loihi2-optimistic",
                    help="profile of the project's own partitioner (hardware limits)")
    ap.add_argument("--no-own", action="store_true", help="skip the own partitioner")
    ap.add_argument("--order", default="width", choices=lava.ORDERS,
                    help="spatial halving order of conv tiles (backends/loihi2_map/lava.py)")
    ap.add_argument("--detector", action="store_true",
                    help="also print the full-width detector's predicted cores in both orders")
    a = ap.parse_args()
    prof, best_prof = profile.load(a.profile), profile.load(a.best_profile)
    t0 = time.perf_counter()
    rows = run(prof, best_prof, not a.no_own, a.order)
    secs = time.perf_counter() - t0
    if a.detector:
        _detector(prof, a.profile)
    print(f"predicted: lava partitioner of profile {prof.name}; own best: this project's "
          f"partitioner, profile {best_prof.name} (hardware limits)")
    print("Lava's cores: lava-nc/lava-dl tutorials/lava/lib/dl/netx/<notebook>")
    errs = []
    for r in rows:
        print(f"\n## {r['network']} ({SOURCE[r['network']]})")
        print("layer | shape CxHxW | Lava tile WxHxC | Lava cores | predicted tile | "
              "predicted cores | binding | own best cores")
        for x in r["layers"]:
            print(" | ".join(str(v) for v in (
                x["layer"], "x".join(map(str, x["shape"])), "x".join(map(str, x["lava_tile"])),
                x["lava_cores"], "x".join(map(str, x["tile"])), x["cores"], x["binding"],
                x["own"] if x["own"] is not None else "-")))
        e = error(r["predicted"], r["lava"])
        errs.append(e)
        print(f"total: Lava {r['lava']}, predicted {r['predicted']} ({e:.1%} off, "
              f"{'pass' if passes(r['predicted'], r['lava']) else 'FAIL'}), own best "
              f"{r['own'] if r['own'] is not None else '-'}")
    lt, pt = sum(r["lava"] for r in rows), sum(r["predicted"] for r in rows)
    print("\nnetwork | Lava cores | predicted cores | error | own best cores (hardware limits)")
    for r in rows:
        print(f"{r['network']} | {r['lava']} | {r['predicted']} | "
              f"{error(r['predicted'], r['lava']):.1%} | {r['own']}")
    own_t = sum(r["own"] for r in rows) if not a.no_own else None
    print(f"all five | {lt} | {pt} | {error(pt, lt):.1%} | {own_t}")
    errs.append(error(pt, lt))
    ok = all(passes(r["predicted"], r["lava"]) for r in rows) and passes(pt, lt)
    print(f"criterion (within 10 % or 1 core, every network and the total): "
          f"{'pass' if ok else 'FAIL'}; {secs:.2f} s")
    print(f"max error: {max(errs) * 100:.1f}%")


if __name__ == "__main__":
    main()
