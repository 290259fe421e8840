"""Iteration benchmark (issue 8): one Dreamer-SAC training iteration, against SheepRL's DreamerV3 update.

One iteration = ``DreamerSACAgent.update(replay)``: sample, world-model step, imagination from all
B*T posterior states, critic step, actor + alpha step (split with the package's phase timer, dreamer_sac.utils.timing). The
replay holds random rows (random pixels, vectors and actions; episodes of 200 rows), so the cost
is the real one and nothing is learned.

    # ours vs SheepRL 0.8.4 DreamerV3 at the issue's sizes (64x64, B 16 x T 32, H 5); makes .bench_env once
    python benchmarks/iteration.py --sheeprl --out benchmarks/results/iteration_64.json
    # the paper's size (84x84); SheepRL rejects 84x84, so ours only
    python benchmarks/iteration.py --image-size 84 --out benchmarks/results/iteration_84.json
    # scaling of the iteration with the horizon H and the batch size B
    python benchmarks/iteration.py --scaling --out benchmarks/results/scaling_64.json
    # float32 vs bf16 mixed precision (issue 15) at the cpu and the paper sizes, fresh processes A B A B
    python benchmarks/iteration.py --precision both --sizes cpu paper --fresh --out benchmarks/results/precision.json

Method: every side runs in its own long-lived worker process (ours in this interpreter's
environment, SheepRL in ``.bench_env``), built and warmed up once; the driver then asks them in
turn for ``--iters`` iterations per round, A B A B ... for ``--rounds`` rounds, so slow phases of
the machine hit both sides alike. Only one worker computes at a time. Reported: median and
min-max over all timed iterations, per side and per phase, and the ratios of the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_ENV = ROOT / ".bench_env"
SHEEPRL_VERSION = "0.8.4"
PHASES = ("sample", "world_model", "real_targets", "imagination", "critic", "actor")


# ----------------------------------------------------------------------------------------- helpers
def summary(xs):
    xs = sorted(float(x) for x in xs)
    return {"median": statistics.median(xs), "min": xs[0], "max": xs[-1], "n": len(xs)}


def fmt(s):
    return f"{s['median']:.3f} s ({s['min']:.3f}-{s['max']:.3f}, n={s['n']})"


def machine():
    import torch

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version()}


def load_average():
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def ensure_bench_env(python: str = sys.executable) -> Path:
    """Create ``.bench_env`` with sheeprl==0.8.4 beside the installed torch (never a dependency of
    the package). pip gets a constraints file pinning torch to this environment's version, so it
    cannot pull another (e.g. CUDA) build."""
    import torch

    py = BENCH_ENV / "bin" / "python"
    if py.exists():
        ok = subprocess.run([str(py), "-c", f"import sheeprl, torch; assert sheeprl.__version__ == '{SHEEPRL_VERSION}'"],
                            capture_output=True).returncode == 0
        if ok:
            return py
    print(f"[iteration] creating {BENCH_ENV} with sheeprl=={SHEEPRL_VERSION} (benchmark only) ...", flush=True)
    subprocess.run([python, "-m", "venv", str(BENCH_ENV)], check=True)
    torch_version = torch.__version__.split("+")[0]
    constraints = BENCH_ENV / "constraints.txt"
    constraints.write_text(f"torch=={torch_version}\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", f"sheeprl=={SHEEPRL_VERSION}", "-c", str(constraints)],
                   check=True)
    return py


# ----------------------------------------------------------------------------------------- our worker
def _rebuild_adam(opt, **kw):
    import torch

    g = opt.param_groups[0]
    assert len(opt.param_groups) == 1
    return torch.optim.Adam(g["params"], lr=g["lr"], eps=g["eps"], betas=g["betas"], **kw)


def _variant_adam(agent, **kw):
    wm, sac = agent.world_model, agent.sac
    wm.optimizer = _rebuild_adam(wm.optimizer, **kw)
    sac.actor_opt, sac.critic_opt, sac.alpha_opt = (_rebuild_adam(o, **kw) for o in (sac.actor_opt, sac.critic_opt, sac.alpha_opt))


def _variant_channels_last(agent, value):
    from dreamer_sac.world_model.networks import ImageDecoder, ImageEncoder

    ImageEncoder.channels_last = ImageDecoder.channels_last = value


def _variant_channels_last_weights(agent):
    import torch

    wm = agent.world_model
    for m in (wm.image_encoder, wm.image_decoder):
        m.to(memory_format=torch.channels_last)


def _variant_cat_critic(agent):
    import torch

    from dreamer_sac.agents.sac import TwinCritic

    def forward(self, feat, action):
        x = torch.cat([feat, action.to(feat.dtype)], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    TwinCritic.forward = forward


def _variant_compile(agent):
    import torch

    agent.world_model._loss = torch.compile(agent.world_model._loss)


def _variant_compile_convnets(agent):
    agent.world_model.image_encoder.compile()
    agent.world_model.image_decoder.compile()


# ideas measured against the current code: each function changes a freshly built agent (--variant / --ab)
VARIANTS = {
    "no_channels_last": lambda agent: _variant_channels_last(agent, False),  # NCHW inputs to the first convs
    "channels_last_weights": _variant_channels_last_weights,  # also channels-last conv weights
    "fused_adam": lambda agent: _variant_adam(agent, fused=True),
    "forloop_adam": lambda agent: _variant_adam(agent, fused=False, foreach=False),  # torch's CPU default
    "foreach_adam": lambda agent: _variant_adam(agent, foreach=True),
    "cat_critic": _variant_cat_critic,  # critic on concat(feat, action) also in the actor loss (no column split)
    "compile_wm": _variant_compile,  # torch.compile of the world-model loss
    "compile_convnets": _variant_compile_convnets,  # torch.compile of the image encoder and decoder only
}


def fill_replay(replay, rows: int, seed: int = 0, episode_len: int = 200):
    """Random rows in the replay layout (dreamer_sac/data.py): episodes of ``episode_len`` rows,
    the last one a final-observation row with zero action/rewards; every 3rd episode terminates."""
    import numpy as np

    rng = np.random.default_rng(seed)
    C, H, W = replay.image_shape
    t = np.arange(rows)
    pos = t % episode_len
    is_first = (pos == 0).astype(np.float32)
    is_last = (pos == episode_len - 1).astype(np.float32)
    episode = t // episode_len
    before_last = pos == episode_len - 2
    terminated = (before_last & (episode % 3 == 0)).astype(np.float32)
    truncated = (before_last & (episode % 3 != 0)).astype(np.float32)
    live = 1.0 - is_last
    replay.add_batch(
        image=rng.integers(0, 256, size=(rows, C, H, W), dtype=np.uint8),
        vector=rng.standard_normal((rows, replay.vector_dim), dtype=np.float32),
        action=(rng.uniform(-1, 1, size=(rows, replay.action_dim)).astype(np.float32) * live[:, None]),
        r_eff=rng.uniform(0, 1, rows).astype(np.float32) * live,
        r_lane=-rng.uniform(0, 1, rows).astype(np.float32) * live,
        r_term=(-40.0 * terminated).astype(np.float32),
        terminated=terminated, truncated=truncated, is_first=is_first, is_last=is_last,
    )


def build_ours(preset: str, sets, threads: int, seed: int = 0, variants=(), device: str = "cpu"):
    import torch

    from dreamer_sac.agents import make_agent
    from dreamer_sac.presets import resolve
    from dreamer_sac.replay import SequenceReplay
    from dreamer_sac.utils import timing

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    cfg = resolve("dreamer-sac", preset, list(sets), seed=seed, device=device)
    agent = make_agent(cfg, torch.device(device))
    for v in variants:
        VARIANTS[v](agent)
    env = cfg.env
    replay = SequenceReplay(3000, env.image_shape, env.vector_dim, env.action_dim, seed=seed)
    fill_replay(replay, 3000, seed)

    def step():
        timing.clear()
        t0 = time.perf_counter()
        m = agent.update(replay)
        total = time.perf_counter() - t0
        out = {"full": total}
        out.update(timing.pop())  # the agent's phases (dreamer_sac.utils.timing)
        out["rows_real"], out["rows_imagined"] = m["sac/real_rows"], m["sac/imagined_rows"]
        return out

    counts = {"world_model": sum(p.numel() for p in agent.world_model.parameters() if p.requires_grad),
              "sac": sum(p.numel() for p in agent.sac.parameters() if p.requires_grad)}
    counts["total"] = counts["world_model"] + counts["sac"]
    import dreamer_sac

    info = {"package": str(Path(dreamer_sac.__file__).parent), "device": device, "precision": agent.precision,
            "precision_requested": cfg.train.precision,
            "device_name": torch.cuda.get_device_name(0) if agent.device.type == "cuda" else "cpu", "preset": preset, "sets": list(sets), "threads": torch.get_num_threads(), "params": counts, "variants": list(variants),
            "image_shape": list(env.image_shape), "vector_dim": env.vector_dim, "batch": cfg.train.batch_size,
            "seq": cfg.train.seq_len, "horizon": cfg.dreamer_sac.horizon, "decoder_proj": cfg.world_model.decoder_proj}
    return agent, step, info


def serve(step, info, warmup: int):
    for _ in range(warmup):
        step()
    out = sys.stdout
    out.write(json.dumps({"ready": True, **info}) + "\n")
    out.flush()
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "run":
            runs = [step() for _ in range(int(cmd[1]))]
            out.write(json.dumps({"runs": runs}) + "\n")
            out.flush()


# ----------------------------------------------------------------------------------------- driver
class Worker:
    def __init__(self, name, cmd, env=None):
        self.name = name
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        self.info = self._read()

    def _read(self):
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise SystemExit(f"worker {self.name} exited ({self.proc.wait()})")
            line = line.strip()
            if line.startswith("{"):
                return json.loads(line)

    def run(self, n):
        self.proc.stdin.write(f"run {n}\n")
        self.proc.stdin.flush()
        return self._read()["runs"]

    def close(self):
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
        except OSError:
            pass
        self.proc.wait(timeout=60)


def worker_env(threads, root=ROOT):
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(threads)
    env["MKL_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def our_cmd(args, sets, variants=()):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--serve-ours", "--preset", args.preset,
           "--threads", str(args.threads), "--warmup", str(args.warmup)]
    for v in variants:
        cmd += ["--variant", v]
    cmd += ["--device", args.device]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def sheeprl_cmd(args, py):
    return [str(py), str(Path(__file__).resolve().parent / "sheeprl_update.py"), "--serve", "--threads", str(args.threads),
            "--image-size", str(args.sheeprl_image_size), "--batch", str(args.batch), "--seq", str(args.seq),
            "--horizon", str(args.sheeprl_horizon), "--warmup", str(args.warmup)] + (
                ["--keep-freed-memory"] if args.sheeprl_keep_freed_memory else [])


def alternate(specs, rounds, iters, fresh=False, pause=0.5):
    """A B A B ...: each round asks every side in turn for ``iters`` timed iterations.

    ``specs`` are (name, command, environment). By default every side is one long-lived worker
    (built and warmed up once). ``fresh``: each side's turn is a new process (built and warmed
    up again, then closed), so no two benchmark processes are alive at the same time.
    Returns (runs per side, load averages, info per side)."""
    runs = {name: [] for name, _, _ in specs}
    infos = {}
    loads = []
    workers = {} if fresh else {name: Worker(name, cmd, env) for name, cmd, env in specs}
    try:
        for r in range(rounds):
            for name, cmd, env in specs:
                w = Worker(name, cmd, env) if fresh else workers[name]
                infos[name] = w.info
                time.sleep(pause)  # let the other worker's threads go idle
                loads.append(load_average())
                got = w.run(iters)
                if fresh:
                    w.close()
                runs[name] += got
                print(f"[iteration] round {r + 1}/{rounds} {name}: " + ", ".join(f"{x['full']:.3f}" for x in got), flush=True)
    finally:
        for w in workers.values():
            w.close()
    return runs, loads, infos


def base_sets(args):
    sets = [f"env.image_size={args.image_size}", f"train.batch_size={args.batch}", f"train.seq_len={args.seq}",
            f"dreamer_sac.horizon={args.horizon}"]
    if args.precision != "both":
        sets.append(f"train.precision={args.precision}")
    if args.channels is not None:  # 3: an RGB-sized image as in SheepRL's anchor (no simulator is made here)
        sets.append("env.image_source=" + {3: "rgb", 5: "topdown"}[args.channels])
    return sets + list(args.set or [])


def our_side(xs, info, label: str) -> dict:
    """Summary of one side running our agent (ours or the A/B 'baseline'): full time, each phase,
    the actor-critic part and the SAC row counts; printed as one line."""
    side = {"info": info, "full": summary([x["full"] for x in xs])}
    for p in PHASES:
        if p in xs[0]:
            side[p] = summary([x[p] for x in xs])
    side["actor_critic"] = summary([x.get("real_targets", 0) + x.get("imagination", 0) + x["critic"] + x["actor"] for x in xs])
    side["rows"] = {"real": xs[0]["rows_real"], "imagined": xs[0]["rows_imagined"]}
    print(f"[iteration] {label} full {fmt(side['full'])}; " + ", ".join(f"{p} {side[p]['median']:.3f}" for p in PHASES if p in side))
    return side


def compare(args):
    if args.precision == "both":
        return compare_precision(args)
    sets = base_sets(args)
    specs = [("ours", our_cmd(args, sets, args.variant or []), worker_env(args.threads))]
    baseline = bool(args.baseline_root or args.ab or args.ab_env)
    if baseline:  # the same benchmark on another copy of the package or with an idea applied (before/after)
        env = worker_env(args.threads, args.baseline_root or ROOT)
        env.update(kv.split("=", 1) for kv in args.ab_env or [])
        specs.append(("baseline", our_cmd(args, sets, args.ab or []), env))
    if args.sheeprl:
        py = ensure_bench_env()
        specs.append(("sheeprl", sheeprl_cmd(args, py), worker_env(args.threads)))
    runs, loads, infos = alternate(specs, args.rounds, args.iters, fresh=args.fresh)
    result = {"what": "time of one training iteration (s)", "threads": args.threads, "machine": machine(),
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rounds": args.rounds, "iters": args.iters,
              "warmup": args.warmup, "fresh_processes": bool(args.fresh), "ab_env": args.ab_env or [],
              "load_average_1min": loads, "sides": {}}
    o = result["sides"]["ours"] = our_side(runs["ours"], infos["ours"], "ours    ")
    if baseline:
        b = result["sides"]["baseline"] = our_side(runs["baseline"], infos["baseline"], "baseline")
        result["ratios"] = {"ours_over_baseline_median": o["full"]["median"] / b["full"]["median"],
                            "ours_over_baseline_min": o["full"]["min"] / b["full"]["min"]}
        print(f"[iteration] ours / baseline {o['full']['median'] / b['full']['median']:.3f} (medians), "
              f"{o['full']['min'] / b['full']['min']:.3f} (minima)")
    if args.sheeprl:
        sh = runs["sheeprl"]
        s = {"info": infos["sheeprl"], **{k: summary([x[k] for x in sh]) for k in ("full", "world_model", "actor_critic")}}
        result["sides"]["sheeprl"] = s
        result.setdefault("ratios", {}).update({
            "ours_over_sheeprl_world_model": o["full"]["median"] / s["world_model"]["median"],
            "ours_over_sheeprl_full": o["full"]["median"] / s["full"]["median"],
            "ours_world_model_over_sheeprl_world_model": o["world_model"]["median"] / s["world_model"]["median"],
        })
        print(f"[iteration] sheeprl  full {fmt(s['full'])}; world_model {fmt(s['world_model'])}; "
              f"actor+critic {fmt(s['actor_critic'])}")
        print("[iteration] ratios " + ", ".join(f"{k} {v:.2f}" for k, v in result["ratios"].items()))
    return result


# sizes of the precision benchmark: (preset, image size, B, T); H = 5 in both
PRECISION_SIZES = {"cpu": ("cpu", 64, 16, 16), "paper": ("paper", 84, 16, 32)}
PRECISION_PHASES = ("world_model", "imagination", "critic", "actor", "full")


def compare_precision(args):
    """float32 against bf16 mixed precision (train.precision), the two sides alternating (A B A B,
    fresh processes with --fresh), at each of ``--sizes`` (default: the sizes of --preset/--image-size/
    --batch/--seq). Speedup = float32 median / bf16 median, per phase."""
    sizes = args.sizes or [None]
    result = {"what": "float32 vs bf16 mixed precision (torch.autocast), time of one Dreamer-SAC iteration (s) "
                      "and of its phases; speedup = fp32 median / bf16 median",
              "threads": args.threads, "machine": machine(), "device": args.device,
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rounds": args.rounds, "iters": args.iters,
              "warmup": args.warmup, "fresh_processes": bool(args.fresh), "sizes": {}}
    for size in sizes:
        a = argparse.Namespace(**vars(args))
        if size is not None:
            a.preset, a.image_size, a.batch, a.seq = PRECISION_SIZES[size]
        name = size or f"{a.preset}_{a.image_size}"
        sets = base_sets(a)
        specs = [(p, our_cmd(a, sets + [f"train.precision={p}"], args.variant or []), worker_env(args.threads))
                 for p in ("fp32", "bf16")]
        print(f"[iteration] precision: {name} sizes (preset {a.preset}, {a.image_size}x{a.image_size}, "
              f"B {a.batch} x T {a.seq}, H {a.horizon})", flush=True)
        runs, loads, infos = alternate(specs, args.rounds, args.iters, fresh=args.fresh)
        entry = {"preset": a.preset, "image_size": a.image_size, "batch": a.batch, "seq": a.seq, "horizon": a.horizon,
                 "load_average_1min": loads, "sides": {}}
        for p in ("fp32", "bf16"):
            entry["sides"][p] = our_side(runs[p], infos[p], f"{name} {p}")
            if infos[p].get("precision") != p:
                raise SystemExit(f"side {p} ran in {infos[p].get('precision')}")
        f32, b16 = entry["sides"]["fp32"], entry["sides"]["bf16"]
        entry["speedup"] = {ph: f32[ph]["median"] / b16[ph]["median"] for ph in PRECISION_PHASES + ("actor_critic",)
                            if ph in f32 and ph in b16}
        entry["median_s"] = {p: {ph: entry["sides"][p][ph]["median"] for ph in PRECISION_PHASES if ph in entry["sides"][p]}
                             for p in ("fp32", "bf16")}
        print(f"[iteration] {name} speedup fp32/bf16: " + ", ".join(f"{k} {v:.2f}x" for k, v in entry["speedup"].items()))
        result["sizes"][name] = entry
        result[f"world_model_speedup_{name}"] = entry["speedup"]["world_model"]
        result[f"iteration_speedup_{name}"] = entry["speedup"]["full"]
    return result


def scaling(args):
    """One worker; settings (H, B) asked for in turn each round (round-robin = alternation)."""
    import torch

    settings = [("H", h, args.batch) for h in args.horizons] + [("B", args.horizon, b) for b in args.batches if b != args.batch]
    agent, step, info = build_ours(args.preset, base_sets(args), args.threads, device=args.device)

    def setting_step(h, b):
        agent.cfg.horizon = h
        agent.batch_size = b
        return step()

    for h, b in {(h, b) for _, h, b in settings}:
        for _ in range(args.warmup):
            setting_step(h, b)
    runs = {(h, b): [] for _, h, b in settings}
    for r in range(args.rounds):
        for _, h, b in settings:
            if len(runs[(h, b)]) >= args.rounds * args.iters:
                continue
            for _ in range(args.iters):
                runs[(h, b)].append(setting_step(h, b))
        print(f"[scaling] round {r + 1}/{args.rounds} done", flush=True)
    rows = []
    base = runs[(args.horizon, args.batch)]
    base_t = statistics.median(x["full"] for x in base)
    for axis, h, b in settings:
        xs = runs[(h, b)]
        n_real, n_imag = xs[0]["rows_real"], xs[0]["rows_imagined"]
        row = {"axis": axis, "horizon": h, "batch": b, "rows_real": n_real, "rows_imagined": n_imag,
               "full": summary([x["full"] for x in xs])}
        for p in PHASES:
            if p in xs[0]:
                row[p] = summary([x[p] for x in xs])
        row["rel_time"] = row["full"]["median"] / base_t
        rows.append(row)
        print(f"[scaling] {axis} H={h:2d} B={b:3d} rows real {int(n_real):5d} imagined {int(n_imag):6d}: {fmt(row['full'])} "
              f"(x{row['rel_time']:.2f} of H={args.horizon}, B={args.batch})")
    return {"what": "scaling of one iteration with the horizon H and the batch size B", "threads": torch.get_num_threads(),
            "machine": machine(), "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "info": info,
            "rounds": args.rounds, "iters": args.iters, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", help="our preset (default paper: the paper's network sizes)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--channels", type=int, choices=(3, 5),
                    help="image channels of ours: 5 = the top-down image (default), 3 = RGB-sized as SheepRL's 64x64x3")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq", type=int, default=32)
    ap.add_argument("--horizon", type=int, default=5, help="our imagination horizon H")
    ap.add_argument("--sheeprl-horizon", type=int, default=15, help="SheepRL's horizon (DreamerV3: 15)")
    ap.add_argument("--sheeprl-image-size", type=int, default=64, help="SheepRL's image size (it rejects 84: powers of 2 only)")
    ap.add_argument("--sheeprl-keep-freed-memory", action="store_true",
                    help="give SheepRL the glibc malloc setting our agent applies on CPU (see keep_freed_memory)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="our device (cuda: the phase timer synchronises)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=2, help="timed iterations per worker per round")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--sheeprl", action="store_true", help="also time SheepRL's update (creates .bench_env if missing)")
    ap.add_argument("--fresh", action="store_true",
                    help="a new process for every turn, so no two benchmark processes are alive at once")
    ap.add_argument("--scaling", action="store_true", help="time over --horizons and --batches instead")
    ap.add_argument("--horizons", type=int, nargs="+", default=[0, 1, 5, 10, 20])
    ap.add_argument("--batches", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--set", action="append", help="extra override of our config (key=value)")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "auto", "both"),
                    help="our train.precision (default fp32, the issue-8 comparisons); both = fp32 and bf16 "
                         "alternating, with per-phase speedups (issue 15)")
    ap.add_argument("--sizes", nargs="+", choices=sorted(PRECISION_SIZES),
                    help="with --precision both: measure at these sizes (cpu = cpu preset, 64x64, B 16 x T 16; "
                         "paper = paper preset, 84x84, B 16 x T 32)")
    ap.add_argument("--baseline-root", type=Path, help="also time the package found in this directory (e.g. a "
                    "`git archive` of an older commit), alternating with ours")
    ap.add_argument("--out", type=Path, help="write the JSON here")
    ap.add_argument("--ab", action="append", choices=sorted(VARIANTS),
                    help="also time ours with this idea applied (the 'baseline' side), alternating")
    ap.add_argument("--ab-env", action="append", help="KEY=VALUE in the environment of the 'baseline' side")
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="apply this idea to ours")
    ap.add_argument("--serve-ours", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.serve_ours:
        _, step, info = build_ours(args.preset, args.set or [], args.threads, variants=args.variant or [],
                                   device=args.device)
        serve(step, info, args.warmup)
        return
    load = load_average()
    if load is not None and load > 0.5:
        print(f"[iteration] warning: 1-min load average is {load:.2f}; timings are only honest on an idle machine",
              flush=True)
    result = scaling(args) if args.scaling else compare(args)
    result["command"] = " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"[iteration] wrote {args.out}")


if __name__ == "__main__":
    main()
