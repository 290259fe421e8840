"""benchmarks/profile_iteration.py --quick: the profile's JSON and markdown have the promised structure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_profile_quick(tmp_path):
    out = tmp_path / "profile.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_iteration.py"), "--quick", "--threads", "1",
                           "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(out.read_text())
    for key in ("machine", "torch", "threads", "preset", "sizes", "phases", "iteration", "python_overhead",
                "world_model", "wm_backward_by_module", "peaks", "load"):
        assert key in res, key
    assert res["preset"] == "debug" and res["threads"] == 1 and res["iters"] == 2
    assert len(res["load"]["before"]["loadavg_1_5_15"]) == 3

    phases = res["phases"]
    expected = {"sample", "wm.image_encoder", "wm.vector_encoder", "wm.rssm_observe", "wm.image_decoder",
                "wm.vector_decoder", "wm.reward_heads", "wm.cont_head", "wm.kl_loss_assembly", "wm.backward",
                "wm.optimizer_step", "wm.other", "real_targets", "imagination", "critic.forward",
                "critic.backward", "critic.step", "critic.other", "actor.forward", "actor.backward", "actor.step",
                "actor.other", "alpha", "polyak", "update.other"}
    assert expected <= set(phases)
    for name, r in phases.items():
        assert set(r) >= {"ms", "share", "gflop", "gflops"}, name
        assert r["ms"] >= 0 and r["gflop"] >= 0, name
    assert abs(sum(r["share"] for r in phases.values()) - 1.0) < 1e-6
    # the rows partition the iteration: their medians add up to about its median
    it = res["iteration"]
    assert 0.5 < it["sum_of_phase_medians_ms"] / it["ms"] < 2.0

    # FLOPs where there must be some: the convs, the backward, the critic's and the actor's matmuls
    for name in ("wm.image_encoder", "wm.image_decoder", "wm.rssm_observe", "wm.backward", "imagination",
                 "critic.forward", "critic.backward", "actor.forward", "actor.backward"):
        assert phases[name]["gflop"] > 0 and phases[name]["gflops"] > 0, name
    for name in ("sample", "wm.optimizer_step", "polyak"):  # elementwise only: FlopCounterMode counts 0
        assert phases[name]["gflop"] == 0, name
    # backward of a conv net = 2x its forward (input and weight gradients) but for the first layer
    # (no input gradient): so more than the forward, at most twice it
    wm_fwd = sum(phases[k]["gflop"] for k in phases if k.startswith("wm.") and k not in
                 ("wm.backward", "wm.optimizer_step", "wm.other"))
    assert wm_fwd < phases["wm.backward"]["gflop"] <= 2 * wm_fwd + 1e-9
    assert abs(res["world_model"]["gflop"] - wm_fwd - phases["wm.backward"]["gflop"]) < 1e-9

    # hand count: the debug vector encoder is one bias-free Linear(vector_dim -> mlp_units) over the
    # B*T rows (LayerNorm and SiLU are not counted): 2 * in * out * rows
    s = res["sizes"]
    assert s["mlp_layers"] == 1 and s["rows"] == s["batch"] * s["seq"]
    assert phases["wm.vector_encoder"]["gflop"] * 1e9 == 2 * s["vector_dim"] * s["mlp_units"] * s["rows"]

    pk = res["peaks"]
    assert pk["matmul"]["gflops"] > 0 and pk["conv_shapes"]["gflops"] > 0
    layers = pk["conv_layers"]
    assert sum(L["transposed"] for L in layers.values()) == 4 and len(layers) == 8
    # first encoder conv: 2 * N * Cout * Ho * Wo * Cin * k * k
    c0 = layers["encoder.conv0"]
    n, cin, h, w = c0["input"]
    k = c0["kernel"][0]
    assert c0["forward"]["gflop"] * 1e9 == 2 * n * c0["out_channels"] * (h // 2) * (w // 2) * cin * k * k
    assert 0 < res["world_model"]["share_of_matmul_peak"]
    assert 0 <= res["python_overhead"]["share"] <= 1

    md = out.with_suffix(".md").read_text()
    assert "| wm.backward |" in md and "GFLOP/s" in md and "load average" in md


def test_markdown_keeps_the_candidates_section(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("profile_benchmark", ROOT / "benchmarks" / "profile_iteration.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    md = tmp_path / "p.md"
    md.write_text("# old table\n\n" + mod.CANDIDATES_HEADER + "\n\nhand-written\n")
    mod.write_markdown(md, "# new table\n")
    assert md.read_text() == "# new table\n\n" + mod.CANDIDATES_HEADER + "\n\nhand-written\n"
    mod.write_markdown(tmp_path / "q.md", "# only\n")
    assert (tmp_path / "q.md").read_text() == "# only\n"
