"""Bitwise fingerprint of the project's numerics, for changes that must not move a number.

Prints one SHA-256 prefix per item: a PID closed loop and its gradient, the tuned PID and
PID+R (tiny budgets), tiny PPO / MLP / SAC / resonator runs (curve, weights, a held-out
trace), tiny BPTT runs (the neuralized PID's, the MLP's) and the env's observations and
rewards. Run it before and after a change and diff the two outputs (``make fingerprint >
before.txt``); a speed-up that keeps every hash keeps every table number. Deterministic on
a given machine.
"""

from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from budgets import TINY, TINY_PPO, TINY_SAC  # noqa: E402

from mu2e_ablate.agents.bptt import train_bptt  # noqa: E402
from mu2e_ablate.agents.controller import PolicyController  # noqa: E402
from mu2e_ablate.agents.training import train_agent  # noqa: E402
from mu2e_ablate.config.compose import compose_run  # noqa: E402
from mu2e_ablate.controllers.gains import tuned_gains, tuned_pidr  # noqa: E402
from mu2e_ablate.controllers.pid import PidController  # noqa: E402
from mu2e_ablate.envs import Mu2eSpillVecEnv  # noqa: E402
from mu2e_ablate.experiment.ceilings import ceiling_config  # noqa: E402
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance  # noqa: E402
from mu2e_ablate.sim.seeding import Purpose  # noqa: E402
from mu2e_ablate.task.closed_loop import run_closed_loop  # noqa: E402
from mu2e_ablate.task.features import resonator_bank  # noqa: E402
from mu2e_ablate.util.process import configure_process  # noqa: E402


def digest(*arrays) -> str:
    """First 16 hex digits of the SHA-256 of the arrays as float64 bytes."""
    sha = hashlib.sha256()
    for a in arrays:
        if isinstance(a, torch.Tensor):
            a = a.detach().cpu().numpy()
        sha.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return sha.hexdigest()[:16]


def main() -> None:
    configure_process()
    out: dict[str, str] = {}
    results = tempfile.mkdtemp(prefix="mu2e-fingerprint-")
    seed = ["seed=3", f"results_dir={results}"]
    _, run = compose_run(["experiment=headline", *seed, *TINY_PPO])
    model = ReducedSpillModel(run.sim)
    spills = draw_disturbance(run.sim, [Episode(3, Purpose.EVAL, i) for i in range(6)])
    gains_t = torch.tensor([0.1, 0.02, 0.05], dtype=model.dtype, requires_grad=True)
    trace = run_closed_loop(model, spills, PidController(gains_t))
    trace.sdf(run.sim.fill_bins).mean().backward()
    out["pid_trace"] = digest(trace.delivered, trace.observed, trace.command)
    out["pid_grad"] = digest(gains_t.grad)
    gains, pidr = tuned_gains(run, show_progress=False), tuned_pidr(run, show_progress=False)
    out["tuned_pid"] = digest([gains.kp, gains.ki, gains.kd])
    out["pidr"] = digest(pidr.weights, pidr.bias)
    with torch.no_grad():
        out["pidr_loop"] = digest(run_closed_loop(model, spills, pidr).delivered)
    for name, budget in [
        ("headline", TINY_PPO),
        ("resonator", TINY_PPO),
        ("nn", TINY_PPO),
        ("sac", TINY_SAC),
        ("resonator_sac", TINY_SAC),
    ]:
        _, cfg = compose_run([f"experiment={name}", *seed, *budget])
        result = train_agent(cfg, gains, Path(results) / name)
        policy = result.model.policy
        agent = PolicyController(policy, cfg.state.features, resonator_bank(cfg.state, cfg.sim))
        with torch.no_grad():
            delivered = run_closed_loop(model, spills, agent).delivered
        curve = [v for point in result.curve for v in point]
        out[name] = digest(curve, *policy.parameters(), delivered)
    for name in ("bptt_headline", "bptt_resonator"):
        _, cfg = compose_run(
            [f"experiment={name}", *seed, *TINY, "train.bptt_steps=3", "algo.curve_every=1"]
        )
        result = train_bptt(cfg, gains)
        curve = [v for point in result.curve for v in point]
        out[name] = digest(curve, *result.model.policy.parameters())
    # The MLP's ceiling: BPTT through the compiled actor loop (reverse mode)
    _, cfg = compose_run(["experiment=nn", *seed, *TINY, "train.bptt_steps=3"])
    result = train_bptt(ceiling_config(cfg), gains)
    curve = [v for point in result.curve for v in point]
    out["bptt_nn"] = digest(curve, *result.model.policy.parameters())
    _, cfg = compose_run(["experiment=resonator", *seed, *TINY_PPO])
    env = Mu2eSpillVecEnv(cfg.sim, cfg.state, cfg.reward, 3, 4)
    rng = np.random.default_rng(0)
    frames = [env.reset()]
    for _ in range(cfg.sim.n_steps):
        obs, reward, _, _ = env.step(rng.uniform(-0.2, 0.2, (4, 1)).astype(np.float32))
        frames += [obs, reward]
    out["env"] = digest(*frames)
    for key, value in out.items():
        print(key, value)


if __name__ == "__main__":
    main()
