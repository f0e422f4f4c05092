"""Placement: region order is a permutation of the slots and never adds hops over layer order."""

import numpy as np

from nircompile.backends.loihi2_map import mapper, place, profile

from helpers.mapping import lower


def test_region_placement(tmp_path):
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    g = trace(SpikingBEVDetector(width=0.25, input_size=96), (11, 96, 96))
    prof = profile.load("loihi2")
    m = mapper.map_network(lower(g), prof, {}, "hala-point", 4)
    assert m.placement.n_chips >= 2
    hops = {}
    for R in (1, 2, 3):
        pl = place.Placement(m.net, m.tilings, prof, "hala-point", regions=R)
        pos = set(zip(pl.chip.tolist(), pl.row.tolist(), pl.col.tolist()))
        assert len(pos) == pl.n_cores                         # one core per mesh position
        assert np.bincount(pl.chip).max() <= prof.usable_cores
        tr = place.traffic(m.net, m.tilings, pl, {})
        hops[R] = tr["totals"]["hops_ew"] + tr["totals"]["hops_ns"]
    best = m.traffic["totals"]["hops_ew"] + m.traffic["totals"]["hops_ns"]
    assert best <= min(hops.values()) + 1e-6
    assert m.placement.regions >= 1
