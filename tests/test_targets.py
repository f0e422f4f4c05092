"""The target contract: declarations drive the parser, preflight, validate and the option
table; the driver runs the pipeline once and hands each target what it declared."""

import json

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile.api import run_target
from nircompile.cli import build_parser, main
from nircompile.cli.options_table import markdown
from nircompile.cli.validate import build_parser as validate_parser
from nircompile.context import RunContext
from nircompile.options import OPTIONS, CompileOptions
from nircompile.outputs import OutputDir
from nircompile.preflight import APPLIES
from nircompile.target_contract import Needs, Target
from nircompile.targets import TARGETS, accepting


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("targets")
    torch.manual_seed(0)
    return save_checkpoint(zoo.ConvLinear().eval(), d / "m.pt", (2, 8, 8), 3,
                           arch="zoo:ConvLinear")


def test_every_option_is_declared_once_and_derived_everywhere():
    p = build_parser()
    for name, o in OPTIONS.items():
        assert p.get_default(name) == o.default == getattr(CompileOptions(), name), name
        assert APPLIES[name] == (o.default, accepting(o), o.what)
    # what a target needs brings its options: every target running passes takes --profile
    assert accepting(OPTIONS["profile"]) == {n for n, t in TARGETS.items()
                                             if t.needs is not Needs.FLOAT}
    v = {a.dest: a for a in validate_parser()._actions}
    assert {"maxpool_currents", "strict", "profile", "schedule"} <= set(v)
    assert v["maxpool_currents"].default == "refuse" and "dump_ir" not in v


def test_option_table_lists_every_parser_option():
    table = markdown()
    for act in build_parser()._actions:
        for s in act.option_strings:
            if s not in ("-h", "--help"):
                assert f"`{s}`" in table, s
    assert "| `--fit` |  | loihi2 |" in table


def test_unknown_option_is_named_with_the_closest_spelling(ckpt, capsys):
    with pytest.raises(SystemExit) as exc:
        main([str(ckpt), "--targ", "loihi2-sim"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown option --targ: did you mean --target?" in err
    assert "None" not in err


def test_a_registered_target_gets_what_it_declared(ckpt, tmp_path):
    """A target outside the registry, run by the driver: it receives the folded graph of one
    pipeline run and the services it declared, and its phases land in the timing."""
    seen = {}

    def run(ctx, compiled):
        seen["compiled"] = compiled
        seen["lower_member"] = ctx.lower_member
        with ctx.timer.phase("probe"):
            ctx.report["probe"] = len(compiled.folded_graph.lif_names())
        return 0

    probe = Target("probe", "test", Needs.FOLDED, run, services=frozenset({"lower_member"}))
    assert probe.accepts == Needs.FOLDED.options
    from nircompile.api import load_model
    opts = CompileOptions(target="float")
    loaded = load_model(str(ckpt), opts)
    x = np.random.default_rng(0).random((1, 2, 8, 8), dtype=np.float32)
    ctx = RunContext(options=opts, graph=loaded.graph, module=loaded.module, x=x, timesteps=3,
                     out=OutputDir(tmp_path / "o"), console=None)
    assert run_target(ctx, probe) == 0
    ctx.out.abort()
    assert seen["compiled"].folded_graph is not None and callable(seen["lower_member"])
    assert "quantize" not in seen["compiled"].passes_run       # Needs.FOLDED: no quantizer
    assert {"passes", "probe", "probe (rest)"} <= set(ctx.timer.phases)
    with pytest.raises(ValueError, match="unknown services"):
        Target("bad", "x", Needs.FLOAT, run, services=frozenset({"nope"}))


def test_report_timing_has_phases(ckpt, tmp_path):
    out = tmp_path / "sim"
    assert main([str(ckpt), "--target", "loihi2-sim", "-o", str(out), "--json"]) == 0
    t = json.loads((out / "report.json").read_text())["timing"]
    assert {"load and trace", "passes", "simulator build", "simulation",
            "parity vs float_groupnorm", "parity vs float_folded",
            "report writing"} <= set(t["phases"])
    assert "quantize" in t["passes"] and t["total_s"] >= sum(t["phases"].values()) - 0.05


def test_one_answer_to_is_this_a_synapse():
    import nircompile.ir.structure  # noqa: F401  (registers LPPool2d and the other forms)
    from nircompile.ir import NODE_TYPES, SYNAPSE_TYPES
    for cls in NODE_TYPES.values():
        assert cls.is_synapse == issubclass(cls, SYNAPSE_TYPES), cls.__name__
    assert NODE_TYPES["LPPool2d"].is_synapse


def test_finetune_fake_quantizes_at_the_profile_widths():
    from nircompile.finetune import FakeQuantBias, FakeQuantThreshold, FakeQuantWeight
    from nircompile.intsem import LOIHI2, BitWidths
    from nircompile.profile import load_profile
    w1 = BitWidths.from_profile(load_profile("loihi1"))
    assert w1.weight_bits == 9 != LOIHI2.weight_bits
    fq = FakeQuantWeight(0, 1, [(0, 4)], w1)
    assert fq.mant_max == 255 and FakeQuantWeight(0, 1, [(0, 4)]).mant_max == 127
    w = torch.full((2, 4), 1e6)
    assert float(fq(w).max()) == 255.0       # scale 1, exponent 0: the mantissa bound
    assert FakeQuantBias(w1).hi == w1.bias_mant_max
    assert FakeQuantThreshold((-1,), widths=w1).vth_max == w1.vth_max


def test_profile_family_is_declared_not_guessed(tmp_path):
    from nircompile.backends.loihi2_map import profile as mapprof
    from nircompile.errors import UserError
    from nircompile.profile import load_profile
    raw = json.loads(json.dumps(load_profile("loihi1").raw))
    assert load_profile("loihi1").family == "loihi1" == mapprof.load("loihi1").family
    del raw["family"]
    raw["name"] = "my-loihi1-variant"          # a name is not a family
    p = tmp_path / "my-loihi1-variant.json"
    p.write_text(json.dumps(raw))
    assert load_profile(p).family == "loihi2"
    p.write_text(json.dumps({**raw, "base": "loihi1"}))
    assert load_profile(p).family == "loihi1" == mapprof.load(str(p)).family
    p.write_text(json.dumps({**raw, "family": "loihi3"}))
    with pytest.raises(UserError, match="not a chip family"):
        load_profile(p)


def test_profile_constants_have_one_spelling(tmp_path):
    """A constant the core does not know (another spelling, a typo) is refused naming the
    closest known name, never silently replaced by a default; the mapper reads the
    profile's own names."""
    import json

    from nircompile.errors import UserError
    from nircompile.backends.loihi2_map import profile as map_profile
    from nircompile.profile import _C, load_profile
    raw = json.loads(json.dumps(load_profile("loihi2").raw))
    raw["constants"]["neuron_per_core"] = raw["constants"].pop("neurons_per_core")
    bad = tmp_path / "typo.json"
    bad.write_text(json.dumps(raw))
    with pytest.raises(UserError, match="did you mean neurons_per_core"):
        load_profile(str(bad))
    assert set(map_profile.KEYS) - {"mesh"} <= set(_C)
    assert map_profile.load("loihi1").conv_weight_sharing is False
