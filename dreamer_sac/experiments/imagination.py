"""Open-loop world-model rollouts from a real context, and the imagination video.

The world model filters ``c`` real observations (posterior), then rolls forward through the PRIOR
under given actions, never seeing another observation (DreamerV3's open-loop ``report``)::

    real row        0 ... c-2   c-1          c              ...   c-1+H
    context obs     o_0 ... o_{c-2}  o_{c-1}                                  (filtered: posterior)
    actions         a_0 ... a_{c-2} | a_{c-1}    a_c        ...   a_{c+H-2}   (``actions``, H of them)
    predicted state            s_0 = post_{c-1}  s_1         ...   s_H         s_k = img(s_{k-1}, actions[k-1])
    predicted reward           r_0 = R(s_0, actions[0]) ...  r_{H-1}         vs real r_{c-1+k}

:func:`rollout` is the one open-loop loop of the package (the model-bias analysis of
``experiments/bias.py`` uses it too); :func:`imagine` adds the filter, the decoders and the heads.

    dreamer-sac imagine RUN [--scenarios test] [--scenario 0] [--context 5] [--horizon 30]
        -> RUN/imagine_<set>.gif (real frames above predicted ones, reward per step beneath) + .json
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np
import torch

from dreamer_sac.config import ConfigError
from dreamer_sac.utils.rundir import RunDir


def world_model_of(obj) -> Any:
    """The world model of an agent (``.world_model``) or the model itself; a clear error otherwise."""
    wm = getattr(obj, "world_model", obj)
    for name in ("observe", "imagine_step", "feature", "heads", "decode"):
        if not hasattr(wm, name):
            algo = getattr(obj, "algo", type(obj).__name__)
            raise ConfigError(f"{algo} has no world model (no .{name}): open-loop imagination needs a "
                              f"dreamer-sac or dreamerv3 run")
    return wm


def rollout(world_model, start, actions: torch.Tensor, sample: bool = False):
    """Open loop through the prior: ``start`` (N,) RSSMState, ``actions`` (N, H, A) ->
    states (N, H + 1), index 0 = ``start``, index k = the state after ``actions[:, :k]``."""
    state, states = start, [start]
    for k in range(actions.shape[1]):
        state = world_model.imagine_step(state, actions[:, k], sample=sample)
        states.append(state)
    return type(start).stack(states, dim=1)


@dataclass
class Imagination:
    """What the world model predicts from a real context under given actions (numpy arrays; a
    leading batch dim N only when the inputs had one). ``H`` = number of given actions.

    image (N, H+1, C, h, w) uint8: decoded predicted observations (index 0 = the last context
    observation as the model sees it, k = after k imagined steps); vector (N, H+1, V);
    reward, cont (N, H): heads at (s_k, actions[k]) (at s_{k+1} with head_input='next_state'); ``parts`` maps every reward part the world
    model has a head for (r_eff, r_lane, r_term by default) to its prediction (N, H), also readable
    as an attribute (``imag.r_eff``);
    context_image (N, c, C, h, w) uint8: the context's reconstructions (posterior).
    """

    image: np.ndarray
    vector: np.ndarray
    reward: np.ndarray
    cont: np.ndarray
    context_image: np.ndarray
    parts: Dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name: str) -> np.ndarray:
        parts = self.__dict__.get("parts")
        if parts is not None and name in parts:
            return parts[name]
        raise AttributeError(f"Imagination has no field or reward part {name!r}")


def _to_pixels(decoded: torch.Tensor) -> np.ndarray:
    return (decoded.float() + 0.5).clamp(0.0, 1.0).mul(255.0).round().to(torch.uint8).cpu().numpy()


@torch.no_grad()
def imagine(agent_or_world_model, context: Mapping[str, Any], actions, sample: bool = False) -> Imagination:
    """Filter the real ``context`` and roll the world model out open-loop under ``actions``.

    Args:
        agent_or_world_model: a dreamer-sac / dreamerv3 agent, or a :class:`WorldModel`.
        context: ``image`` (c, C, h, w) uint8, ``vector`` (c, V) and ``action`` (c-1, A): c real
            observations and the c-1 actions taken between them (each may have a leading batch N).
        actions: (H, A) (or (N, H, A)): the actions from the last context observation on.
        sample: sample the latents instead of taking their modes.
    """
    wm = world_model_of(agent_or_world_model)
    dev = wm.device
    image = torch.as_tensor(np.asarray(context["image"]))
    vector = torch.as_tensor(np.asarray(context["vector"], dtype=np.float32))
    acts = torch.as_tensor(np.asarray(actions, dtype=np.float32))
    batched = image.dim() == 5
    if not batched:
        image, vector, acts = image[None], vector[None], acts[None]
    n, c = image.shape[:2]
    ctx_action = context.get("action")
    ctx_action = (torch.zeros(n, 0, wm.action_dim) if ctx_action is None or np.size(ctx_action) == 0
                  else torch.as_tensor(np.asarray(ctx_action, dtype=np.float32)).reshape(n, -1, wm.action_dim))
    if image.dtype != torch.uint8:
        raise ValueError(f"context image must be uint8 pixels, got {image.dtype}")
    if ctx_action.shape[1] != c - 1:
        raise ValueError(f"context holds {c} observations and {ctx_action.shape[1]} actions; expected {c - 1}")
    if acts.dim() != 3 or acts.shape[0] != n or acts.shape[2] != wm.action_dim or acts.shape[1] < 1:
        raise ValueError(f"actions must be (H, {wm.action_dim}) with H >= 1, got {tuple(np.shape(actions))}")
    was_training = wm.training
    wm.eval()
    try:
        # row layout of dreamer_sac/data.py: action[:, t] is taken at row t; the filter reads a_{t-1}
        row_actions = torch.cat([ctx_action, acts[:, :1]], dim=1).to(dev)
        is_first = torch.zeros(n, c, device=dev)
        is_first[:, 0] = 1.0
        post, _ = wm.observe(image.to(dev), vector.to(dev), row_actions, is_first, sample=sample)
        acts = acts.to(dev)
        pred = rollout(wm, post[:, c - 1], acts, sample=sample)  # (N, H+1)
        feat = wm.feature(pred)
        heads = wm.heads(feat[:, :-1], acts, feat[:, 1:])
        decoded = wm.decode(feat.flatten(0, 1))
        ctx_decoded = wm.decode(wm.feature(post).flatten(0, 1))
    finally:
        if was_training:
            wm.train()
    h = acts.shape[1]
    out = Imagination(
        image=_to_pixels(decoded["image"]).reshape(n, h + 1, *image.shape[2:]),
        vector=decoded["vector"].float().cpu().numpy().reshape(n, h + 1, -1),
        reward=heads["reward"].float().cpu().numpy(), cont=heads["cont"].float().cpu().numpy(),
        context_image=_to_pixels(ctx_decoded["image"]).reshape(n, c, *image.shape[2:]),
        parts={p.name: heads[p.name].float().cpu().numpy() for p in wm.reward_parts},
    )
    if not batched:
        out = Imagination(**{k: ({name: a[0] for name, a in v.items()} if k == "parts" else v[0])
                             for k, v in vars(out).items()})
    return out


# ----------------------------------------------------------------------------- a real episode
def record_episode(agent, env, scenario: int, steps: int) -> Dict[str, np.ndarray]:
    """Drive the deterministic policy for up to ``steps`` steps on ``scenario`` of the env's set:
    observations o_0..o_T (image, vector), actions a_0..a_{T-1}, rewards r_0..r_{T-1}."""
    obs, _ = env.reset(options={"scenario": scenario})
    action_dim = env.action_space.shape[0]
    state, prev, first = agent.initial_state(1), np.zeros((1, action_dim), np.float32), True
    images, vectors, actions, rewards = [obs["image"]], [obs["vector"]], [], []
    end = "running"
    for _ in range(steps):
        action, state = agent.act({k: v[None] for k, v in obs.items()}, prev, np.array([first]), state, explore=False)
        obs, reward, terminated, truncated, info = env.step(action[0])
        images.append(obs["image"])
        vectors.append(obs["vector"])
        actions.append(np.asarray(action[0], np.float32))
        rewards.append(float(reward))
        prev, first = action.astype(np.float32), False
        if terminated or truncated:
            from dreamer_sac.training.evaluation import end_state

            end = end_state(info)
            break
    return {"image": np.stack(images), "vector": np.stack(vectors).astype(np.float32),
            "action": np.stack(actions) if actions else np.zeros((0, action_dim), np.float32),
            "reward": np.asarray(rewards, np.float64), "end": end}


def imagine_episode(agent, episode: Mapping[str, np.ndarray], context: int, horizon: int) -> Dict[str, Any]:
    """Context = the first ``context`` observations; imagined under the episode's own actions."""
    steps = len(episode["action"])
    if context < 1:
        raise ConfigError(f"--context {context}: must be at least 1")
    if horizon < 1:
        raise ConfigError(f"--horizon {horizon}: must be at least 1")
    if steps < context:
        raise ConfigError(f"the episode ended after {steps} steps, before the {context} context steps: "
                          f"use a smaller --context or another --scenario")
    h = min(horizon, steps - context + 1)
    ctx = {"image": episode["image"][:context], "vector": episode["vector"][:context],
           "action": episode["action"][:context - 1]}
    imag = imagine(agent, ctx, episode["action"][context - 1: context - 1 + h])
    return {"imagination": imag, "horizon": h, "context": context,
            "real_image": episode["image"][: context + h], "real_reward": episode["reward"][context - 1: context - 1 + h]}


# ----------------------------------------------------------------------------- the video
def imagination_frames(result: Mapping[str, Any], title: str = "") -> List[np.ndarray]:
    """One RGB frame per row: real top-down frame above the model's, the reward per step beneath
    (real vs predicted, cursor at the current step). Context rows show the posterior reconstruction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamer_sac.training.evaluation import topdown_to_rgb

    imag: Imagination = result["imagination"]
    c, h = result["context"], result["horizon"]
    real = result["real_image"]
    model = np.concatenate([imag.context_image[:-1], imag.image], axis=0)  # rows 0..c-1+h
    steps = np.arange(h)
    frames = []
    fig = plt.figure(figsize=(3.2, 5.4), dpi=100)
    for row in range(c + h):
        fig.clf()
        grid = fig.add_gridspec(3, 1, height_ratios=[1, 1, 0.9], hspace=0.35)
        imagined = row >= c
        for i, (img, label) in enumerate(((real[row], "real"),
                                          (model[row], f"imagined +{row - c + 1}" if imagined else "model (context)"))):
            ax = fig.add_subplot(grid[i])
            ax.imshow(topdown_to_rgb(img), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(label, fontsize=8, color="tab:red" if (i == 1 and imagined) else "black")
        ax = fig.add_subplot(grid[2])
        ax.plot(steps, result["real_reward"], color="black", lw=1.2, label="real")
        ax.plot(steps, imag.reward, color="tab:red", lw=1.2, ls="--", label="predicted")
        k = row - (c - 1)
        if 0 <= k < h:
            ax.axvline(k, color="tab:blue", lw=0.8)
        ax.set_xlabel("open-loop step", fontsize=7)
        ax.set_ylabel("reward", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6, loc="best")
        if title:
            fig.suptitle(title, fontsize=7)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return frames


def write_gif(frames: List[np.ndarray], path: Path, fps: int = 5) -> Path:
    """The frames as a looping GIF, written atomically (the evaluation's video writer, unscaled)."""
    from dreamer_sac.training.evaluation import write_video

    return write_video(frames, path, fps=max(fps, 1), scale=1)


def main(args) -> int:
    """``dreamer-sac imagine RUN [--scenarios test] [--scenario 0] [--context 5] [--horizon 30]``."""
    from dreamer_sac.envs.config import ScenarioSet
    from dreamer_sac.envs.workers import EnvFactory, EnvWorker
    from dreamer_sac.training.run import load_agent
    from dreamer_sac.utils.atomic import atomic_write_json, json_safe

    if args.context < 1 or args.horizon < 1:
        raise ConfigError(f"--context {args.context} --horizon {args.horizon}: both must be at least 1")
    scenarios = ScenarioSet.named(args.scenarios)
    if not 0 <= args.scenario < scenarios.num_scenarios:
        raise ConfigError(f"--scenario {args.scenario}: the {args.scenarios!r} set has scenarios "
                          f"0..{scenarios.num_scenarios - 1}")
    cfg, agent, step, run_dir = load_agent(args.path, device=args.device)
    world_model_of(agent)  # a model-free run fails here, before the simulator starts
    torch.set_num_threads(cfg.train.resolved_threads)
    t0 = time.perf_counter()
    worker = EnvWorker(EnvFactory(cfg.env, scenarios), timeout=cfg.train.env_timeout, name="imagine")
    try:
        episode = record_episode(agent, worker, args.scenario, args.context - 1 + args.horizon)
    finally:
        worker.close()
    result = imagine_episode(agent, episode, args.context, args.horizon)
    imag = result["imagination"]
    path = Path(args.out) if args.out else RunDir(run_dir).imagine_video(args.scenarios)
    title = f"{cfg.algo} step {step}, {args.scenarios} scenario {args.scenario}"
    write_gif(imagination_frames(result, title), path, fps=args.fps)
    err = np.abs(imag.reward - result["real_reward"])
    summary = {"run": str(run_dir), "algo": cfg.algo, "preset": cfg.preset, "seed": cfg.seed, "step": step,
               "scenarios": args.scenarios, "scenario": args.scenario,
               "map_seed": scenarios.start_seed + args.scenario, "context": args.context, "horizon": result["horizon"],
               "episode_end": episode["end"], "reward_real": result["real_reward"].tolist(),
               "reward_pred": imag.reward.tolist(), "cont_pred": imag.cont.tolist(),
               "reward_mae": float(err.mean()), "gif": path.name, "seconds": time.perf_counter() - t0}
    atomic_write_json(path.with_suffix(".json"), json_safe(summary))
    print(f"[imagine] {cfg.algo} step {step}: context {args.context}, {result['horizon']} open-loop steps on "
          f"{args.scenarios} scenario {args.scenario}; |r_pred - r_real| {summary['reward_mae']:.3f} per step")
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0
