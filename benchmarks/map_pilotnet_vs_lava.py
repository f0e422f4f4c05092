"""Calibrate the loihi2 resource model against Lava's own Loihi 2 compiler.

Lava's Loihi 2 compiler mapped PilotNet LIF onto 74 cores of one chip. The lava-dl notebook
``tutorials/lava/lib/dl/netx/pilotnet_snn/benchmark.ipynb`` prints the network (input
200 x 66 x 3, five 3x3 convs, dense 2560-100-50-10-1) and a per-core table (``LAVA`` below).
The spec cites the same notebooks (`shared/specs/loihi2-target.md` section 3).

This script builds the same network in snnTorch, traces it, and maps it with a chip profile
(default ``loihi2-optimistic``: this project's own partitioner at the hardware limits; the
default ``loihi2`` profile predicts Lava's cores instead, compared on all five public
networks by ``benchmarks/map_vs_lava.py``). It prints, per layer:

* Lava's tile, cores and per-core neurons, AxonIn and AxonMap;
* this model's usage of Lava's own tiles (largest tile): neurons, input axons, output axons,
  synapse kbit;
* the cores this mapper chooses for the layer.

Lava keeps the 200 x 66 x 3 input layer on chip (13 cores); here the input frame comes from
the host. So the totals compare the 61 cores of the other layers.
"""

from __future__ import annotations

import argparse

import snntorch as snn
import torch
from torch import nn

#: layer -> (tile W, H, C or neurons, cores, neurons/core, AxonIn, AxonMap), from the notebook
LAVA = {
    "c1": ((4, 32, 24), 25, 3072, 2, 253),
    "c2": ((4, 15, 36), 13, 2160, 2, 113),
    "c3": ((8, 7, 48), 3, 2688, 2, 112),
    "c4": ((8, 4, 64), 3, 2048, 1, 29),
    "c5": ((16, 2, 64), 2, 2048, 1, 1280),
    "f1": ((1, 1, 8), 12, 8, 2560, 8),
    "f2": ((1, 1, 50), 1, 50, 100, 50),
    "f3": ((1, 1, 10), 1, 10, 50, 10),
    "f4": ((1, 1, 1), 1, 1, 10, 1),
}
LAVA_INPUT_CORES = 13


class PilotNetLIF(nn.Module):
    """The layer table printed by the notebook: convs 3x3 (strides W x H 2x2, 2x2, 2x2, 1x2
    with H padding 1, 1x1), then dense 2560 -> 100 -> 50 -> 10 -> 1, LIF after each."""

    def __init__(self):
        super().__init__()

        def lif():
            return snn.Leaky(beta=0.9, threshold=1.0, init_hidden=True)
        self.c1, self.l1 = nn.Conv2d(3, 24, 3, stride=2), lif()
        self.c2, self.l2 = nn.Conv2d(24, 36, 3, stride=2), lif()
        self.c3, self.l3 = nn.Conv2d(36, 48, 3, stride=2), lif()
        self.c4, self.l4 = nn.Conv2d(48, 64, 3, stride=(2, 1), padding=(1, 0)), lif()
        self.c5, self.l5 = nn.Conv2d(64, 64, 3), lif()
        self.flat = nn.Flatten()
        self.f1, self.m1 = nn.Linear(64 * 2 * 20, 100), lif()
        self.f2, self.m2 = nn.Linear(100, 50), lif()
        self.f3, self.m3 = nn.Linear(50, 10), lif()
        self.f4, self.m4 = nn.Linear(10, 1), lif()

    def forward(self, x):
        x = self.l5(self.c5(self.l4(self.c4(self.l3(self.c3(self.l2(self.c2(self.l1(
            self.c1(x))))))))))
        x = self.flat(x)
        return self.m4(self.f4(self.m3(self.f3(self.m2(self.f2(self.m1(self.f1(x))))))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="loihi2-optimistic")
    a = ap.parse_args()
    from nircompile.backends.loihi2_map import cost, mapper, network, profile
    from nircompile.backends.loihi2_map.fit import lower_member
    from nircompile.frontends.snntorch_fx import trace
    torch.manual_seed(0)
    graph = trace(PilotNetLIF().eval(), (3, 66, 200))
    prof = profile.load(a.profile)
    lowered = lower_member(graph, a.profile)   # the network --target loihi2 maps
    net = network.from_lowered(lowered)
    pops = [p for p in net.mapped()]
    if len(pops) != len(LAVA):
        raise SystemExit(f"expected {len(LAVA)} populations, got {[p.name for p in pops]}")
    names = dict(zip(LAVA, [p.name for p in pops]))
    lava_t = {}
    for key, p in zip(LAVA, pops):
        (tw, th, tc), *_ = LAVA[key]
        C, H, W = p.shape
        lava_t[p.name] = (cost.Tiling(p, C, th, tw) if H * W > 1
                          else cost.Tiling(p, tc, 1, 1))
    cons = net.consumers()
    m = mapper.map_network(lowered, prof, {}, "oheo-gulch", 16)
    print(f"profile {prof.name}; Lava figures from lava-dl pilotnet_snn/benchmark.ipynb")
    hdr = ("layer", "shape", "Lava tile", "Lava cores", "Lava n/core", "Lava AxonIn",
           "Lava AxonMap", "ours: neurons", "in axons", "out axons", "syn kbit", "our cores")
    print(" | ".join(hdr))
    tot_lava = tot_ours = 0
    for key, name in names.items():
        p = net.pops[name]
        u = cost.tile_usage(lava_t[name], cost.consumer_fanout(p, cons[name], lava_t, prof),
                            prof)
        tile, cores, npc, ain, amap = LAVA[key]
        ours = m.tilings[name].n_tiles
        tot_lava += cores
        tot_ours += ours
        print(" | ".join(str(v) for v in (
            key, "x".join(map(str, p.shape)), "x".join(map(str, tile)), cores, npc, ain, amap,
            int(u["neurons"].max()), int(u["input_axons"].max()), int(u["output_axons"].max()),
            round(int(u["synapse_bits"].max()) / 1000, 1), ours)))
    print(f"lava_cores_without_input: {tot_lava} (+{LAVA_INPUT_CORES} input = "
          f"{tot_lava + LAVA_INPUT_CORES})")
    print(f"our_cores: {tot_ours}")
    print(f"lava_over_ours: {tot_lava / tot_ours:.2f}")


if __name__ == "__main__":
    main()
