"""Fixed checkpoint, acting like the trainer: train scenarios, env.reset() without options
(random scenario), explore=True, no updates. Prints per-episode end state."""
import sys, json, time
import numpy as np, torch
sys.path.insert(0, '/work/main')
from dreamer_sac.training.run import load_agent
from dreamer_sac.envs.workers import EnvFactory, EnvWorker
def main():
    ckpt, n, explore, out = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "explore", sys.argv[4]
    torch.set_num_threads(1); torch.manual_seed(0)
    cfg, agent, step, _ = load_agent(ckpt)
    env = EnvWorker(EnvFactory(cfg.env, "train"), timeout=120, name="probe")
    obs, _ = env.reset(seed=123)
    res = []
    for ep in range(n):
        state, prev, first = None, np.zeros((1, 2), np.float32), True
        R, L, speeds = 0.0, 0, []
        while True:
            a, state = agent.act({k: v[None] for k, v in obs.items()}, prev, np.array([first]), state, explore=explore)
            obs, r, term, trunc, info = env.step(a[0])
            R += r; L += 1; speeds.append(info.get("velocity", np.nan))
            prev, first = a.astype(np.float32), False
            if term or trunc: break
        row = dict(ret=R, len=L, success=bool(info.get("arrive_dest")), crash=bool(info.get("crash")),
                   oor=bool(info.get("out_of_road")), trunc=bool(trunc), rc=info.get("route_completion"), scen=info.get("scenario"))
        res.append(row); print(ep, row, flush=True)
        obs, _ = env.reset()
    print("SUMMARY", {k: float(np.mean([r[k] for r in res])) for k in ("ret", "success", "crash", "oor", "trunc")})
    json.dump(res, open(out, "w"), indent=1)
    env.close()

if __name__ == '__main__':
    main()
