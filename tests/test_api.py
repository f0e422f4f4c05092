"""Python API: nircompile.compile gives the CLI's report and files on every target."""

import json

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint
from helpers.untimed import untimed

import nircompile
from nircompile.cli import main
from nircompile.errors import OptionError, ParityError, UserError
from nircompile.targets import TARGETS
from nircompile.preflight import APPLIES


_untimed = untimed


@pytest.fixture(scope="module")
def model_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("api")
    torch.manual_seed(0)
    m = zoo.ConvLinear().eval()
    path = save_checkpoint(m, d / "m.pt", (2, 8, 8), 5, arch="zoo:ConvLinear")
    rng = np.random.default_rng(3)
    np.save(d / "x.npy", rng.random((2, 2, 8, 8), dtype=np.float32) * 2)
    np.save(d / "calib.npy", rng.random((4, 2, 8, 8), dtype=np.float32) * 2)
    return d, path, m


@pytest.mark.parametrize("target", list(TARGETS))
def test_api_report_equals_cli_on_every_target(model_files, target, tmp_path):
    d, path, _ = model_files
    cli_out = tmp_path / "cli"
    # only the options that apply to the target (others are refused, see preflight.APPLIES)
    calib = target in APPLIES["calib"][1]
    spikes = target in APPLIES["save_spikes"][1]
    assert main([str(path), "--target", target, "-o", str(cli_out), "--input",
                 str(d / "x.npy"), "--json"]
                + (["--calib", str(d / "calib.npy")] if calib else [])
                + (["--save-spikes"] if spikes else [])) == 0
    cli_rep = json.loads((cli_out / "report.json").read_text())
    res = nircompile.compile(str(path), target=target, x=str(d / "x.npy"),
                             calib=str(d / "calib.npy") if calib else None,
                             save_spikes=spikes)
    assert _untimed(res.report) == _untimed(cli_rep)
    saved = tmp_path / "api"
    res.save(saved)
    assert sorted(p.name for p in saved.iterdir()) == sorted(p.name for p in cli_out.iterdir())
    for f in cli_out.iterdir():
        if f.suffix not in (".json", ".png"):  # report.json holds timings; PNG metadata
            assert f.read_bytes() == (saved / f.name).read_bytes(), f.name
    if target in ("float", "loihi2-sim"):
        cli_spikes = np.load(cli_out / "spikes.npz")
        assert set(res.spikes) == set(cli_spikes.files)
        for k in cli_spikes.files:
            np.testing.assert_array_equal(res.spikes[k], cli_spikes[k])
    html = res._repr_html_()
    assert target in html and "<table>" in html


def test_module_and_arrays_give_the_file_and_path_results(model_files):
    d, path, m = model_files
    x, calib = np.load(d / "x.npy"), np.load(d / "calib.npy")
    by_path = nircompile.compile(str(path), target="loihi2-sim", x=str(d / "x.npy"),
                                 calib=str(d / "calib.npy"))
    by_module = nircompile.compile(m, target="loihi2-sim", input_shape=(2, 8, 8), timesteps=5,
                                   x=x, calib=calib)
    a, b = _untimed(by_path.report), _untimed(by_module.report)
    assert b["model"].pop("trace_check")["result"] == "equal"
    assert a["model"].pop("trace_check") == {"steps": 2, "outputs": 1, "populations": 2,
                                             "result": "equal", "graph_run": "its own"}
    assert b["model"] == {"format": "module", "class": "zoo:ConvLinear"}
    assert b["input"]["source"].startswith("array [2, 2, 8, 8]")
    for k in ("model", "input"):
        a.pop(k), b.pop(k)
    assert a == b
    assert by_module.spikes is None   # save_spikes not asked for


def test_errors_name_the_keyword(model_files, tmp_path):
    d, path, m = model_files
    with pytest.raises(OptionError, match=r"^timesteps=0 is out of range"):
        nircompile.compile(str(path), timesteps=0)
    with pytest.raises(TypeError, match="unknown keyword"):
        nircompile.compile(str(path), time_steps=3)
    with pytest.raises(UserError, match="input shape"):
        nircompile.compile(torch.nn.Sequential(torch.nn.Linear(2, 2)), timesteps=2)
    with pytest.raises(UserError, match="needs"):
        nircompile.compile(m, input_shape=(2, 8, 8), timesteps=2, x=np.zeros((3, 3)))
    # this small model's integer run agrees with float on 0.79 of the spikes: 1.0 fails
    with pytest.raises(ParityError, match="< threshold 1.0") as exc:
        nircompile.compile(str(path), target="loihi2-sim", x=str(d / "x.npy"),
                           parity_threshold=1.0)
    assert exc.value.result.exit_code == 3 and exc.value.result.report["parity"]["passed"] is False
    out = tmp_path / "o"
    assert main([str(path), "--target", "float", "-o", str(out), "--timesteps", "0"]) == 2
    assert not out.exists()


def test_rates_from_a_loihi2_sim_report_and_simulate(model_files, tmp_path):
    d, path, _ = model_files
    common = dict(x=str(d / "x.npy"), calib=str(d / "calib.npy"))
    sim = nircompile.compile(str(path), target="loihi2-sim", outdir=tmp_path / "sim", **common)
    measured = {r["name"]: r["firing_rate"] for r in sim.report["layers"]}
    from_file = nircompile.compile(str(path), target="loihi2",
                                   rates_from=tmp_path / "sim" / "report.json", **common)
    simulated = nircompile.compile(str(path), target="loihi2", rates_from="simulate", **common)
    assumed = nircompile.compile(str(path), target="loihi2", **common)
    for res in (from_file, simulated):
        lay = {r["name"]: r["rate"] for r in res.report["mapping"]["layers"]}
        assert {n: lay[n] for n in measured} == measured
        assert "measured" in res.report["mapping"]["traffic_per_step"]["rates"] or \
            "simulated" in res.report["mapping"]["traffic_per_step"]["rates"]
    assert from_file.report["mapping"]["performance"] == simulated.report["mapping"][
        "performance"]
    assert "default" in assumed.report["mapping"]["traffic_per_step"]["rates"]
    with pytest.raises(OptionError, match="rates_from"):
        nircompile.compile(str(path), target="loihi2-sim", rates_from="simulate")
    with pytest.raises(OptionError, match="not the report.json of a loihi2-sim run"):
        nircompile.compile(str(path), target="loihi2", rates_from=tmp_path / "sim" /
                           "network.json", **common)
