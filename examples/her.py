"""SAC with Hindsight Experience Replay on FetchReach (Gymnasium-Robotics).

The ``fetch`` preset (picked by the env id) turns on ``her`` and ``norm_obs``; the arguments
below spell them out. Needs ``pip install -e ".[robotics]"``.

    python examples/her.py            # 10,000 env steps: success 1.00 from about 3,000 on
    HELMSMAN_EXAMPLE_STEPS=500 python examples/her.py
"""

from __future__ import annotations

import os

STEPS = int(os.environ.get("HELMSMAN_EXAMPLE_STEPS", "10000"))


def main() -> None:
    import helmsman

    run = helmsman.train("sac", "FetchReach-v4", steps=STEPS, run_dir="runs/example-her",
                         her=True, her_k=4, her_strategy="future", norm_obs=True,
                         eval_every=max(STEPS // 5, 1), eval_episodes=5)
    result = run.evaluate(episodes=5)
    print(f"success rate: {result.get('success_rate')}, mean return: {result['mean_return']:.2f}")
    assert "success_rate" in result, "FetchReach reports info['is_success']"


if __name__ == "__main__":
    main()
