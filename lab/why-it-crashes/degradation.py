"""Issue 12, cause 6: why does the evaluated policy degrade late in a run?

Two parts:

  metrics  -- alpha / entropy / q_mean / target_mean / imagined reward & continue means between
              5k and 10k env steps, from each run's metrics.jsonl (binned by 1k steps)
  probe    -- drive a checkpoint's deterministic policy (dreamer_sac.Policy, explore=False, the act
              path evaluation uses) on test scenarios and record per step the critic's
              min(Q1, Q2)(posterior feature, action), the realized discounted return
              G_t = sum_k gamma^k r_{t+k} (env reward incl. terminal penalties; truncated at the
              episode end, so it under-counts time-outs), and the world model's predicted reward,
              r_term and continue probability of the transition, as imagination would predict it:
              heads(s_t, a_t), or with world_model.head_input='next_state' heads at the prior
              s_{t+1} = imagine_step(s_t, a_t) (latent mode).

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python lab/why-it-crashes/degradation.py probe RUN/checkpoints/ckpt_000010000 \
        --episodes 5 --out OUT.json
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python lab/why-it-crashes/degradation.py metrics RUN1 RUN2 ... --out OUT.json
    .venv/bin/python lab/why-it-crashes/degradation.py summarize PROBE1.json PROBE2.json ... --out OUT.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

METRIC_KEYS = ["train/sac/alpha", "train/sac/entropy", "train/sac/q_mean", "train/sac/target_mean",
               "train/sac/q_std", "train/imagine/reward_mean", "train/imagine/cont_mean",
               "train/sac/real_rows", "train/sac/imagined_rows", "train/wm/reward_mae", "train/wm/cont_acc",
               "train/episode/avg_speed_kmh", "train/episode/crash", "train/episode/return"]
EVAL_KEYS = ["eval/return_mean", "eval/crash_rate", "eval/avg_speed_kmh", "eval/success_rate", "eval/episodes"]


def predicted_heads(wm, state, action):
    """The heads of the transition (s_t, a_t) as imagination sees it (``WorldModelAgent.imagine``):
    at (s_t, a_t), or at the prior of s_{t+1} (mode) when the heads read the next state."""
    feat = wm.feature(state)
    nxt = wm.feature(wm.imagine_step(state, action, sample=False)) if wm.cfg.head_input == "next_state" else None
    return feat, wm.heads(feat, action, nxt)


def metrics(runs, lo=4000, hi=10000, bin_size=1000):
    out = {}
    for run in runs:
        rows = [json.loads(line) for line in open(Path(run) / "metrics.jsonl")]
        bins = {}
        for b0 in range(lo, hi, bin_size):
            sel = [r for r in rows if b0 < r["step"] <= b0 + bin_size]
            bins[f"{b0}-{b0 + bin_size}"] = {k.split("/", 1)[1]: (float(np.mean(v)) if (v := [r[k] for r in sel if k in r]) else None)
                                            for k in METRIC_KEYS}
        evals = [{"step": r["step"], **{k.split("/", 1)[1]: r[k] for k in EVAL_KEYS if k in r}}
                 for r in rows if "eval/return_mean" in r]
        out[str(run)] = {"bins": bins, "evals": evals}
    return out


def discounted(rewards, gamma):
    g, out = 0.0, np.zeros(len(rewards))
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def probe(ckpt, episodes, offset, scenarios, also=None):
    import torch

    import dreamer_sac
    from dreamer_sac.training.evaluation import end_state

    torch.set_num_threads(1)
    run = dreamer_sac.load(ckpt, device="cpu")
    agent, gamma = run.agent, float(run.config.sac.gamma)
    wm = agent.world_model
    env = dreamer_sac.make_env(run.config.env, scenarios=scenarios)
    policy = dreamer_sac.Policy(agent, explore=False)
    # optional second checkpoint: its world model filters the same observations / executed actions and
    # its critic and heads score the same (feature, action) -- "would the other run's model see the crash?"
    other = dreamer_sac.load(also, device="cpu").agent if also else None
    eps = []
    t0 = time.time()
    try:
        for i in range(episodes):
            obs, info = env.reset(options={"scenario": offset + i})
            policy.reset()
            rec = {k: [] for k in ("q", "q1", "q2", "r", "r_term", "pred_r", "pred_r_term", "pred_cont", "speed")}
            if other is not None:
                rec.update({"o_q": [], "o_pred_r_term": [], "o_pred_cont": []})
                o_state, o_prev, o_first = other.initial_state(1), np.zeros((1, 2), np.float32), True
            while True:
                action = policy.act(obs)  # filters the posterior with obs, acts on its feature
                with torch.no_grad():
                    a = torch.as_tensor(action[None], dtype=torch.float32, device=wm.device)
                    feat, heads = predicted_heads(wm, policy._state, a)
                    q1, q2 = agent.sac.critic(feat, a)
                if other is not None:
                    _, o_state = other.act({k: np.asarray(v)[None] for k, v in obs.items()}, o_prev, np.array([o_first]),
                                           o_state, explore=False)
                    with torch.no_grad():
                        oa = torch.as_tensor(action[None], dtype=torch.float32)
                        of, oh = predicted_heads(other.world_model, o_state, oa)
                        oq = torch.minimum(*other.sac.critic(of, oa))
                    rec["o_q"].append(float(oq)); rec["o_pred_r_term"].append(float(oh["r_term"]))
                    rec["o_pred_cont"].append(float(oh["cont"]))
                    o_prev, o_first = np.asarray(action[None], np.float32), False
                obs, reward, terminated, truncated, info = env.step(action)
                rec["q1"].append(float(q1)); rec["q2"].append(float(q2)); rec["q"].append(float(torch.minimum(q1, q2)))
                rec["r"].append(float(reward)); rec["r_term"].append(float(info.get("r_term", 0.0)))
                rec["pred_r"].append(float(heads["reward"])); rec["pred_r_term"].append(float(heads.get("r_term", torch.zeros(1))))
                rec["pred_cont"].append(float(heads["cont"])); rec["speed"].append(float(info.get("speed_kmh", 0.0)))
                if terminated or truncated:
                    break
            end = end_state({**info, "truncated": truncated})
            rec["G"] = discounted(rec["r"], gamma).tolist()
            eps.append({"scenario": offset + i, "map_seed": info.get("map_seed"), "end": end, "terminated": bool(terminated),
                        "length": len(rec["r"]), "return": float(sum(rec["r"])), **rec})
            print(f"ep {i}: {end} len {len(rec['r'])} return {sum(rec['r']):.1f} "
                  f"mean(Q-G) {np.mean(np.array(rec['q']) - np.array(rec['G'])):.1f} ({time.time() - t0:.0f}s)", flush=True)
    finally:
        env.close()
    return {"ckpt": str(ckpt), "step": run.step, "gamma": gamma, "scenarios": scenarios, "episodes": eps}


def summarize_probe(p, last=10):
    eps = p["episodes"]
    allq = np.concatenate([np.array(e["q"]) - np.array(e["G"]) for e in eps])
    crash = [e for e in eps if e["end"].startswith("crash") or e["end"] == "out_of_road"]
    near = [np.array(e["q"][-last:]) - np.array(e["G"][-last:]) for e in crash]
    non_terminal = [e for e in eps if not e["terminated"]]
    s = {"ckpt": p["ckpt"], "episodes": len(eps), "ends": [e["end"] for e in eps],
         "returns": [round(e["return"], 1) for e in eps], "lengths": [e["length"] for e in eps],
         "mean_speed_kmh": float(np.mean(np.concatenate([e["speed"] for e in eps]))),
         "steps": int(allq.size), "mean_Q_minus_G_all": float(allq.mean()),
         "mean_Q_all": float(np.mean(np.concatenate([e["q"] for e in eps]))),
         "mean_G_all": float(np.mean(np.concatenate([e["G"] for e in eps]))),
         "mean_Q_minus_G_first_half_of_terminated_eps": None,
         "n_crash_eps": len(crash)}
    # time-outs under-count G near the end; restrict to steps >= 100 before the end for a fairer "all" number
    far = [np.array(e["q"][:-100]) - np.array(e["G"][:-100]) for e in eps if e["length"] > 100]
    s["mean_Q_minus_G_excl_last100"] = float(np.concatenate(far).mean()) if far else None
    term = [np.array(e["q"]) - np.array(e["G"]) for e in eps if e["terminated"]]
    s["mean_Q_minus_G_terminated_eps"] = float(np.concatenate(term).mean()) if term else None
    if crash:
        s["mean_Q_minus_G_last10_before_crash"] = float(np.concatenate(near).mean())
        s["mean_Q_last10_before_crash"] = float(np.mean(np.concatenate([e["q"][-last:] for e in crash])))
        s["mean_G_last10_before_crash"] = float(np.mean(np.concatenate([e["G"][-last:] for e in crash])))
        s["crash_step"] = [{"end": e["end"], "real_r": round(e["r"][-1], 2), "real_r_term": round(e["r_term"][-1], 2),
                            "pred_r": round(e["pred_r"][-1], 2), "pred_r_term": round(e["pred_r_term"][-1], 2),
                            "pred_cont": round(e["pred_cont"][-1], 3),
                            "pred_cont_min_last10": round(min(e["pred_cont"][-last:]), 3),
                            "Q": round(e["q"][-1], 2), "speed_kmh": round(e["speed"][-1], 1),
                            **({"other_pred_cont": round(e["o_pred_cont"][-1], 3), "other_pred_r_term": round(e["o_pred_r_term"][-1], 2),
                                "other_Q": round(e["o_q"][-1], 2)} if "o_q" in e else {})} for e in crash]
        if "o_q" in crash[0]:
            s["other_mean_Q_minus_G_last10_before_crash"] = float(np.concatenate(
                [np.array(e["o_q"][-last:]) - np.array(e["G"][-last:]) for e in crash]).mean())
    s["pred_cont_mean_nonterminal_steps"] = float(np.mean(np.concatenate([e["pred_cont"][:-1] for e in eps])))
    if non_terminal:
        s["time_out_eps"] = len(non_terminal)
    return s


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("metrics"); m.add_argument("runs", nargs="+"); m.add_argument("--out", required=True)
    p = sub.add_parser("probe"); p.add_argument("ckpt"); p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--offset", type=int, default=0); p.add_argument("--scenarios", default="test")
    p.add_argument("--also", default=None, help="a second checkpoint scored along the same trajectories")
    p.add_argument("--out", required=True)
    s = sub.add_parser("summarize"); s.add_argument("probes", nargs="+"); s.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.cmd == "metrics":
        res = metrics(args.runs)
    elif args.cmd == "probe":
        res = probe(args.ckpt, args.episodes, args.offset, args.scenarios, args.also)
        res["summary"] = summarize_probe(res)
    else:
        res = {}
        for f in args.probes:
            d = json.load(open(f))
            res[d["ckpt"]] = summarize_probe(d)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res.get("summary", res), indent=1)[:6000])


if __name__ == "__main__":
    main()
