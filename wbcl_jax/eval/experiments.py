"""The paper's evaluation experiments, each a list of episodes in MuJoCo's C engine (run_episode).

* ``table``: Table IV for every method: highest linear / yaw speed on flat ground under a
  command ramp, success rate on the 20 deg slope and the 12 cm stairs at 0.5 m/s over N trials,
  hazards (slip, collision, torque) over those trials.
* ``friction``: one policy at 1 m/s on ``low_friction`` with T6 off and with mu fixed at 0.5,
  0.2, 0.1 (and the estimate): slip per stride, effective step length, the RF foot's path.
* ``rom``: hip (HAA) range of motion limited to 40, 25, 15 deg and without T2: the RF hip's
  trajectory and the speed reached.
* ``followers``: PD vs whole-body follower with the same policy at 1 m/s on ``low_friction``.

Definitions of every number: docs/results.md. Each experiment returns a :class:`Result`;
``report.py`` writes it (Markdown, CSV, JSON, PNG).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import re
import sys
import time
from typing import Any, Callable

import numpy as np

from wbcl_jax.deploy.operator import Operator
from wbcl_jax.eval import metrics as M

EXPERIMENTS = ("table", "friction", "rom", "followers")
T6_OFF_STACK = [["T1", "T2", "T3"], ["T4"], ["T5"], ["T7"]]  # the deployment stack without T6
T2_OFF_STACK = [["T1", "T3"], ["T4"], ["T5", "T6"], ["T7"]]  # ... without the kinematic limits
HALF_TRUNK = 0.35  # m: the trunk box's half length; success needs the whole trunk over the top


@dataclasses.dataclass(frozen=True)
class Durations:
    """Seconds of simulated time per episode (``settle``: standing still before the command starts)."""

    settle: float = 0.5
    speed: float = 16.0  # command ramp for the highest speed; the ramp ends at 90 %, then holds
    slope: float = 20.0  # the slope's top (x = 6.5 m) is 13 s away at 0.5 m/s
    stairs: float = 15.0  # the stairs' top step (x = 3.1 m) is 6 s away
    friction: float = 8.0
    rom: float = 4.0
    followers: float = 10.0

    def with_all(self, duration: float | None) -> "Durations":
        if duration is None:
            return self
        return dataclasses.replace(self, **{f.name: float(duration) for f in dataclasses.fields(self)
                                            if f.name != "settle"})


FULL = Durations()
QUICK = Durations(settle=0.1, speed=0.6, slope=0.4, stairs=0.4, friction=0.6, rom=0.4, followers=0.6)


# Follower fields of --follower-config that are constraints, shared with the model-based baseline.
SHARED_CONSTRAINTS = ("torque_cap", "joint_range", "velocity_limit", "use_velocity_limit")


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    checkpoints: tuple[tuple[str, str], ...] = ()  # (method or 'policy', dir) given on the command line
    methods: tuple[str, ...] | None = None  # None: all four, missing checkpoints skipped with a warning
    trials: int = 10
    durations: Durations = FULL
    seed: int = 0
    progress: bool = True
    video_dir: str | None = None  # GIFs of each scenario's first trial go here (None: no videos)
    top_linear: float = 3.0  # m/s at the end of the linear command ramp (above the paper's 2.4)
    top_yaw: float = 3.2  # rad/s at the end of the yaw ramp (above the paper's 2.6)
    course_speed: float = 0.5  # m/s on the slope and the stairs (the paper's)
    operator: Operator | None = Operator()  # steers the course trials; None: the command alone
    walk_speed: float = 1.0  # m/s in the friction, rom and followers experiments (the paper's)
    friction_mus: tuple[float, ...] = (0.5, 0.2, 0.1)
    friction_t6_off: bool = True  # the 'T6 off' row
    rom_deg: tuple[float, ...] = (40.0, 25.0, 15.0)
    rom_no_t2: bool = True  # the 'no T2' row
    metric: M.MetricConfig = M.DEFAULT
    # FollowerConfig fields (as a deploy config's [follower_config]) under every whole-body follower
    # of 'ours' (Table IV's ours, every friction / rom variant, followers' WBC); a variant's own
    # fields win. Empty: DEPLOYMENT_CONFIG with the policy's training T4 gains.
    wbc_overrides: tuple[tuple[str, Any], ...] = ()
    # MuJoCo noslip iterations in every episode's plant (None: the MJCF's 0, MuJoCo's soft friction,
    # under which loaded feet creep on the slope and count as slips; docs/deploy.md).
    plant_noslip_iterations: int | None = None
    plant_impratio: float | None = None  # MuJoCo's impratio in the plant (None: the MJCF's 1)

    def plant(self):
        """The PlantOptions of every episode, or None for the defaults."""
        if self.plant_noslip_iterations is None and self.plant_impratio is None:
            return None
        from wbcl_jax.deploy.loop import PlantOptions

        return PlantOptions(noslip_iterations=self.plant_noslip_iterations, impratio=self.plant_impratio)

    def wbc(self, variant: dict | None = None) -> dict | None:
        """The follower overrides of one WBC controller of ours: the file's, then the variant's."""
        d = {**dict(self.wbc_overrides), **(variant or {})}
        return d or None

    def mpc_wbc(self) -> dict:
        """MPCWBCController overrides: the constraint fields of ``wbc_overrides`` on its follower
        (the model-based baseline has "the same constraints as ours"; T4 gains, stack and friction
        stay its own)."""
        d = {k: v for k, v in self.wbc_overrides if k in SHARED_CONSTRAINTS}
        if not d:
            return {}
        from wbcl_jax.baselines.mpc_wbc import MPCWBCConfig
        from wbcl_jax.deploy.config import follower_config_from_dict

        base = MPCWBCConfig().follower
        return {"follower": follower_config_from_dict(d, base.control_dt, base=base)}

    def checkpoint_for(self, method: str) -> str | None:
        for k, v in self.checkpoints:
            if k == method:
                return v
        return None


@dataclasses.dataclass
class Result:
    name: str
    title: str
    columns: list[tuple[str, str]]  # (row key, Markdown header)
    rows: list[dict[str, Any]]
    episodes: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    plots: dict[str, Callable] = dataclasses.field(default_factory=dict)  # file stem -> fn(path)
    notes: list[str] = dataclasses.field(default_factory=list)
    checkpoints: dict[str, str] = dataclasses.field(default_factory=dict)
    skipped: list[str] = dataclasses.field(default_factory=list)


class EvalError(RuntimeError):
    """An evaluation that cannot run (missing checkpoint of an explicitly named method, ...)."""


def warn(msg: str):
    print(f"warning: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- commands and courses
def step_command(v: tuple[float, float, float], t_on: float) -> Callable[[float], np.ndarray]:
    """Zero before ``t_on`` (standing), then ``v``."""
    v = np.asarray(v, float)
    return lambda t: v if t >= t_on else np.zeros(3)


def ramp_command(v_top: tuple[float, float, float], t_on: float, t_top: float) -> Callable[[float], np.ndarray]:
    """Zero before ``t_on``, then linear to ``v_top`` at ``t_top``, then held."""
    v = np.asarray(v_top, float)
    span = max(t_top - t_on, 1e-6)
    return lambda t: v * float(np.clip((t - t_on) / span, 0.0, 1.0))


@functools.lru_cache(maxsize=None)
def goal_x(scene: str) -> float:
    """World x the trunk must reach on ``scene``: the top of the course (along y = 0) + half a trunk."""
    from wbcl_jax.deploy.loop import Plant

    P = Plant(scene)
    xs = np.linspace(-3.0, 9.0, 2401)
    h = P.terrain_height(np.stack([xs, np.zeros_like(xs)], -1))
    top = float(np.max(h))
    if top - float(h[0]) < 0.05:
        raise ValueError(f"scene {scene!r} has no course (no rise along x)")
    return float(xs[np.argmax(h >= top - 1e-3)]) + HALF_TRUNK


def goal_reached(goal_x: float):
    """``run_episode``'s ``stop_when`` for a course: the trunk at or past world x = goal_x."""
    return lambda truth: bool(truth.base_pos[0] >= goal_x)


def trial_init(seed: int, trial: int) -> dict | None:
    """Trial 0 starts at the env's spawn; the others 0-0.3 m to the side and up to 0.1 rad off heading."""
    if trial == 0:
        return None
    rng = np.random.default_rng([seed, trial])
    return {"xy": (0.0, float(rng.uniform(-0.3, 0.3))), "yaw": float(rng.uniform(-0.1, 0.1))}


def course_trial(scene: str, trial: int, *, seed: int = 0, speed: float = 0.5, settle: float = 0.5,
                 operator: Operator | None = None) -> dict:
    """``run_episode``'s keyword arguments (all but controller, scene and duration) for Table IV's
    course trial ``trial`` on ``scene``: stand ``settle`` s, then ``speed`` m/s steered by ``operator``
    from the trial's start pose, ending when the trunk reaches the course's goal.  One definition, so
    that a re-run of trial N (docs/media/make_gif.py, diagnostics) is the table's trial N."""
    return {"command": step_command((speed, 0.0, 0.0), settle), "seed": trial, "init": trial_init(seed, trial),
            "steer": operator, "stop_when": goal_reached(goal_x(scene))}


# ---------------------------------------------------------------------------- running episodes
class Runner:
    """Runs episodes with one progress bar per experiment and keeps a record of each."""

    def __init__(self, name: str, total: int, progress: bool, video_dir: str | None = None, plant=None):
        from tqdm.auto import tqdm

        self.name = name
        self.plant = plant  # PlantOptions of every episode (None: the defaults)
        self.video_dir = pathlib.Path(video_dir) if video_dir else None
        self.bar = tqdm(total=total, desc=name, unit="episode", disable=not progress, file=sys.stderr,
                        dynamic_ncols=True)
        self.records: list[dict[str, Any]] = []

    def run(self, controller, scene: str, command, duration: float, *, label: str, scenario: str, seed: int = 0,
            init=None, cfg: M.MetricConfig = M.DEFAULT, stop_when=None, steer=None, **extra):
        from wbcl_jax.deploy.interface import run_episode

        self.bar.set_postfix_str(f"{label} {scenario}")
        t0 = time.perf_counter()
        plant = {"plant": self.plant} if self.plant is not None else {}
        log = run_episode(controller, scene, command, duration, seed=seed, init=init, stop_when=stop_when,
                          steer=steer, **plant)
        wall = time.perf_counter() - t0
        self.bar.update(1)
        rec = {"experiment": self.name, "label": label, "scenario": scenario, "scene": scene, "seed": seed,
               "duration_s": duration, "simulated_s": float(log.t[-1] - log.t[0]) if len(log) > 1 else 0.0,
               "wall_s": wall, "fell": bool(log.fell),
               "fall_time_s": float(log.fall_time) if log.fall_time is not None else float("nan")}
        h = M.hazard_counts(log, cfg=cfg)
        rec.update({f"hazard_{k}": v for k, v in h.items()})
        rec["ctrl_ms_per_tick"] = float(np.mean(log.tick_time) * 1e3) if len(log) else float("nan")
        fb = log.info.get("follower_fallback") if isinstance(log.info, dict) else None
        rec["follower_fallbacks"] = int(np.sum(fb)) if fb is not None else 0
        rec.update(extra)
        if self.video_dir is not None and seed == 0 and len(log) > 1:
            rec["video"] = self.save_video(log, scene, label, scenario).name
        self.records.append(rec)
        return log, rec

    def save_video(self, log, scene, label: str, scenario: str, every: int = 40) -> pathlib.Path:
        """A GIF of the episode from the log (MuJoCo's offscreen renderer, a camera tracking the
        trunk), every ``every``-th tick: 12.5 fps from the 500 Hz loop."""
        import mujoco

        from wbcl_jax import robot, viz

        model = scene if isinstance(scene, mujoco.MjModel) else robot.load_model(scene)
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{self.name}_{label}_{scenario}")
        return viz.save_episode_video(log, model, self.video_dir / f"{stem}.gif", every=every)

    def close(self):
        self.bar.close()


# ---------------------------------------------------------------------------- controllers
def resolve_methods(opts: EvalOptions) -> tuple[list[str], list[str]]:
    """(methods to run, warnings for skipped ones); an explicitly named method that cannot run raises."""
    from wbcl_jax import baselines as B

    explicit = opts.methods is not None
    methods = list(opts.methods) if explicit else list(B.METHODS)
    run, skipped = [], []
    for m in methods:
        if m not in B.METHODS:
            raise EvalError(f"unknown method {m!r}; known: {B.METHODS}")
        try:
            if B.needs_checkpoint(m):
                B.checkpoint_path(m, opts.checkpoint_for(m))
            else:
                import importlib

                importlib.import_module("wbcl_jax.baselines.mpc_wbc")
        except (B.MissingCheckpoint, ImportError) as e:
            if explicit:
                raise EvalError(str(e)) from None
            skipped.append(f"skipping method {m!r}: {e}")
            continue
        run.append(m)
    return run, skipped


def policy_checkpoint(opts: EvalOptions) -> pathlib.Path:
    """The one policy of friction / rom / followers: 'policy=', else 'ours=', else checkpoints/flat, else rough."""
    from wbcl_jax import baselines as B

    given = opts.checkpoint_for("policy") or opts.checkpoint_for("ours")
    candidates = [given] if given else [B.REPO / "checkpoints/flat", B.default_checkpoint("ours")]
    errors = []
    for c in candidates:
        try:
            return B.checkpoint_path("ours", c)
        except B.MissingCheckpoint as e:
            errors.append(str(e))
    raise EvalError("no policy for this experiment: " + "; ".join(errors) + " (pass --checkpoint DIR)")


def _ckpt_label(path) -> str:
    p = pathlib.Path(path)
    try:
        return str(p.resolve().relative_to(pathlib.Path.cwd().resolve()))
    except ValueError:
        return str(p)


# ---------------------------------------------------------------------------- Table IV
def run_table(opts: EvalOptions) -> Result:
    from wbcl_jax import baselines as B

    methods, skipped = resolve_methods(opts)
    for s in skipped:
        warn(s)
    if not methods:
        raise EvalError("table: no method can run (" + "; ".join(skipped) + ")")
    d, n = opts.durations, opts.trials
    goals = {s: goal_x(s) for s in ("slope", "stairs")}
    runner = Runner("table", len(methods) * (2 + 2 * n), opts.progress, opts.video_dir, opts.plant())
    rows, ckpts, ramps = [], {}, {}
    try:
        for m in methods:
            ck = B.checkpoint_path(m, opts.checkpoint_for(m)) if B.needs_checkpoint(m) else None
            ckpts[m] = _ckpt_label(ck) if ck else "(model-based)"
            kw = {"overrides": opts.wbc()} if m == "ours" else opts.mpc_wbc() if m == "mpc_wbc" else {}
            ctrl = B.make_controller(m, ck, **kw)
            t_top = d.settle + 0.9 * (d.speed - d.settle)
            lin_log, lin = runner.run(ctrl, "flat", ramp_command((opts.top_linear, 0, 0), d.settle, t_top), d.speed,
                                      label=m, scenario="speed_linear", cfg=opts.metric)
            lin["highest_linear"] = M.highest_speed(lin_log, opts.metric, "linear")
            yaw_log, yaw = runner.run(ctrl, "flat", ramp_command((0, 0, opts.top_yaw), d.settle, t_top), d.speed,
                                      label=m, scenario="speed_yaw", cfg=opts.metric)
            yaw["highest_yaw"] = M.highest_speed(yaw_log, opts.metric, "yaw")
            ramps[m] = (lin_log, yaw_log)
            course = {}
            for scene in ("slope", "stairs"):
                dur = d.slope if scene == "slope" else d.stairs
                recs = []
                for i in range(n):
                    # A trial ends at its goal: the course's heightfield ends at x = 9 m, which a policy
                    # tracking 0.5 m/s would otherwise walk off (a fall) before the 20 s are up.
                    kw = course_trial(scene, i, seed=opts.seed, speed=opts.course_speed, settle=d.settle,
                                      operator=opts.operator)
                    log, rec = runner.run(ctrl, scene, kw.pop("command"), dur, label=m, scenario=scene,
                                          cfg=opts.metric, **kw)
                    rec["success"] = float(M.success(log, goals[scene]))
                    rec["time_to_goal_s"] = float(log.t[-1]) if rec["success"] else float("nan")
                    rec["distance_m"] = M.distance_covered(log)
                    rec["max_x_m"] = float(np.max(log.base_pos[:, 0]))
                    recs.append(rec)
                course[scene] = recs
            trials = course["slope"] + course["stairs"]
            row = {"method": m, "checkpoint": ckpts[m],
                   "highest_linear_mps": lin["highest_linear"], "highest_yaw_radps": yaw["highest_yaw"],
                   "trials": n}
            for scene in ("slope", "stairs"):  # the rate and its Wilson interval from one count
                k, total = int(sum(r["success"] for r in course[scene])), len(course[scene])
                row[f"{scene}_success"] = k / total
                row[f"{scene}_success_lo"], row[f"{scene}_success_hi"] = M.wilson_interval(k, total)
            for k in ("slip", "collision", "torque", "slip_loaded"):
                tot = int(sum(r[f"hazard_{k}"] for r in trials))
                row[f"hazard_{k}"] = tot
                row[f"hazard_{k}_per_trial"] = tot / len(trials)
            row["falls"] = int(sum(r["fell"] for r in trials))
            rows.append(row)
    finally:
        runner.close()
    cols = [("method", "method"), ("highest_linear_mps", "max linear (m/s)"), ("highest_yaw_radps", "max yaw (rad/s)"),
            ("slope_success", "slopes"), ("stairs_success", "stairs"), ("hazard_slip", "slippage"),
            ("hazard_collision", "collision"), ("hazard_torque", "torque"), ("hazard_slip_loaded", "loaded slips"),
            ("falls", "falls"), ("trials", "trials"), ("checkpoint", "checkpoint")]
    res = Result("table", "Table IV: motion and safety (simulation)", cols, rows, runner.records,
                 checkpoints=ckpts, skipped=skipped)
    res.notes = [
        f"max speed: command ramp on flat ground, 0 -> {opts.top_linear} m/s (yaw: 0 -> {opts.top_yaw} rad/s) "
        f"from t = {d.settle} s to 90 % of {d.speed} s; the highest {opts.metric.speed_smooth_s} s-average "
        f"speed within {opts.metric.speed_tolerance:.0%} of the command, before any fall",
        f"slopes / stairs: {n} trials each at {opts.course_speed} m/s for {d.slope} / {d.stairs} s; success = trunk "
        f"reached x >= {goals['slope']:.2f} / {goals['stairs']:.2f} m without falling (a trial ends there; its "
        f"hazards are counted up to the goal)" + (
            f"; steered by the operator (heading held towards the centre line, yaw rate within "
            f"+-{opts.operator.max_yaw_rate:g} rad/s)" if opts.operator is not None else "; not steered"),
        "success rates: the share of trials, in brackets its 95 % Wilson score interval",
        f"hazards: totals over the {2 * n} slope and stairs trials (per-trial means in the CSV); slippage counts a "
        f"foot within {opts.metric.safety.contact_distance * 1e3:g} mm of the terrain as in contact (the training "
        f"rule), loaded slips only one also pushed by more than {opts.metric.loaded_force:g} N",
    ]
    res.plots["table_speed"] = functools.partial(_plot_ramps, ramps, opts.metric)
    return res


# ---------------------------------------------------------------------------- friction (F-T constraint)
def _variants_friction(opts: EvalOptions):
    out = [("T6 off", {"stack": T6_OFF_STACK})] if opts.friction_t6_off else []
    out += [(f"mu = {mu:g}", {"fixed_friction": float(mu)}) for mu in opts.friction_mus]
    out.append(("mu estimated", {}))
    return out


def run_friction(opts: EvalOptions) -> Result:
    from wbcl_jax import baselines as B

    ck = policy_checkpoint(opts)
    d = opts.durations
    variants = _variants_friction(opts)
    runner = Runner("friction", len(variants), opts.progress, opts.video_dir, opts.plant())
    rows, logs = [], {}
    start = 0.5 * d.friction  # strides of the second half: steady walking
    try:
        for label, ov in variants:
            ctrl = B.make_controller("ours", ck, overrides=opts.wbc(ov), name=f"ours[{label}]")
            log, rec = runner.run(ctrl, "low_friction", step_command((opts.walk_speed, 0, 0), d.settle), d.friction,
                                  label=label, scenario="low_friction", cfg=opts.metric)
            s_all = M.strides(log, opts.metric, start_s=start)
            s_rf = M.strides(log, opts.metric, feet=[0], start_s=start)
            row = {"variant": label, "slip_mm": _mean(s_all["slip"]) * 1e3, "step_length_m": _mean(s_all["step_length"]),
                   "slip_mm_RF": _mean(s_rf["slip"]) * 1e3, "step_length_m_RF": _mean(s_rf["step_length"]),
                   "strides": int(s_all["slip"].size), "hazard_slip": rec["hazard_slip"],
                   "hazard_slip_loaded": rec["hazard_slip_loaded"], "speed_mps": _mean_speed(log, start),
                   "fell": rec["fell"]}
            rec.update({k: row[k] for k in ("slip_mm", "step_length_m", "speed_mps")})
            rows.append(row)
            logs[label] = log
    finally:
        runner.close()
    cols = [("variant", "F-T constraint"), ("slip_mm", "slip / stride (mm)"), ("step_length_m", "step length (m)"),
            ("slip_mm_RF", "RF slip (mm)"), ("step_length_m_RF", "RF step (m)"), ("strides", "strides"),
            ("hazard_slip", "slip hazards"), ("hazard_slip_loaded", "loaded slips"), ("speed_mps", "speed (m/s)"),
            ("fell", "fell")]
    res = Result("friction", "Foot-terrain constraint on low friction (mu 0.1)", cols, rows, runner.records,
                 checkpoints={"policy": _ckpt_label(ck)})
    res.notes = [f"one policy at {opts.walk_speed} m/s on low_friction for {d.friction} s; strides from t >= {start} s",
                 "T6 off: the deployment stack without T6; mu = x: T6 with the friction fixed at x; "
                 "mu estimated: T6 with the estimator's friction (the default)"]
    res.plots["friction_rf_foot"] = functools.partial(_plot_foot, logs, start, opts.metric)
    return res


# ---------------------------------------------------------------------------- range of motion (T2)
def rom_range(rom_deg: float, q0: float = 0.0) -> tuple[float, float]:
    """A range of motion of ``rom_deg`` in total, centred on the default angle."""
    h = math.radians(rom_deg) / 2
    return (q0 - h, q0 + h)


def run_rom(opts: EvalOptions) -> Result:
    from wbcl_jax import baselines as B
    from wbcl_jax import robot as R

    spec = R.robot_spec(R.load_model("flat"))
    j = spec.joint_names.index("RF_HAA")
    q0 = float(spec.default_pose[j])
    ck = policy_checkpoint(opts)
    d = opts.durations
    variants = [(f"ROM {r:g} deg", {"joint_range": {"HAA": list(rom_range(r, q0))}}, rom_range(r, q0))
                for r in opts.rom_deg]
    if opts.rom_no_t2:
        variants.append(("no T2", {"stack": T2_OFF_STACK}, None))
    runner = Runner("rom", len(variants), opts.progress, opts.video_dir, opts.plant())
    rows, logs = [], {}
    start = 0.5 * d.rom
    mech = spec.joint_range[j]
    try:
        for label, ov, lim in variants:
            ctrl = B.make_controller("ours", ck, overrides=opts.wbc(ov), name=f"ours[{label}]")
            log, rec = runner.run(ctrl, "flat", step_command((opts.walk_speed, 0, 0), d.settle), d.rom,
                                  label=label, scenario="rom", cfg=opts.metric)
            q = log.q[:, j]
            lo, hi = lim if lim else mech
            s_rf = M.strides(log, opts.metric, feet=[0])
            dur = s_rf["t1"] - s_rf["t0"]
            row = {"variant": label, "limit_lo_deg": math.degrees(lo), "limit_hi_deg": math.degrees(hi),
                   "q_min_deg": math.degrees(float(q.min())), "q_max_deg": math.degrees(float(q.max())),
                   "overrun_deg": math.degrees(max(0.0, float(np.max(np.maximum(q - hi, lo - q))))),
                   "stride_hz": float(1.0 / np.mean(dur)) if dur.size else float("nan"),
                   "speed_mps": _mean_speed(log, start), "hazard_collision": rec["hazard_collision"],
                   "fell": rec["fell"]}
            rec.update({k: row[k] for k in ("q_min_deg", "q_max_deg", "speed_mps")})
            rows.append(row)
            logs[label] = (log, lim)
    finally:
        runner.close()
    cols = [("variant", "hip (HAA) limit"), ("limit_lo_deg", "lo (deg)"), ("limit_hi_deg", "hi (deg)"),
            ("q_min_deg", "RF HAA min (deg)"), ("q_max_deg", "RF HAA max (deg)"), ("overrun_deg", "overrun (deg)"),
            ("stride_hz", "RF strides / s"), ("speed_mps", "speed (m/s)"), ("hazard_collision", "collisions"),
            ("fell", "fell")]
    res = Result("rom", "Hip range of motion (kinematic limits, T2)", cols, rows, runner.records,
                 checkpoints={"policy": _ckpt_label(ck)})
    res.notes = [f"all six HAA joints limited to default +- ROM/2; 'no T2': the deployment stack without T2 "
                 f"(mechanical limits {math.degrees(mech[0]):.0f} / {math.degrees(mech[1]):.0f} deg shown)",
                 f"{opts.walk_speed} m/s on flat ground for {d.rom} s; speed = mean over t >= {start} s"]
    res.plots["rom_rf_hip"] = functools.partial(_plot_rom, logs, j, mech, d)
    return res


# ---------------------------------------------------------------------------- PD vs WBC follower
def run_followers(opts: EvalOptions) -> Result:
    from wbcl_jax import baselines as B

    ck = policy_checkpoint(opts)
    d = opts.durations
    runner = Runner("followers", 2, opts.progress, opts.video_dir, opts.plant())
    rows, logs = [], {}
    steady = 0.5 * d.followers
    try:
        for label in ("pd", "wbc"):
            extra = {"overrides": opts.wbc()} if label == "wbc" else {}
            ctrl = B.make_controller("ours", ck, follower=label, name=f"ours[{label}]", **extra)
            log, rec = runner.run(ctrl, "low_friction", step_command((opts.walk_speed, 0, 0), d.settle), d.followers,
                                  label=label, scenario="low_friction", cfg=opts.metric)
            row = {"follower": label, "rise_time_s": M.rise_time(log, opts.metric, t0=d.settle, target=opts.walk_speed),
                   "steady_state_error_mps": M.steady_state_error(log, start_s=steady),
                   "roll_range_rad": M.roll_range(log, start_s=d.settle),
                   "hazard_collision": rec["hazard_collision"], "hazard_torque": rec["hazard_torque"],
                   "hazard_slip": rec["hazard_slip"], "hazard_slip_loaded": rec["hazard_slip_loaded"],
                   "slip_mm": M.slip_per_stride_mm(log, opts.metric), "fell": rec["fell"]}
            rec.update({k: row[k] for k in ("rise_time_s", "steady_state_error_mps", "roll_range_rad")})
            rows.append(row)
            logs[label] = log
    finally:
        runner.close()
    cols = [("follower", "follower"), ("rise_time_s", "rise time (s)"), ("steady_state_error_mps", "steady-state error (m/s)"),
            ("roll_range_rad", "roll range (rad)"), ("hazard_collision", "collisions"), ("hazard_torque", "torque"),
            ("hazard_slip", "slips"), ("hazard_slip_loaded", "loaded slips"), ("slip_mm", "slip / stride (mm)"),
            ("fell", "fell")]
    res = Result("followers", "PD vs whole-body follower on low friction", cols, rows, runner.records,
                 checkpoints={"policy": _ckpt_label(ck)})
    res.notes = [f"same policy, {opts.walk_speed} m/s step at t = {d.settle} s on low_friction for {d.followers} s",
                 f"rise time to {opts.metric.rise_fraction:.0%} of the command; steady-state error over t >= {steady} s; "
                 f"roll range over t >= {d.settle} s"]
    res.plots["followers"] = functools.partial(_plot_followers, logs, d, opts)
    return res


RUNNERS = {"table": run_table, "friction": run_friction, "rom": run_rom, "followers": run_followers}


def preflight(name: str, opts: EvalOptions) -> None:
    """Raises EvalError now, before any episode, if experiment ``name`` could not run."""
    if name == "table":
        methods, skipped = resolve_methods(opts)
        if not methods:
            raise EvalError("table: no method can run (" + "; ".join(skipped) + ")")
    else:
        policy_checkpoint(opts)


# ---------------------------------------------------------------------------- small helpers
def _mean(x) -> float:
    x = np.asarray(x, float)
    return float(np.mean(x)) if x.size else float("nan")


def _mean_speed(log, start_s: float) -> float:
    t = np.asarray(log.t)
    m = (t >= start_s) & M._alive(log)
    return _mean(M.speed_along_command(log)[m])


# ---------------------------------------------------------------------------- plots (matplotlib, Agg)
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_ramps(ramps, cfg, path):
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    for m, (lin, yaw) in ramps.items():
        n = max(1, round(cfg.speed_smooth_s / M.control_dt(lin)))
        line, = ax[0].plot(lin.t, M.moving_average(M.speed_along_command(lin), n), label=m)
        ax[0].plot(lin.t, np.linalg.norm(lin.command[:, :2], axis=1), "--", color=line.get_color(), lw=0.8)
        line, = ax[1].plot(yaw.t, M.moving_average(yaw.base_ang_vel_body[:, 2], n), label=m)
        ax[1].plot(yaw.t, yaw.command[:, 2], "--", color=line.get_color(), lw=0.8)
    ax[0].set(xlabel="t (s)", ylabel="forward speed (m/s)", title="linear ramp (dashed: command)")
    ax[1].set(xlabel="t (s)", ylabel="yaw rate (rad/s)", title="yaw ramp (dashed: command)")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_foot(logs, start, cfg, path, strides: int = 5):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for label, log in logs.items():
        s = M.strides(log, cfg, feet=[0], start_s=start)
        t = np.asarray(log.t)
        if s["t0"].size:
            a, b = s["t0"][0], s["t1"][min(strides, s["t1"].size) - 1]
        else:  # too short for strides: the whole second half
            a, b = start, t[-1]
        m = (t >= a) & (t <= b)
        p = log.foot_pos[m, 0]
        if p.size:
            ax.plot(p[:, 0] - p[0, 0], p[:, 2], label=label)
    ax.set(xlabel="RF foot x from the first touch-down (m)", ylabel="RF foot z (m)",
           title=f"right-front foot over {strides} strides")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_rom(logs, j, mech, d, path):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    t_end = max(float(log.t[-1]) for log, _ in logs.values())
    a = max(0.0, t_end - 2.0)  # the last 2 s
    for label, (log, lim) in logs.items():
        m = log.t >= a
        line, = ax.plot(log.t[m], np.degrees(log.q[m, j]), label=label)
        if lim:
            for v in lim:
                ax.axhline(math.degrees(v), ls="--", lw=0.8, color=line.get_color())
    for v in mech:
        ax.axhline(math.degrees(v), ls=":", color="grey", lw=1)
    ax.set(xlabel="t (s)", ylabel="RF HAA (deg)", title="right-front hip (HAA); dashed: limit, dotted: mechanical")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_followers(logs, d, opts, path):
    from wbcl_jax import robot as R

    plt = _plt()
    j = R.JOINT_NAMES.index("RF_HFE")
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for label, log in logs.items():
        n = max(1, round(opts.metric.rise_smooth_s / M.control_dt(log)))
        line, = ax[0].plot(log.t, M.moving_average(log.base_lin_vel_body[:, 0], n), label=label)
        c = line.get_color()
        ax[1].plot(log.t, M.euler_zyx(log.base_quat)[:, 0], color=c, label=label)
        ax[2].plot(log.t, log.q[:, j], color=c, label=label)
        ax[3].plot(log.t, np.max(np.abs(log.tau), axis=1), color=c, lw=0.7, label=label)
        ev = M.hazard_events(log, cfg=opts.metric)
        for k in ("torque", "collision"):
            for t in ev["t"][ev[k] > 0]:
                ax[3 if k == "torque" else 2].axvspan(t - opts.metric.hazard_period_s, t, color="pink", alpha=0.6)
    first = next(iter(logs.values()))
    ax[0].plot(first.t, first.command[:, 0], "k--", lw=0.8, label="command")
    ax[3].axhline(opts.metric.safety.torque, color="k", ls="--", lw=0.8)
    ax[0].set(ylabel="vx (m/s)")
    ax[1].set(ylabel="roll (rad)")
    ax[2].set(ylabel="RF HFE (rad)")
    ax[3].set(ylabel="max |tau| (N m)", xlabel="t (s)")
    ax[0].legend(fontsize=8)
    fig.suptitle("PD vs whole-body follower, low friction (pink: hazards)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
