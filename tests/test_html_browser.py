"""The HTML report as a browser shows it: headless Chromium (Debian's ``chromium`` package,
installed by ``.ci/run``) opens the page, every image must decode, every section must be
there, and a screenshot is saved under the test's temporary directory."""

import re
import shutil
import subprocess
import tempfile

import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile.cli import main

BROWSER = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome")
                if shutil.which(b)), None)
pytestmark = pytest.mark.skipif(BROWSER is None, reason="no headless browser: install "
                                "Debian's chromium package (.ci/run does)")

#: section ids each target's report must show, in page order
SECTIONS = {
    "loihi2-sim": ["warnings", "summary", "parity", "layers", "raster", "energy", "passes"],
    "loihi2": ["warnings", "summary", "mapping", "passes"],
}
PROBE = ("<script>window.addEventListener('load',()=>{document.title='probe:'+"
         "[...document.images].map(i=>i.complete&&i.naturalWidth>0?1:0).join('')+':'+"
         "[...document.querySelectorAll('h2[id]')].map(h=>h.id).join(',');});</script></body>")


def _chromium(*args, timeout=180):
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run(
            [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", "--hide-scrollbars",
             "--virtual-time-budget=10000", *args],
            capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def ck(tmp_path):
    torch.manual_seed(0)
    m = zoo.ConvLinear().eval()
    return save_checkpoint(m, tmp_path / "m.pt", (2, 8, 8), 5, arch="zoo:ConvLinear")


@pytest.mark.parametrize("target", ["loihi2-sim", "loihi2"])
def test_report_renders_in_chromium(target, ck, tmp_path, capsys):
    out = tmp_path / "out"
    html = out / "report.html"
    extra = ["--save-spikes"] if target == "loihi2-sim" else []
    assert main([str(ck), "--target", target, "-o", str(out), "--html", str(html),
                 "--json", *extra]) == 0
    capsys.readouterr()
    text = html.read_text()
    probe = tmp_path / "probe.html"
    probe.write_text(text.replace("</body>", PROBE))
    r = _chromium("--dump-dom", probe.as_uri())
    m = re.search(r"<title>probe:([01]*):([\w,-]*)</title>", r.stdout)
    assert m, r.stderr[-800:]
    loaded, ids = m.group(1), m.group(2).split(",")
    assert loaded and set(loaded) == {"1"}, loaded        # every image decoded
    assert len(loaded) == text.count("<img")
    assert [i for i in ids if i in SECTIONS[target]] == SECTIONS[target], ids
    if target == "loihi2":
        dom = r.stdout
        assert "predicted for Lava" in dom and "own partitioner" in dom
    shot = tmp_path / f"report-{target}.png"
    r = _chromium(f"--screenshot={shot}", "--window-size=1280,2400", html.as_uri())
    assert shot.is_file() and shot.stat().st_size > 10_000, r.stderr[-800:]
    print(f"screenshot: {shot}")


def test_per_layer_columns_and_passes_read_as_text(ck, tmp_path, capsys):
    """name is the first column of the per-layer table; module paths are text, not JSON;
    the passes are a list with no truncated JSON."""
    out = tmp_path / "out"
    assert main([str(ck), "--target", "loihi2-sim", "-o", str(out), "--html",
                 str(out / "r.html"), "--json"]) == 0
    capsys.readouterr()
    text = (out / "r.html").read_text()
    layers = text[text.index('id="layers"'):text.index('id="energy"')]
    heads = re.findall(r"<th>([^<]*)</th>", layers)
    assert heads[0] == "name", heads
    assert '[&quot;' not in text and '{&quot;' not in text     # no raw JSON anywhere
    passes = text[text.index('id="passes"'):]
    assert '<ol class="passes">' in passes and "..." not in passes
    assert "<strong>fold-batchnorm</strong>" in passes
