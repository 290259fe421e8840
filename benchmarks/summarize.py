"""Render benchmarks/results/*.json (issue 8) into the tables of benchmarks/results/README.md.

Numbers are read from the JSON files the benchmark scripts wrote; nothing is typed by hand.

    python benchmarks/summarize.py              # prints the markdown
    python benchmarks/summarize.py --write      # also writes benchmarks/results/README.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"

# (file, what the comparison is)
COMPARISONS = [
    ("iteration_64_rgb.json", "64x64x3 (SheepRL's image), 2 threads"),
    ("iteration_64.json", "64x64x5 (our top-down image), 2 threads"),
    ("iteration_64_rgb_sheeprl_keep_memory.json", "64x64x3, SheepRL given our malloc setting, 2 threads"),
    ("iteration_64_rgb_1thread.json", "64x64x3, 1 thread"),
    ("iteration_84.json", "ours at 84x84x5 (the paper; SheepRL rejects 84, so it stays at 64x64x3: sizes differ), 2 threads"),
]


def load(name: str):
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def s(x) -> str:
    return f"{x['median']:.2f} ({x['min']:.2f}-{x['max']:.2f})"


def iteration_table(lines):
    lines += ["## Target 1: one training iteration vs SheepRL 0.8.4 DreamerV3 (seconds, median (min-max))", "",
              "Ours: `DreamerSACAgent.update` (world model, imagination H = 5 from all B·T = 512 posterior states, "
              "critic on real + imagined rows, actor + alpha), B 16 x T 32, paper network sizes. SheepRL: its own "
              "`train()` at the issue's Hydra overrides (horizon 15). Alternating fresh processes (A B A B), "
              "float32, eager.", "",
              "| setting | ours full | ours WM | ours actor-critic | SheepRL WM | SheepRL full | ours / SheepRL-WM (≤ 1.0) | ours / SheepRL-full (≤ 0.6) | date (UTC) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for name, what in COMPARISONS:
        d = load(name)
        if d is None or "sheeprl" not in d["sides"]:
            continue
        o, sh, r = d["sides"]["ours"], d["sides"]["sheeprl"], d["ratios"]
        ac = o["actor_critic"]["median"] if "actor_critic" in o else None
        lines.append(f"| {what} ([json]({name})) | {s(o['full'])} | {o['world_model']['median']:.2f} | "
                     f"{ac:.2f} | {s(sh['world_model'])} | {s(sh['full'])} | "
                     f"**{r['ours_over_sheeprl_world_model']:.2f}** | **{r['ours_over_sheeprl_full']:.2f}** | {d['date_utc']} |")
    d = load("iteration_64_rgb.json")
    if d:
        p_o, p_s = d["sides"]["ours"]["info"]["params"], d["sides"]["sheeprl"]["info"]["params"]
        lines += ["", f"Trained parameters at 64x64x3: ours {p_o['total']:,} (world model {p_o['world_model']:,}, "
                      f"SAC {p_o['sac'] if 'sac' in p_o else p_o['actor_critic']:,}); SheepRL {p_s['total']:,} (world model {p_s['world_model']:,})."]
    b = load("before_after_64.json")
    if b:
        lines += ["", f"Before/after the hot-path work of issue 8 (64x64x5, same alternating method, "
                      f"[before_after_64.json](before_after_64.json)): {s(b['sides']['baseline']['full'])} s before, "
                      f"{s(b['sides']['ours']['full'])} s after: ratio **{b['ratios']['ours_over_baseline_median']:.2f}**."]
    c = load("before_after_cpu_preset.json")
    if c:
        lines += ["", f"The same at the `cpu` preset's sizes (64x64x5, B 16 x T 16, H 5, 1 thread, "
                      f"[before_after_cpu_preset.json](before_after_cpu_preset.json)): {s(c['sides']['baseline']['full'])} s "
                      f"before, {s(c['sides']['ours']['full'])} s after: ratio **{c['ratios']['ours_over_baseline_median']:.2f}**."]
    lines.append("")


# ablations/<file>: what the 'baseline' side changes relative to the current code
ABLATIONS = [
    ("malloc_default.json", "glibc's default malloc (`DREAMER_SAC_KEEP_FREED_MEMORY=0`)", "kept: the agent sets M_MMAP_MAX=0 and a 1 GiB trim threshold on CPU"),
    ("no_channels_last.json", "NCHW conv inputs instead of channels-last", "kept: no loss in training, ~20% faster convs when acting (batch 1)"),
    ("cat_critic.json", "critic on concat(feat, action) also in the actor loss", "kept: the column-split first layer skips the (rows x F) input gradient"),
    ("fused_adam.json", "fused Adam (`fused=True`) instead of torch's default", "not adopted: within the noise (an earlier run with fused Adam as the default gave 1.00)"),
    ("channels_last_weights.json", "channels-last conv weights too", "not adopted: slower"),
    ("compile_convnets.json", "`torch.compile` of the image encoder and decoder", "not adopted: slower (and ~1 min of compilation)"),
]


def ablation_table(lines):
    rows = [(f, what, verdict, load("ablations/" + f)) for f, what, verdict in ABLATIONS]
    rows = [r for r in rows if r[3] is not None]
    if not rows:
        return
    lines += ["## What each hot-path choice is worth (64x64x5, 2 threads)", "",
              "`bash benchmarks/ablate_hot_path.sh`: the current code against the same code with one choice changed, "
              "alternating fresh processes; ratio = current / changed (below 1: the current code is faster). "
              "All rows but fused Adam were measured while fused Adam was still the default (it was then reverted).", "",
              "| changed side | current (s) | changed (s) | ratio (medians) | decision |", "|---|---:|---:|---:|---|"]
    for f, what, verdict, d in rows:
        o, b = d["sides"]["ours"]["full"], d["sides"]["baseline"]["full"]
        lines.append(f"| {what} ([json](ablations/{f})) | {s(o)} | {s(b)} | **{d['ratios']['ours_over_baseline_median']:.2f}** | {verdict} |")
    lines += ["", "The transposed convolutions of the decoder: torch's `ConvTranspose2d` on channels-last inputs replaced "
              "the earlier sub-pixel rewrite (one stride-1 conv + pixel shuffle); fwd+bwd of the four decoder layers at "
              "B·T = 512, 2 threads, with the malloc setting: sub-pixel NCHW 0.84 s, sub-pixel channels-last 0.64 s, "
              "`ConvTranspose2d` NCHW 0.61 s, `ConvTranspose2d` channels-last 0.54 s (measured once, 2026-12-13, "
              "with the sub-pixel code of commit 8a672f9; not kept as a script).", ""]


def scaling_table(lines):
    d = load("scaling_64.json")
    if d is None:
        return
    lines += ["## Target 4: scaling with the horizon H and the batch size B (64x64x5, 2 threads)", "",
              "`rel time` is relative to H = 5, B = 16; `rel rows` the same for the SAC rows (real + imagined) "
              f"([scaling_64.json](scaling_64.json)).", "",
              "| axis | H | B | real rows | imagined rows | full (s) | world model | imagination | critic | actor | rel time | rel rows |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ref = next(r for r in d["rows"] if r["horizon"] == 5 and r["batch"] == 16)
    ref_rows = ref["rows_real"] + ref["rows_imagined"]
    for r in d["rows"]:
        rows = r["rows_real"] + r["rows_imagined"]
        lines.append(f"| {r['axis']} | {r['horizon']} | {r['batch']} | {r['rows_real']:.0f} | {r['rows_imagined']:.0f} | "
                     f"{r['full']['median']:.3f} | {r['world_model']['median']:.3f} | "
                     f"{r.get('imagination', {'median': 0.0})['median']:.3f} | {r['critic']['median']:.3f} | "
                     f"{r['actor']['median']:.3f} | {r['rel_time']:.2f} | {rows / ref_rows:.2f} |")
    lines.append("")


def acting_table(lines):
    d = load("acting.json")
    if d is None:
        return
    lines += ["## Target 2: the agent's own time per env step while acting (ms, 1 torch thread)", "",
              "`agent.act` on one observation (encoder + posterior step + actor) plus `replay.add`, measured in the "
              "same loop as MetaDrive's `env.step` with the top-down image ([acting.json](acting.json)).", "",
              "| image | agent | act + replay add | env step | share of env step (target ≤ 10%) |", "|---|---|---:|---:|---:|"]
    for res in d["results"]:
        for label, a in res["agents"].items():
            lines.append(f"| {res['image_size']}x{res['image_size']} | {label} | {1e3 * a['act_plus_add']['median']:.2f} | "
                         f"{1e3 * res['env_step']['median']:.2f} | **{a['percent_of_env_step_median']:.0f}%** |")
    lines.append("")


def memory_table(lines):
    d = load("memory.json")
    if d is None:
        return
    gib = 2 ** 30
    rp, run = d["replay"], d["rss_cpu_run"]
    lines += ["## Target 3: memory ([memory.json](memory.json))", "",
              f"- Replay for the paper's 40,000 steps at {'x'.join(map(str, rp['image_shape']))}: "
              f"**{rp['rows_40k'] / gib:.2f} GiB** ({rp['bytes_per_row']:,} bytes per row); the paper preset allocates "
              f"{rp['default_capacity_rows']:,} rows = {rp['default_capacity_bytes'] / gib:.2f} GiB.",
              f"- `cpu` preset replay when full: {rp['cpu_preset']['rows']:,} rows = {rp['cpu_preset']['bytes'] / gib:.2f} GiB.",
              f"- Peak RSS of a `cpu` run of {run['env_steps']:,} env steps: trainer **{run['peak_rss_trainer_bytes'] / gib:.2f} GiB**, "
              f"trainer + simulator worker **{run['peak_rss_tree_bytes'] / gib:.2f} GiB**"
              + (f"; projected to the full run (replay full): {run['projected_full_run_tree_bytes'] / gib:.2f} GiB"
                 if "projected_full_run_tree_bytes" in run else "") + ".", ""]


def precision_table(lines):
    d = load("precision.json")
    if d is None:
        return
    lines += ["## Issue 15: float32 vs bf16 mixed precision (seconds, median (min-max); speedup = fp32 / bf16 median)", "",
              f"`{d.get('command', 'iteration.py --precision both')}`: fp32 and bf16 sides alternating in fresh "
              f"processes, {d['threads']} threads, device {d.get('device', 'cpu')}, {d['date_utc']}. "
              + (d.get("caveat", "")), "",
              "| sizes | phase | fp32 | bf16 | speedup |", "|---|---|---:|---:|---:|"]
    for name, e in d["sizes"].items():
        what = f"{name} ({e['image_size']}x{e['image_size']}, B {e['batch']} x T {e['seq']}, H {e['horizon']})"
        for ph in ("world_model", "imagination", "critic", "actor", "full"):
            if ph not in e["speedup"]:
                continue
            f32, b16 = e["sides"]["fp32"][ph], e["sides"]["bf16"][ph]
            sp = f"**{e['speedup'][ph]:.2f}x**" if ph == "world_model" else f"{e['speedup'][ph]:.2f}x"
            lines.append(f"| {what} | {ph} | {s(f32)} | {s(b16)} | {sp} |")
    lines.append("")


def render() -> str:
    lines = ["# Issue 8 performance results", "",
             "Generated by `python benchmarks/summarize.py --write` from the JSON files here; the commands that "
             "wrote them are in [../README.md](../README.md). Machine: 2 CPU cores (Intel Xeon, AVX-512), "
             "no GPU, torch 2.13.0+cpu, float32.", ""]
    iteration_table(lines)
    precision_table(lines)
    acting_table(lines)
    memory_table(lines)
    scaling_table(lines)
    ablation_table(lines)
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args(argv)
    text = render()
    print(text)
    if args.write:
        sys.path.insert(0, str(RESULTS.parents[1]))
        from dreamer_sac.utils.atomic import atomic_write_text

        atomic_write_text(RESULTS / "README.md", text + "\n")


if __name__ == "__main__":
    main()
