"""Energy estimates. Every figure carries its source; none is a measurement of this run's
hardware.

(a) **paper model** (45 nm, Horowitz 2014, as used by the BEV detector paper):
    ``E_SNN = sum_blocks N_MAC * FR * T * E_AC``, ``E_CNN = sum_blocks N_MAC * E_MAC`` with
    ``E_AC = 0.9 pJ``, ``E_MAC = 4.6 pJ``, ``N_MAC`` in the paper's convention
    (``macs_paper``) and ``FR`` the block firing rates: from ``--firing-rates FILE``
    (JSON ``{block: rate}``; the paper's own are in ``paper_firing_rates.json``) or, without
    it, this run's measured block rates.
(b) **counted**: the same per-op energies on the events this run actually counted:
    ``E = synaptic_events * E_AC + graded_macs * E_MAC`` per frame, against the dense
    ``E_CNN``.
(c) **Loihi 1 per-op figures** (Davies et al., IEEE Micro 38(1), 2018; pre-silicon, 0.75 V):
    synaptic spike op 23.6 pJ, neuron update 52 pJ inactive / 81 pJ active (here: active =
    the neuron spiked that step, an assumption), spike within a tile 1.7 pJ (hops between
    tiles, 3.0/4.0 pJ, are not counted: no placement here). Hala Point's press figure
    (380 T synaptic ops/s at <= 2.6 kW) bounds a system-level synaptic op at ~6.8 pJ.
"""

from __future__ import annotations

from pathlib import Path

from nircompile.firing_rates import load_firing_rates

E_AC_PJ = 0.9
E_MAC_PJ = 4.6
PAPER_SOURCE = "Horowitz 2014 (45 nm), as used by the BEV detector paper: E_AC 0.9 pJ, E_MAC 4.6 pJ"
LOIHI1 = {
    "synaptic_op_pj": 23.6, "neuron_update_inactive_pj": 52.0,
    "neuron_update_active_pj": 81.0, "spike_in_tile_pj": 1.7,
    "tile_hop_ew_pj": 3.0, "tile_hop_ns_pj": 4.0,
    "source": "Davies et al., 'Loihi: a neuromorphic manycore processor with on-chip "
              "learning', IEEE Micro 38(1), 2018; pre-silicon measurements at 0.75 V",
}
HALA_POINT_PJ_PER_SYNOP = 2.6e3 / 380e12 * 1e12
PAPER_RATES_FILE = Path(__file__).with_name("paper_firing_rates.json")


#: the core's reader (one for every target)
load_rates = load_firing_rates


def paper_model(block_macs: dict[str, int], rates: dict[str, float], timesteps: int,
                rates_source: str = "") -> dict:
    """(a): per block and total ``E_SNN``/``E_CNN`` in microjoules and their ratio."""
    blocks, missing = {}, []
    for b, macs in block_macs.items():
        if b not in rates:
            missing.append(b)
            continue
        fr = rates[b]
        blocks[b] = {"macs_paper": int(macs), "firing_rate": fr,
                     "e_snn_uj": macs * fr * timesteps * E_AC_PJ * 1e-6,
                     "e_cnn_uj": macs * E_MAC_PJ * 1e-6}
    snn = sum(v["e_snn_uj"] for v in blocks.values())
    cnn = sum(v["e_cnn_uj"] for v in blocks.values())
    return {"model": "E_SNN = N_MAC * FR * T * E_AC; E_CNN = N_MAC * E_MAC",
            "source": PAPER_SOURCE, "e_ac_pj": E_AC_PJ, "e_mac_pj": E_MAC_PJ,
            "timesteps": int(timesteps), "rates_source": rates_source, "blocks": blocks,
            "blocks_without_rate": missing, "e_snn_uj": snn, "e_cnn_uj": cnn,
            "ratio": cnn / snn if snn else None}


def counted_model(acc: dict, batch: int) -> dict:
    """(b) per frame on this run's counted events."""
    t = acc["totals"]
    ev, mac = t["synaptic_events"] / batch, t["graded_macs"] / batch
    snn = (ev * E_AC_PJ + mac * E_MAC_PJ) * 1e-6
    cnn = t["macs_paper"] * E_MAC_PJ * 1e-6
    blocks = {b: {"synaptic_events": v["synaptic_events"] / batch,
                  "graded_macs": v["graded_macs"] / batch,
                  "e_snn_uj": (v["synaptic_events"] * E_AC_PJ + v["graded_macs"] * E_MAC_PJ)
                  / batch * 1e-6} for b, v in acc["blocks"].items()}
    return {"model": "E = synaptic_events * E_AC + graded_macs * E_MAC (per frame, all "
                     "simulated steps)", "source": PAPER_SOURCE,
            "synaptic_events_per_frame": ev, "graded_macs_per_frame": mac,
            "e_snn_uj": snn, "e_cnn_uj": cnn, "ratio": cnn / snn if snn else None,
            "blocks": blocks}


def loihi1_model(acc: dict, batch: int) -> dict:
    """(c) per frame with Loihi 1's per-op energies."""
    t = acc["totals"]
    syn = (t["synaptic_events"] + t["graded_macs"]) / batch
    spikes = t["spikes"] / batch
    updates = t["neuron_steps"] / batch
    parts = {
        "synaptic_ops_uj": syn * LOIHI1["synaptic_op_pj"] * 1e-6,
        "neuron_updates_uj": ((updates - spikes) * LOIHI1["neuron_update_inactive_pj"]
                              + spikes * LOIHI1["neuron_update_active_pj"]) * 1e-6,
        "spikes_uj": spikes * LOIHI1["spike_in_tile_pj"] * 1e-6,
    }
    return {"source": LOIHI1["source"], "figures_pj": {k: v for k, v in LOIHI1.items()
                                                      if k != "source"},
            "assumptions": "active neuron update = a neuron-step that spiked; graded input "
                           "synapses counted as synaptic ops; tile hops not counted",
            "per_frame": {"synaptic_ops": syn, "neuron_updates": updates, "spikes": spikes},
            **parts, "total_uj": sum(parts.values()),
            "hala_point_bound_pj_per_synop": round(HALA_POINT_PJ_PER_SYNOP, 2),
            "hala_point_source": "Intel Hala Point press: 380 T synaptic ops/s at <= 2.6 kW"}


def energy_report(acc: dict, timesteps: int, batch: int, rates_file: str | None = None) -> dict:
    block_macs = {b: v["macs_paper"] for b, v in acc["blocks"].items()}
    if rates_file:
        rates, src = load_rates(rates_file), f"--firing-rates {rates_file}"
    else:
        rates = {b: v["firing_rate"] for b, v in acc["blocks"].items()}
        src = "this run's measured block firing rates"
    return {"paper_model": paper_model(block_macs, rates, timesteps, src),
            "counted": counted_model(acc, batch),
            "loihi1": loihi1_model(acc, batch)}
