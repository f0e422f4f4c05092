"""`nircompile inspect` reproduces the paper's MAC table for the full-width detector."""

import json

import pytest

from nircompile.cli import main
from nircompile.examples.bev_detector.model import SpikingBEVDetector
from nircompile.frontends.snntorch_fx import trace
from nircompile.reports.static import static_report

PAPER_BLOCKS = {
    "Stem": 162_201_600, "DB1": 2_785_280_000, "DB2": 3_632_332_800, "DB3": 4_066_918_400,
    "DB4": 4_286_976_000, "UB4_4": 8_659_763_200, "UB3_4": 16_472_473_600,
    "UB2_3": 14_981_529_600, "UB1_2": 12_215_910_400, "Keypoint": 532_070_400,
    "Box": 534_528_000, "Rotation": 568_934_400,
}
TRUE_UP = {"ub4_4.up.conv": 393_625_600, "ub3_4.up.conv": 1_574_502_400,
           "ub2_3.up.conv": 1_474_560_000, "ub1_2.up.conv": 1_284_505_600}


@pytest.fixture(scope="module")
def full_report():
    m = SpikingBEVDetector()
    g = trace(m, (11, 320, 320))
    g.meta["blocks"] = {n: m.block_of(n) for n in g.names()}
    return static_report(g)


def test_paper_mac_table_exact(full_report):
    blocks = {b: v["macs_paper"] for b, v in full_report["blocks"].items()}
    assert blocks == PAPER_BLOCKS
    assert full_report["totals"]["macs_paper"] == 68_898_918_400
    assert full_report["totals"]["neurons"] == 55_417_600
    assert full_report["totals"]["lif_layers"] == 27
    assert full_report["totals"]["params"] == 14_354_209  # ~14.35 M of the spec


def test_true_connections_of_transposed_convs(full_report):
    rows = {r["name"]: r for r in full_report["layers"]}
    for name, conns in TRUE_UP.items():
        assert rows[name]["connections"] == conns
        assert rows[name]["macs_paper"] == 4 * conns
    # a 3x3 'same' conv loses taps at the borders: fewer connections than paper MACs
    assert rows["db1.c2.conv"]["connections"] < rows["db1.c2.conv"]["macs_paper"]


def test_inspect_cli_json(tmp_path, capsys, small_detector):
    from helpers.snn import save_checkpoint
    ck = save_checkpoint(small_detector, tmp_path / "d.pt", (11, 32, 32), 4,
                         kwargs={"width": 0.25, "input_size": 32, "timesteps": 4})
    assert main(["inspect", str(ck), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) == {"layers", "blocks", "totals"}
    assert len(rep["layers"]) == 27
    assert {"name", "op", "macs_paper", "connections", "neurons", "params"} <= set(rep["layers"][0])
    assert rep["layers"][0]["name"] == "stem.conv"
    assert list(rep["blocks"]) == list(PAPER_BLOCKS)
