"""Pictures: offscreen MuJoCo frames with a tracking camera, videos, rollouts to render, plots.

    from wbcl_jax import viz
    roll = viz.rollout(env, 100, num_envs=2, act_fn=viz.random_act_fn(0.3))   # MJX, batched
    frames = viz.render_frames(env.mj_model, roll.qpos[:, 0])                  # (T, H, W, 3) uint8
    viz.save_video(frames, "walk.gif", fps=50)                                  # .gif or .mp4
    fig = viz.plot_training_curves("runs/cpu_small", path="curves.png")        # metrics.jsonl
    fig = viz.plot_timeseries(t, {"base height [m]": z, "joint q [rad]": q}, path="q.png")

Rendering backend: MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first
imported. On Linux this module sets ``MUJOCO_GL=egl`` (headless, GPU or Mesa) if the variable is
unset, and leaves any value the user chose alone. If ``mujoco`` was imported before this module
with the variable unset, the EGL context is selected for the renderers made here only (MuJoCo's
default there, GLFW, needs a display). Set ``MUJOCO_GL`` yourself (e.g. ``osmesa``, ``glfw``) to
choose another backend.

Plots are ``matplotlib.figure.Figure`` objects with an Agg canvas, made without ``pyplot``: no GUI
backend is needed, the caller's pyplot state is not touched, and in Jupyter a returned figure
displays inline as a PNG (whether or not ``%matplotlib inline`` is active).

Videos: ``.mp4`` needs the ``ffmpeg`` program (through mediapy); ``.gif`` uses mediapy when ffmpeg
is present and Pillow otherwise, so GIFs always work.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pathlib
import platform
import shutil
from typing import Any, Callable, Iterable, Mapping, Sequence

_GL_DEFAULTED = False
if platform.system() == "Linux" and "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl"
    _GL_DEFAULTED = True

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wbcl_jax._compiled_cache import CompiledCache  # noqa: E402

# ------------------------------------------------------------------------------------------ rendering

DEFAULT_DISTANCE = 1.6  # m from the tracked body
DEFAULT_AZIMUTH = 135.0  # deg
DEFAULT_ELEVATION = -20.0  # deg


def _ensure_gl_context():
    """If mujoco chose its GL backend before we defaulted MUJOCO_GL (it was imported first, with the
    variable unset), use EGL for our renderers; a user's explicit choice is never overridden."""
    if not _GL_DEFAULTED:
        return
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older mujoco layouts choose at import; nothing to adjust
        return
    if getattr(gl_context, "_MUJOCO_GL", "egl") == "":
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
        gl_context._MUJOCO_GL = "egl"


def tracking_camera(model: mujoco.MjModel, body: str | int = "trunk", *, distance: float = DEFAULT_DISTANCE,
                    azimuth: float = DEFAULT_AZIMUTH, elevation: float = DEFAULT_ELEVATION) -> mujoco.MjvCamera:
    """A free camera that follows ``body`` (name or id) at a fixed distance, azimuth and elevation."""
    bid = body if isinstance(body, (int, np.integer)) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0 or bid >= model.nbody:
        raise ValueError(f"tracking_camera: no body {body!r} in the model")
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = int(bid)
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def _camera(model, camera, track_body):
    if camera is None:
        return tracking_camera(model, track_body)
    if isinstance(camera, mujoco.MjvCamera):
        return camera
    if isinstance(camera, str):  # a camera defined in the MJCF
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise ValueError(f"render_frames: the model has no camera {camera!r}")
        return cid
    if isinstance(camera, (int, np.integer)):
        return int(camera)
    raise TypeError(f"render_frames: camera must be None, a camera name/id or an MjvCamera, got {type(camera)}")


def render_frames(model: mujoco.MjModel, qpos_seq, *, width: int = 480, height: int = 320, camera=None,
                  track_body: str | int = "trunk", scene_option: mujoco.MjvOption | None = None,
                  shadows: bool = True, reflections: bool = True) -> np.ndarray:
    """Renders each qpos of ``qpos_seq`` ((T, nq) or (nq,)) offscreen; returns (T, height, width, 3) uint8.

    ``camera``: None (a tracking camera on ``track_body``, see :func:`tracking_camera`), the name or
    id of a camera in the model, or an ``MjvCamera``. Only positions are set (kinematics are
    recomputed per frame), so any qpos source works: MJX rollouts, logs, hand-made poses. The
    model's offscreen buffer is enlarged if the requested size exceeds it. ``shadows=False``
    renders ~6x faster on a software OpenGL (Mesa llvmpipe: ~0.2 s a frame with shadows).
    """
    qpos_seq = np.asarray(qpos_seq, np.float64)
    if qpos_seq.ndim == 1:
        qpos_seq = qpos_seq[None]
    if qpos_seq.ndim != 2 or qpos_seq.shape[1] != model.nq:
        raise ValueError(f"render_frames: qpos_seq must be (T, {model.nq}), got {qpos_seq.shape}")
    if not np.all(np.isfinite(qpos_seq)):
        raise ValueError("render_frames: qpos_seq has non-finite entries")
    _ensure_gl_context()
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    data = mujoco.MjData(model)
    cam = _camera(model, camera, track_body)
    frames = np.empty((qpos_seq.shape[0], height, width, 3), np.uint8)
    renderer = mujoco.Renderer(model, height=height, width=width)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflections)
    try:
        for i, q in enumerate(qpos_seq):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)  # subtree CoMs: where the tracking camera looks
            mujoco.mj_camlight(model, data)
            if scene_option is None:
                renderer.update_scene(data, camera=cam)
            else:
                renderer.update_scene(data, camera=cam, scene_option=scene_option)
            frames[i] = renderer.render()
    finally:
        renderer.close()
    return frames


# ------------------------------------------------------------------------------------------ videos

def have_ffmpeg() -> bool:
    """Whether the ``ffmpeg`` program mediapy uses is on the PATH."""
    try:
        import mediapy

        return bool(mediapy.video_is_available())
    except Exception:  # noqa: BLE001 (mediapy missing or broken: no video encoding through it)
        return shutil.which("ffmpeg") is not None


def _as_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] not in (3, 4) or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty (T, H, W, 3) array, got shape {frames.shape}")
    if frames.dtype != np.uint8:
        frames = np.clip(frames * (255.0 if frames.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return frames[..., :3]


def _gif_pillow(frames: np.ndarray, fps: float) -> bytes:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    # GIF delays are whole centiseconds; Pillow rounds the milliseconds given here.
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=max(int(round(1000.0 / fps)), 10), optimize=False)
    return buf.getvalue()


def save_video(frames, path, fps: float = 50.0) -> pathlib.Path:
    """Writes ``frames`` (T, H, W, 3) to ``path``: ``.gif`` (always works) or ``.mp4`` (needs ffmpeg)."""
    frames = _as_frames(frames)
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"save_video: use a .gif or .mp4 path, got {path.name!r}")
    if fps <= 0:
        raise ValueError(f"save_video: fps must be positive, got {fps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":
        if not have_ffmpeg():
            raise RuntimeError("save_video: .mp4 needs the ffmpeg program (apt install ffmpeg); "
                               "a .gif path works without it")
        import mediapy

        # h264 wants even frame sizes
        h, w = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2
        mediapy.write_video(path, frames[:, :h, :w], fps=fps)
    elif have_ffmpeg():
        import mediapy

        mediapy.write_video(path, frames, fps=fps, codec="gif")
    else:
        path.write_bytes(_gif_pillow(frames, fps))
    return path


def show_video(frames, fps: float = 50.0, *, title: str | None = None):
    """Displays frames in a notebook: mediapy's player when ffmpeg exists, else an inline GIF."""
    frames = _as_frames(frames)
    if have_ffmpeg():
        import mediapy

        mediapy.show_video(frames, fps=fps, title=title)
        return
    from IPython.display import HTML, Image, display

    if title:
        display(HTML(f"<b>{title}</b>"))
    display(Image(data=_gif_pillow(frames, fps), format="gif"))


# ------------------------------------------------------------------------------------------ rollouts

@dataclasses.dataclass
class Rollout:
    """A batched MJX rollout, host arrays; time first, then env. Index 0 is the reset state.

    The env resets finished episodes in place, so ``qpos`` jumps where ``done`` is set."""

    qpos: np.ndarray  # (T+1, E, nq)
    qvel: np.ndarray  # (T+1, E, nv)
    obs: dict  # name -> (T+1, E, ...) for the recorded observation keys
    action: np.ndarray  # (T, E, 18)
    reward: np.ndarray  # (T, E)
    done: np.ndarray  # (T, E)
    metrics: dict  # name -> (T, E)
    dt: float  # s between records (the env's policy period)

    @property
    def time(self) -> np.ndarray:
        return np.arange(self.qpos.shape[0]) * self.dt


ActFn = Callable[[dict, Any], Any]  # (batched obs, PRNG key) -> (E, 18) actions


def zero_act_fn() -> ActFn:
    """Action 0: hold the default pose."""
    import jax.numpy as jnp

    return lambda obs, key: jnp.zeros(obs["state"].shape[:-1] + (18,))


def random_act_fn(scale: float = 0.3) -> ActFn:
    """Gaussian actions around the default pose (env action units: target = q0 + action_scale a)."""
    import jax

    return lambda obs, key: scale * jax.random.normal(key, obs["state"].shape[:-1] + (18,))


def policy_act_fn(policy, student: bool = True) -> ActFn:
    """Deterministic actions of a :class:`wbcl_jax.rl.policy.Policy` (the student by default;
    the teacher needs the privileged observation, which the env provides)."""
    act = policy.student if student else policy.teacher
    return lambda obs, key: act(obs)[0]


# Values keep env and act_fn alive, so the ids in the keys stay unique while an entry lives.
_ROLLOUT_CACHE = CompiledCache(maxsize=8)
_RESET_CACHE = CompiledCache(maxsize=4)
_ZERO_ACT: ActFn | None = None


def rollout(env, n_steps: int, *, num_envs: int = 1, act_fn: ActFn | None = None, rng: int | Any = 0,
            obs_keys: Sequence[str] = ("state", "estimator_target"), state=None) -> Rollout:
    """Runs ``n_steps`` policy steps of ``num_envs`` copies of an MJX env (``HexapodEnv``) in one
    jitted ``lax.scan``. ``act_fn(obs, key)`` maps the batched observation dict to (E, 18) actions
    (default: zeros). ``state``: a batched env state to start from (e.g. a previous rollout's end,
    or one from your own jitted reset) instead of resetting ``num_envs`` envs. Compiled programs
    are cached per (env, act_fn, n_steps, num_envs)."""
    import jax

    global _ZERO_ACT
    if act_fn is None:  # one default function, so repeated calls reuse the compiled rollout
        _ZERO_ACT = _ZERO_ACT or zero_act_fn()
        act_fn = _ZERO_ACT
    key = jax.random.PRNGKey(rng) if isinstance(rng, (int, np.integer)) else rng
    k_reset, k_roll = jax.random.split(key)
    obs_keys = tuple(obs_keys)
    if state is not None:
        num_envs = int(jax.tree_util.tree_leaves(state.obs)[0].shape[0])
    ck = (id(env), id(act_fn), int(n_steps), int(num_envs), obs_keys)
    def make_run():
        step = jax.vmap(env.step)

        def record(s):
            return s.pipeline_state.qpos, s.pipeline_state.qvel, {k: s.obs[k] for k in obs_keys}

        def run(s0, k):
            def body(s, k_t):
                a = act_fn(s.obs, k_t)
                s = step(s, a)
                return s, (record(s), a, s.reward, s.done, s.metrics)

            _, out = jax.lax.scan(body, s0, jax.random.split(k, n_steps))
            return record(s0), out

        return env, act_fn, jax.jit(run)

    run = _ROLLOUT_CACHE.get(ck, make_run)[2]
    if state is None:  # the reset program is shared by every act_fn and length
        reset = _RESET_CACHE.get(id(env), lambda: (env, jax.jit(jax.vmap(env.reset))))[1]
        state = reset(jax.random.split(k_reset, num_envs))
    s0 = state
    first, (rec, actions, reward, done, metrics) = jax.device_get(run(s0, k_roll))

    def cat(a0, seq):
        return np.concatenate([np.asarray(a0)[None], np.asarray(seq)], axis=0)

    return Rollout(qpos=cat(first[0], rec[0]), qvel=cat(first[1], rec[1]),
                   obs={k: cat(first[2][k], rec[2][k]) for k in obs_keys}, action=np.asarray(actions),
                   reward=np.asarray(reward), done=np.asarray(done),
                   metrics={k: np.asarray(v) for k, v in metrics.items()}, dt=float(env.dt))


def rollout_qpos(env, n_steps: int, *, env_index: int = 0, **kw) -> np.ndarray:
    """qpos of one env of :func:`rollout`, (n_steps + 1, nq), ready for :func:`render_frames`."""
    return rollout(env, n_steps, num_envs=max(kw.pop("num_envs", 1), env_index + 1), **kw).qpos[:, env_index]


def episode_qpos(log, model: mujoco.MjModel, *, every: int = 1) -> np.ndarray:
    """qpos (T, nq) from a deployment :class:`wbcl_jax.deploy.EpisodeLog` (base pose + joints),
    every ``every``-th tick (e.g. 10 for 50 fps video from a 500 Hz log)."""
    from wbcl_jax.robot import robot_spec

    spec = robot_spec(model)
    idx = np.arange(0, len(log.t), max(int(every), 1))
    qpos = np.zeros((idx.size, model.nq))
    qpos[:, 0:3] = np.asarray(log.base_pos)[idx]
    qpos[:, 3:7] = np.asarray(log.base_quat)[idx]
    qpos[:, np.asarray(spec.qpos_adr)] = np.asarray(log.q)[idx]
    return qpos


def save_episode_video(log, model: mujoco.MjModel, path, *, every: int = 40, width: int = 320,
                       height: int = 240) -> pathlib.Path:
    """Renders a deployment log (every ``every``-th tick, a camera tracking the trunk) and writes it
    to ``path`` (.gif / .mp4) at the log's own pace: 12.5 fps for a 500 Hz log at every = 40."""
    if len(log.t) < 2:
        raise ValueError("save_episode_video: the log needs two ticks or more")
    frames = render_frames(model, episode_qpos(log, model, every=every), width=width, height=height)
    dt = float(np.median(np.diff(log.t)))
    return save_video(frames, path, fps=1.0 / (dt * every))


# ------------------------------------------------------------------------------------------ plots

def _figure_class():
    from matplotlib.figure import Figure

    class InlineFigure(Figure):
        """A Figure that IPython shows as a PNG even when no pyplot backend is active."""

        def _repr_png_(self):
            buf = io.BytesIO()
            self.savefig(buf, format="png", dpi=100)
            return buf.getvalue()

    return InlineFigure


_FIGURE_CLASS = None


def _figure(nrows: int, ncols: int, panel_size=(4.0, 2.6)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    global _FIGURE_CLASS
    _FIGURE_CLASS = _FIGURE_CLASS or _figure_class()
    fig = _FIGURE_CLASS(figsize=(panel_size[0] * ncols, panel_size[1] * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def save_figure(fig, path, dpi: int = 110) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def load_metrics(run) -> dict[str, np.ndarray]:
    """A run's ``metrics.jsonl`` (the run directory or the file) as name -> (N,) float arrays; a
    metric missing from some records is NaN there."""
    p = pathlib.Path(run)
    if p.is_dir():
        p = p / "metrics.jsonl"
    if not p.is_file():
        raise FileNotFoundError(f"load_metrics: no metrics file at {p}")
    records = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    if not records:
        raise ValueError(f"load_metrics: {p} is empty")
    keys = list(dict.fromkeys(k for r in records for k in r))
    return {k: np.array([float(r.get(k, np.nan)) for r in records]) for k in keys}


DEFAULT_CURVES = (
    "env/reward", "env/episode_return", "env/lin_vel_error", "env/tracking_lin_vel",
    "loss/policy_loss", "loss/v_loss", "loss/student_loss", "loss/estimator_loss",
    "curriculum/cmd_progress", "env/hazard_slip", "env/hazard_torque", "env/hazard_collision",
)


def plot_training_curves(metrics, keys: Sequence[str] | None = None, *, x: str = "env_steps",
                         path=None, ncols: int = 3, title: str | None = None):
    """Learning curves, one panel per metric. ``metrics``: a run dir, a metrics.jsonl path, or
    :func:`load_metrics`'s dict. ``keys`` default: those of :data:`DEFAULT_CURVES` present."""
    m = metrics if isinstance(metrics, Mapping) else load_metrics(metrics)
    if keys is None:
        keys = [k for k in DEFAULT_CURVES if k in m]
    missing = [k for k in keys if k not in m]
    if missing:
        raise KeyError(f"plot_training_curves: metrics without {missing}; have {sorted(m)}")
    if not keys:
        raise ValueError("plot_training_curves: nothing to plot")
    xs = m[x] if x in m else np.arange(len(next(iter(m.values()))))
    ncols = min(ncols, len(keys))
    nrows = math.ceil(len(keys) / ncols)
    fig, axes = _figure(nrows, ncols)
    for ax, k in zip(axes.flat, keys):
        ax.plot(xs, m[k], marker="." if len(xs) < 30 else None)
        _style_axis(ax, k, x.replace("_", " "))
    return _finish_panels(fig, axes, len(keys), title, path)


def _style_axis(ax, name, xlabel):
    ax.set_title(name, fontsize=9)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def _finish_panels(fig, axes, n_used, title, path):
    for ax in list(axes.flat)[n_used:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_timeseries(t, panels: Mapping[str, Any], *, labels: Mapping[str, Sequence[str]] | None = None,
                    path=None, ncols: int = 2, title: str | None = None, xlabel: str = "time [s]",
                    hlines: Mapping[str, Iterable[float]] | None = None):
    """Generic time-series panels. ``panels``: title -> (T,) or (T, k) array, or a dict of
    label -> (T,) array (several lines with a legend). ``labels[title]`` names the columns of a
    (T, k) array; ``hlines[title]`` draws dashed reference lines (limits, targets)."""
    t = np.asarray(t)
    if not panels:
        raise ValueError("plot_timeseries: no panels")
    labels, hlines = labels or {}, hlines or {}
    ncols = min(ncols, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = _figure(nrows, ncols)
    for ax, (name, val) in zip(axes.flat, panels.items()):
        if isinstance(val, Mapping):
            lines = [(lab, np.asarray(y)) for lab, y in val.items()]
        else:
            arr = np.asarray(val)
            arr = arr[:, None] if arr.ndim == 1 else arr.reshape(arr.shape[0], -1)
            names = labels.get(name)
            if names is not None and len(names) != arr.shape[1]:
                raise ValueError(f"plot_timeseries: {len(names)} labels for the {arr.shape[1]} columns of {name!r}")
            lines = [(names[i] if names is not None else None, arr[:, i]) for i in range(arr.shape[1])]
        for lab, y in lines:
            if y.shape[0] != t.shape[0]:
                raise ValueError(f"plot_timeseries: panel {name!r} has {y.shape[0]} samples, t has {t.shape[0]}")
            ax.plot(t, y, label=lab, lw=1.2)
        for h in hlines.get(name, ()):
            ax.axhline(h, color="k", ls="--", lw=0.8)
        if any(lab is not None for lab, _ in lines):
            ax.legend(fontsize=7)
        _style_axis(ax, name, xlabel)
    return _finish_panels(fig, axes, len(panels), title, path)


__all__ = [
    "render_frames", "tracking_camera", "save_video", "show_video", "have_ffmpeg", "Rollout", "rollout",
    "rollout_qpos", "episode_qpos", "save_episode_video", "zero_act_fn", "random_act_fn", "policy_act_fn", "load_metrics",
    "plot_training_curves", "plot_timeseries", "save_figure", "DEFAULT_CURVES",
]
