"""CLI contract: targets write report.json/spikes.npz; bad input gives one line and exit 2."""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint, snntorch_run

from nircompile.cli import main


@pytest.fixture
def ck(tmp_path):
    torch.manual_seed(0)
    m = zoo.ConvLinear().eval()
    return save_checkpoint(m, tmp_path / "m.pt", (2, 8, 8), 5, arch="zoo:ConvLinear"), m


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_float_target_writes_report_and_spikes(tmp_path, ck, capsys):
    path, model = ck
    x = np.random.default_rng(1).random((2, 2, 8, 8), dtype=np.float32) * 2
    np.save(tmp_path / "x.npy", x)
    out = tmp_path / "out"
    assert main([str(path), "--target", "float", "-o", str(out), "--input",
                 str(tmp_path / "x.npy"), "--save-spikes", "--json"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["timesteps"] == 5 and rep["target"] == "float"
    assert json.loads(capsys.readouterr().out)["layers"] == rep["layers"]
    spikes = np.load(out / "spikes.npz")
    ref, _ = snntorch_run(model, torch.from_numpy(x), 5)
    assert set(spikes.files) == set(ref) == {"lif1", "lif2"}
    for k in ref:
        assert spikes[k].dtype == np.uint8 and spikes[k].shape[:2] == (5, 2)
        np.testing.assert_array_equal(spikes[k], ref[k])
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging left


def test_state_dict_with_arch_and_timesteps(tmp_path, ck):
    path, model = ck
    sd = tmp_path / "sd.pt"
    torch.save(model.state_dict(), sd)
    assert main([str(sd), "--target", "float", "-o", str(tmp_path / "o"), "--arch",
                 "zoo:ConvLinear", "--input-shape", "2,8,8", "--timesteps", "3"]) == 0
    assert json.loads((tmp_path / "o" / "report.json").read_text())["timesteps"] == 3


class _Evil:
    """Unpickling this writes a file: proof that code would run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _bad_files(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    good = tmp_path / "good.pt"
    torch.save({"a": torch.zeros(3)}, good)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[:50])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint at all")
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    lst = tmp_path / "list.pt"
    torch.save([1, 2, 3], lst)
    sd = tmp_path / "sd.pt"
    torch.save(zoo.ConvLinear().state_dict(), sd)
    nomod = tmp_path / "nomod.pt"
    torch.save({"arch": "no_such_pkg.models:Net", "kwargs": {}, "state_dict": {},
                "input_shape": [2, 8, 8], "timesteps": 2}, nomod)
    nocls = tmp_path / "nocls.pt"
    torch.save({"arch": "zoo:NoSuchNet", "kwargs": {}, "state_dict": {},
                "input_shape": [2, 8, 8], "timesteps": 2}, nocls)
    unsup = tmp_path / "unsup.pt"
    save_checkpoint(zoo.Unsupported(), unsup, (2, 8, 8), 2, arch="zoo:Unsupported")
    nan = tmp_path / "nan.pt"
    m = zoo.ConvLinear()
    with torch.no_grad():
        m.fc.weight[0, 0] = float("nan")
    save_checkpoint(m, nan, (2, 8, 8), 2, arch="zoo:ConvLinear")
    ok = save_checkpoint(zoo.ConvLinear(), tmp_path / "ok.pt", (2, 8, 8), 2,
                         arch="zoo:ConvLinear")
    return {
        "missing": ([str(tmp_path / "nope.pt")], "does not exist"),
        "empty": ([str(empty)], "is empty"),
        "truncated": ([str(trunc)], "truncated or corrupt"),
        "garbage": ([str(garbage)], "cannot be read as a PyTorch file"),
        "tensor": ([str(tensor)], "holds a Tensor"),
        "list": ([str(lst)], "holds a list"),
        "state dict without arch": ([str(sd)], "--arch"),
        "missing module": ([str(nomod)], "cannot import module 'no_such_pkg.models'"),
        "missing class": ([str(nocls)], "has no class 'NoSuchNet'"),
        "unsupported": ([str(unsup)], "2 unsupported operation(s)"),
        "nan weights": ([str(nan)], "NaN or Inf"),
        "timesteps 0": ([str(good), "--timesteps", "0"], "out of range"),
        "timesteps absurd": ([str(good), "--timesteps", "100000000"], "out of range"),
        "unknown device": ([str(good), "--device", "potato"], "is not a torch device"),
        "parity threshold": ([str(good), "--parity-threshold", "2"], "out of range"),
        "passes flag on float": ([str(good), "--stop-after", "quantize"], "does not run"),
        "wrong input shape": ([str(ok), "--input-shape", "1,2"], "does not accept"),
        "arch with a checkpoint": ([str(ok), "--arch-kwargs", "{bad"], "names its architecture"),
        **({} if torch.cuda.is_available() else
           {"cuda without a GPU": ([str(good), "--device", "cuda"], "sees no CUDA device")}),
    }


def test_bad_inputs_one_line_exit_2(tmp_path, capsys):
    for case, (argv, expected) in _bad_files(tmp_path).items():
        out = tmp_path / f"out-{case.replace(' ', '_')}"
        code = main(argv + ["--target", "float", "-o", str(out)])
        line = _err(capsys)
        assert code == 2, (case, line)
        assert expected in line, (case, line)
        assert not out.exists() or not list(out.iterdir()), case


def test_unsupported_lists_every_op_with_path(tmp_path, capsys):
    p = save_checkpoint(zoo.Unsupported(), tmp_path / "u.pt", (2, 8, 8), 2, arch="zoo:Unsupported")
    assert main([str(p), "--target", "float", "-o", str(tmp_path / "o")]) == 2
    line = _err(capsys)
    assert "up: upsampling mode='bicubic'" in line and "sigmoid" in line


def test_pickled_module_refused_without_running_code(tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    with open(evil, "wb") as fh:
        pickle.dump({"x": _Evil(str(marker))}, fh)
    torch.save(_Evil(str(marker)), tmp_path / "evil2.pt")
    for f in (evil, tmp_path / "evil2.pt"):
        assert main([str(f), "--target", "float", "-o", str(tmp_path / "o")]) == 2
        line = _err(capsys)
        assert "--trust-pickle" in line and not marker.exists()


def test_trusted_pickle_loads_module(tmp_path):
    torch.manual_seed(0)
    p = tmp_path / "full.pt"
    torch.save(zoo.picklable(zoo.ConvLinear().eval()), p)
    assert main([str(p), "--target", "float", "-o", str(tmp_path / "o"), "--trust-pickle",
                 "--input-shape", "2,8,8", "--timesteps", "2"]) == 0


def test_input_file_errors(tmp_path, ck, capsys):
    path, _ = ck
    cases = {
        "shape": (np.zeros((3, 8, 8), np.float32), "has shape [3, 8, 8]"),
        "dtype": (np.array(["a", "b"]), "dtype"),
        "nan": (np.full((2, 8, 8), np.nan, np.float32), "NaN or Inf"),
    }
    for name, (arr, expected) in cases.items():
        f = tmp_path / f"{name}.npy"
        np.save(f, arr)
        assert main([str(path), "--target", "float", "-o", str(tmp_path / "o"),
                     "--input", str(f)]) == 2
        assert expected in _err(capsys), name


def test_unwritable_outdir(tmp_path, ck, capsys):
    path, _ = ck
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main([str(path), "--target", "float", "-o", str(blocker / "sub")]) == 2
    assert "cannot write to output directory" in _err(capsys)


def test_console_script_exit_codes_no_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "nircompile.cli", str(tmp_path / "x.pt"),
                        "--target", "float"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1
    r = subprocess.run([sys.executable, "-m", "nircompile.cli", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "UNSAFE" in r.stdout and "--trust-pickle" in r.stdout


def test_exit_now_runs_exit_handlers_and_flushes():
    """The console script ends with ``exit_now``: exit handlers run, buffered output is
    written, the status is kept."""
    code = ("import atexit, sys; from nircompile.cli import exit_now; "
            "atexit.register(lambda: print('handler ran')); "
            "print('buffered', end=' '); sys.stderr.write('err'); exit_now(3)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert (r.returncode, r.stdout, r.stderr) == (3, "buffered handler ran\n", "err")
    r = subprocess.run([sys.executable, "-c", "from nircompile.cli import exit_now; "
                        "exit_now(None)"], capture_output=True, text=True)
    assert r.returncode == 0


def test_console_script_run_writes_everything(tmp_path, ck):
    path, _ = ck
    out = tmp_path / "o"
    env = {**os.environ, "PYTHONPATH": str(Path(zoo.__file__).parent)}   # the zoo's arch
    r = subprocess.run([sys.executable, "-m", "nircompile.cli", str(path), "--target", "float",
                        "-o", str(out)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "report.json").read_text())["target"] == "float"
    assert r.stdout.endswith("\n") and "Traceback" not in r.stderr


def test_corrupt_nir_and_bad_profiles_through_the_cli(tmp_path, ck, capsys):
    from nircompile.passes.limits import load_profile
    junk = tmp_path / "junk.nir"
    junk.write_bytes(b"this is not hdf5" * 10)
    assert main([str(junk), "--target", "float", "-o", str(tmp_path / "o")]) == 2
    assert "junk.nir" in _err(capsys)
    path, _ = ck
    base = load_profile("loihi2").raw
    cases = {
        "missing": (lambda r: r["constants"].pop("neurons_per_core"), "is missing"),
        "negative": (lambda r: r["constants"]["neurons_per_core"].update(value=-5), "negative"),
        "text": (lambda r: r["constants"]["neurons_per_core"].update(value="many"),
                 "not a number"),
    }
    for name, (mutate, expected) in cases.items():
        raw = json.loads(json.dumps(base))
        mutate(raw)
        prof = tmp_path / f"{name}.json"
        prof.write_text(json.dumps(raw))
        for target in ("loihi2-sim", "loihi2"):
            out = tmp_path / f"o-{name}-{target}"
            assert main([str(path), "--target", target, "-o", str(out), "--profile",
                         str(prof)]) == 2, (name, target)
            line = _err(capsys)
            assert expected in line and "neurons_per_core" in line, line
            assert not out.exists() or not list(out.iterdir())


def test_html_report_option(tmp_path, ck, capsys):
    from html.parser import HTMLParser
    path, _ = ck
    html = tmp_path / "out" / "report.html"
    assert main([str(path), "--target", "loihi2-sim", "-o", str(tmp_path / "out"), "--html",
                 str(html), "--json"]) == 0
    capsys.readouterr()
    text = html.read_text()
    HTMLParser().feed(text)
    assert "data:image/png;base64," in text and "firing" in text.lower()


def test_usage_errors_are_one_line(capsys, tmp_path):
    for argv, expected in ((["m.pt", "--target", "nosuch"], "invalid choice: 'nosuch'"),
                           (["m.pt"], "--target"),
                           (["inspect"], "the model file is required")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        line = _err(capsys)
        assert expected in line and "--help" in line, line


def test_unwritable_html_leaves_nothing(tmp_path, capsys):
    ok = save_checkpoint(zoo.ConvLinear(), tmp_path / "ok.pt", (2, 8, 8), 2,
                         arch="zoo:ConvLinear")
    out = tmp_path / "o"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main([str(ok), "--target", "float", "-o", str(out),
                 "--html", str(blocker / "r.html")])
    assert code == 2 and "cannot write the HTML report" in _err(capsys)
    assert not out.exists() or not list(out.iterdir())
    good = tmp_path / "h" / "r.html"
    assert main([str(ok), "--target", "float", "-o", str(out), "--html", str(good)]) == 0
    assert good.exists() and not list(good.parent.glob("*.partial"))

