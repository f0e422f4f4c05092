"""Numeric safety: impossible fixed-point mappings are errors, doubtful ones are warnings in
the report, never loose prints."""

import json

import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile.cli import main


def _ck(tmp_path, edit, name="m.pt"):
    torch.manual_seed(0)
    m = zoo.ConvLinear().eval()
    sd = m.state_dict()
    edit(sd)
    m.load_state_dict(sd)
    return save_checkpoint(m, tmp_path / name, (2, 8, 8), 4, arch="zoo:ConvLinear")


def _run(tmp_path, ck, capsys, target="loihi2-sim"):
    out = tmp_path / "out"
    code = main([str(ck), "--target", target, "-o", str(out), "--json"])
    cap = capsys.readouterr()
    return code, cap, out


def test_negative_threshold_is_an_error(tmp_path, capsys):
    ck = _ck(tmp_path, lambda sd: sd["lif1.threshold"].fill_(-0.5))
    code, cap, out = _run(tmp_path, ck, capsys)
    assert code == 2
    assert "lif1: threshold -0.5 is negative" in cap.err and cap.err.count("\n") == 1
    assert not out.exists() or not list(out.iterdir())


def test_membrane_overflowing_24_bits_is_an_error(tmp_path, capsys):
    def huge(sd):
        sd["conv.weight"].mul_(1e7)
        sd["conv.bias"].mul_(1e7)
    code, cap, out = _run(tmp_path, _ck(tmp_path, huge), capsys)
    assert code == 2
    assert "lif1: the membrane reaches" in cap.err and "24-bit" in cap.err
    assert not out.exists() or not list(out.iterdir())


@pytest.mark.parametrize("edit, expected", [
    (lambda sd: sd["lif2.beta"].fill_(1.5), "lif2: beta 1.5..1.5 lies outside [0, 1]"),
    (lambda sd: sd["lif1.threshold"].fill_(0.0), "lif1: threshold 0"),
    (lambda sd: sd["conv.weight"][1].mul_(1e-6), "round to zero"),
])
def test_doubtful_parameters_become_report_warnings(tmp_path, capsys, edit, expected):
    code, cap, out = _run(tmp_path, _ck(tmp_path, edit), capsys)
    assert code == 0, cap.err
    rep = json.loads((out / "report.json").read_text())
    assert any(expected in w for w in rep["warnings"]), rep["warnings"]
    assert expected not in cap.err  # reported, not printed loose


def test_saturation_counts_are_reported(tmp_path, capsys):
    code, cap, out = _run(tmp_path, _ck(tmp_path, lambda sd: None), capsys)
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    assert all("saturations" in layer for layer in rep["layers"])
    assert "saturations" in json.dumps(rep["totals"])
