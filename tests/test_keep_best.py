"""``algo.keep_best``: an ARS run ends with the actor of its best learning-curve point."""

import torch
from budgets import tiny_run

from mu2e_ablate.agents.training import train_agent
from mu2e_ablate.controllers.gains import tuned_gains


def test_keep_best_ends_with_the_best_curve_points_actor(tmp_path, pid_results):
    # Steps large enough that the curve moves; 8 curve points over the budget.
    args = ["experiment=ars_headline", "seed=0", "algo.learning_rate=0.05", "algo.delta_std=0.02"]
    args += ["train.timesteps=27520", "train.curve_every=3440", "train.curve_episodes=4"]
    results = {}
    for keep in (False, True):
        run = tiny_run(tmp_path / str(keep), pid_results, *args, f"algo.keep_best={keep}")
        result = train_agent(run, tuned_gains(run, show_progress=False), tmp_path)
        results[keep] = result
    last, best = results[False], results[True]
    assert last.curve == best.curve  # the same search; only the actor kept differs
    values = [v for _, v in best.curve]
    assert last.selected_timesteps is None
    assert max(values) > values[-1], "the tiny search must end below its best for this test"
    chosen = values.index(max(values))
    assert best.selected_timesteps == best.curve[chosen][0]
    # The kept actor scores its curve point again, and ARS's own flat copy is that actor.
    from mu2e_ablate.agents.training import LearningCurve

    curve = LearningCurve(run, run.train.curve_every)
    assert curve.score(best.model.policy) == max(values)
    flat = torch.nn.utils.parameters_to_vector(best.model.policy.parameters()).detach()
    assert torch.equal(best.model.weights, flat)
    assert curve.score(last.model.policy) == values[-1]
