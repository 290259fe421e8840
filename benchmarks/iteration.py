"""Iteration benchmark (issue 8): one Dreamer-SAC training iteration, against SheepRL's DreamerV3 update.

One iteration = ``DreamerSACAgent.update(replay)``: sample, world-model step, imagination from all
B*T posterior states, critic step, actor + alpha step (split with the package's phase timer, dreamer_sac.utils.timing). The
replay holds random rows (random pixels, vectors and actions; episodes of 200 rows), so the cost
is the real one and nothing is learned.

    # ours vs SheepRL 0.8.4 DreamerV3 at the issue's sizes (64x64, B 16 x T 32, H 5); makes .bench_env once
    python benchmarks/iteration.py --sheeprl --out benchmarks/results/iteration_64.json
    # the paper's size (84x84); SheepRL rejects 84x84, so ours only
    python benchmarks/iteration.py --image-size 84 --out benchmarks/results/iteration_84.json
    # the DreamerV3 baseline's iteration against Dreamer-SAC's on one world model, at the reproduction's
    # cpu task (48x48, B 16 x T 16; the baseline side runs its own actor-critic, H 15)
    python benchmarks/iteration.py --preset cpu --image-size 48 --seq 16 --ab-algo dreamerv3
        --out benchmarks/results/iteration_dreamerv3_cpu.json                                        # (one line)
    # two trained runs, each with its own config, newest checkpoint and saved replay (e.g. the horizons
    # an adaptive run has learned to use, against a fixed-horizon run), alternating
    python benchmarks/iteration.py --threads 2 --run RUN_A --ab-run RUN_B --out iteration_runs.json
    # scaling of the iteration with the horizon H and the batch size B
    python benchmarks/iteration.py --scaling --out benchmarks/results/scaling_64.json
    # float32 vs bf16 mixed precision (issue 15) at the cpu and the paper sizes, fresh processes A B A B
    python benchmarks/iteration.py --precision both --sizes cpu paper --fresh --out benchmarks/results/precision.json
    # ... and ours vs SheepRL in both precisions: SheepRL's 32-true and bf16-mixed sides join our fp32
    # and bf16 ones (A B C D A B C D) at the size 'sheeprl' (paper networks at 64x64x3, B 16 x T 32;
    # added to --sizes if missing); writes ratio_world_model_best / _equal_fp32 / _equal_bf16
    python benchmarks/iteration.py --precision both --sizes cpu paper sheeprl --fresh
        --sheeprl --sheeprl-precision 32-true bf16-mixed --out benchmarks/results/precision.json   # (one line)

SheepRL sides: ``--sheeprl-precision 32-true bf16-mixed`` (Lightning Fabric's ``fabric.precision``;
default 32-true alone, named ``sheeprl`` as in issue 8; with several, or with ``--precision both``,
the sides are ``sheeprl_fp32`` / ``sheeprl_bf16``), ``--sheeprl-set KEY=VALUE`` for any other Hydra
override of SheepRL (e.g. ``algo.compile.enabled=True``). SheepRL rejects 84x84 (powers of 2 only),
so it runs at ``--sheeprl-image-size`` (64) with 3 channels and the B, T of the size it joins; with
``--precision both`` that is the size ``sheeprl`` (or the default size when ``--sizes`` is not
given). A SheepRL side that fails to build or run (e.g. a precision it cannot do on this device) is
kept in the JSON as ``{"error": <its stderr tail>}`` and the run goes on; its ratios are null.

Method: every side runs in its own long-lived worker process (ours in this interpreter's
environment, SheepRL in ``.bench_env``), built and warmed up once; the driver then asks them in
turn for ``--iters`` iterations per round, A B A B ... for ``--rounds`` rounds, so slow phases of
the machine hit both sides alike. Only one worker computes at a time. Reported: median and
min-max over all timed iterations, per side and per phase, and the ratios of the medians.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH_ENV = ROOT / ".bench_env"
SHEEPRL_VERSION = "0.8.4"
PHASES = ("sample", "world_model", "real_targets", "imagination", "critic", "actor")
# SheepRL's Lightning Fabric precisions (sheeprl_update.py --precision) and the names of their sides
SHEEPRL_SIDES = {"32-true": "sheeprl_fp32", "bf16-mixed": "sheeprl_bf16"}


# ----------------------------------------------------------------------------------------- helpers
def summary(xs):
    xs = sorted(float(x) for x in xs)
    return {"median": statistics.median(xs), "min": xs[0], "max": xs[-1], "n": len(xs)}


def fmt(s):
    return f"{s['median']:.3f} s ({s['min']:.3f}-{s['max']:.3f}, n={s['n']})"


def machine():
    import torch

    from dreamer_sac.utils.machine import machine_description

    return {"description": machine_description(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version()}


def load_average():
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _bench_env_ok(py: Path) -> bool:
    """.bench_env has sheeprl==SHEEPRL_VERSION and imports *this* environment's torch (same version, same files)."""
    import torch

    check = (f"import os, sheeprl, torch; assert sheeprl.__version__ == '{SHEEPRL_VERSION}', sheeprl.__version__; "
             f"assert torch.__version__ == '{torch.__version__}', torch.__version__; "
             f"assert os.path.realpath(torch.__file__) == {os.path.realpath(torch.__file__)!r}, torch.__file__")
    return subprocess.run([str(py), "-c", check], capture_output=True).returncode == 0


def ensure_bench_env(python: str = sys.executable) -> Path:
    """Create ``.bench_env`` with sheeprl==0.8.4 beside the installed torch (never a dependency of
    the package) and return its python.

    The installed torch is reused, not reinstalled: a ``.pth`` file puts the site-packages that hold
    this environment's torch on ``.bench_env``'s path (after its own site-packages, so what pip
    installs there wins), and pip gets a constraints file pinning torch (and numpy) to the exact
    installed versions, local label included (``2.13.0+cpu``). pip then sees torch as already
    installed and can neither pull another build (a bare ``torch==2.13.0`` from PyPI is the CUDA
    wheel) nor touch this environment: packages that need another version than the ones found
    there are installed into ``.bench_env`` only."""
    import numpy
    import torch

    py = BENCH_ENV / "bin" / "python"
    if py.exists() and _bench_env_ok(py):
        return py
    print(f"[iteration] creating {BENCH_ENV} with sheeprl=={SHEEPRL_VERSION} (benchmark only), reusing torch "
          f"{torch.__version__} ...", flush=True)
    subprocess.run([python, "-m", "venv", "--clear", str(BENCH_ENV)], check=True)
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    torch_site = Path(torch.__file__).resolve().parents[1]
    (Path(site) / "_dreamer_sac_base_site.pth").write_text(f"{torch_site}\n")
    constraints = BENCH_ENV / "constraints.txt"
    constraints.write_text(f"torch=={torch.__version__}\nnumpy=={numpy.__version__}\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", f"sheeprl=={SHEEPRL_VERSION}", "-c", str(constraints)],
                   check=True)
    if not _bench_env_ok(py):
        raise SystemExit(f"{BENCH_ENV}: sheeprl=={SHEEPRL_VERSION} or the reused torch {torch.__version__} "
                         f"({torch_site}) does not import there")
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


def _variant_fp32_channel_norm(agent):
    """The image nets' channel LayerNorms in float32 under bf16 autocast (input cast up, output cast
    back to the input's dtype), against torch's bf16 layer_norm kernel (slower than float32 at 16-32
    channels in a profile of the cpu sizes, docs/performance.md)."""
    import torch
    import torch.nn.functional as F

    from dreamer_sac.world_model.networks import ChannelLayerNorm

    def forward(self, x):
        y = x.permute(0, 2, 3, 1)
        with torch.autocast(device_type=y.device.type, enabled=False):
            out = F.layer_norm(y.float(), self.norm.normalized_shape, self.norm.weight, self.norm.bias, self.norm.eps)
        return out.to(x.dtype).permute(0, 3, 1, 2)

    ChannelLayerNorm.forward = forward


def _variant_norm_options(agent, **kw):
    """world_model.norm_precision / compile_channel_norm on a built agent (networks.set_norm_options),
    the one not given as configured: norm_precision='autocast' is torch's bf16 layer_norm (the code
    before 2026-12-17), compiled=True the compiled channel norms."""
    from dreamer_sac.world_model.networks import set_norm_options

    wm = agent.world_model
    set_norm_options(wm, kw.get("norm_precision", wm.cfg.norm_precision),
                     compiled=kw.get("compiled", wm.cfg.compile_channel_norm))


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
    "fp32_channel_norm": _variant_fp32_channel_norm,  # channel LayerNorms of the image nets in float32 under bf16
    "norm_autocast": lambda agent: _variant_norm_options(agent, norm_precision="autocast"),  # torch's bf16 layer_norm (before 2026-12-17)
    "compiled_channel_norm": lambda agent: _variant_norm_options(agent, compiled=True),  # compiled channel norms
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


def build_ours(preset: str, sets, threads: int, seed: int = 0, variants=(), device: str = "cpu",
               algo: str = "dreamer-sac", run=None):
    """(agent, step, info, replay): ``algo`` (Dreamer-SAC, or the DreamerV3 baseline on the same world
    model) at ``preset`` + ``sets``, one timed iteration ``step()`` on ``replay`` (3,000 random rows,
    :func:`fill_replay`), and the JSON-able ``info``.

    ``run``: a trained run's directory instead (its config, newest checkpoint and saved replay;
    ``preset``, ``sets`` and ``algo`` are then the run's own): the iteration as that run trains,
    e.g. with the horizons an adaptive run has learned to use. Its Adam moments are not in the
    checkpoint, so the warm-up iterations rebuild them before anything is timed."""
    import torch

    from dreamer_sac.agents import make_agent
    from dreamer_sac.presets import resolve
    from dreamer_sac.replay import SequenceReplay
    from dreamer_sac.utils import timing

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    if run is not None:
        from dreamer_sac.experiments.bias import load_replay
        from dreamer_sac.training.run import load_agent

        cfg, agent, trained_step, run_dir = load_agent(run, device=device)
        agent.train()
        algo, preset, sets = cfg.algo, cfg.preset, []
        replay = load_replay(run_dir)
    else:
        cfg = resolve(algo, preset, list(sets), seed=seed, device=device)
        agent = make_agent(cfg, torch.device(device))
        replay = SequenceReplay(3000, cfg.env.image_shape, cfg.env.vector_dim, cfg.env.action_dim, seed=seed)
        fill_replay(replay, 3000, seed)
    for v in variants:
        VARIANTS[v](agent)
    env = cfg.env
    horizon = cfg.dreamer_sac.horizon if algo == "dreamer-sac" else cfg.dreamerv3.horizon

    def step():
        timing.clear()
        t0 = time.perf_counter()
        m = agent.update(replay)
        total = time.perf_counter() - t0
        out = {"full": total}
        out.update(timing.pop())  # the agent's phases (dreamer_sac.utils.timing)
        if algo == "dreamer-sac":
            out["rows_real"], out["rows_imagined"] = m["sac/real_rows"], m["sac/imagined_rows"]
        else:  # DreamerV3: imagination only, H rows from each of the B*T starts
            out["rows_real"], out["rows_imagined"] = 0.0, float(horizon * cfg.train.batch_size * cfg.train.seq_len)
        return out

    wm_params = {id(p) for p in agent.world_model.parameters()}
    counts = {"world_model": sum(p.numel() for p in agent.world_model.parameters() if p.requires_grad),
              "actor_critic": sum(p.numel() for p in agent.parameters() if p.requires_grad and id(p) not in wm_params)}
    counts["total"] = counts["world_model"] + counts["actor_critic"]
    import dreamer_sac

    info = {"package": str(Path(dreamer_sac.__file__).parent), "device": device, "precision": agent.precision,
            "precision_requested": cfg.train.precision,
            "device_name": torch.cuda.get_device_name(0) if agent.device.type == "cuda" else "cpu", "preset": preset, "sets": list(sets), "threads": torch.get_num_threads(), "params": counts, "variants": list(variants),
            "image_shape": list(env.image_shape), "vector_dim": env.vector_dim, "batch": cfg.train.batch_size,
            "seq": cfg.train.seq_len, "algo": algo, "horizon": horizon, "decoder_proj": cfg.world_model.decoder_proj}
    if run is not None:
        info.update(run=str(run), trained_step=trained_step, replay_rows=len(replay),
                    horizon_mode=cfg.dreamer_sac.horizon_mode, max_horizon=cfg.dreamer_sac.max_horizon)
    return agent, step, info, replay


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
class WorkerError(RuntimeError):
    """A worker died (building, warming up or timing); the message ends with the tail of its stderr."""


class Worker:
    def __init__(self, name, cmd, env=None):
        self.name = name
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=ROOT, env=env)
        self.stderr_tail = collections.deque(maxlen=80)  # for the error message; stderr is still shown as it comes
        self._tee = threading.Thread(target=self._pump_stderr, daemon=True)
        self._tee.start()
        self.info = self._read()

    def _pump_stderr(self):
        for line in self.proc.stderr:
            sys.stderr.write(line)
            sys.stderr.flush()
            self.stderr_tail.append(line)

    def _read(self):
        while True:
            line = self.proc.stdout.readline()
            if not line:
                rc = self.proc.wait()
                self._tee.join(timeout=10)
                raise WorkerError(f"worker {self.name} exited ({rc}):\n" + "".join(self.stderr_tail)[-4000:])
            line = line.strip()
            if line.startswith("{"):
                return json.loads(line)

    def run(self, n):
        try:
            self.proc.stdin.write(f"run {n}\n")
            self.proc.stdin.flush()
        except OSError:
            pass  # it died: _read reports it with its stderr
        return self._read()["runs"]

    def close(self):
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
        except OSError:
            pass
        self.proc.wait(timeout=60)
        self._tee.join(timeout=10)


def worker_env(threads, root=ROOT):
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = str(threads)
    env["MKL_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def our_cmd(args, sets, variants=(), algo=None, run=None):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--serve-ours", "--algo", algo or args.algo, "--preset", args.preset,
           "--threads", str(args.threads), "--warmup", str(args.warmup)]
    if run is not None:
        cmd += ["--run", str(run)]
    for v in variants:
        cmd += ["--variant", v]
    cmd += ["--device", args.device]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def sheeprl_cmd(args, py, precision="32-true"):
    cmd = [str(py), str(Path(__file__).resolve().parent / "sheeprl_update.py"), "--serve", "--threads", str(args.threads),
           "--image-size", str(args.sheeprl_image_size), "--batch", str(args.batch), "--seq", str(args.seq),
           "--horizon", str(args.sheeprl_horizon), "--warmup", str(args.warmup), "--precision", precision]
    cmd += ["--keep-freed-memory"] if args.sheeprl_keep_freed_memory else []
    for s in args.sheeprl_set or []:
        cmd += ["--set", s]
    return cmd


def sheeprl_specs(args, py, single_name=None):
    """(name, command, environment) of the SheepRL side(s), one per ``--sheeprl-precision``: named
    sheeprl_fp32 / sheeprl_bf16, or ``single_name`` when only 32-true is asked for (the issue-8 name)."""
    precisions = list(dict.fromkeys(args.sheeprl_precision))
    specs = []
    for p in precisions:
        name = single_name if single_name and precisions == ["32-true"] else SHEEPRL_SIDES[p]
        specs.append((name, sheeprl_cmd(args, py, p), worker_env(args.threads)))
    return specs


def sheeprl_side(name, xs, info, error=None, precision=None):
    """Summary of one SheepRL side (full, world model, actor+critic), or its error text if it did not run."""
    if error is not None:
        last = [line for line in error.splitlines() if line.strip()]
        print(f"[iteration] {name} did not run: {last[-1] if last else error}")
        return {"error": error, "info": info, "precision_requested": precision}
    s = {"info": info, **{k: summary([x[k] for x in xs]) for k in ("full", "world_model", "actor_critic")}}
    print(f"[iteration] {name} full {fmt(s['full'])}; world_model {fmt(s['world_model'])}; "
          f"actor+critic {fmt(s['actor_critic'])}")
    return s


def alternate(specs, rounds, iters, fresh=False, pause=0.5, tolerant=(), errors=None):
    """A B A B ...: each round asks every side in turn for ``iters`` timed iterations.

    ``specs`` are (name, command, environment). By default every side is one long-lived worker
    (built and warmed up once). ``fresh``: each side's turn is a new process (built and warmed
    up again, then closed), so no two benchmark processes are alive at the same time.
    A side named in ``tolerant`` that fails (e.g. SheepRL in a precision it cannot run) is
    dropped and its error text stored in ``errors[name]``; any other failure ends the run.
    Returns (runs per side, load averages, info per side)."""
    runs = {name: [] for name, _, _ in specs}
    infos = {}
    loads = []
    errors = {} if errors is None else errors
    workers = {}

    def failed(name, exc):
        if name not in tolerant:
            raise SystemExit(str(exc))
        errors[name] = str(exc)
        w = workers.pop(name, None)
        if w is not None:
            w.close()

    try:
        if not fresh:
            for name, cmd, env in specs:
                try:
                    workers[name] = Worker(name, cmd, env)
                except WorkerError as exc:
                    failed(name, exc)
        for r in range(rounds):
            for name, cmd, env in specs:
                if name in errors:
                    continue
                try:
                    w = Worker(name, cmd, env) if fresh else workers[name]
                    infos[name] = w.info
                    time.sleep(pause)  # let the other worker's threads go idle
                    loads.append(load_average())
                    got = w.run(iters)
                except WorkerError as exc:
                    failed(name, exc)
                    continue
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
    specs = [("ours", our_cmd(args, sets, args.variant or [], run=args.run), worker_env(args.threads))]
    baseline = bool(args.baseline_root or args.ab or args.ab_env or args.ab_set or args.ab_algo or args.ab_run)
    if baseline:  # the same benchmark on another copy of the package, with an idea applied or another config
        env = worker_env(args.threads, args.baseline_root or ROOT)
        env.update(kv.split("=", 1) for kv in args.ab_env or [])
        specs.append(("baseline", our_cmd(args, sets + list(args.ab_set or []), args.ab or [], args.ab_algo,
                                          args.ab_run), env))
    sh_specs = sheeprl_specs(args, ensure_bench_env(), single_name="sheeprl") if args.sheeprl else []
    specs += sh_specs
    errors = {}
    runs, loads, infos = alternate(specs, args.rounds, args.iters, fresh=args.fresh,
                                   tolerant={name for name, _, _ in sh_specs}, errors=errors)
    result = {"what": "time of one training iteration (s)", "threads": args.threads, "machine": machine(),
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rounds": args.rounds, "iters": args.iters,
              "warmup": args.warmup, "fresh_processes": bool(args.fresh), "ab_env": args.ab_env or [],
              "ab_set": args.ab_set or [],
              "load_average_1min": loads, "sides": {}}
    o = result["sides"]["ours"] = our_side(runs["ours"], infos["ours"], "ours    ")
    if baseline:
        b = result["sides"]["baseline"] = our_side(runs["baseline"], infos["baseline"], "baseline")
        result["ratios"] = {"ours_over_baseline_median": o["full"]["median"] / b["full"]["median"],
                            "ours_over_baseline_min": o["full"]["min"] / b["full"]["min"]}
        print(f"[iteration] ours / baseline {o['full']['median'] / b['full']['median']:.3f} (medians), "
              f"{o['full']['min'] / b['full']['min']:.3f} (minima)")
    for name, cmd, _ in sh_specs:
        precision = cmd[cmd.index("--precision") + 1]
        s = result["sides"][name] = sheeprl_side(name, runs[name], infos.get(name), errors.get(name), precision)
        if "error" in s:
            continue
        tag = "sheeprl" if name == "sheeprl" else name  # issue-8 keys for the single float32 SheepRL side
        result.setdefault("ratios", {}).update({
            f"ours_over_{tag}_world_model": o["full"]["median"] / s["world_model"]["median"],
            f"ours_over_{tag}_full": o["full"]["median"] / s["full"]["median"],
            f"ours_world_model_over_{tag}_world_model": o["world_model"]["median"] / s["world_model"]["median"],
        })
    if sh_specs and result.get("ratios"):
        print("[iteration] ratios " + ", ".join(f"{k} {v:.2f}" for k, v in result["ratios"].items()))
    return result


# sizes of the precision benchmark: (preset, image size, B, T, image channels; None = the top-down
# image's 5); H = --horizon (5). "sheeprl" is SheepRL's anchor (issue 8): the paper's networks at its
# 64x64x3 image, B 16 x T 32 -- the only size at which the SheepRL sides (--sheeprl) run.
PRECISION_SIZES = {"cpu": ("cpu", 64, 16, 16, None), "paper": ("paper", 84, 16, 32, None),
                   "sheeprl": ("paper", 64, 16, 32, 3)}
PRECISION_PHASES = ("world_model", "imagination", "critic", "actor", "full")


def sheeprl_ratios(entry) -> dict:
    """World-model update (and whole-iteration) time ratios ours / SheepRL of one size entry:
    ``ratio_world_model_best`` = our fastest world-model median (fp32 or bf16) / SheepRL's fastest
    (32-true or bf16-mixed), ``ratio_world_model_equal_fp32`` / ``_bf16`` = the same precision on
    both sides (None where a side did not run)."""
    sides = entry["sides"]
    ours = {p: sides[p] for p in ("fp32", "bf16") if p in sides}
    theirs = {p: sides[f"sheeprl_{p}"] for p in ("fp32", "bf16") if "world_model" in sides.get(f"sheeprl_{p}", {})}
    out = {}
    for key, phase in (("world_model", "world_model"), ("full", "full")):
        for p in ("fp32", "bf16"):
            out[f"ratio_{key}_equal_{p}"] = (ours[p][phase]["median"] / theirs[p][phase]["median"]
                                             if p in ours and p in theirs else None)
        if ours and theirs:
            o = min(ours, key=lambda p: ours[p][phase]["median"])
            t = min(theirs, key=lambda p: theirs[p][phase]["median"])
            out[f"ratio_{key}_best"] = ours[o][phase]["median"] / theirs[t][phase]["median"]
            out[f"ratio_{key}_best_sides"] = [o, f"sheeprl_{t}"]
        else:
            out[f"ratio_{key}_best"], out[f"ratio_{key}_best_sides"] = None, None
    return out


def compare_precision(args):
    """float32 against bf16 mixed precision (train.precision), the two sides alternating (A B A B,
    fresh processes with --fresh), at each of ``--sizes`` (default: the sizes of --preset/--image-size/
    --batch/--seq). Speedup = float32 median / bf16 median, per phase.

    With ``--sheeprl``, SheepRL's update in each of ``--sheeprl-precision`` (sides sheeprl_fp32 /
    sheeprl_bf16) joins the alternation at one size: ``sheeprl`` (added to ``--sizes`` if missing),
    or the default size when ``--sizes`` is not given; SheepRL runs at its --sheeprl-image-size
    with that size's B and T. A SheepRL side that fails is recorded with its error text."""
    sizes = list(args.sizes or [None])
    if args.sheeprl and args.sizes and "sheeprl" not in sizes:
        print("[iteration] --sheeprl: adding the size 'sheeprl' (SheepRL's 64x64x3, B 16 x T 32, paper networks)")
        sizes.append("sheeprl")
    sheeprl_at = ("sheeprl" if args.sizes else None) if args.sheeprl else False
    bench_py = ensure_bench_env() if args.sheeprl else None
    result = {"what": "float32 vs bf16 mixed precision (torch.autocast), time of one Dreamer-SAC iteration (s) "
                      "and of its phases; speedup = fp32 median / bf16 median",
              "threads": args.threads, "machine": machine(), "device": args.device,
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "rounds": args.rounds, "iters": args.iters,
              "warmup": args.warmup, "fresh_processes": bool(args.fresh), "sizes": {}}
    for size in sizes:
        a = argparse.Namespace(**vars(args))
        if size is not None:
            a.preset, a.image_size, a.batch, a.seq, channels = PRECISION_SIZES[size]
            if a.channels is None:
                a.channels = channels
        name = size or f"{a.preset}_{a.image_size}"
        sets = base_sets(a)
        specs = [(p, our_cmd(a, sets + [f"train.precision={p}"], args.variant or []), worker_env(args.threads))
                 for p in ("fp32", "bf16")]
        sh_specs = sheeprl_specs(a, bench_py) if sheeprl_at is not False and size == sheeprl_at else []
        print(f"[iteration] precision: {name} sizes (preset {a.preset}, {a.image_size}x{a.image_size}x"
              f"{a.channels or 5}, B {a.batch} x T {a.seq}, H {a.horizon})"
              + (f"; SheepRL {' '.join(args.sheeprl_precision)} at {a.sheeprl_image_size}x{a.sheeprl_image_size}x3, "
                 f"H {a.sheeprl_horizon}" if sh_specs else ""), flush=True)
        errors = {}
        runs, loads, infos = alternate(specs + sh_specs, args.rounds, args.iters, fresh=args.fresh,
                                       tolerant={n for n, _, _ in sh_specs}, errors=errors)
        entry = {"preset": a.preset, "image_size": a.image_size, "channels": a.channels or 5, "batch": a.batch,
                 "seq": a.seq, "horizon": a.horizon, "load_average_1min": loads, "sides": {}}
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
        if sh_specs:
            for n, cmd, _ in sh_specs:
                precision = cmd[cmd.index("--precision") + 1]
                entry["sides"][n] = sheeprl_side(n, runs[n], infos.get(n), errors.get(n), precision)
            entry["sheeprl"] = {"image_size": a.sheeprl_image_size, "channels": 3, "batch": a.batch, "seq": a.seq,
                                "horizon": a.sheeprl_horizon, "precisions": list(args.sheeprl_precision),
                                "set": list(args.sheeprl_set or [])}
            ratios = sheeprl_ratios(entry)
            entry["ratios_vs_sheeprl"] = ratios
            result.update({k: v for k, v in ratios.items()})  # one size runs SheepRL: its ratios at the top level
            result["ratio_sheeprl_size"] = name
            result["ratio_world_model_target"] = "ratio_world_model_best <= 0.5 (issue 15)"
            print("[iteration] ours / SheepRL world model: " + (", ".join(
                f"{k[len('ratio_world_model_'):]} {v:.2f}" for k, v in ratios.items()
                if k.startswith("ratio_world_model_") and isinstance(v, float)) or "n/a (no SheepRL side ran)"))
        result["sizes"][name] = entry
        result[f"world_model_speedup_{name}"] = entry["speedup"]["world_model"]
        result[f"iteration_speedup_{name}"] = entry["speedup"]["full"]
    return result


def scaling(args):
    """One worker; settings (H, B) asked for in turn each round (round-robin = alternation)."""
    import torch

    settings = [("H", h, args.batch) for h in args.horizons] + [("B", args.horizon, b) for b in args.batches if b != args.batch]
    agent, step, info, _ = build_ours(args.preset, base_sets(args), args.threads, device=args.device)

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
    ap.add_argument("--algo", default="dreamer-sac", choices=("dreamer-sac", "dreamerv3"),
                    help="whose iteration 'ours' times: Dreamer-SAC, or the DreamerV3 baseline on the same world model")
    ap.add_argument("--ab-algo", choices=("dreamer-sac", "dreamerv3"),
                    help="the 'baseline' side's algorithm (default --algo), e.g. DreamerV3 against Dreamer-SAC")
    ap.add_argument("--run", type=Path, help="time this trained run's iteration (its config, newest checkpoint and "
                    "saved replay) as 'ours' instead of a fresh agent on random rows; --preset/--set/sizes are then the run's")
    ap.add_argument("--ab-run", type=Path, help="the 'baseline' side: another trained run, alternating with --run")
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
    ap.add_argument("--sheeprl-precision", nargs="+", choices=sorted(SHEEPRL_SIDES), default=["32-true"],
                    help="SheepRL's Fabric precision(s), each its own side alternating with ours (sheeprl_fp32, "
                         "sheeprl_bf16; one 32-true side outside --precision both is named 'sheeprl' as in issue 8)")
    ap.add_argument("--sheeprl-set", action="append",
                    help="extra Hydra override of SheepRL, e.g. algo.compile.enabled=True (its torch.compile)")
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
                    help="with --precision both: measure at these sizes (cpu = cpu preset, 64x64x5, B 16 x T 16; "
                         "paper = paper preset, 84x84x5, B 16 x T 32; sheeprl = paper preset at SheepRL's 64x64x3, "
                         "B 16 x T 32, the only size where --sheeprl runs SheepRL)")
    ap.add_argument("--baseline-root", type=Path, help="also time the package found in this directory (e.g. a "
                    "`git archive` of an older commit), alternating with ours")
    ap.add_argument("--out", type=Path, help="write the JSON here")
    ap.add_argument("--ab", action="append", choices=sorted(VARIANTS),
                    help="also time ours with this idea applied (the 'baseline' side), alternating")
    ap.add_argument("--ab-env", action="append", help="KEY=VALUE in the environment of the 'baseline' side")
    ap.add_argument("--ab-set", action="append", help="KEY=VALUE config override of the 'baseline' side only "
                    "(after --set), e.g. world_model.decoder_depth=8: two configs alternating in one run")
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="apply this idea to ours")
    ap.add_argument("--serve-ours", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.serve_ours:
        _, step, info, _ = build_ours(args.preset, args.set or [], args.threads, variants=args.variant or [],
                                      device=args.device, algo=args.algo, run=args.run)
        serve(step, info, args.warmup)
        return
    ab_given = [flag for flag, v in (("--ab", args.ab), ("--ab-set", args.ab_set), ("--ab-env", args.ab_env),
                                     ("--ab-algo", args.ab_algo), ("--baseline-root", args.baseline_root)) if v]
    if args.run or args.ab_run:
        runs_given = [r for r in (args.run, args.ab_run) if r is not None]
        clash = [flag for flag, v in (("--set", args.set), ("--ab-set", args.ab_set), ("--ab-algo", args.ab_algo),
                                      ("--scaling", args.scaling), ("--sheeprl", args.sheeprl),
                                      ("--precision both", args.precision == "both")) if v]
        if clash:
            ap.error(f"--run/--ab-run: a trained run brings its own config; not with {', '.join(clash)}")
        if args.ab_run and not args.run:
            ap.error("--ab-run: give --run too (the two runs alternate)")
        from dreamer_sac.training.checkpoint import latest_checkpoint
        from dreamer_sac.utils.rundir import RunDir

        for r in runs_given:
            if not (RunDir(r).config.exists() and latest_checkpoint(RunDir(r).checkpoints) and RunDir(r).replay.is_dir()):
                ap.error(f"--run {r}: not a run directory with config.json, a checkpoint and a saved replay/")
    if args.scaling and args.algo != "dreamer-sac":
        ap.error(f"--scaling varies dreamer_sac.horizon: only with --algo dreamer-sac, not {args.algo}")
    if args.sheeprl and "dreamerv3" in (args.algo, args.ab_algo):
        ap.error("--sheeprl: SheepRL's side is timed against Dreamer-SAC's iteration; leave --algo / --ab-algo out")
    if ab_given and (args.scaling or args.precision == "both"):
        ap.error(f"{', '.join(ab_given)}: only for the A/B comparison, not with "
                 + ("--scaling" if args.scaling else "--precision both"))
    if args.ab_set:  # a bad override fails here, with the config's own message, not inside a worker
        from dreamer_sac.config import ConfigError
        from dreamer_sac.presets import resolve

        try:  # the baseline side's own config, as compare() builds it
            resolve(args.ab_algo or args.algo, args.preset, base_sets(args) + list(args.ab_set))
        except ConfigError as e:
            ap.error(f"--ab-set {' '.join(args.ab_set)}: {e}")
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
