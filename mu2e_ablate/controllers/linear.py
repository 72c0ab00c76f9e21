"""Linear spill regulator over scaled state features, a = w . f + b: the PID+R baseline
(a PID plus damped resonators at the mains harmonics, one gain set for every setting)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mu2e_ablate.task import features as feat


class LinearController:
    """``a = w . feature_vector(state, names) + b``; ``weights``/``bias`` may require grad."""

    def __init__(
        self,
        weights: torch.Tensor,
        bias: torch.Tensor,
        feature_names: Sequence[str],
        resonators: feat.ResonatorBank | None,
    ) -> None:
        self.weights, self.bias = weights, bias
        self.feature_names = list(feature_names)
        self.resonators = resonators
        """The resonators behind a ``Res`` feature (the closed loop builds the feature state with them)."""

    def __call__(self, state: feat.FeatureState) -> torch.Tensor:
        features = feat.feature_vector(state, self.feature_names)
        return features @ self.weights.to(features.dtype) + self.bias.to(features.dtype)
