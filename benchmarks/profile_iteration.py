"""Issue 43, deliverable 1: where one Dreamer-SAC training iteration spends its time and FLOPs on
this CPU, against the machine's measured fp32 peak.

    # the cpu preset, both cores, fp32 (the issue's profile)
    python benchmarks/profile_iteration.py --preset cpu --out benchmarks/results/profile_cpu.json
    # a smoke run (debug preset, 2 iterations; tests/test_profile_benchmark.py)
    python benchmarks/profile_iteration.py --quick --out /tmp/profile.json

One iteration is ``DreamerSACAgent.update(replay)`` on a replay of random rows, built as
``benchmarks/iteration.py`` builds it (``build_ours``). Nothing in the package is changed: the
script wraps methods of the built objects (module ``forward``s, ``rssm.observe``,
``world_model._loss``, each optimiser's ``step``, ``sac.polyak_update``), ``torch.Tensor.backward``
/ ``torch.autograd.grad`` and the package's phase timer ``dreamer_sac.utils.timing.phase``, each
wrapper opening a named *span*. A span's exclusive time (its wall time minus its child spans')
goes to one row of the table:

- ``sample``; ``wm.image_encoder``, ``wm.vector_encoder``, ``wm.rssm_observe`` (the posterior
  loop and the prior over all rows), ``wm.image_decoder``, ``wm.vector_decoder``,
  ``wm.reward_heads``, ``wm.cont_head``, ``wm.kl_loss_assembly`` (the rest of ``WorldModel._loss``:
  image scaling, KL, the loss terms, the metrics), ``wm.backward``, ``wm.optimizer_step``,
  ``wm.other`` (zero_grad, grad-norm clipping, the NaN guard, the metrics' host read);
- ``real_targets``, ``imagination`` (phases of the agent, not split further);
- ``critic.forward`` / ``.backward`` / ``.step`` / ``.other`` (loss, clip, guard);
  ``actor.forward`` (actor and critic on the actor's states) / ``.backward`` (``autograd.grad``) /
  ``.step`` / ``.other``; ``alpha`` (its backward and step); ``polyak``;
- ``update.other``: the rest of ``update`` (row assembly, the metrics' host reads).

The rows partition the iteration, so their shares (row median / sum of row medians) sum to 1.

Passes, in this order, on one agent:
1. timing: ``--warmup`` iterations, then ``--iters`` timed ones; per row the median over them.
2. FLOPs: one iteration under ``torch.utils.flop_counter.FlopCounterMode`` (forward and backward
   ops: mm, addmm, bmm, convolution and their backward; elementwise ops count 0), read at every
   span boundary; ``gflops`` = row GFLOP / row median seconds.
3. ops: ``--profile-iters`` iterations under ``torch.profiler`` (every span is also a
   ``record_function``): per row the number of top-level aten ops and ``op_fraction``, their summed
   self CPU time (the time inside torch's operators, dispatch included) over the row's wall time in
   the same profiled iterations. ``python_overhead`` = 1 - op_fraction of the whole iteration (the
   Python between the ops), in ms = that x the iteration median; not a row (it cuts across the rows). The world model's backward is split by module as well, by matching each
   backward node's sequence number to the forward op that created it.
4. peaks, both threads: the best of several 2048^3 fp32 matmuls, and each image-encoder conv and
   image-decoder transposed conv at the preset's shapes (B*T rows, channels-last as the package
   feeds them; forward, and forward+backward as in the update), GFLOP/s each; ``conv_shapes`` =
   their summed FLOPs over their summed best times (forward+backward).

Writes ``--out`` (JSON) and the same name with ``.md`` (a table). When the ``.md`` already has a
section ``## Speed-up candidates``, that section and what follows are kept (they are written by
hand from the profile). The load average (before/after) is recorded: on a shared machine shares
and FLOPs stay meaningful, absolute milliseconds do not.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
# this file is named like the stdlib's `profile` (which cProfile, imported by torch._dynamo, needs):
# keep the benchmarks folder behind the stdlib on the path, so `import iteration` still finds ours
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
sys.path.insert(0, str(ROOT))
sys.path.append(str(HERE))

# row names in table order
WM_MODULES = ("image_encoder", "vector_encoder", "rssm_observe", "image_decoder", "vector_decoder", "reward_heads",
              "cont_head")
ROWS = ("sample", *(f"wm.{m}" for m in WM_MODULES), "wm.kl_loss_assembly", "wm.backward", "wm.optimizer_step",
        "wm.other", "real_targets", "imagination", "critic.forward", "critic.backward", "critic.step", "critic.other",
        "actor.forward", "actor.backward", "actor.step", "actor.other", "alpha", "polyak", "update.other")
ROOT_SPAN = "iteration"
CANDIDATES_HEADER = "## Speed-up candidates"


def row_of(path) -> str:
    """The table row a span path (innermost span last, ``ROOT_SPAN`` first) belongs to."""
    p = tuple(path[1:])
    if not p:
        return "update.other"
    phase, sub = p[0], (p[1] if len(p) > 1 else None)
    if phase == "world_model":
        if sub == "forward":
            return f"wm.{p[2]}" if len(p) > 2 and p[2] in WM_MODULES else "wm.kl_loss_assembly"
        return {"backward": "wm.backward", "optimizer_step": "wm.optimizer_step"}.get(sub, "wm.other")
    if phase == "critic":
        return {"critic_fwd": "critic.forward", "backward": "critic.backward",
                "critic_opt_step": "critic.step"}.get(sub, "critic.other")
    if phase == "actor":
        return {"actor_fwd": "actor.forward", "critic_fwd": "actor.forward", "autograd_grad": "actor.backward",
                "actor_opt_step": "actor.step", "backward": "alpha", "alpha_opt_step": "alpha",
                "polyak": "polyak"}.get(sub, "actor.other")
    return phase  # sample, real_targets, imagination (and any phase the package adds later)


# ----------------------------------------------------------------------------------------- spans
class Recorder:
    """Nested named spans: inclusive wall time (and FLOPs, when a FlopCounterMode is attached) per
    span path, accumulated until :meth:`pop`."""

    def __init__(self):
        self.stack = []
        self.time = defaultdict(float)
        self.flops = defaultdict(float)
        self.flop_mode = None  # a FlopCounterMode to read at the boundaries
        self.record_functions = False  # also open a torch.profiler record_function per span

    def _flops(self):
        return self.flop_mode.get_total_flops() if self.flop_mode is not None else 0

    @contextlib.contextmanager
    def span(self, name):
        import torch

        self.stack.append(name)
        path = tuple(self.stack)
        rf = torch.profiler.record_function("span:" + "/".join(path)) if self.record_functions else None
        if rf is not None:
            rf.__enter__()
        f0, t0 = self._flops(), time.perf_counter()
        try:
            yield
        finally:
            self.time[path] += time.perf_counter() - t0
            self.flops[path] += self._flops() - f0
            if rf is not None:
                rf.__exit__(None, None, None)
            self.stack.pop()

    def pop(self):
        out = (dict(self.time), dict(self.flops))
        self.time.clear()
        self.flops.clear()
        return out


def exclusive(inclusive):
    """Per span path: its inclusive value minus its direct children's."""
    out = dict(inclusive)
    for path, v in inclusive.items():
        if len(path) > 1 and path[:-1] in out:
            out[path[:-1]] -= v
    return out


def by_row(inclusive):
    rows = dict.fromkeys(ROWS, 0.0)
    for path, v in exclusive(inclusive).items():
        rows[row_of(path)] = rows.get(row_of(path), 0.0) + v
    return rows


def _wrap_callable(rec, fn, name):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with rec.span(name):
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def instrumented(agent, rec):
    """Wrap the agent's parts (instance attributes: the package's classes are untouched), the phase
    timer and the two backward entry points of torch; undone on exit."""
    import torch

    from dreamer_sac.utils import timing

    wm, sac = agent.world_model, agent.sac
    undo = []

    def patch(obj, attr, new):
        d = vars(obj)  # an instance's, a class's or a module's own attributes
        undo.append((obj, attr, attr in d, d.get(attr)))
        setattr(obj, attr, new)

    def wrap(obj, attr, name):
        patch(obj, attr, _wrap_callable(rec, getattr(obj, attr), name))

    orig_phase = timing.phase

    @contextlib.contextmanager
    def phase(name):
        with orig_phase(name), rec.span(name):
            yield

    patch(timing, "phase", phase)
    patch(torch.Tensor, "backward", _wrap_callable(rec, torch.Tensor.backward, "backward"))
    patch(torch.autograd, "grad", _wrap_callable(rec, torch.autograd.grad, "autograd_grad"))
    for name in ("image_encoder", "vector_encoder", "image_decoder", "vector_decoder", "cont_head"):
        wrap(getattr(wm, name), "forward", name)
    for part in wm.reward_parts:
        wrap(getattr(wm, f"{part.name}_head"), "forward", "reward_heads")
    wrap(wm.rssm, "observe", "rssm_observe")
    wrap(wm, "_loss", "forward")
    wrap(wm.optimizer, "step", "optimizer_step")
    wrap(sac.critic, "forward", "critic_fwd")
    wrap(sac.critic_target, "forward", "critic_target_fwd")
    wrap(sac.actor, "forward", "actor_fwd")
    for opt in ("critic_opt", "actor_opt", "alpha_opt"):
        wrap(getattr(sac, opt), "step", f"{opt}_step")
    wrap(sac, "polyak_update", "polyak")
    try:
        yield
    finally:
        for obj, attr, had, old in reversed(undo):
            if had:
                setattr(obj, attr, old)
            else:
                delattr(obj, attr)


# ----------------------------------------------------------------------------------------- passes
def timed_pass(step, rec, warmup, iters):
    for _ in range(warmup):
        with rec.span(ROOT_SPAN):
            step()
        rec.pop()
    per_iter = []
    for _ in range(iters):
        with rec.span(ROOT_SPAN):
            step()
        t, _ = rec.pop()
        per_iter.append((t[(ROOT_SPAN,)], by_row(t)))
    return per_iter


def flop_pass(step, rec):
    from torch.utils.flop_counter import FlopCounterMode

    mode = FlopCounterMode(display=False, depth=None)
    rec.flop_mode = mode
    try:
        with mode:
            with rec.span(ROOT_SPAN):
                step()
    finally:
        rec.flop_mode = None
    _, f = rec.pop()
    by_op = defaultdict(int)
    for op, n in mode.get_flop_counts().get("Global", {}).items():
        by_op[str(op)] += int(n)
    return by_row(f), f[(ROOT_SPAN,)], dict(by_op)


def _is_aten(e):
    return e.name.startswith("aten::")


def profiler_pass(step, rec, iters):
    """Per row (median over the profiled iterations): top-level aten op count and summed aten self
    CPU ms; the world model's backward by module; the op time of a whole iteration."""
    from torch.profiler import ProfilerActivity, profile

    rec.record_functions = True
    walls = []  # per profiled iteration: (its wall, its rows' wall), seconds
    try:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(iters):
                with rec.span(ROOT_SPAN):
                    step()
                t, _ = rec.pop()
                walls.append((t[(ROOT_SPAN,)], by_row(t)))
    finally:
        rec.record_functions = False
    events = prof.events()

    def span_of(e):
        """(innermost span path, whether an aten op lies between e and it)."""
        nested, p = False, e.cpu_parent
        while p is not None:
            if p.name.startswith("span:"):
                return tuple(p.name[5:].split("/")), nested
            nested = nested or _is_aten(p)
            p = p.cpu_parent
        return None, nested

    iter_spans = sorted((e for e in events if e.name == "span:" + ROOT_SPAN), key=lambda e: e.time_range.start)
    n_iter = max(len(iter_spans), 1)

    def iteration_index(e):
        for i, s in enumerate(iter_spans):
            if s.time_range.start <= e.time_range.start <= s.time_range.end:
                return i
        return 0

    ops = [defaultdict(int) for _ in range(n_iter)]
    op_us = [defaultdict(float) for _ in range(n_iter)]
    seq_module = {}
    backward_nodes = []
    for e in events:
        if _is_aten(e):
            path, nested = span_of(e)
            if path is None:
                continue
            i = iteration_index(e)
            row = row_of(path)
            op_us[i][row] += e.self_cpu_time_total
            if not nested:
                ops[i][row] += 1
            if e.sequence_nr is not None and e.sequence_nr >= 0 and len(path) >= 3 \
                    and path[1] == "world_model" and path[2] == "forward":
                seq_module[(i, e.sequence_nr)] = path[3] if len(path) > 3 and path[3] in WM_MODULES else \
                    "kl_loss_assembly"
        elif e.name.startswith("autograd::engine::evaluate_function:"):
            path, _ = span_of(e)
            if path is not None and path[1:] == ("world_model", "backward"):
                backward_nodes.append((iteration_index(e), e))
    bw = [defaultdict(float) for _ in range(n_iter)]
    for i, e in backward_nodes:
        kind = "accumulate_grad" if "AccumulateGrad" in e.name else "unattributed"
        bw[i][seq_module.get((i, e.sequence_nr), kind)] += e.cpu_time_total
    med = lambda xs: statistics.median(xs) if xs else 0.0  # noqa: E731
    # the op time as a fraction of the same (profiled) iterations' wall time: under a profiler both
    # are inflated, and on a shared machine iterations of two passes are not comparable
    n = min(len(walls), n_iter)
    rows = {}
    for r in ROWS:
        wall = sum(w[1][r] for w in walls[:n]) * 1e6
        op = sum(u.get(r, 0.0) for u in op_us[:n])
        rows[r] = {"ops": med([o.get(r, 0) for o in ops]), "op_fraction": min(op / wall, 1.0) if wall > 0 else None}
    modules = sorted({m for b in bw for m in b})
    bw_total = sum(sum(b.values()) for b in bw)
    backward_by_module = {m: sum(b.get(m, 0.0) for b in bw) / bw_total if bw_total else 0.0 for m in modules}
    iteration_op_fraction = sum(sum(u.values()) for u in op_us[:n]) / (sum(w[0] for w in walls[:n]) * 1e6)
    top = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30)
    return rows, backward_by_module, iteration_op_fraction, top


# ----------------------------------------------------------------------------------------- peaks
def _best(fn, reps, warmup=2):
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _count_flops(fn):
    from torch.utils.flop_counter import FlopCounterMode

    mode = FlopCounterMode(display=False)
    with mode:
        fn()
    return mode.get_total_flops()


def peaks(agent, rows, quick=False):
    """Measured fp32 GFLOP/s of a large matmul and of the preset's own conv layers."""
    import copy

    import torch
    from torch import nn

    n = 512 if quick else 2048
    reps = 2 if quick else 6
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = _best(lambda: torch.mm(a, b), reps)
    out = {"matmul": {"n": n, "best_s": t, "gflops": 2 * n ** 3 / t / 1e9, "reps": reps}}
    wm = agent.world_model
    enc, dec = wm.image_encoder, wm.image_decoder
    layers = []
    conv_i = 0
    for m in enc.convs:
        if isinstance(m, nn.Conv2d):
            (h, w), c = enc.sizes[conv_i], enc.channels[conv_i]
            layers.append((f"encoder.conv{conv_i}", m, (rows, c, h, w), conv_i > 0, enc.channels_last))
            conv_i += 1
    sizes = list(enc.sizes)[::-1]
    dec_i = 0
    for m in dec.deconvs:
        if isinstance(m, nn.ConvTranspose2d):
            h, w = sizes[dec_i]
            layers.append((f"decoder.deconv{dec_i}", m, (rows, m.in_channels, h, w), True, dec.channels_last))
            dec_i += 1
    results = {}
    tot_flops = tot_time = tot_fwd_flops = tot_fwd_time = 0.0
    for name, mod, shape, input_grad, cl in layers:
        mod = copy.deepcopy(mod)
        x = torch.randn(*shape)
        if cl:
            x = x.contiguous(memory_format=torch.channels_last)
        x.requires_grad_(input_grad)

        def fwd():
            with torch.no_grad():
                mod(x)

        def fwd_bwd():
            mod.zero_grad(set_to_none=True)
            x.grad = None
            y = mod(x)
            y.backward(torch.ones_like(y))

        f_fwd, f_all = _count_flops(fwd), _count_flops(fwd_bwd)
        t_fwd, t_all = _best(fwd, reps), _best(fwd_bwd, reps)
        results[name] = {"input": list(shape), "out_channels": mod.out_channels, "kernel": list(mod.kernel_size),
                         "stride": list(mod.stride), "transposed": isinstance(mod, nn.ConvTranspose2d),
                         "input_grad": input_grad, "channels_last": cl,
                         "forward": {"gflop": f_fwd / 1e9, "ms": t_fwd * 1e3, "gflops": f_fwd / t_fwd / 1e9},
                         "forward_backward": {"gflop": f_all / 1e9, "ms": t_all * 1e3, "gflops": f_all / t_all / 1e9}}
        tot_flops += f_all
        tot_time += t_all
        tot_fwd_flops += f_fwd
        tot_fwd_time += t_fwd
    out["conv_layers"] = results
    out["conv_shapes"] = {"gflops": tot_flops / tot_time / 1e9 if tot_time else None,
                          "forward_gflops": tot_fwd_flops / tot_fwd_time / 1e9 if tot_fwd_time else None,
                          "gflop": tot_flops / 1e9, "best_ms": tot_time * 1e3,
                          "definition": "sum of the layers' forward+backward FLOPs / sum of their best times"}
    return out


# ----------------------------------------------------------------------------------------- report
def load_snapshot():
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    try:
        top = subprocess.run(["top", "-bn1"], capture_output=True, text=True, timeout=10).stdout.splitlines()[:15]
    except (OSError, subprocess.SubprocessError):
        top = None
    return {"loadavg_1_5_15": load, "top": top}


def sizes_of(agent, cfg_info):
    wm = agent.world_model
    c = wm.cfg
    return {"image_shape": cfg_info["image_shape"], "vector_dim": cfg_info["vector_dim"],
            "action_dim": wm.action_dim, "batch": cfg_info["batch"], "seq": cfg_info["seq"],
            "rows": cfg_info["batch"] * cfg_info["seq"], "horizon": cfg_info["horizon"],
            "cnn_depth": c.cnn_depth, "mlp_units": c.mlp_units, "mlp_layers": c.mlp_layers, "deter": c.deter,
            "stoch": c.stoch, "classes": c.classes, "hidden": c.hidden, "decoder_proj": c.decoder_proj,
            "feature_dim": c.feature_dim, "params": cfg_info["params"]}


def _num(x, fmt):
    return "" if x is None else format(x, fmt)


def markdown(res):
    s = res["sizes"]
    la = res["load"]
    lines = [f"# Profile of one Dreamer-SAC iteration, `{res['preset']}` preset, fp32, {res['threads']} threads",
             "",
             f"`{res['command']}`",
             "",
             f"Machine: {res['machine']}. Sizes: image {'x'.join(map(str, s['image_shape']))}, "
             f"B {s['batch']} x T {s['seq']} = {s['rows']} rows, H {s['horizon']}, cnn_depth {s['cnn_depth']}, "
             f"mlp_units {s['mlp_units']}, deter {s['deter']}, latent {s['stoch']}x{s['classes']}. "
             f"Medians of {res['iters']} iterations after {res['warmup']} warm-up; FLOPs from one iteration "
             f"under FlopCounterMode; ops from {res['profile_iters']} under torch.profiler.",
             "",
             f"**Load**: 1-min load average {_num((la['before']['loadavg_1_5_15'] or [None])[0], '.2f')} before, "
             f"{_num((la['after']['loadavg_1_5_15'] or [None])[0], '.2f')} after, on {os.cpu_count()} cores. "
             "Shares and FLOPs are what to read; the ms vary from run to run (on a shared 2-core VM one "
             "iteration's time varied by up to 1.6x within one run), so compare ms only side by side.",
             "",
             "| phase | ms | share | GFLOP | GFLOP/s | aten ops | in ops |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in res["phases"].items():
        lines.append(f"| {name} | {r['ms']:.2f} | {r['share']:.3f} | {r['gflop']:.3f} | "
                     f"{_num(r['gflops'], '.1f')} | {r['ops']:.0f} | {_num(r['op_fraction'], '.0%')} |")
    it = res["iteration"]
    lines.append(f"| **iteration** | **{it['ms']:.1f}** | 1 | **{it['gflop']:.2f}** | **{it['gflops']:.1f}** | "
                 f"{it['ops']:.0f} | {it['op_fraction']:.0%} |")
    po = res["python_overhead"]
    wm = res["world_model"]
    pk = res["peaks"]
    lines += ["",
              "*aten ops*: top-level torch operators per iteration (profiler); *in ops*: the share of the "
              "phase's wall time spent inside them (aten self CPU time under the profiler); the rest is Python.",
              "",
              f"Python overhead (1 - in ops, whole iteration): {po['share']:.1%} of the iteration, "
              f"~{po['ms']:.0f} ms.",
              "",
              f"World-model update: {wm['ms']:.1f} ms, {wm['gflop']:.2f} GFLOP, {wm['gflops']:.1f} GFLOP/s = "
              f"**{wm['share_of_matmul_peak']:.1%} of the matmul peak** and "
              f"**{wm['share_of_conv_shape_peak']:.1%} of the conv-shape peak**. Its backward by module "
              "(profiler, autograd nodes matched to their forward ops; share of the backward, ~ms): "
              + ", ".join(f"{k} {v['share']:.0%} ({v['ms']:.1f})" for k, v in
                          sorted(res["wm_backward_by_module"].items(), key=lambda kv: -kv[1]["share"])) + ".",
              "",
              f"Peaks (fp32, {res['threads']} threads, best of {pk['matmul']['reps']}): matmul "
              f"{pk['matmul']['n']}^3 **{pk['matmul']['gflops']:.1f} GFLOP/s**; the preset's conv layers "
              f"(fwd+bwd summed) **{pk['conv_shapes']['gflops']:.1f} GFLOP/s** (forward only "
              f"{pk['conv_shapes']['forward_gflops']:.1f}).",
              "",
              "| layer | input (N,C,H,W) | out C | fwd GFLOP | fwd GFLOP/s | fwd+bwd GFLOP | fwd+bwd GFLOP/s |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for name, L in pk["conv_layers"].items():
        lines.append(f"| {name} | {'x'.join(map(str, L['input']))} | {L['out_channels']} | "
                     f"{L['forward']['gflop']:.3f} | {L['forward']['gflops']:.1f} | "
                     f"{L['forward_backward']['gflop']:.3f} | {L['forward_backward']['gflops']:.1f} |")
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, text: str):
    keep = ""
    if path.exists():
        old = path.read_text()
        i = old.find(CANDIDATES_HEADER)
        if i >= 0:
            keep = "\n" + old[i:]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + keep)


# ----------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--profile-iters", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=HERE / "results" / "profile_cpu.json")
    p.add_argument("--quick", action="store_true", help="debug preset, 2 iterations, small peaks (for a test)")
    args = p.parse_args(argv)
    if args.quick:
        args.preset, args.iters, args.warmup, args.profile_iters = "debug", 2, 1, 1
    for name in ("iters", "threads", "profile_iters"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")

    import torch

    from dreamer_sac.utils.machine import machine_description
    from iteration import build_ours

    load_before = load_snapshot()
    agent, step, info, _replay = build_ours(args.preset, args.set, args.threads, seed=args.seed)
    torch.set_num_threads(args.threads)
    rec = Recorder()
    with instrumented(agent, rec):
        per_iter = timed_pass(step, rec, args.warmup, args.iters)
        flops, iter_flops, flops_by_op = flop_pass(step, rec)
        prof_rows, bw_modules, iter_op_fraction, top_ops = profiler_pass(step, rec, args.profile_iters)
    sizes = sizes_of(agent, info)
    peak = peaks(agent, sizes["rows"], quick=args.quick)
    load_after = load_snapshot()

    med = {r: statistics.median(x[1][r] for x in per_iter) * 1e3 for r in ROWS}
    total = sum(med.values())
    phases = {}
    for r in ROWS:
        g = flops[r] / 1e9
        phases[r] = {"ms": med[r], "share": med[r] / total if total else 0.0, "gflop": g,
                     "gflops": g / (med[r] / 1e3) if med[r] > 0 and g > 0 else None,
                     "ops": prof_rows[r]["ops"], "op_fraction": prof_rows[r]["op_fraction"]}
    iter_ms = statistics.median(x[0] for x in per_iter) * 1e3
    wm_rows = [r for r in ROWS if r.startswith("wm.")]
    wm_ms = statistics.median(sum(x[1][r] for r in wm_rows) for x in per_iter) * 1e3
    wm_gflop = sum(flops[r] for r in wm_rows) / 1e9
    wm_gflops = wm_gflop / (wm_ms / 1e3)
    res = {
        "command": "python benchmarks/profile_iteration.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": machine_description(), "torch": torch.__version__, "threads": torch.get_num_threads(),
        "preset": args.preset, "sets": list(args.set), "precision": info["precision"],
        "iters": args.iters, "warmup": args.warmup, "profile_iters": args.profile_iters,
        "load": {"before": load_before, "after": load_after},
        "sizes": sizes,
        "phases": phases,
        "iteration": {"ms": iter_ms, "sum_of_phase_medians_ms": total, "gflop": iter_flops / 1e9,
                      "gflops": iter_flops / 1e9 / (iter_ms / 1e3),
                      "ops": sum(v["ops"] for v in prof_rows.values()), "op_fraction": iter_op_fraction,
                      "per_iteration_ms": [x[0] * 1e3 for x in per_iter]},
        "python_overhead": {"ms": (1.0 - iter_op_fraction) * iter_ms, "share": 1.0 - iter_op_fraction,
                            "definition": "1 - (summed aten self CPU time / wall time) of the profiled iterations "
                                          "(the time between torch's operators: Python, module calls, autograd "
                                          "engine bookkeeping); ms = share x iteration median"},
        "world_model": {"ms": wm_ms, "gflop": wm_gflop, "gflops": wm_gflops,
                        "share_of_matmul_peak": wm_gflops / peak["matmul"]["gflops"],
                        "share_of_conv_shape_peak": (wm_gflops / peak["conv_shapes"]["gflops"]
                                                     if peak["conv_shapes"]["gflops"] else None)},
        "wm_backward_by_module": {m: {"share": v, "ms": v * phases["wm.backward"]["ms"]}
                                  for m, v in bw_modules.items()},
        "flops_by_op_gflop": {k: v / 1e9 for k, v in sorted(flops_by_op.items())},
        "peaks": peak,
        "top_ops": top_ops.splitlines(),
    }
    out = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    write_markdown(out.with_suffix(".md"), markdown(res))
    print(markdown(res))
    print(top_ops)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
