"""wbcl_jax.viz: offscreen frames show the robot, videos are written, rollouts record, plots save."""

from __future__ import annotations

import os
import subprocess
import sys
import types

import mujoco
import numpy as np
import pytest

from wbcl_jax import robot as robot_lib
from wbcl_jax import viz


def _standing(model):
    spec = robot_lib.robot_spec(model)
    q = np.zeros(model.nq)
    q[2], q[3] = 0.18, 1.0
    q[spec.qpos_adr] = spec.default_pose
    return q, spec


@pytest.fixture(scope="module")
def flat_model():
    return robot_lib.load_model("flat")


def test_frames_shape_and_the_robot_is_visible(flat_model):
    q, spec = _standing(flat_model)
    bent = q.copy()
    bent[spec.qpos_adr] += 0.5  # every joint moved: the legs change shape
    frames = viz.render_frames(flat_model, np.stack([q, bent]))
    assert frames.shape == (2, 320, 480, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 10.0  # not a blank image
    # The same view with every robot geom transparent: the robot is what fills the middle.
    hidden = robot_lib.load_model("flat")
    robot_geoms = hidden.geom_bodyid != 0
    hidden.geom_rgba[robot_geoms, 3] = 0.0
    empty = viz.render_frames(hidden, q)[0]
    robot_px = np.abs(frames[0].astype(int) - empty.astype(int)).max(-1) > 30
    assert robot_px.mean() > 0.03, robot_px.mean()  # the robot covers a few percent of the frame ...
    assert robot_px[100:220, 160:320].mean() > 0.25  # ... around the middle (tracking camera)
    # Moving the joints changes the picture.
    diff_pose = np.abs(frames[0].astype(float) - frames[1].astype(float)).mean()
    assert diff_pose > 2.0, diff_pose


def test_camera_choices_and_sizes(flat_model):
    q, _ = _standing(flat_model)
    cam = viz.tracking_camera(flat_model, "trunk", distance=3.0, azimuth=90.0, elevation=-30.0)
    near = viz.render_frames(flat_model, q, width=160, height=120)
    far = viz.render_frames(flat_model, q, width=160, height=120, camera=cam)
    assert np.abs(near.astype(float) - far.astype(float)).mean() > 2.0  # another viewpoint
    flat_light = viz.render_frames(flat_model, q, width=160, height=120, shadows=False, reflections=False)
    assert np.abs(near.astype(float) - flat_light.astype(float)).max() > 30  # the shadows were drawn
    wide = viz.render_frames(flat_model, q, width=800, height=96)  # beyond the MJCF's 640 px offscreen buffer
    assert wide.shape == (1, 96, 800, 3)
    with pytest.raises(ValueError, match="no camera"):
        viz.render_frames(flat_model, q, camera="nope")
    with pytest.raises(ValueError, match="no body"):
        viz.tracking_camera(flat_model, "nope")
    with pytest.raises(ValueError, match="qpos_seq"):
        viz.render_frames(flat_model, np.zeros((2, 3)))


def test_save_video_gif_without_ffmpeg_and_mp4(tmp_path, monkeypatch):
    from PIL import Image

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (5, 32, 48, 3), dtype=np.uint8)
    with monkeypatch.context() as mp:
        mp.setattr(viz, "have_ffmpeg", lambda: False)
        p = viz.save_video(frames, tmp_path / "a.gif", fps=25)
        assert p.stat().st_size > 0
        with Image.open(p) as im:
            assert im.size == (48, 32) and im.n_frames == 5
        with pytest.raises(RuntimeError, match="ffmpeg"):
            viz.save_video(frames, tmp_path / "a.mp4")
    # With the real environment: GIF always works; MP4 exactly when ffmpeg is there.
    assert viz.save_video(frames, tmp_path / "b.gif", fps=50).stat().st_size > 0
    if viz.have_ffmpeg():
        assert viz.save_video(frames, tmp_path / "b.mp4", fps=50).stat().st_size > 0
    else:
        with pytest.raises(RuntimeError, match="ffmpeg"):
            viz.save_video(frames, tmp_path / "b.mp4")
    with pytest.raises(ValueError, match=".gif or .mp4"):
        viz.save_video(frames, tmp_path / "c.avi")


def test_rollout_records_and_frames_follow_the_robot(flat_env, flat_fns):
    import jax

    act = viz.random_act_fn(0.6)
    reset, _ = flat_fns  # the suite's compiled reset (shared with test_env)
    s0 = reset(jax.random.split(jax.random.PRNGKey(3), 2))
    roll = viz.rollout(flat_env, 12, act_fn=act, rng=3, state=s0)
    assert roll.qpos.shape == (13, 2, 25) and roll.qvel.shape == (13, 2, 24)
    assert roll.obs["state"].shape == (13, 2, 64) and roll.obs["estimator_target"].shape == (13, 2, 10)
    assert roll.action.shape == (12, 2, 18) and roll.reward.shape == (12, 2) and roll.done.shape == (12, 2)
    assert roll.metrics["tracking_lin_vel"].shape == (12, 2)
    assert np.all(np.isfinite(roll.qpos)) and np.isclose(roll.dt, 0.02)
    spec = flat_env.spec
    moved = np.abs(roll.qpos[-1, :, spec.qpos_adr] - roll.qpos[0, :, spec.qpos_adr]).max()
    assert moved > 0.05  # the random targets move the joints
    q1 = viz.rollout_qpos(flat_env, 12, env_index=1, act_fn=act, rng=3, state=s0)  # cached program
    np.testing.assert_array_equal(q1, roll.qpos[:, 1])
    assert np.abs(roll.qpos[0] - np.asarray(s0.pipeline_state.qpos)).max() == 0  # started from the given state
    frames = viz.render_frames(flat_env.mj_model, q1[::6], width=240, height=160)
    assert frames.shape == (3, 160, 240, 3)
    assert np.abs(frames[0].astype(float) - frames[-1].astype(float)).mean() > 1.0


def test_episode_qpos_layout(flat_model):
    spec = robot_lib.robot_spec(flat_model)
    T = 20
    log = types.SimpleNamespace(t=np.arange(T) * 0.002, base_pos=np.tile([0.1, 0.2, 0.18], (T, 1)),
                                base_quat=np.tile([1.0, 0, 0, 0], (T, 1)),
                                q=np.tile(spec.default_pose, (T, 1)) + np.arange(T)[:, None] * 1e-3)
    qpos = viz.episode_qpos(log, flat_model, every=10)
    assert qpos.shape == (2, flat_model.nq)
    np.testing.assert_allclose(qpos[1, :3], [0.1, 0.2, 0.18])
    np.testing.assert_allclose(qpos[1, spec.qpos_adr], spec.default_pose + 10e-3)


def test_save_episode_video_paces_the_log(flat_model, tmp_path, monkeypatch):
    """A log rendered every 10th tick of 2 ms: two frames at 50 fps; a one-tick log is refused."""
    spec = robot_lib.robot_spec(flat_model)
    T = 20
    log = types.SimpleNamespace(t=np.arange(T) * 0.002, base_pos=np.tile([0.0, 0.0, 0.18], (T, 1)),
                                base_quat=np.tile([1.0, 0, 0, 0], (T, 1)), q=np.tile(spec.default_pose, (T, 1)))
    seen = {}
    real = viz.save_video
    monkeypatch.setattr(viz, "save_video", lambda frames, path, fps: seen.update(n=len(frames), fps=fps)
                        or real(frames, path, fps))
    out = viz.save_episode_video(log, flat_model, tmp_path / "ep.gif", every=10, width=64, height=48)
    assert out.exists() and out.stat().st_size > 0
    assert seen["n"] == 2 and seen["fps"] == pytest.approx(50.0)
    one = types.SimpleNamespace(**{k: v[:1] for k, v in vars(log).items()})
    with pytest.raises(ValueError, match="two ticks"):
        viz.save_episode_video(one, flat_model, tmp_path / "one.gif")


def test_training_curves_and_timeseries_write_pngs(tmp_path):
    from PIL import Image

    from wbcl_jax.rl.logging import TrainLogger

    logger = TrainLogger(tmp_path / "run", total_iterations=4, progress=False, tensorboard=False)
    for it in range(1, 5):
        logger.log(it, it * 32, {"env/reward": 0.1 * it, "loss/policy_loss": 1.0 / it,
                                 "curriculum/cmd_progress": 0.0, **({"env/episode_return": 2.0} if it > 2 else {})})
    logger.close()
    m = viz.load_metrics(tmp_path / "run")
    assert list(m["iteration"]) == [1, 2, 3, 4]
    assert np.isnan(m["env/episode_return"][0]) and m["env/episode_return"][3] == 2.0
    fig = viz.plot_training_curves(tmp_path / "run", path=tmp_path / "curves.png")
    assert len([a for a in fig.axes if a.get_visible()]) == 4  # the default curves present
    assert fig._repr_png_()[:8] == b"\x89PNG\r\n\x1a\n"  # shows inline in Jupyter without pyplot
    with Image.open(tmp_path / "curves.png") as im:
        assert im.size[0] > 200 and im.size[1] > 100
    with pytest.raises(KeyError, match="env/nope"):
        viz.plot_training_curves(m, ["env/nope"])

    t = np.linspace(0, 1, 50)
    fig = viz.plot_timeseries(t, {"q": np.stack([np.sin(t), np.cos(t)], 1),
                                  "pair": {"a": t, "b": 2 * t}},
                              labels={"q": ["sin", "cos"]}, hlines={"q": [1.0]}, path=tmp_path / "ts.png")
    assert (tmp_path / "ts.png").stat().st_size > 1000
    assert [line.get_label() for line in fig.axes[0].lines[:2]] == ["sin", "cos"]
    with pytest.raises(ValueError, match="samples"):
        viz.plot_timeseries(t, {"bad": np.zeros(3)})


def test_egl_chosen_when_mujoco_was_imported_first():
    """mujoco imported with MUJOCO_GL unset picks GLFW (needs a display); viz switches its renderers to EGL."""
    code = ("import mujoco, numpy as np\nfrom wbcl_jax import robot, viz\nm = robot.load_model('flat')\n"
            "q = np.zeros(m.nq); q[2], q[3] = 0.18, 1.0\nf = viz.render_frames(m, q, width=64, height=48)\n"
            "print(f.shape, f.std() > 5)")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "(1, 48, 64, 3) True"


def test_mujoco_gl_default_respects_the_user():
    code = "import os, wbcl_jax.viz; print(os.environ.get('MUJOCO_GL', ''))"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ("egl" if sys.platform.startswith("linux") else "")
    env["MUJOCO_GL"] = "osmesa"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "osmesa"


def test_readme_gif_commands_parse_and_name_files_that_exist():
    """docs/media/make_gif.py's docstring holds the command of every GIF the README shows: each still
    parses, and names a shipped checkpoint, a GIF in the README and an existing deployment config."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("make_gif", root / "docs/media/make_gif.py")
    make_gif = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_gif)
    readme = (root / "README.md").read_text()
    commands = make_gif.readme_commands()
    shown = {line.split("(")[-1].rstrip(")") for line in readme.splitlines() if line.startswith("![")}
    assert {make_gif.parse_args(c).out for c in commands} == shown
    for c in commands:
        a = make_gif.parse_args(c)
        assert (root / a.checkpoint / "meta.json").is_file(), a.checkpoint
        assert a.follower_config is None or (root / a.follower_config).is_file()
    with pytest.raises(SystemExit):
        make_gif.parse_args(["ours", "--scene", "flat", "--out", "x.gif"])  # no checkpoint
    with pytest.raises(SystemExit):  # the PD baselines have no whole-body follower to configure
        make_gif.parse_args(["rma", "--checkpoint", "c", "--scene", "flat", "--out", "x.gif",
                             "--follower-config", "experiments/deploy/flat_stiff.toml"])
