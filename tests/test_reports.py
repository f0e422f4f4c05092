"""Reports people look at: the HTML report of real runs, the core map picture at any size,
terminal tables at 80 columns."""

import re
import types

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint
from rich.console import Console
from helpers.html import check_html

import nircompile
from nircompile.backends.loihi2_map import artifact
from nircompile.reports.tables import table


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    torch.manual_seed(0)
    return save_checkpoint(zoo.ConvLinear().eval(), d / "m.pt", (2, 8, 8), 5,
                           arch="zoo:ConvLinear")


def _headings(text):
    return re.findall(r"<h2[^>]*>(.*?)</h2>", text)


def test_sim_report_warnings_first_parity_bars_and_raster(ck, tmp_path):
    res = nircompile.compile(str(ck), target="loihi2-sim", save_spikes=True,
                             html=tmp_path / "r.html", raster="lif2")
    text = (tmp_path / "r.html").read_text()
    imgs = check_html(text)
    h = _headings(text)
    assert h[:3] == ["Check these first: warnings", "Summary",
                     "Does the chip match the float model?"]
    assert "How active is each layer?" in h and "Spike raster" in h
    assert h.index("Spike raster") == h.index("How active is each layer?") + 1
    assert "Populations shown: lif2;" in text
    assert len(imgs) >= 4    # agreement, float-vs-chip rates, firing rate, events, raster
    assert res.report["warnings"][0][:20] in text.replace("&#x27;", "'")


def test_mapping_report_embeds_the_core_map(ck, tmp_path):
    nircompile.compile(str(ck), target="loihi2", html=tmp_path / "m.html",
                       outdir=tmp_path / "o")
    text = (tmp_path / "m.html").read_text()
    check_html(text)
    assert "Where it sits on the chip" in _headings(text)
    png = (tmp_path / "o" / "core_map.png").read_bytes()
    import base64
    assert base64.b64encode(png).decode() in text


def test_raster_needs_html_and_spikes(ck):
    with pytest.raises(nircompile.errors.OptionError, match="raster"):
        nircompile.compile(str(ck), target="float", raster="lif1")


class _Tiling:
    def __init__(self, name, nb):
        self.pop, self.nb = types.SimpleNamespace(name=name), nb
        self.n_tiles = int(np.prod(nb))


def _fake_mapping(n_layers, cores_per_layer, usable=120, mesh=(8, 16)):
    tilings = {f"block{i}.stage.conv{i}.lif": _Tiling(f"block{i}.stage.conv{i}.lif",
                                                    (1, cores_per_layer, 1))
               for i in range(n_layers)}
    base, k = {}, 0
    for n, t in tilings.items():
        base[n] = k
        k += t.n_tiles
    idx = np.arange(k)

    def core_of(t, ci, yi, xi):
        return base[t.pop.name] + (np.asarray(yi) * t.nb[2] + np.asarray(xi)) * t.nb[0] + ci

    pl = types.SimpleNamespace(n_cores=k, n_chips=-(-k // usable), chip=idx // usable,
                               row=(idx % usable) // mesh[1], col=(idx % usable) % mesh[1],
                               base=base, system="test-system", core_of=core_of)
    rng = np.random.default_rng(0)
    usage = {n: {"neurons": rng.integers(0, 8192, t.nb)} for n, t in tilings.items()}
    prof = types.SimpleNamespace(name="test", mesh=mesh, limits=lambda: {"neurons": 8192})
    return types.SimpleNamespace(placement=pl, prof=prof, tilings=tilings, usage=usage)


@pytest.mark.parametrize("layers,per_layer,level", [(3, 5, "core"), (45, 60, "core"),
                                                     (70, 2000, "chip")])
def test_core_map_legible_at_any_size(tmp_path, monkeypatch, layers, per_layer, level):
    monkeypatch.setattr(artifact, "RESOURCES", ("neurons",))
    m = _fake_mapping(layers, per_layer)
    info = artifact.core_map_png(m, tmp_path / "c.png")
    img = mpimg.imread(tmp_path / "c.png")
    assert info["level"] == level and info["px_per_cell"] >= artifact.MIN_CORE_PX
    assert img.shape[1] >= 900 and img.shape[1] <= 2 * artifact.MAX_PX + 400
    assert info["layers"] == layers


def test_tables_keep_names_whole_at_80_columns():
    long = "ub1_2.up.decoder_stage.lif"
    cols = ["name", "block", "neurons", "firing_rate", "synaptic_events", "macs_paper",
            "connections", "saturations", "wraps"]
    rows = [[long, "UB1_2", 126976, 0.3535, 123456789, 987654321, 55555555, 0, 0]] * 4
    con = Console(width=80, record=True, highlight=False)
    table("populations", cols, rows, con)
    text = con.export_text()
    assert all(len(line) <= 80 for line in text.splitlines())
    assert long in text and "123,456,789" in text and "…" not in text
    # no column is dropped: the table is split over the columns, the name repeated
    for v in ("987,654,321", "55,555,555", "0.3535", "126,976"):
        assert v in text, v
    assert "(1/2)" in text and "not shown" not in text and text.count(long) == 8


def test_narrow_records_at_80_columns():
    """A table whose labels are too long for columns becomes label: value lines."""
    label = "predicted for Lava's Loihi 2 compiler (partitioner lava, calibrated to tables)"
    con = Console(width=80, record=True, highlight=False)
    table("Core estimates", ["estimate", "cores", "chips"],
          [[label, 21470, 179], ["this project's own partitioner", 6850, 58]], con)
    text = con.export_text()
    assert all(len(line) <= 80 for line in text.splitlines())
    assert "cores: 21,470" in text and "chips: 179" in text
    assert "  this project's own partitioner\n    cores: 6,850\n    chips: 58" in text
    con = Console(width=80, record=True, highlight=False)
    table("Totals", ["abcdefghijklmn" + str(i) for i in range(8)],
          [list(range(8))], con)
    text = con.export_text()
    assert "abcdefghijklmn7: 7" in text


def test_progress_bars_only_on_a_terminal():
    import io
    from nircompile.reports.progress import enabled, progress_bar
    pipe = Console(file=io.StringIO())
    tty = Console(file=io.StringIO(), force_terminal=True)
    assert not enabled(None) and not enabled(pipe) and enabled(tty)
    with progress_bar(pipe, "steps", 3) as advance:
        for _ in range(3):
            advance()
    assert pipe.file.getvalue() == ""
