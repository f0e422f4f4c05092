"""The self-contained HTML report (nircompile/reports/html.py)."""

from __future__ import annotations

import json

import numpy as np

from helpers.html import check_html

from nircompile.reports.html import render_html, write_html


def full_report() -> dict:
    rng = np.random.default_rng(0)
    layers = [{"name": f"db{i // 3 + 1}.c{i % 3 + 1}.lif", "neurons": int(rng.integers(100, 9000)),
               "firing_rate": float(rng.random() * 0.3),
               "synaptic_events": int(rng.integers(1e3, 1e7)), "block": f"DB{i // 3 + 1}"}
              for i in range(14)]
    return {
        "tool": {"name": "nircompile", "version": "0.1.0"}, "target": "loihi2",
        "model": {"path": "det.pt", "format": "checkpoint"}, "timesteps": 4,
        "input": {"shape": [1, 11, 32, 32], "source": "default"},
        "warnings": ["no --calib given <b>not bold</b>", "second & last"],
        "layers": layers,
        "parity": {"verdict": "pass", "spike_agreement": 0.9981, "threshold": 0.99,
                   "per_layer": [{"name": l["name"], "agreement": 1 - rng.random() * 0.01}
                                 for l in layers]},
        "energy": {"total_uJ": 12.5, "model": "Loihi 2 assumption",
                   "breakdown_pJ": {"synaptic_ops": 8e6, "neuron_updates": 3e6,
                                    "spike_routing": 1.5e6},
                   "per_block": {f"DB{k}": {"energy_pJ": float(rng.random() * 1e6),
                                            "events": int(rng.integers(1e4, 1e6))}
                                 for k in range(1, 6)}},
        "mapping": {"cores_used": 23, "chips": 1, "fits": True,
                    "cores": [{"core": k, "layer": layers[k // 2]["name"],
                               "neurons": int(rng.integers(100, 4096)),
                               "memory_kib": round(float(rng.random() * 128), 1)}
                              for k in range(23)]},
        "passes": {"run": ["fold-batchnorm", "quantize"], "timing_s": {"quantize": 0.5}},
        "timing": {"total_s": 3.2},
    }


def test_full_report_is_self_contained(tmp_path):
    path = write_html(full_report(), tmp_path / "r.html")
    text = path.read_text(encoding="utf-8")
    imgs = check_html(text)
    # firing rate, synaptic events, parity agreement, energy x2, core map
    assert len(imgs) >= 6
    for heading in ("How active is each layer?", "Does the chip match the float model?",
                    "Energy per frame", "Where it sits on the chip", "Core map",
                    "What the compiler did", "Check these first: warnings", "Summary"):
        assert heading in text
    assert "&lt;b&gt;not bold&lt;/b&gt;" in text and "<b>" not in text
    assert "db1.c1.lif" in text


def test_tolerates_odd_and_partial_reports(tmp_path):
    odd = [
        {},
        {"target": "float", "layers": []},
        {"layers": "not a list", "parity": 0.5, "energy": [1, 2], "mapping": None},
        {"layers": [{"name": "a", "firing_rate": None}, {"firing_rate": float("nan")}, 3],
         "parity": {"per_layer": {"a": 0.9, "b": 1.0}},
         "energy": {"breakdown": {"x": {"pJ": 1.0}}},
         "mapping": {"cores": {"0": {"layer": ["a", "b"]}, "1": {"population": "c"}}}},
    ]
    for k, rep in enumerate(odd):
        check_html(render_html(rep))
        write_html(rep, tmp_path / f"{k}.html")


def test_float_target_report_renders(tmp_path):
    import torch
    import zoo
    from helpers.snn import save_checkpoint
    from nircompile.cli import main
    torch.manual_seed(0)
    ck = save_checkpoint(zoo.ConvLinear().eval(), tmp_path / "m.pt", (2, 8, 8), 4,
                         arch="zoo:ConvLinear", kwargs={})
    assert main([str(ck), "--target", "float", "-o", str(tmp_path / "o")]) == 0
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    imgs = check_html(render_html(rep))
    assert len(imgs) >= 1
