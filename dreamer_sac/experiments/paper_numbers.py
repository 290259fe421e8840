"""Every number the paper reports in Sec. 4 (its tables and the values its figure captions and text
quote), so the report can print them beside ours. Source: the paper (Dreamer-SAC, Sec. 4).

Keys follow our own names: algorithms as in ``dreamer_sac.presets.ALGOS``, Table 2 metrics as in
:func:`dreamer_sac.training.evaluation.summarize_episodes`, ablation rows by their paper IDs.
"""

from __future__ import annotations

from typing import Dict

# Sec. 4.2, Fig. 3: final average training return of each method (40k env steps, paper preset).
FINAL_RETURN: Dict[str, float] = {"dreamer-sac": 371.4, "dreamerv3": 189.2, "sac": 134.5, "ppo": 65.5}

# Table 2: generalization on the ~3x longer road network (`long` scenarios), 50 trials each.
TABLE2_METRICS: Dict[str, str] = {  # our metric key -> column title of the paper
    "collision_per_km": "Collision (/km)",
    "out_of_road_per_km": "Out-of-road (/km)",
    "avg_speed_kmh": "Avg Speed (km/h)",
    "avg_distance_m": "Avg Dist (m)",
    "max_distance_m": "Max Dist (m)",
}
TABLE2: Dict[str, Dict[str, float]] = {
    "dreamer-sac": {"collision_per_km": 1.56, "out_of_road_per_km": 1.37, "avg_speed_kmh": 25.5,
                    "avg_distance_m": 320.8, "max_distance_m": 951.6},
    "dreamerv3": {"collision_per_km": 2.88, "out_of_road_per_km": 1.76, "avg_speed_kmh": 39.7,
                  "avg_distance_m": 215.5, "max_distance_m": 515.2},
    "sac": {"collision_per_km": 1.68, "out_of_road_per_km": 8.85, "avg_speed_kmh": 28.0,
            "avg_distance_m": 95.0, "max_distance_m": 348.0},
    "ppo": {"collision_per_km": 3.72, "out_of_road_per_km": 4.03, "avg_speed_kmh": 25.1,
            "avg_distance_m": 129.1, "max_distance_m": 369.6},
}

# Sec. 4.3, Fig. 4: average return vs rollout horizon H (only these three values are quoted; the
# figure also shows H = 1, 3, 10, 15, whose values the text does not give).
HORIZON_RETURN: Dict[int, float] = {0: -2.6, 5: 371.4, 20: 285.6}
HORIZONS = (0, 1, 3, 5, 10, 15, 20)  # the H values of Fig. 4 / Fig. 5

# Table 3: ablations (return = average over 50 trajectories). The configuration columns are kept
# as printed so the grid's cells can be checked against them.
TABLE3: Dict[str, Dict[str, object]] = {
    "A1": {"horizon": 1, "use_real": False, "grad_heads": ("decoder", "reward", "cont"), "td_target": "1step",
           "latent": "discrete", "return": 167.3},
    "A2": {"horizon": 1, "use_real": True, "grad_heads": ("decoder", "reward", "cont"), "td_target": "1step",
           "latent": "discrete", "return": 226.2},
    "A3": {"horizon": 5, "use_real": True, "grad_heads": ("decoder", "reward", "cont"), "td_target": "nstep",
           "latent": "discrete", "return": 371.4},
    "A4": {"horizon": 5, "use_real": False, "grad_heads": ("decoder", "reward", "cont"), "td_target": "nstep",
           "latent": "discrete", "return": 347.5},
    "A5": {"horizon": 5, "use_real": True, "grad_heads": ("reward", "cont"), "td_target": "nstep",
           "latent": "discrete", "return": -5.6},
    "A6": {"horizon": 5, "use_real": True, "grad_heads": ("decoder",), "td_target": "nstep",
           "latent": "discrete", "return": 280.8},
    "A7": {"horizon": 5, "use_real": True, "grad_heads": ("decoder", "reward", "cont"), "td_target": "1step",
           "latent": "discrete", "return": 331.6},
    "A8": {"horizon": 5, "use_real": True, "grad_heads": ("decoder", "reward", "cont"), "td_target": "nstep",
           "latent": "gaussian", "return": 303.4},
}

# Sec. 4.5, Fig. 6: model bias over rollout depth (512 replay trajectories, recorded actions).
# Only the first and the fifth predicted step are quoted.
BIAS: Dict[str, Dict[int, float]] = {
    "cosine_deter": {1: 0.438, 5: 0.371},  # cosine similarity of real vs predicted hidden states
    "reward_mae": {1: 0.855, 5: 3.698},  # mean |r_pred - r_real|
}
BIAS_TRAJECTORIES = 512
BIAS_HORIZON = 5

# Sec. 4.1: training budget and size of the paper's setup.
PAPER_SETUP: Dict[str, object] = {"env_steps": 40_000, "parameters": 13_000_000, "test_scenarios": 50,
                                  "train_scenarios": 10, "eval_episodes": 50}
