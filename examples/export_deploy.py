"""Train, export to ONNX, and run the exported policy with onnxruntime alone.

The deploy half imports neither helmsman nor torch: the robot side needs the .onnx file and an
ONNX runtime. The graph takes raw observations and returns actions in the env's units.

    python examples/export_deploy.py            # 10,000 env steps
    HELMSMAN_EXAMPLE_STEPS=500 python examples/export_deploy.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np

STEPS = int(os.environ.get("HELMSMAN_EXAMPLE_STEPS", "10000"))
RUN = Path("runs/example-export")


def train_and_export() -> Path:
    import helmsman
    from helmsman.tools.export import export_policy

    helmsman.train("sac", "Pendulum-v1", steps=STEPS, run_dir=str(RUN))
    result = export_policy(RUN, "onnx")
    print(f"exported to {result.path}")
    return Path(result.path)


def deploy(path: Path, episodes: int = 3) -> list[float]:
    """The control loop with onnxruntime only, fed as the contract beside the file says."""
    import onnxruntime as ort

    contract = json.loads(path.with_name(path.name + ".json").read_text())
    inputs = [spec["name"] for spec in contract["inputs"]]
    assert inputs == ["obs"], f"a filtered policy needs prev_action and episode_start: {inputs}"
    session = ort.InferenceSession(str(path))
    env = gym.make(contract.get("env", "Pendulum-v1"))
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            (action,) = session.run(["action"], {"obs": obs[None].astype(np.float32)})
            obs, reward, terminated, truncated, _ = env.step(action[0])
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


if __name__ == "__main__":
    returns = deploy(train_and_export())
    print("returns with onnxruntime:", [round(r, 1) for r in returns])
