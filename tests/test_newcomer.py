"""What a new user meets first: no cache files inside the installed package, the report's
warnings on the terminal (and never in ``--json`` output), each written file named once."""

import io
import re
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile import cachedir
from nircompile.backends.loihi2_sim import lif_kernel
from nircompile.cli import main
from nircompile.reports.messages import print_warnings

HERE = Path(__file__).parent


@pytest.fixture
def ck(tmp_path):
    torch.manual_seed(0)
    m = zoo.ConvLinear().eval()
    return save_checkpoint(m, tmp_path / "m.pt", (2, 8, 8), 5, arch="zoo:ConvLinear")


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(HERE), os.environ.get("PYTHONPATH", "")]))
    env.update(extra)
    return env


@pytest.mark.skipif(not lif_kernel.available(), reason="numba is not installed")
def test_numba_cache_goes_to_the_user_cache_not_the_package(tmp_path, ck):
    """A loihi2-sim run compiles the numba kernels with their on-disk cache under
    ``$XDG_CACHE_HOME/nircompile``; no cache file appears in the package folder (files left
    there outlive ``pip uninstall`` and shadow a later install)."""
    pkg_cache = Path(lif_kernel.__file__).parent / "__pycache__"
    t0 = time.time() - 1
    cache = tmp_path / "cache"
    r = subprocess.run([sys.executable, "-c", "import sys; from nircompile.cli import main; "
                        "sys.exit(main())", str(ck), "--target",
                        "loihi2-sim", "-o", str(tmp_path / "out"), "--json"],
                       env=_env(XDG_CACHE_HOME=str(cache)), capture_output=True, text=True,
                       cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    assert list((cache / "nircompile" / "numba").rglob("*.nbi")), "no numba cache written"
    fresh = [p for p in pkg_cache.glob("*.nb[ic]") if p.stat().st_mtime >= t0]
    assert not fresh, fresh


def test_no_cache_when_the_cache_dir_is_unwritable(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))      # a file: no folder under it
    assert cachedir.user_cache_dir("numba") is None
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")   # ignored, as XDG says
    assert cachedir.cache_root() == Path.home() / ".cache" / "nircompile"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cachedir.user_cache_dir("numba") == tmp_path / "nircompile" / "numba"


def test_warnings_on_stderr_and_json_stays_clean(tmp_path, ck, capsys):
    out = tmp_path / "out"
    html = out / "report.html"
    assert main([str(ck), "--target", "loihi2-sim", "-o", str(out), "--html", str(html)]) == 0
    cap = capsys.readouterr()
    warns = json.loads((out / "report.json").read_text())["warnings"]
    assert any("no --calib given" in w for w in warns)
    err = cap.err.splitlines()
    assert err[:len(warns)] == [f"nircompile: warning: {' '.join(w.split())}"
                                for w in warns[:10]]
    wrote = [line for line in cap.out.splitlines() if "report.html" in line]
    assert cap.out.count("report.html") == 1, wrote      # the HTML file is named once
    assert main([str(ck), "--target", "loihi2-sim", "-o", str(out), "--json"]) == 0
    cap = capsys.readouterr()
    assert cap.err == ""
    assert json.loads(cap.out)["warnings"] == warns


def test_warnings_capped_with_a_count():
    buf = io.StringIO()
    print_warnings([f"w{i}\nsecond line" for i in range(13)], file=buf, limit=10)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 11 and lines[0] == "nircompile: warning: w0 second line"
    assert lines[-1] == "nircompile: ... and 3 more warnings (all are in report.json)"


def test_evaluate_writes_one_file_per_engine_in_the_working_directory(tmp_path, monkeypatch):
    """``evaluate`` writes ``<stem>.<engine>.eval.json`` in the working directory (never
    next to the installed checkpoint), so the loihi2-sim run does not overwrite the float
    results; on a terminal its steps show progress bars."""
    from rich.console import Console

    from nircompile.examples.bev_detector import evaluate as ev
    ck = Path(ev.__file__).with_name("checkpoint.pt")
    before = sorted(p.name for p in ck.parent.iterdir())
    monkeypatch.chdir(tmp_path)
    float_res = ev.main(["--checkpoint", str(ck), "--scenes", "2"])
    sim_res = ev.main(["--checkpoint", str(ck), "--scenes", "2", "--engine", "loihi2-sim"])
    files = {p.name: json.loads(p.read_text()) for p in tmp_path.glob("*.eval.json")}
    assert set(files) == {"checkpoint.snntorch.eval.json", "checkpoint.loihi2-sim.eval.json"}
    assert files["checkpoint.snntorch.eval.json"]["results"] == float_res["results"]
    assert files["checkpoint.loihi2-sim.eval.json"]["results"] == sim_res["results"]
    assert set(sim_res["results"]) == {"spike"} and set(float_res["results"]) == {"vmem", "spike"}
    assert sorted(p.name for p in ck.parent.iterdir()) == before
    model, meta = ev.load_checkpoint(ck)
    ds = ev.SyntheticBEVDataset(2, ev.VAL_SEED, ev.BEVConfig.from_dict(meta["bev"]),
                                ev.SceneConfig.for_bev(ev.BEVConfig.from_dict(meta["bev"])))
    buf = io.StringIO()
    ev.evaluate(model, ds, 2, console=Console(file=buf, force_terminal=True, width=100))
    assert "evaluating (snntorch)" in buf.getvalue()


def test_inspect_names_no_file_it_does_not_write(ck, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["inspect", str(ck)]) == 0
    out = capsys.readouterr().out
    assert "report.json" not in out and "None" not in out
    assert all(len(line) <= 80 for line in out.splitlines())


ROOT = HERE.parent
#: words about the project's own history, which users do not need
HISTORY = re.compile(r"\b(the issue|issue \d+|issues? #?\d+|this round|previous round|"
                     r"earlier round|round \d+|seed paper)\b", re.IGNORECASE)


def test_readme_and_docs_speak_to_users():
    texts = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    texts += [p for d in ("nircompile", "backends", "frontends", "examples", "benchmarks")
              for p in sorted((ROOT / d).rglob("*")) if p.suffix in (".py", ".json", ".md")]
    hits = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for p in texts
            for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
            if HISTORY.search(line)]
    assert not hits, hits[:8]


def test_readme_lists_every_option():
    from nircompile.cli import build_parser
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    missing = [opt for a in build_parser()._actions for opt in a.option_strings
               if opt.startswith("--") and opt != "--help" and f"`{opt}" not in readme]
    assert not missing, missing
    assert "loihi2-optimistic" in readme


def test_readme_option_table_is_the_generated_one():
    """The README's option table is `python -m nircompile.cli.options_table`, verbatim."""
    from nircompile.cli.options_table import markdown
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    start = "<!-- options-table: python -m nircompile.cli.options_table -->\n"
    block = readme[readme.index(start) + len(start):readme.index("\n<!-- end options-table -->")]
    assert block.strip() == markdown().strip()
