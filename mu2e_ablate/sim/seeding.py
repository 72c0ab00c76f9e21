"""Seeds: every random draw in the project comes from a numpy Generator made here.

A *setting seed* fixes the machine setting (the ripple spectrum). An *episode* is one spill
of that setting; its randomness (phase jitter, coloured noise, monitor noise) comes from a
stream keyed by (setting seed, purpose, episode index). Purposes keep training, held-out
evaluation, PID tuning and figures on disjoint spills, so "held-out" is true by
construction rather than by convention.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Purpose(IntEnum):
    """Disjoint episode streams of one setting."""

    TRAIN = 0
    EVAL = 1
    TUNE = 2
    FIGURE = 3
    BENCH = 4
    CURVE = 5


_SETTING_TAG = 0x5E771
_EPISODE_TAG = 0xE9150


def setting_rng(setting_seed: int) -> np.random.Generator:
    """Generator of the machine setting itself (ripple amplitudes and phases)."""
    return np.random.default_rng([_SETTING_TAG, int(setting_seed)])


def episode_rng(setting_seed: int, purpose: Purpose, episode: int) -> np.random.Generator:
    """Generator of one spill's own randomness."""
    return np.random.default_rng([_EPISODE_TAG, int(setting_seed), int(purpose), int(episode)])
