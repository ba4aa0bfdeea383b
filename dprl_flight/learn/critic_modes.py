"""The registry of critic input modes (train.privileged): what each critic reads and how it is built.

A new mode is one entry here: the config accepts it, the buffer stores the fields it names (features.buffer_fields),
the learner routes them to it (td3.TD3.update) and the networks build it (networks.TwinCritic). Torch-free, so
that the config can validate against it without loading the networks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["CriticMode", "CRITIC_MODES", "CRITIC_MODE_NAMES"]


@dataclass(frozen=True)
class CriticMode:
    """One way for the critic to see the world."""

    inputs: tuple[str, ...]
    """Buffer fields the critic reads (features.py documents each), in this order: image fields (`*depth`) go
    through a DepthEncoder each, vector fields are concatenated as they are."""
    network: Literal["cnn", "mlp"]
    """`cnn`: a DepthEncoder per image input (the paper's critic); `mlp`: no CNN, vector inputs only (compact)."""
    privileged: bool
    """Whether it sees information the actor does not (clean depth/state, map features)."""
    description: str


CRITIC_MODES: dict[str, CriticMode] = {
    "none": CriticMode(("depth", "state"), "cnn", False,
                       "plain TD3: the critic sees what the actor sees (its own CNN on the noisy depth)"),
    "clean": CriticMode(("clean_depth", "clean_state"), "cnn", True,
                        "the paper's DPRL critic: its own CNN on the clean depth + the clean state"),
    "clean+noisy": CriticMode(("depth", "state", "clean_depth", "clean_state"), "cnn", True,
                              "the official code's critic: a CNN on each of the noisy and the clean depth"),
    "compact": CriticMode(("clean_state", "priv"), "mlp", True,
                          "an MLP on the clean state + map features (clean range profile, nearest obstacle)"),
    "noisy-compact": CriticMode(("state", "noisy_profile"), "mlp", False,
                                "the same MLP on the actor's noisy state + a range profile read from the noisy depth"),
}

CRITIC_MODE_NAMES: tuple[str, ...] = tuple(CRITIC_MODES)
