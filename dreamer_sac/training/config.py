"""Configuration of the training loop (what the loop does, not what the agent learns)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional


@dataclass
class TrainConfig:
    total_steps: int = field(default=40_000, metadata={"range": ">= 1", "help": "Environment steps to train for (paper: 40,000)."})
    prefill: int = field(default=1_000, metadata={"range": ">= 0", "help": "Random-action env steps before learning starts (not in paper)."})
    prefill_policy: str = field(
        default="random",
        metadata={"help": "How the prefill steps act: 'random' = uniform actions (they mostly leave the road slowly); "
                          "'scripted' = the environment's scripted_action(speed_kmh) (MetaDrive: a pure-pursuit lane "
                          "follower without obstacle avoidance, which runs into slower traffic) plus N(0, 0.1) noise, "
                          "at a target speed drawn per episode, so the world model sees vehicle crashes from the "
                          "start (issue 12, cause 6). Not in the paper.",
                  "choices": ("random", "scripted")})
    prefill_speed_kmh: float = field(
        default=40.0, metadata={"range": "> 0", "help": "prefill_policy='scripted': mean target speed; each episode "
                                                        "draws its own uniformly from [0.5, 1.5] x this."})
    train_ratio: float = field(
        default=1.0, metadata={"range": "> 0", "help": "Training iterations per env step after prefill (paper: 1, Algorithm 1). "
                                       "0.25 = one iteration every 4 steps; 2 = two per step."})
    batch_size: int = field(default=16, metadata={"range": ">= 1", "help": "Replay segments per iteration B (paper: 16)."})
    seq_len: int = field(default=32, metadata={"range": ">= 2", "help": "Segment length T (paper: 32)."})
    burn_in: int = field(
        default=0, metadata={"range": ">= 0", "help": "Burn-in rows K sampled before each world-model segment: the RSSM "
                                          "filters them without gradient or loss and the T trained rows continue "
                                          "from their last state instead of starting fresh, so every imagination "
                                          "start and real SAC row has >= K rows of context. Costs K encoder + "
                                          "recurrence rows per segment, forward only. 0 = the paper (segments "
                                          "start fresh). Applies to both world-model agents (docs/world_model.md)."})
    terminal_fraction: float = field(
        default=0.0, metadata={"range": "[0, 1]", "help": "Share of the B replay segments of a world-model update drawn so that "
                                           "each holds a terminated transition (collision, out of road, arrival) "
                                           "and its final row; 0 = all uniform (paper). Rare terminal rewards "
                                           "(arrival +10) reach the heads more often (docs/world_model.md)."})
    replay_capacity: Optional[int] = field(
        default=None, metadata={"help": "Replay rows; None = total_steps plus room for one final-observation row per episode."})
    eval_every: int = field(default=5_000, metadata={"range": ">= 0", "help": "Env steps between evaluations on the test scenarios (0 = only at the end)."})
    eval_episodes: int = field(default=50, metadata={"range": ">= 1", "help": "Episodes per evaluation (paper: 50 test scenarios)."})
    final_eval_episodes: Optional[int] = field(default=None, metadata={"range": ">= 0", "help": "Episodes of the final evaluation (None = eval_episodes, 0 = none)."})
    val_every: int = field(default=0, metadata={"range": ">= 0", "help": "Env steps between validations of the current policy on the `val` scenarios (map seeds 500-519: neither training nor test); the one with the best mean return is kept as RUN/best/ and evaluated on the test scenarios at the end (best_eval in train_summary.json). 0 = off: the final policy only, as the paper reports (docs/training.md, Model selection)."})
    val_episodes: int = field(default=20, metadata={"range": ">= 1", "help": "Episodes per validation (train.val_every), one per val scenario."})
    eval_workers: int = field(default=2, metadata={"range": ">= 1", "help": "Simulator worker processes per evaluation and validation (never more than its episodes): the episodes go to the next free worker and the policy acts for each at batch 1, so the deterministic policy's results equal one worker's, in less wall time where the simulator dominates (docs/infrastructure.md)."})
    val_from: int = field(default=0, metadata={"range": ">= 0", "help": "First env step at which train.val_every validates; earlier policies are no candidates."})
    checkpoint_every: int = field(default=5_000, metadata={"range": ">= 0", "help": "Env steps between checkpoints (0 = only at the end)."})
    keep_checkpoints: int = field(default=2, metadata={"range": ">= 1", "help": "Checkpoints kept on disk (oldest deleted)."})
    log_every: int = field(default=500, metadata={"range": ">= 0", "help": "Env steps between train/ metric lines."})
    async_env: bool = field(default=True, metadata={"help": "Run the training simulator in its own worker process (a hung or "
                                                            "crashed simulator is restarted, see env_timeout); false = in this "
                                                            "process (tests)."})
    overlap_env: bool = field(default=True, metadata={
        "help": "With async_env: the learner updates while the simulator steps (one-step replay lag; torch gets all "
                "cores but one). false = the simulator steps first and the update then gets all cores: faster "
                "where the update dominates and cores are few (2 cores: 1.2-1.4x more env steps per second, "
                "docs/performance.md)."})
    env_timeout: float = field(default=120.0, metadata={"help": "Seconds before a silent simulator worker counts as hung and is restarted."})
    max_worker_restarts: int = field(default=20, metadata={"help": "Give up after this many simulator worker restarts."})
    nonfinite: str = field(default="stop", metadata={"help": "On a NaN/inf loss or gradient: save the last good state and stop, or skip the update.",
                                                     "choices": ["stop", "skip"]})
    threads: int = field(default=0, metadata={"range": ">= 0", "help": "torch CPU threads; 0 = auto: all cores but one when the simulator "
                                                      "steps during the update (async_env and overlap_env), else all "
                                                      "cores."})
    precision: str = field(default="auto", metadata={
        "help": "Compute precision: fp32, or bf16 mixed precision (torch.autocast) for the world model's networks "
                "in training, acting and imagination (parameters, optimiser state, losses and distribution math "
                "stay float32). auto = bf16 on CUDA with bf16 support or a CPU with AMX-BF16, else fp32 "
                "(docs/performance.md, Mixed precision).",
        "choices": ["auto", "fp32", "bf16"]})
    deterministic: bool = field(default=False, metadata={"help": "torch.use_deterministic_algorithms (CUDA: slower; see docs/reliability.md)."})
    tensorboard: bool = field(default=True, metadata={"help": "Also write TensorBoard event files."})
    schedule: List[str] = field(default_factory=list, metadata={
        "help": "Config changes during the run: entries STEP:KEY=VALUE (e.g. 30000:sac.tau=0.05) set KEY for the "
                "updates from env step STEP on; only the keys the algorithm reads at every update "
                "(dreamer_sac/training/schedule.py; not in the paper)."})

    @property
    def resolved_threads(self) -> int:
        import os

        if self.threads:
            return self.threads
        cores = os.cpu_count() or 1
        return max(1, cores - 1) if self.overlaps_env else cores

    @property
    def overlaps_env(self) -> bool:
        """Whether the simulator steps while the learner updates (it then needs a core of its own)."""
        return self.async_env and self.overlap_env

    @property
    def replay_rows(self) -> int:
        if self.replay_capacity is not None:
            return self.replay_capacity
        return self.total_steps + max(1_000, self.total_steps // 5)

    CONFIG_BLOCK = "train"  # the name check_fields gives the fields in its messages

    def validate(self) -> None:
        from dreamer_sac.config import ConfigError, check_fields

        from dreamer_sac.training.schedule import parse_schedule

        parse_schedule(self.schedule)  # the form of each entry; the keys are checked by Config.validate
        check_fields(self)  # choices and ranges of the fields' metadata (seq_len >= 2: a real transition needs two rows)
        if self.replay_capacity is not None and self.replay_capacity < (self.burn_in + self.seq_len) * 2:
            raise ConfigError(f"train.replay_capacity={self.replay_capacity}: must hold at least 2 segments of "
                              f"train.burn_in + train.seq_len = {self.burn_in + self.seq_len} rows")
