"""Output roles: the keypoint comparison applies to the output a model marks as a heatmap,
not to whatever output happens to have one channel."""

import torch
from torch import nn

import snntorch as snn

from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.fidelity import keypoint_layer


class TwoHeads(nn.Module):
    def __init__(self, roles=None):
        super().__init__()
        self.a = nn.Conv2d(2, 1, 3, padding=1)
        self.la = snn.Leaky(beta=0.9, init_hidden=True)
        self.b = nn.Conv2d(2, 1, 3, padding=1)
        self.lb = snn.Leaky(beta=0.9, init_hidden=True)
        if roles is not None:
            self.output_roles = roles

    def forward(self, x):
        return self.la(self.a(x)), self.lb(self.b(x))


def test_no_role_no_keypoints():
    g = trace(TwoHeads(), (2, 8, 8))
    assert g.meta["output_roles"] == {}
    assert keypoint_layer(g) is None        # a one-channel first output is not enough


def test_the_marked_output_is_the_heatmap():
    torch.manual_seed(0)
    g = trace(TwoHeads(roles=(None, "heatmap")), (2, 8, 8))
    assert list(g.meta["output_roles"].values()) == ["heatmap"]
    assert keypoint_layer(g) == "lb"
