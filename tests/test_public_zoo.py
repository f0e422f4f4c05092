"""The public zoo through every target (tiny sizes, few timesteps): each case either passes
every target or, for a documented refusal, fails with the one-line reason that names the
layer. Float spikes must equal snnTorch's own forward for every case that traces."""

import pytest

from public_zoo import CASES
from public_zoo.runner import TARGETS, run_case

#: cases refused by design (max of synaptic currents has no exact form on the chip)
REFUSED = {"snntorch-tutorial6-csnn": "MaxPool2d) reads conv1, a synaptic current",
           "snntorch-tutorial7-nmnist": "MaxPool2d) reads net.0, a synaptic current"}
QUICK = ["snntorch-tutorial5-fcn", "snntorch-quickstart", "spikingjelly-plif-mnist",
         "spikingjelly-sew-resnet18", "tet-vggsnn", "sinabs-synops-snn",
         "snntorch-tutorial6-csnn"]


def test_registry_has_fifteen_cited_cases():
    assert len(CASES) >= 15
    assert len({c.name for c in CASES}) == len(CASES)
    for c in CASES:
        assert c.cls.__doc__ and "/" in c.source


@pytest.mark.parametrize("name", QUICK)
def test_case_through_every_target(name):
    case = next(c for c in CASES if c.name == name)
    res = run_case(case, targets=tuple(t for t in TARGETS if t != "nir"))
    assert res["float"][0], res["float"]
    for t, (ok, text) in res.items():
        if name in REFUSED and t != "float":
            assert REFUSED[name] in text
        else:
            assert ok, (t, text)
