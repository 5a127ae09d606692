"""How steep is a trained critic in the action? For stored TD3 runs: mean |Q|, std Q and
``E ||dQ/da||`` (on the ``[-1, 1]`` action scale) of the first critic at the actor's actions, on
4,096 states drawn from the run's own replay buffer. A fixed CAPS weight trades action distance
against this slope, so its ratio between envs is what a fixed weight gets wrong (benchmarks/RESULTS.md,
"CAPS weights relative to Q's slope").

    python -m benchmarks.caps_q_slope benchmarks/out/smoothness/runs/TD3-Pendulum-v1-s0 ...
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from helmsman.algos import get
from helmsman.caps import q_and_slope
from helmsman.checkpoints import load_checkpoint
from helmsman.runs import RunDir


def measure(run_dir: Path, states: int = 4096) -> dict[str, float]:
    spec = get("td3")
    ckpt = load_checkpoint(RunDir(run_dir).last, algo=spec.name)
    algo = spec.build(spec.config_from_run(run_dir), ckpt["obs_dim"], ckpt["action_dim"], ckpt["action_low"],
                      ckpt["action_high"], torch.device("cpu"))
    agent = algo.agent
    agent.load_state_dict(ckpt["agent"])
    buffer = ckpt["buffer"]
    obs = torch.as_tensor(buffer["obs"][: int(buffer["size"])], dtype=torch.float32)
    obs = obs[torch.randint(0, len(obs), (states,), generator=torch.Generator().manual_seed(0))]
    action = agent.actor(obs).detach()
    q, slope = q_and_slope(lambda a: agent.critic(obs, a, members=1)[0], action)
    q = q.detach()
    return {"mean_abs_q": float(q.abs().mean()), "std_q": float(q.std()), "slope": float(slope),
            "slope_per_abs_q": float(slope / q.abs().mean())}


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    for run in argv:
        m = measure(Path(run))
        print(f"{Path(run).name:32s} mean|Q| {m['mean_abs_q']:8.3f}  std Q {m['std_q']:7.3f}  "
              f"E||dQ/da|| {m['slope']:7.3f}  slope / mean|Q| {m['slope_per_abs_q']:.4f}")


if __name__ == "__main__":
    main(sys.argv[1:])
