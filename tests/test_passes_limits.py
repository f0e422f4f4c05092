"""Chip profiles (validation) and limit checks (loihi1: UB4_4's conv at full width)."""

import json

import numpy as np
import pytest

from nircompile.errors import UserError
from nircompile.examples.bev_detector.model import SpikingBEVDetector
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import GroupNorm
from nircompile.passes import (AbsorbBias, CheckLimits, LowerAdd, LowerConcat, check_limits,
                               load_profile)


@pytest.mark.parametrize("name", ["loihi1", "loihi2"])
def test_builtin_profiles_load_and_cite(name):
    p = load_profile(name)
    assert p["neurons_per_core"] > 0 and p.systems["hala-point"] == 1152
    for section in ("constants", "systems", "energy"):
        for key, e in p.raw[section].items():
            assert e.get("source") or e.get("assumption") is True, key
    assert p["conv_weight_sharing"] is (name == "loihi2")


@pytest.mark.parametrize("name", ["loihi2_discrete_axons", "loihi2_lava_density"])
def test_example_profiles_load_and_cite(name):
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "examples" / "profiles" / f"{name}.json"
    p = load_profile(str(path))
    for section in ("constants", "systems", "energy"):
        for key, e in p.raw[section].items():
            assert e.get("source") or e.get("assumption") is True, key


def _write(tmp_path, mutate):
    raw = json.loads(json.dumps(load_profile("loihi1").raw))
    mutate(raw)
    f = tmp_path / "p.json"
    f.write_text(json.dumps(raw))
    return str(f)


@pytest.mark.parametrize("mutate,match", [
    (lambda r: r["constants"].pop("neurons_per_core"), "neurons_per_core is missing"),
    (lambda r: r["constants"]["input_axons_per_core"].update(value=-1),
     "input_axons_per_core is negative"),
    (lambda r: r["constants"]["weight_bits"].update(value="8"), "weight_bits is '8', not a number"),
    (lambda r: r["constants"]["vth_bits"].pop("source"), "vth_bits names no source"),
    (lambda r: r["systems"].pop("kapoho-point"), "kapoho-point is missing"),
])
def test_profile_validation_errors(tmp_path, mutate, match):
    path = _write(tmp_path, mutate)
    with pytest.raises(UserError, match=match) as err:
        load_profile(path)
    assert "\n" not in str(err.value)


def test_profile_not_found():
    with pytest.raises(UserError, match="neither a built-in"):
        load_profile("loihi9")



def _lowered_without_gn(g):
    """Drop GroupNorm structurally (limits need no calibration) and lower."""
    for n in g.of_type(GroupNorm):
        (src,) = g.inputs(n)
        g.redirect(n, src)
        g.remove(n)
    for p in (LowerConcat(), LowerAdd(), AbsorbBias()):
        g, _ = p(g)
    return g

@pytest.fixture(scope="module")
def full_width_lowered():
    """Full-width detector, GN removed structurally (no calibration needed for limits)."""
    return _lowered_without_gn(trace(SpikingBEVDetector(), (11, 320, 320)))


def test_loihi1_flags_ub4_4_conv(full_width_lowered):
    viol, info = check_limits(full_width_lowered, load_profile("loihi1"))
    ub = [v for v in viol if v["layer"] == "ub4_4.conv.lif" and v["check"] == "input_axons"]
    assert len(ub) == 1
    assert ub[0]["value"] == 992 * 9 == 8928 and ub[0]["limit"] == 4096
    assert "8,928" in ub[0]["message"] and "4,096" in ub[0]["message"]
    assert info["populations"]["ub4_4.conv.lif"]["fan_in"] == 8928
    assert len(viol) > 1  # all listed at once


def test_population_axons_count_pixels_not_channels(full_width_lowered):
    """loihi2 (population axons): a conv group takes one input axon per presynaptic pixel,
    so UB4_4's smallest tile needs 9 per concatenated source, not 992 x 9."""
    info = check_limits(full_width_lowered, load_profile("loihi2"))[1]["populations"]
    ub = info["ub4_4.conv.lif"]
    assert ub["fan_in"] == 8928 and ub["tile_input_axons"] == 9 * len(ub["groups"])
    assert load_profile("loihi1")["population_axons"] is False


def test_strict_raises_with_all_violations(full_width_lowered):
    with pytest.raises(UserError, match="ub4_4.conv.lif"):
        CheckLimits("loihi1", strict=True)(full_width_lowered)
    g, changed = CheckLimits("loihi1")(full_width_lowered)
    assert not changed


def test_bit_width_violation_reported():
    from nircompile.ir import LIFQuant
    import torch
    torch.manual_seed(0)
    g = _lowered_without_gn(trace(SpikingBEVDetector(width=0.25, input_size=32), (11, 32, 32)))
    g.node("stem.lif").quant = LIFQuant(du=4095, dv=5000, vth_mant=np.array([2 ** 18]),
                                        bias_mant=np.zeros(4, np.int64), bias_exp=9,
                                        scale=np.ones(4))
    g.node("stem.conv").delay = 70
    checks = {v["check"] for v in check_limits(g, load_profile("loihi2"))[0]}
    assert {"vth_bits", "bias_exp", "decay_bits", "delay"} <= checks
