"""The compiled env step (``task.compiled_spills``) against the torch task it replaces."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mu2e_ablate.config.presets import load_sim_config, resolve_state
from mu2e_ablate.config.schema import EmaReward, SumReward
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.spill_task import NonFiniteError, SpillTask

BATCH = 6


def batch_episodes(n: int = BATCH) -> list[Episode]:
    return [Episode(i % 9, Purpose.BENCH, i) for i in range(n)]


def commands(n_steps: int, seed: int) -> np.ndarray:
    """Random commands (B, n_steps) of which a quarter lie beyond [-1, 1] (the clip)."""
    return np.random.default_rng(seed).uniform(-1.4, 1.4, (n_steps, BATCH))


def roll(task: SpillTask, actions: np.ndarray) -> dict[str, np.ndarray]:
    """One whole spill: observations (incl. the first), rewards, rates, truncation flags."""
    out: dict[str, list] = {"obs": [task.reset(batch_episodes()).double().numpy()]}
    for key in ("reward", "observed", "delivered", "truncated"):
        out[key] = []
    for a in actions:
        r = task.step(torch.from_numpy(a))
        out["obs"].append(r.observation.double().numpy())
        out["reward"].append(r.reward.double().numpy())
        out["observed"].append(r.spill_rate.double().numpy())
        out["delivered"].append(r.delivered_rate.double().numpy())
        out["truncated"].append(r.truncated)
    return {k: np.array(v) for k, v in out.items()}


CASES = [
    # (state, latency_steps, fill_bins, reward)
    ("pid_act", 3, 6, EmaReward(alpha=0.1)),
    ("pid_act", 0, 0, SumReward()),
    ("cd_over1", 3, 6, EmaReward(alpha=0.9)),
    ("pid_act_res", 2, 6, EmaReward(alpha=0.1)),
    ("pid", 1, 0, SumReward()),
]


@pytest.mark.parametrize("state, latency, fill, reward", CASES)
def test_compiled_task_matches_torch_task_in_float64(state, latency, fill, reward):
    sim = load_sim_config("mu2e", dtype="float64", latency_steps=latency, fill_bins=fill)
    state_cfg = resolve_state(state)
    compiled = SpillTask(sim, state_cfg, reward)
    reference = SpillTask(sim, state_cfg, reward, compiled=False)
    assert compiled._compiled is not None and reference._compiled is None
    actions = commands(sim.n_steps, seed=latency + fill)
    got, want = roll(compiled, actions), roll(reference, actions)
    assert got["obs"].shape == want["obs"].shape == (sim.n_steps + 1, BATCH, compiled.n_features)
    for key in ("obs", "reward", "observed", "delivered"):
        # 1e-10: rounding only; the resonators (gain ~1/(1 - pole) = 200) amplify it to ~5e-11.
        np.testing.assert_allclose(got[key], want[key], rtol=1e-10, atol=1e-12, err_msg=key)
    assert list(got["truncated"]) == list(want["truncated"]) == [False] * (sim.n_steps - 1) + [True]
    # The clip and the control act: the commands move the spill away from the fixed-command one.
    assert (
        np.abs(got["delivered"][-100:] - roll(compiled, 0 * actions)["delivered"][-100:]).max()
        > 1e-3
    )


def test_compiled_float32_config_agrees_with_torch_float32_to_its_rounding():
    sim = load_sim_config("mu2e")
    assert sim.dtype == "float32"
    state_cfg = resolve_state("pid_act_res")
    reward = EmaReward(alpha=0.1)
    actions = commands(sim.n_steps, seed=5)
    compiled = SpillTask(sim, state_cfg, reward)
    assert compiled.reset(batch_episodes()).dtype == torch.float64  # the kernel's own precision
    got = roll(compiled, actions)
    want = roll(SpillTask(sim, state_cfg, reward, compiled=False), actions)
    np.testing.assert_allclose(got["delivered"], want["delivered"], rtol=2e-4, atol=2e-5)
    np.testing.assert_allclose(got["reward"], want["reward"], rtol=2e-4, atol=2e-5)
    # Features are of order 1; float32 rounding in the torch resonators (gain ~200) reaches 8e-4.
    np.testing.assert_allclose(got["obs"], want["obs"], rtol=0, atol=3e-3)


def test_tracking_backend_keeps_the_torch_task():
    sim = load_sim_config("mu2e", backend="tracking")
    task = SpillTask(sim, resolve_state("pid_act"), EmaReward(alpha=0.1))
    assert task._compiled is None
    with pytest.raises(TypeError, match="compiled=True needs sim.backend=reduced"):
        SpillTask(sim, resolve_state("pid_act"), EmaReward(alpha=0.1), compiled=True)


def test_compiled_task_refuses_misuse_with_clear_errors():
    sim = load_sim_config("mu2e")
    task = SpillTask(sim, resolve_state("pid_act"), EmaReward(alpha=0.1))
    with pytest.raises(RuntimeError, match="reset"):
        task.step(torch.zeros(BATCH))
    task.reset(batch_episodes())
    bad = torch.zeros(BATCH)
    bad[2] = float("nan")
    with pytest.raises(NonFiniteError, match="non-finite command at step 0"):
        task.step(bad)
    assert task.step_index == 0  # the refused command changed nothing
    with pytest.raises(ValueError, match=r"expected \(6,\)"):
        task.step(torch.zeros(BATCH + 1))
    for _ in range(sim.n_steps):
        task.step(torch.zeros(BATCH))
    with pytest.raises(IndexError, match="spill is over"):
        task.step(torch.zeros(BATCH))


def test_every_feature_code_is_one_enumeration_of_both_sides():
    """The torch side's feature names are the config's, each with its codes in the kernels'
    one enumeration; every code is some feature's, and every (B,)-valued feature has a scale."""
    from mu2e_ablate.config.schema import STATE_FEATURES
    from mu2e_ablate.task import features as feat
    from mu2e_ablate.task.kernels import Column

    assert tuple(feat.FEATURE_CODES) == STATE_FEATURES
    assert sorted(c for codes in feat.FEATURE_CODES.values() for c in codes) == list(Column)
    single = [name for name, codes in feat.FEATURE_CODES.items() if len(codes) == 1]
    assert list(feat.FEATURE_SCALES) == single
    assert feat.FEATURE_CODES[feat.RESONATOR_TOKEN] == (Column.Ra, Column.Rb)


def test_an_unknown_feature_code_or_name_is_refused_where_the_kernel_inputs_are_built():
    """A code outside ``kernels.Column`` (or a name outside the features) is refused in one
    line naming it and what is accepted, and the kernels raise on one that reaches them:
    never a column of zeros or of another feature."""
    from mu2e_ablate.task.kernel_inputs import FeatureColumns
    from mu2e_ablate.task.kernels import UNKNOWN_CODE, fill_observation

    def columns(codes: list[int]) -> FeatureColumns:
        n = len(codes)
        return FeatureColumns(
            np.array(codes, np.int64), np.zeros(n, np.int64), np.ones(n), np.zeros(0), 0.0
        )

    assert columns([0, 1, 2, 3, 4, 5]).n_columns == 6
    with pytest.raises(ValueError) as refused:
        columns([0, 8, 1])
    message = str(refused.value)
    assert "\n" not in message and "code 8 (column 1)" in message
    assert "accepted 0 (P), 1 (I), 2 (D), 3 (Act), 4 (CD), 5 (Over1), 6 (Ra), 7 (Rb)" in message
    with pytest.raises(KeyError) as refused_name:
        FeatureColumns.of(["P", "Q", "D"], None)
    message = str(refused_name.value)
    assert "'Q'" in message and "accepted P, I, D, Act, CD, Over1, Res" in message
    # The kernels' own guard, for arguments that did not come through FeatureColumns.
    memory, res = np.ones((2, 7)), np.ones((2, 1))
    observation = np.full((2, 1), np.nan)
    for code in (-1, 8, 99):
        with pytest.raises(ValueError, match="unknown feature column code"):
            fill_observation(
                memory,
                res,
                res,
                1,
                np.array([code]),
                np.zeros(1, np.int64),
                np.ones(1),
                observation,
            )
    assert "kernels.Column" in UNKNOWN_CODE
