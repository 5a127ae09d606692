"""Videos while training (``--video-every``): when they are recorded, what they show, that they
change nothing of the run (resume stays exact), where else they go, and the refusals at start."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from conftest import NO_RENDER_MODE_ID, SMALL, assert_same_run, run_cli

from helmsman.algos import ALGORITHMS
from helmsman.errors import HelmsmanError
from helmsman.training.runs import RunDir

pytest.importorskip("imageio_ffmpeg")
os.environ.setdefault("MUJOCO_GL", "egl")  # before the first MuJoCo renderer

PPO_SMALL = dict(n_steps=100, batch_size=50, hidden=(16,), eval_every=300, eval_episodes=1,
                 log_every=100, progress=False, tensorboard=False, seed=0)


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def config(algo: str, run_dir: Path, env: str = "Pendulum-v1", **overrides):
    base = SMALL if algo == "sac" else PPO_SMALL
    return ALGORITHMS[algo].make_config(env, None, run_dir=str(run_dir), threads=1,
                                        **{**base, "steps": 600, **overrides})


def videos(run_dir: Path) -> list[str]:
    return sorted(p.name for p in (run_dir / "videos").glob("*.mp4"))


class Recorded:
    """A callback keeping each video's recording and each evaluation's returns."""

    def __init__(self) -> None:
        self.videos, self.returns = {}, {}

    def on_video(self, step, recording):
        self.videos[step] = recording

    def on_evaluation(self, step, result):
        self.returns[step] = result["returns"]


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_videos_change_nothing_and_a_resume_with_them_is_exact(algo, tmp_path):
    spec = ALGORITHMS[algo]
    plain, straight, cut = tmp_path / "plain", tmp_path / "straight", tmp_path / "cut"
    spec.train(config(algo, plain))
    spec.train(config(algo, straight, video_every=300))
    first = spec.train(config(algo, cut, video_every=300), stop_at=300)
    assert first.interrupted and videos(cut) == ["step-000000300.mp4"]
    resumed = spec.config_from_run(cut)
    assert resumed.video_every == 300  # stored in config.json, so the resume records on
    spec.train(resumed, resume=True)
    assert_same_run(plain, straight)  # videos draw from none of the run's random generators
    assert_same_run(straight, cut)  # and a resume with them is exact
    assert videos(straight) == videos(cut) == ["step-000000300.mp4", "step-000000600.mp4"]
    assert not (plain / "videos").exists()


def test_the_video_is_the_first_episode_of_the_evaluation_it_follows(tmp_path):
    import imageio.v2 as imageio

    seen = Recorded()
    ALGORITHMS["sac"].train(config("sac", tmp_path / "run", video_every=300), callbacks=[seen])
    assert sorted(seen.videos) == [300, 600]
    for step, recording in seen.videos.items():
        assert recording.ep_return == seen.returns[step][0]
        assert recording.frames == 201  # a 200-step Pendulum episode: after reset and each step
        reader = imageio.get_reader(str(recording.path))
        try:
            frames = list(reader.iter_data())
            fps = reader.get_meta_data()["fps"]
        finally:
            reader.close()
        assert len(frames) == 201 and frames[0].ndim == 3 and frames[0].max() > 0
        assert fps == recording.fps == 30  # Pendulum's render_fps


def test_a_video_comes_at_the_first_evaluation_at_or_after_each_multiple(tmp_path):
    run = tmp_path / "run"
    ALGORITHMS["sac"].train(config("sac", run, eval_every=200, video_every=250))
    # evaluations at 200, 400, 600: 400 is the first at or after 250, 600 the first after 500
    assert videos(run) == ["step-000000400.mp4", "step-000000600.mp4"]


def test_mujoco_video_and_tensorboard_gif(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    try:
        ALGORITHMS["ppo"].train(config("ppo", run, "InvertedPendulum-v5", steps=200,
                                       eval_every=200, video_every=200, tensorboard=True))
    except HelmsmanError as exc:  # a machine without EGL (or OSMesa) cannot render MuJoCo
        if "could not render" in str(exc):
            pytest.skip(str(exc))
        raise
    assert videos(run) == ["step-000000200.mp4"]
    events = EventAccumulator(str(RunDir(run).tb), size_guidance={"images": 0})
    events.Reload()
    (image,) = events.Images("eval/video")
    assert image.step == 200 and image.encoded_image_string[:6] == b"GIF89a"
    assert max(image.width, image.height) <= 160


def test_videos_go_to_the_trackers(tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    wandb = pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    for name in ("MLFLOW_TRACKING_URI", "WANDB_API_KEY"):
        monkeypatch.delenv(name, raising=False)
    for name in ("DIR", "CACHE_DIR", "DATA_DIR", "CONFIG_DIR"):
        monkeypatch.setenv(f"WANDB_{name}", str(tmp_path / f"wandb-{name.lower()}"))
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    from mlflow.tracking import MlflowClient

    run = tmp_path / "run"
    ALGORITHMS["sac"].train(config("sac", run, steps=300, video_every=300, track="wandb,mlflow"))
    ids = json.loads(RunDir(run).trackers.read_text())
    client = MlflowClient(tracking_uri=(run.resolve() / "mlruns").as_uri())
    stored = [a.path for a in client.list_artifacts(ids["mlflow"]["run_id"], "videos")]
    assert stored == ["videos/step-000000300.mp4"]
    logged = list((run / "wandb").glob("offline-run-*/files/media/videos/eval/video_*.mp4"))
    assert len(logged) == 1 and logged[0].stat().st_size > 0
    assert wandb.run is None  # the W&B run was finished


def test_without_the_video_extra_the_run_is_refused_at_start(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # `import imageio_ffmpeg` now fails
    run = tmp_path / "run"
    with pytest.raises(HelmsmanError, match=r'pip install -e "\.\[video\]"'):
        ALGORITHMS["sac"].train(config("sac", run, video_every=300))
    assert not run.exists()


@pytest.mark.parametrize("env,why", [
    (NO_RENDER_MODE_ID, "unexpected keyword argument 'render_mode'"),  # no render_mode at all
    ("custom_envs:HelmsmanDrive-v0", "render_modes"),  # takes one, declares none, renders nothing
])
def test_an_env_that_cannot_render_is_refused_at_start(env, why, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(HelmsmanError) as caught:
        ALGORITHMS["sac"].train(config("sac", run, env, video_every=300))
    message = str(caught.value)
    assert message.startswith("--video-every needs rgb_array frames of") and why in message
    assert message.count(". ") == 0 and message.endswith(".")
    assert not run.exists()


def test_the_flag_is_in_help_stored_and_checked(tmp_path):
    helped = run_cli("train", "sac", "--help")
    assert "--video-every INT" in helped.stdout and "RUN/videos/step-N.mp4" in helped.stdout
    bad = run_cli("train", "sac", "--video-every", "-1", "--run-dir", str(tmp_path / "r"))
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    assert "video_every must be 0 (no videos) or more" in bad.stderr
    old = config("sac", tmp_path / "old")
    assert old.video_every == 0  # an older run's config.json, without the field, records none
