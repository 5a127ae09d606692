"""Short learning tests that fit in CI: SAC must actually learn to swing Pendulum up."""

import pytest

import helmsman


@pytest.mark.slow
def test_sac_learns_pendulum(tmp_path):
    # Small networks and 4,000 steps: about 15 s on 2 cores. Measured over seeds 0-2 these
    # settings reach -151, -178 and -204 at 4,000 steps; a random policy scores about -1,300.
    run = helmsman.train("sac", "Pendulum-v1", steps=4_000, seed=0, run_dir=str(tmp_path / "run"),
                         learning_starts=500, hidden=(64, 64), eval_every=1_000, eval_episodes=5,
                         tensorboard=False)
    curve = run.metrics()["eval/return"]
    first, final = curve[0][1], curve[-1][1]
    assert final > -400, curve
    assert final - first > 700, curve
    # The deterministic policy keeps its quality through save and load.
    loaded = helmsman.load(run.run_dir)
    assert loaded.evaluate(episodes=3, seed=123)["mean_return"] > -400


@pytest.mark.slow
def test_sac_with_a_beta_actor_learns_pendulum(tmp_path):
    # The same settings with --dist beta, in up to twice the Gaussian test's time (the Beta draw,
    # its
    # implicit gradient and its log-density cost more per update). Measured over seeds 0-2 these
    # reach
    # -151, -176 and -358 at 4,000 steps (the squashed Gaussian: -151, -178, -204).
    run = helmsman.train("sac", "Pendulum-v1", steps=4_000, seed=0, run_dir=str(tmp_path / "run"),
                         dist="beta", learning_starts=500, hidden=(64, 64), eval_every=1_000,
                         eval_episodes=5, tensorboard=False, threads=1)
    curve = run.metrics()["eval/return"]
    first, final = curve[0][1], curve[-1][1]
    assert final > -400, curve
    assert final - first > 700, curve
    loaded = helmsman.load(run.run_dir)
    assert type(loaded.policy).__name__ == "BetaActor"
    assert loaded.evaluate(episodes=3, seed=123)["mean_return"] > -400
