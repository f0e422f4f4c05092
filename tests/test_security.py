"""Hostile and careless inputs, each through the CLI.

Every refusal: exit 2, exactly one stderr line, no traceback, nothing left in OUTDIR (nor a
staging directory beside it), and the marker file the hostile input tries to create never
appears.
"""

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import zoo
from helpers.signals import as_in_a_terminal
from helpers.snn import save_checkpoint

from nircompile.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0] and "internal error" not in err[0], err[0]
    return err[0]


def _refused(capsys, argv, expected, out, marker=None):
    code = main(argv + ["-o", str(out)])
    line = _line(capsys)
    assert code == 2, line
    assert expected in line, line
    assert not out.exists(), line
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")], line
    if marker is not None:
        assert not Path(marker).exists(), line
    return line


def _ck(path, **fields):
    torch.manual_seed(0)
    m = zoo.ConvLinear()
    obj = {"arch": "zoo:ConvLinear", "kwargs": {}, "state_dict": m.state_dict(),
           "input_shape": [2, 8, 8], "timesteps": 2}
    obj.update(fields)
    torch.save(obj, path)
    return str(path)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


# 1. architecture strings and kwargs ---------------------------------------------------------
def _arch_cases(tmp_path, marker):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("precious")
    evil = tmp_path / "evil.pkl"
    with open(evil, "wb") as fh:
        pickle.dump(_Evil(str(marker)), fh)
    script = tmp_path / "script.py"
    script.write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    return {
        "subprocess:run": ({"args": ["touch", str(marker)]}, "names module 'subprocess'"),
        "shutil:rmtree": ({"path": str(victim)}, "names module 'shutil'"),
        "builtins:open": ({"file": str(victim / "keep.txt"), "mode": "w"},
                          "names module 'builtins'"),
        "torch:load": ({"f": str(evil), "weights_only": False}, "not a subclass of torch.nn"),
        "runpy:run_path": ({"path_name": str(script)}, "names module 'runpy'"),
        "os:system": ({"command": f"touch {marker}"}, "names module 'os'"),
        "antigravity:geohash": ({}, "names module 'antigravity'"),
        "__main__:main": ({}, "names module '__main__'"),
        "numpy:ndarray": ({"shape": [2]}, "is a class, not a subclass of torch.nn.Module"),
        "torch:Tensor": ({}, "is a class, not a subclass"),
        "torch.nn.functional:relu": ({}, "is a function, not a subclass"),
        "zoo:leaky": ({}, "is a function, not a subclass"),
        "torch.nn;Linear": ({}, "is not of the form"),
        "x" * 5000 + ":Y": ({}, "is not of the form"),
    }, victim


def test_arch_strings_never_call_anything(tmp_path, capsys):
    marker = tmp_path / "pwned"
    cases, victim = _arch_cases(tmp_path, marker)
    for i, (arch, (kwargs, expected)) in enumerate(cases.items()):
        ck = _ck(tmp_path / f"a{i}.pt", arch=arch, kwargs=kwargs)
        line = _refused(capsys, [ck, "--target", "float"], expected, tmp_path / f"o{i}", marker)
        assert len(line) < 400, line
    assert (victim / "keep.txt").read_text() == "precious"
    # the same through --arch for a plain state dict
    sd = tmp_path / "sd.pt"
    torch.save(zoo.ConvLinear().state_dict(), sd)
    _refused(capsys, [str(sd), "--target", "float", "--arch", "subprocess:run", "--arch-kwargs",
                      json.dumps({"args": ["touch", str(marker)]}), "--input-shape", "2,8,8"],
             "names module 'subprocess'", tmp_path / "o-arch", marker)
    (tmp_path / "broken_models.py").write_text("raise RuntimeError('half-installed')\n")
    sys.path.insert(0, str(tmp_path))
    try:
        _refused(capsys, [_ck(tmp_path / "broken.pt", arch="broken_models:Net"), "--target",
                          "float"], "RuntimeError: half-installed", tmp_path / "o-broken")
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("broken_models", None)
    _ck(tmp_path / "int.pt", arch=5)
    _refused(capsys, [str(tmp_path / "int.pt"), "--target", "float"], "is not of the form",
             tmp_path / "o-int")


def test_kwargs_must_be_small_plain_data(tmp_path, capsys):
    bomb = [0]
    for _ in range(80):                 # 2^80 items once expanded, a few KB as a pickle
        bomb = [bomb, bomb]
    wide = [0] * 100
    for _ in range(8):                  # 10^16 items, 9 levels deep
        wide = [wide] * 100
    cases = {
        "shared-reference bomb": ({"channels": bomb}, "nested more than 16 levels"),
        "wide bomb": ({"channels": wide}, "more than 10,000 values"),
        "tensor": ({"channels": torch.zeros(3)}, "hold a Tensor"),
        "int key": ({1: 2}, "key 1 that is not a string"),
        "huge int": ({"channels": 1 << 200}, "integer of 201 bits"),
        "nan": ({"channels": float("nan")}, "non-finite float"),
        "long string": ({"reset": "z" * 100_000}, "string of 100,000 characters"),
        "not a dict": ([1, 2], "must be a dict"),
    }
    for i, (name, (kwargs, expected)) in enumerate(cases.items()):
        ck = _ck(tmp_path / f"k{i}.pt", kwargs=kwargs)
        assert os.path.getsize(ck) < 200_000
        t0 = time.perf_counter()
        line = _refused(capsys, [ck, "--target", "float"], expected, tmp_path / f"o{i}")
        assert time.perf_counter() - t0 < 60, name    # a hang guard, not a timing
        assert len(line) < 400, (name, line)
    sd = tmp_path / "sd.pt"
    torch.save(zoo.ConvLinear().state_dict(), sd)
    for text, expected in (("[" * 100_000 + "]" * 100_000, "not valid JSON"),
                           ("[1, 2]", "must be a dict"), ('{"a": ' * 40 + "1" + "}" * 40,
                                                          "nested more than")):
        _refused(capsys, [str(sd), "--target", "float", "--arch", "zoo:ConvLinear",
                          "--arch-kwargs", text, "--input-shape", "2,8,8"], expected,
                 tmp_path / "o-json")


def test_constructor_exceptions_are_bad_input(tmp_path, capsys):
    for i, (kwargs, expected) in enumerate((
            ({"channels": -3}, "cannot build zoo:ConvLinear"),
            ({"reset": "sideways"}, "cannot build zoo:ConvLinear"),
            ({"no_such_kwarg": 1}, "unexpected keyword argument"))):
        ck = _ck(tmp_path / f"c{i}.pt", kwargs=kwargs)
        _refused(capsys, [ck, "--target", "float"], expected, tmp_path / f"o{i}")
    m = zoo.ConvLinear()
    m.lif1.threshold.fill_(float("inf"))
    inf = save_checkpoint(m, tmp_path / "inf.pt", (2, 8, 8), 2, arch="zoo:ConvLinear")
    _refused(capsys, [str(inf), "--target", "loihi2-sim"], "NaN or Inf values in lif1.threshold",
             tmp_path / "o-inf")
    ck = _ck(tmp_path / "sd.pt", state_dict={"conv.weight": 3})
    _refused(capsys, [ck, "--target", "float"], "is not a tensor", tmp_path / "o-sd")
    sd = zoo.ConvLinear().state_dict()
    for name, state, expected in (
            ("complex", {**sd, "fc.bias": torch.zeros(5, dtype=torch.complex64)}, "is complex"),
            ("missing", {k: v for k, v in sd.items() if k != "fc.bias"},
             "Missing key(s) in state_dict: \"fc.bias\"")):
        ck = _ck(tmp_path / f"{name}.pt", state_dict=state)
        line = _refused(capsys, [ck, "--target", "float"], expected, tmp_path / f"o-{name}")
        assert "--arch" not in line, line       # the values came from the checkpoint


# 2. HDF5 / NIR -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def nir_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("nir")
    ck = _ck(d / "m.pt")
    assert main([ck, "--target", "nir", "-o", str(d / "exp"), "--json"]) == 0
    return d / "exp" / "model.nir"


def _edited(nir_file, tmp_path, name, edit):
    p = tmp_path / f"{name}.nir"
    p.write_bytes(nir_file.read_bytes())
    with h5py.File(p, "r+") as f:
        edit(f, tmp_path)
    return p


def _secret(tmp_path):
    s = tmp_path / "secret.h5"
    if not s.exists():
        with h5py.File(s, "w") as f:
            f["w"] = np.full((5, 256), 7.0, np.float32)
    return s


def _external_link(f, tmp_path):
    del f["node/nodes/fc/weight"]
    f["node/nodes/fc/weight"] = h5py.ExternalLink(str(_secret(tmp_path)), "/w")


def _external_storage(f, tmp_path):
    raw = tmp_path / "secret.raw"
    raw.write_bytes(np.full((5, 256), 7.0, np.float32).tobytes())
    del f["node/nodes/fc/weight"]
    f.create_dataset("node/nodes/fc/weight", shape=(5, 256), dtype="<f4",
                     external=[(str(raw), 0, 5 * 256 * 4)])


def _virtual(f, tmp_path):
    layout = h5py.VirtualLayout(shape=(5, 256), dtype="f4")
    layout[:] = h5py.VirtualSource(str(_secret(tmp_path)), "w", shape=(5, 256))
    del f["node/nodes/fc/weight"]
    f["node/nodes/fc"].create_virtual_dataset("weight", layout)


def _soft(f, tmp_path):
    del f["node/nodes/fc/bias"]
    f["node/nodes/fc/bias"] = h5py.SoftLink("/node/nodes/conv/bias")


def _setds(path, value, dtype=None):
    def edit(f, tmp_path):
        del f[path]
        f.create_dataset(path, data=np.asarray(value, dtype=dtype))
    return edit


def _declared_only(f, tmp_path):
    del f["node/nodes/fc/weight"]
    f.create_dataset("node/nodes/fc/weight", shape=(10**6, 10**6), dtype="f4",
                     chunks=(1000, 1000))


NIR_CASES = {
    "external link": (_external_link, "node 'fc' (weight) is an HDF5 external link"),
    "external storage": (_external_storage, "node 'fc' (weight) keeps its data in external"),
    "virtual dataset": (_virtual, "node 'fc' (weight) is an HDF5 virtual dataset"),
    "soft link": (_soft, "node 'fc' (bias) is an HDF5 soft link"),
    "inf threshold": (_setds("node/nodes/lif1/v_threshold", np.full((4, 8, 8), np.inf),
                             np.float32), "node 'lif1' (v_threshold) has non-finite"),
    "nan weight": (_setds("node/nodes/conv/weight", np.full((4, 2, 3, 3), np.nan),
                          np.float32), "node 'conv' (weight) has non-finite"),
    "huge input": (_setds("node/nodes/input/shape", [3, 100_000, 100_000], np.int64),
                   "node 'input' (shape) declares a population [3, 100000, 100000]"),
    "declared 4 TB": (_declared_only, "declares [1000000, 1000000]"),
    "fractional timesteps": (_setds("node/metadata/timesteps", 2.5),
                             "metadata 'timesteps' (2.5) is not a positive integer"),
    "text timesteps": (_setds("node/metadata/timesteps", "ten", h5py.string_dtype()),
                       "is not a positive integer"),
    "text dt": (_setds("node/metadata/dt", "x", h5py.string_dtype()),
                "metadata 'dt' (b'x') is not a positive number"),
    "zero stride": (_setds("node/nodes/conv/stride", [0, 0], np.int64),
                    "node 'conv' (stride) must be positive integers"),
    "fractional shape": (_setds("node/nodes/input/shape", [2.5, 8, 8]),
                         "node 'input' (shape) [2.5, 8.0, 8.0] is not a shape of whole"),
}


@pytest.mark.parametrize("case", list(NIR_CASES))
def test_hostile_nir_files(nir_file, tmp_path, capsys, case):
    edit, expected = NIR_CASES[case]
    p = _edited(nir_file, tmp_path, case.replace(" ", "_"), edit)
    for target in ("float", "nir"):
        _refused(capsys, [str(p), "--target", target], expected, tmp_path / f"o-{target}")
    code = main(["inspect", str(p)])
    assert code == 2 and expected in _line(capsys)


# 3. resource bounds before allocation ------------------------------------------------------
def test_resource_bombs_are_refused_with_the_estimate(tmp_path, capsys, monkeypatch):
    big = save_checkpoint(zoo.PerChannel(), tmp_path / "big.pt", (3, 100_000, 100_000), 2,
                          arch="zoo:PerChannel")
    line = _refused(capsys, [str(big), "--target", "float"], "needs an estimated",
                    tmp_path / "o1")
    assert "TiB" in line and "--max-memory" in line and "[3, 100000, 100000]" in line
    line = _refused(capsys, [str(big), "--target", "loihi2-sim", "--input-shape",
                             "3,50000,50000", "--timesteps", "9000"], "needs an estimated",
                    tmp_path / "o0")
    assert "[3, 50000, 50000]" in line and "9000 timesteps" in line
    torch.save({"arch": "torch.nn:Linear", "kwargs": {"in_features": 10**6,
                                                      "out_features": 10**6},
                "state_dict": {}, "input_shape": [10**6], "timesteps": 1}, tmp_path / "lin.pt")
    line = _refused(capsys, [str(tmp_path / "lin.pt"), "--target", "float"],
                    "1,000,001,000,000 parameters", tmp_path / "o2")
    assert "TiB" in line
    tb = tmp_path / "tb.npy"
    with open(tb, "wb") as fh:
        np.lib.format.write_array_header_2_0(fh, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (10**6, 10**6)})
    ok = _ck(tmp_path / "ok.pt")
    for flag in ("--input", "--calib"):
        line = _refused(capsys, [ok, "--target", "loihi2-sim", flag, str(tb)],
                        "[1000000, 1000000] float32", tmp_path / "o3")
        assert "needs an estimated" in line and "TiB" in line
    small = tmp_path / "trunc.npy"
    with open(small, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (1, 2, 8, 8)})
        fh.write(b"\0" * 16)
    _refused(capsys, [ok, "--target", "float", "--input", str(small)], "truncated",
             tmp_path / "o4")
    # the limit is an option: a tiny one refuses an ordinary run, a large one lets it through
    _refused(capsys, [ok, "--target", "float", "--max-memory", "1K"], "limit of 1.0 KiB",
             tmp_path / "o5")
    _refused(capsys, [ok, "--target", "float", "--max-memory", "lots"], "is not a size",
             tmp_path / "o6")
    assert main([ok, "--target", "float", "--max-memory", "64G", "-o", str(tmp_path / "o7")]) \
        == 0


# 4. all-or-nothing outputs ------------------------------------------------------------------
def _tree(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_outdir_holds_exactly_one_runs_files(tmp_path, capsys):
    ok = _ck(tmp_path / "ok.pt")
    out = tmp_path / "out"
    assert main([ok, "--target", "loihi2-sim", "--save-spikes", "-o", str(out), "--html",
                 str(out / "extra" / "r.html"), "--json"]) == 0
    capsys.readouterr()
    first = set(_tree(out))
    assert {"report.json", "spikes.npz", "network.json", "weights.npz",
            "extra/r.html"} <= first
    assert main([ok, "--target", "float", "-o", str(out), "--json"]) == 0
    capsys.readouterr()
    assert set(_tree(out)) == {"report.json"}            # nothing of the earlier run stays
    before = _tree(out)
    hostile = _ck(tmp_path / "h.pt", arch="subprocess:run",
                  kwargs={"args": ["touch", str(tmp_path / "pwned")]})
    assert main([hostile, "--target", "float", "-o", str(out)]) == 2
    _line(capsys)
    assert _tree(out) == before and not (tmp_path / "pwned").exists()
    # a failure late in the run (bad calibration shape) leaves the earlier OUTDIR too
    np.save(tmp_path / "calib.npy", np.zeros((3, 5, 5), np.float32))
    assert main([ok, "--target", "loihi2-sim", "--calib", str(tmp_path / "calib.npy"),
                 "-o", str(out)]) == 2
    _line(capsys)
    assert _tree(out) == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")] == []


def test_outdir_that_is_not_ours_is_refused_untouched(tmp_path, capsys):
    ok = _ck(tmp_path / "ok.pt")
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("years of work")
    assert main([ok, "--target", "float", "-o", str(home)]) == 2
    assert "not a nircompile output" in _line(capsys)
    assert _tree(home) == {"thesis.tex": b"years of work"}
    out = tmp_path / "out"
    assert main([ok, "--target", "float", "-o", str(out), "--json"]) == 0
    capsys.readouterr()
    np.save(out / "x.npy", np.zeros((2, 8, 8), np.float32))
    assert main([ok, "--target", "float", "-o", str(out), "--input", str(out / "x.npy")]) == 2
    assert "lies inside the output directory" in _line(capsys)
    assert (out / "x.npy").exists()


def test_html_is_checked_before_any_work(tmp_path, capsys):
    missing = str(tmp_path / "no-such-model.pt")    # any work would fail on this first
    (tmp_path / "adir").mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = tmp_path / "o"
    for html, expected in ((tmp_path / "adir", "it is a directory"),
                           (out / "report.json", "collides with the run's output"),
                           (out / "spikes.npz", "collides"),
                           (blocker / "r.html", "is not a writable directory")):
        _refused(capsys, [missing, "--target", "float", "--html", str(html)], expected, out)
    assert blocker.read_text() == "x"
    ok = _ck(tmp_path / "ok.pt")
    before = Path(ok).read_bytes()
    _refused(capsys, [ok, "--target", "float", "--html", ok], "--html", out)
    _refused(capsys, [ok, "--target", "loihi2-sim", "--dump-ir", str(out / "ir")],
             "--dump-ir", out)
    assert Path(ok).read_bytes() == before


# 5. signals and pipes -----------------------------------------------------------------------
def _slow_run(tmp_path):
    ck = _ck(tmp_path / "m.pt")
    np.save(tmp_path / "x.npy", np.random.default_rng(0).random((256, 2, 8, 8), np.float32))
    return [sys.executable, "-m", "nircompile.cli", ck, "--target", "float", "--timesteps",
            "10000", "--input", str(tmp_path / "x.npy"), "-o", str(tmp_path / "out"), "--json"]


@pytest.mark.parametrize("sig,code,text", [(signal.SIGTERM, 143, "terminated"),
                                           (signal.SIGINT, 130, "interrupted")])
def test_signals_remove_the_staging(tmp_path, sig, code, text):
    p = subprocess.Popen(_slow_run(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT / "tests", preexec_fn=as_in_a_terminal)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".out.nircompile-*")) and p.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.02)
    assert p.poll() is None, p.communicate()       # the run was still going
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert err.strip().count("\n") == 0 and text in err and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out.*"))


def test_json_into_a_closed_pipe_is_not_an_internal_error(tmp_path):
    ck = _ck(tmp_path / "m.pt")
    p = subprocess.Popen([sys.executable, "-m", "nircompile.cli", ck, "--target", "float",
                          "-o", str(tmp_path / "out"), "--json"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT / "tests")
    p.stdout.close()
    err = p.stderr.read()
    p.wait(timeout=120)
    assert p.returncode == 141, err
    assert err.strip().count("\n") == 0 and "broken pipe" in err, err
    assert "internal error" not in err and "Traceback" not in err and "Exception" not in err


# 6. options ---------------------------------------------------------------------------------
def test_flags_that_do_not_apply_to_the_target(tmp_path, capsys, nir_file):
    ok = _ck(tmp_path / "ok.pt")
    np.save(tmp_path / "c.npy", np.zeros((2, 2, 8, 8), np.float32))
    cases = [
        *[(t, ["--parity-threshold", "0.9"], "--parity-threshold gates")
          for t in ("float", "nir", "onnx", "loihi2")],
        *[(t, ["--save-spikes"], "--save-spikes") for t in ("nir", "onnx", "loihi2")],
        *[(t, ["--fit", "kapoho-point"], "--fit") for t in ("float", "loihi2-sim", "nir",
                                                             "onnx")],
        *[(t, ["--schedule", "pipelined"], "--schedule") for t in ("float", "loihi2", "nir",
                                                                   "onnx")],
        ("float", ["--calib", str(tmp_path / "c.npy")], "--calib"),
        ("float", ["--strict"], "--strict"),
        ("float", ["--profile", "loihi1"], "--profile"),
        ("nir", ["--quant-mode", "per-population"], "--quant-mode"),
        ("nir", ["--input-bits", "6"], "--input-bits"),
        ("onnx", ["--firing-rates", "r.json"], "--firing-rates"),
    ]
    for i, (target, extra, expected) in enumerate(cases):
        line = _refused(capsys, [ok, "--target", target, *extra], expected, tmp_path / f"o{i}")
        assert f"--target {target} does not use" in line, line
    for i, (text, expected) in enumerate((("[" * 100_000 + "]" * 100_000, "not valid JSON"),
                                          ('{"Stem": true}', "must be a number in [0, 1]"),
                                          ('{"Stem": 2}', "must be a number"),
                                          ("[0.1]", "must hold a JSON object"))):
        rates = tmp_path / f"rates{i}.json"
        rates.write_text(text)
        _refused(capsys, [ok, "--target", "loihi2", "--firing-rates", str(rates)], expected,
                 tmp_path / f"o-rates{i}")
    _refused(capsys, [str(nir_file), "--target", "float", "--trust-pickle"],
             "--trust-pickle applies to PyTorch model files", tmp_path / "o-nir")


def test_no_prefix_abbreviations(tmp_path, capsys):
    ok = _ck(tmp_path / "ok.pt")
    for argv, expected in ((["inspect", ok, "--input", "x"], "unknown option --input"),
                           ([ok, "--target", "float", "--parity", "0.5"],
                            "unknown option --parity: did you mean --parity-threshold?"),
                           ([ok, "--targ", "float"], "unknown option --targ: did you mean "
                                                     "--target?")):
        with pytest.raises(SystemExit) as exc:
            main(argv + ["-o", str(tmp_path / "o")])
        assert exc.value.code == 2
        assert expected in _line(capsys)
    assert not (tmp_path / "o").exists()


# 8. user data that used to end in an internal error ----------------------------------------
def test_checkpoint_values_are_bad_input_named_as_such(tmp_path, capsys):
    cases = {
        "shape that does not fit": ({"input_shape": [2, 12, 12]},
                                    "does not accept the checkpoint's 'input_shape' 2,12,12"),
        "fractional shape": ({"input_shape": [2, 8.5, 8]},
                             "the checkpoint's 'input_shape' [2, 8.5, 8] is not a shape"),
        "text shape": ({"input_shape": "2,8,8"}, "the checkpoint's 'input_shape' '2,8,8'"),
        "negative shape": ({"input_shape": [2, -8, 8]}, "is not a shape"),
        "bool shape": ({"input_shape": [True, 8, 8]}, "is not a shape"),
        "text timesteps": ({"timesteps": "13"}, "the checkpoint's 'timesteps' '13'"),
        "fractional timesteps": ({"timesteps": 2.5}, "the checkpoint's 'timesteps' 2.5"),
        "zero timesteps": ({"timesteps": 0}, "the checkpoint's 'timesteps' 0"),
        "absurd timesteps": ({"timesteps": 10**9}, "the model file's timesteps"),
        "state dict not a dict": ({"state_dict": [1, 2]}, "'state_dict' must be a dict"),
    }
    for i, (name, (fields, expected)) in enumerate(cases.items()):
        ck = _ck(tmp_path / f"v{i}.pt", **fields)
        line = _refused(capsys, [ck, "--target", "float"], expected, tmp_path / f"o{i}")
        assert "--timesteps 1000000000" not in line and "--input-shape 2" not in line, line
    ck = _ck(tmp_path / "fine.pt")
    _refused(capsys, [ck, "--target", "float", "--input-shape", "2,8.5,8"],
             "is not a list of integers", tmp_path / "o-frac")


def test_applicability_table_matches_the_parser():
    from nircompile.cli import TARGETS, build_parser
    from nircompile.preflight import APPLIES
    p = build_parser()
    dests = {a.dest for a in p._actions}
    for option, (default, targets, _) in APPLIES.items():
        assert targets <= set(TARGETS), option
        if option in dests:
            assert p.get_default(option) == default, option
    assert {"parity_threshold", "save_spikes", "fit", "calib", "schedule"} <= set(APPLIES)
