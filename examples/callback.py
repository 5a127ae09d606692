"""A callback that watches a run and stops it early once it is good enough.

Every hook is optional: ``on_log`` sees each metrics row as it is logged, ``on_evaluation`` each
evaluation, ``on_checkpoint`` each checkpoint; a hook returning True stops the run, which stays
resumable (``helmsman train --resume``).

    python examples/callback.py            # up to 20,000 env steps
    HELMSMAN_EXAMPLE_STEPS=500 python examples/callback.py
"""

from __future__ import annotations

import os

STEPS = int(os.environ.get("HELMSMAN_EXAMPLE_STEPS", "20000"))


class StopWhenGood:
    """Stop once the evaluation return passes ``threshold``; keep the history."""

    def __init__(self, threshold: float) -> None:
        self.threshold = threshold
        self.history: list[tuple[int, float]] = []
        self.rows = 0

    def on_log(self, step, metrics):
        self.rows += 1

    def on_evaluation(self, step, result):
        self.history.append((step, result["mean_return"]))
        print(f"step {step}: eval return {result['mean_return']:.1f}")
        return result["mean_return"] > self.threshold


def main() -> None:
    import helmsman

    watcher = StopWhenGood(threshold=-200.0)
    run = helmsman.train("sac", "Pendulum-v1", steps=STEPS, run_dir="runs/example-callback",
                         callbacks=[watcher], eval_every=max(STEPS // 10, 1_000), eval_episodes=5)
    print(f"{len(watcher.history)} evaluations, {watcher.rows} metrics rows; "
          f"stopped by: {run.stopped_by or 'the budget'}")
    assert watcher.history, "the callback saw no evaluation"


if __name__ == "__main__":
    main()
