"""One profile loader and one --firing-rates reader for every target:
bad profiles and rate files through the CLI give exit 2, one stderr line, no traceback and
no output; the calibrated loihi2 profile carries a source for every Lava constant."""

import json

import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile.backends.loihi2_map import profile as mapprof
from nircompile.backends.loihi2_sim.energy import PAPER_RATES_FILE
from nircompile.cli import main
from nircompile.errors import UserError
from nircompile.profile import load_profile


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("ck")
    return save_checkpoint(zoo.ConvLinear().eval(), d / "m.pt", (2, 8, 8), 5,
                           arch="zoo:ConvLinear")


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def _base():
    return json.loads(json.dumps(load_profile("loihi2").raw))


def _const(key, value):
    def mutate(raw):
        raw["constants"][key] = {"value": value, "assumption": True}
        return json.dumps(raw)
    return mutate


BAD = {
    "zero neurons": (_const("neurons_per_core", 0), "neurons_per_core"),
    "huge weight_bits": (_const("weight_bits", 1e308), "weight_bits"),
    "fractional count": (_const("usable_cores", 7.5), "usable_cores"),
    "bool as count": (_const("input_axons_per_core", True), "input_axons_per_core"),
    "text as bool": (_const("population_axons", "yes"), "population_axons"),
    "unknown partitioner": (_const("partitioner", "magic"), "partitioner"),
    "nested value": (_const("lava_synapse_memory_units_per_core", {"a": [1, 2]}),
                     "lava_synapse_memory_units_per_core"),
    "zero Lava budget": (_const("lava_neurons_per_core", 0), "lava_neurons_per_core"),
    "negative energy": (lambda r: (r["energy"]["e_ac_pj_45nm"].update(value=-1),
                                   json.dumps(r))[1], "e_ac_pj_45nm"),
    "exp range swapped": (_const("weight_exp_min", 9), "weight_exp_min"),
    "system of zero chips": (lambda r: (r["systems"]["kapoho-point"].update(value=0),
                                        json.dumps(r))[1], "kapoho-point"),
    "deep nesting": (lambda r: "[" * 100000 + "]" * 100000, "nests too deeply"),
    "huge integer literal": (lambda r: json.dumps(r).replace(
        '"value": 8192', '"value": ' + "9" * 5000, 1), "number"),
    "unknown section": (lambda r: json.dumps(dict(r, extra={"x": 1})), "extra"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_profile_refused_by_the_loader(tmp_path, case):
    make, key = BAD[case]
    p = tmp_path / "p.json"
    p.write_text(make(_base()))
    with pytest.raises(UserError) as err:
        load_profile(str(p))
    msg = str(err.value)
    assert key in msg and "\n" not in msg and len(msg) < 400, msg


@pytest.mark.parametrize("case", ["zero neurons", "huge weight_bits", "deep nesting",
                                  "unknown partitioner"])
@pytest.mark.parametrize("target", ["loihi2-sim", "loihi2"])
def test_bad_profile_through_the_cli(tmp_path, ck, capsys, case, target):
    make, key = BAD[case]
    p = tmp_path / "p.json"
    p.write_text(make(_base()))
    out = tmp_path / "out"
    assert main([str(ck), "--target", target, "-o", str(out), "--profile", str(p)]) == 2
    line = _err(capsys)
    assert key in line, line
    assert not out.exists() or not list(out.iterdir())


def test_paper_rates_file_accepted_by_both_targets(tmp_path, ck, capsys):
    for target in ("loihi2-sim", "loihi2"):
        out = tmp_path / target
        assert main([str(ck), "--target", target, "-o", str(out), "--firing-rates",
                     str(PAPER_RATES_FILE)]) == 0, capsys.readouterr().err
    capsys.readouterr()


@pytest.mark.parametrize("content,expect", [
    ('{"Stem": 1.5}', "Stem"), ('{"Stem": "high"}', "Stem"), ("[0.1]", "JSON object"),
    ("[" * 100000, "JSON"), ('{"Stem": NaN}', "Stem")])
@pytest.mark.parametrize("target", ["loihi2-sim", "loihi2"])
def test_bad_rates_file_through_the_cli(tmp_path, ck, capsys, content, expect, target):
    f = tmp_path / "rates.json"
    f.write_text(content)
    out = tmp_path / "out"
    assert main([str(ck), "--target", target, "-o", str(out), "--firing-rates", str(f)]) == 2
    line = _err(capsys)
    assert "--firing-rates" in line and expect in line, line
    assert not out.exists() or not list(out.iterdir())


def test_calibrated_profile_sources_every_lava_constant():
    lava = {k: v for k, v in load_profile("loihi2").raw["constants"].items()
            if k.startswith("lava_") or k == "partitioner"}
    assert len(lava) == 8
    for k, e in lava.items():
        text = e.get("source") or e.get("note") or ""
        assert ("ipynb" in text or k == "partitioner") and (
            e.get("source") or e.get("assumption") is True), k
    p, o = mapprof.load("loihi2"), mapprof.load("loihi2-optimistic")
    assert p.partitioner == "lava" and o.partitioner == "search"
    assert p.lava_neurons_per_core == 4096 and p.neurons_per_core == o.neurons_per_core == 8192
