"""The model-based baseline: tripod gait, convex MPC (optimality), odometry, and the closed loop
(MPC + HQP whole-body controller) standing and walking in MuJoCo's C engine."""

import os
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.sparse as sp

from wbcl_jax.baselines import gait as G
from wbcl_jax.baselines import mpc as M
from wbcl_jax.baselines import odometry as O
from wbcl_jax.baselines import mpc_wbc as MW
from wbcl_jax.baselines.mpc_wbc import MPCWBCConfig, MPCWBCController, _x64
from wbcl_jax.deploy import run_episode
from wbcl_jax.dynamics import terms_mujoco
from wbcl_jax.envs.config import SafetyConfig
from wbcl_jax.robot import load_model, robot_spec

GC = G.GaitConfig()
TRIPOD_A = list(G.TRIPOD_A)
TRIPOD_B = list(G.TRIPOD_B)


# --- gait -------------------------------------------------------------------------------------

def test_gait_schedule_tripods_alternate():
    ts = np.arange(0.0, 3 * GC.period, 0.001)
    st = np.asarray(G.stance(GC, ts))
    # each tripod moves as one: all its legs share the schedule
    for tri in (TRIPOD_A, TRIPOD_B):
        assert np.all(st[:, tri] == st[:, tri[:1]])
    # at least one whole tripod (three feet) is always down, and never are both tripods up
    assert st.sum(1).min() >= 3
    assert not np.any(~st[:, TRIPOD_A[0]] & ~st[:, TRIPOD_B[0]])
    # duty factor: fraction of the time each leg stands
    np.testing.assert_allclose(st.mean(0), GC.duty, atol=2e-3)
    # the tripods alternate: A's swings and B's swings interleave, half a cycle apart
    lift_a = ts[1:][st[:-1, TRIPOD_A[0]] & ~st[1:, TRIPOD_A[0]]]
    lift_b = ts[1:][st[:-1, TRIPOD_B[0]] & ~st[1:, TRIPOD_B[0]]]
    assert len(lift_a) >= 2 and len(lift_b) >= 2
    np.testing.assert_allclose(np.diff(lift_a), GC.period, atol=2e-3)
    d = (lift_b[:, None] - lift_a[None, :]) % GC.period
    np.testing.assert_allclose(d.min(1), GC.period / 2, atol=2e-3)
    # swing progress runs 0 -> 1 over a swing; the next touch-down and lift-off agree with it
    sp_ = np.asarray(G.swing_progress(GC, ts))
    assert np.all(sp_[st] == 1.0) and sp_[~st].max() < 1.0
    td = np.asarray(G.next_touchdown(GC, ts))
    np.testing.assert_allclose(td[~st], ((1 - sp_) * GC.swing_time)[~st], atol=1e-6)
    # the gait starts in a double-support window: every foot down
    assert bool(np.all(G.stance(GC, G.start_time(GC))))
    # not walking: every foot down
    assert bool(np.all(G.stance(GC, 0.1, walking=False)))


def test_swing_trajectory_ends_apex_and_derivatives():
    with _x64():
        _swing_checks()


def _swing_checks():
    p0 = jnp.array([[0.35, -0.30, 0.0]])
    pf = jnp.array([[0.45, -0.28, 0.01]])
    T_sw, h = GC.swing_time, GC.step_height
    s = jnp.linspace(0.0, 1.0, 2001)
    pos, vel, acc = G.swing_trajectory(p0, pf, s[:, None], T_sw, h)
    pos, vel, acc = (np.asarray(a)[:, 0] for a in (pos, vel, acc))
    np.testing.assert_allclose(pos[0], p0[0], atol=1e-12)
    np.testing.assert_allclose(pos[-1], pf[0], atol=1e-12)
    np.testing.assert_allclose(vel[[0, -1]], 0.0, atol=1e-12)  # lands without speed
    np.testing.assert_allclose(pos[1000, 2], 0.5 * (p0[0, 2] + pf[0, 2]) + h, atol=1e-12)  # apex
    # vel and acc are the time derivatives of pos (central differences, t = s T_sw)
    dt = T_sw / 2000
    np.testing.assert_allclose((pos[2:] - pos[:-2]) / (2 * dt), vel[1:-1], atol=1e-4)
    np.testing.assert_allclose((vel[2:] - vel[:-2]) / (2 * dt), acc[1:-1], atol=1e-2)


def test_raibert_footholds():
    with _x64():
        _raibert_checks()


def _raibert_checks():
    nominal = jnp.array([[0.35, -0.30], [0.05, -0.36], [-0.35, -0.30], [0.35, 0.30], [0.05, 0.36], [-0.35, 0.30]])
    t_td = jnp.linspace(0.05, 0.3, 6)
    cmd = jnp.array([0.3, 0.0, 0.0])
    v = jnp.array([0.3, 0.0, 0.0])
    fh = np.asarray(G.raibert_footholds(GC, jnp.array([1.0, 2.0]), 0.0, v, cmd, t_td, nominal))
    # zero velocity error, no turning: hip point at touch-down + half a stance of travel
    expect_x = 1.0 + np.asarray(nominal[:, 0]) + 0.3 * np.asarray(t_td) + 0.5 * GC.stance_time * 0.3
    np.testing.assert_allclose(fh[:, 0], expect_x, atol=1e-9)
    np.testing.assert_allclose(fh[:, 1], 2.0 + np.asarray(nominal[:, 1]), atol=1e-9)
    np.testing.assert_allclose(fh[:, 2], 0.0)
    # too slow: the feedback moves the foothold forward (catching step); huge errors are clipped
    fh_slow = np.asarray(G.raibert_footholds(GC, jnp.zeros(2), 0.0, jnp.array([0.6, 0.0, 0.0]), cmd, t_td, nominal))
    fh_ok = np.asarray(G.raibert_footholds(GC, jnp.zeros(2), 0.0, v, cmd, t_td, nominal))
    assert np.all(fh_slow[:, 0] > fh_ok[:, 0])
    fh_far = np.asarray(G.raibert_footholds(GC, jnp.zeros(2), 0.0, jnp.array([50.0, 0.0, 0.0]), cmd, t_td, nominal))
    hip = np.asarray(nominal) + np.stack([0.3 * np.asarray(t_td), np.zeros(6)], 1)
    np.testing.assert_array_less(np.linalg.norm(fh_far[:, :2] - hip, axis=1), GC.max_step + 1e-9)
    # turning in place: the foothold of a front-right foot moves to +x (counter-clockwise), the
    # commanded yaw at touch-down rotates the hip point
    spin = jnp.array([0.0, 0.0, 1.0])
    fh_spin = np.asarray(G.raibert_footholds(GC, jnp.zeros(2), 0.0, jnp.zeros(3), spin, t_td, nominal))
    assert fh_spin[0, 1] > nominal[0, 1] and fh_spin[3, 0] < nominal[3, 0]


def test_ground_plane_and_cycle_schedule():
    """The blind terrain model: the plane through the stance feet (swing feet ignored), the trunk
    tilt along it, and the cycle that shortens with speed."""
    with _x64():
        xy = jnp.asarray(FEET_XY)
        z = 0.05 + 0.364 * xy[:, 0] - 0.1 * xy[:, 1]  # 20 deg rising along x, falling to the left
        feet = jnp.concatenate([xy, z[:, None]], 1)
        stance = jnp.array([True, False, True, False, True, False])  # one tripod
        feet = feet.at[1, 2].set(0.3)  # a swing foot in the air must not matter
        coef = np.asarray(G.ground_plane(feet, stance))
        np.testing.assert_allclose(coef, [0.05, 0.364, -0.1], atol=2e-3)
        roll, pitch = np.asarray(G.plane_tilt(jnp.asarray(coef), 0.0))
        assert pitch == pytest.approx(-np.arctan(0.364), abs=3e-3)  # nose up: negative ZYX pitch
        assert roll == pytest.approx(np.arctan(-0.1), abs=3e-3)
        # facing +y the same plane is a lateral slope for the trunk
        roll_y, pitch_y = np.asarray(G.plane_tilt(jnp.asarray(coef), np.pi / 2))
        assert roll_y == pytest.approx(np.arctan(-0.364), abs=3e-3)
        assert pitch_y == pytest.approx(-np.arctan(-0.1), abs=3e-3)
    assert float(GC.period_at(0.0)) == GC.period and float(GC.period_at(10.0)) == GC.min_period
    assert GC.min_period < float(GC.period_at(0.5)) < GC.period


FEET_XY = np.array([[0.35, -0.30], [0.05, -0.36], [-0.35, -0.30], [0.35, 0.30], [0.05, 0.36], [-0.35, 0.30]])


# --- MPC --------------------------------------------------------------------------------------

def _standing_data(m, spec, rng=None):
    """MjData at the default pose on the ground; with ``rng`` a perturbed, moving, tilted one."""
    d = mujoco.MjData(m)
    d.qpos[2] = 0.179
    d.qpos[3:7] = (1, 0, 0, 0)
    d.qpos[spec.qpos_adr] = spec.default_pose
    if rng is not None:
        quat = np.array([1.0, *rng.normal(0, 0.04, 3)])
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        d.qpos[2] += rng.normal(0, 0.01)
        d.qpos[spec.qpos_adr] += rng.normal(0, 0.05, 18)
        d.qvel[:6] = rng.normal(0, 0.2, 6)
    mujoco.mj_fwdPosition(m, d)
    mujoco.mj_fwdVelocity(m, d)
    return d


def _mpc_at(c, d, t_gait, walking, cmd, k=1.0):
    terms = terms_mujoco(c.model, d, c.spec, refresh=False)
    with _x64():
        tj = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), terms)
        return c._mpc(c.srb, c.com_offset, c.nominal_xy, tj, jnp.asarray(d.qpos[:3].copy()), t_gait, k, walking,
                      jnp.asarray(cmd, jnp.float64))


def _clarabel(H, g, Gb, hb):
    import clarabel
    n, P = H.shape[0], Gb.shape[0]
    Gd = np.zeros((P * Gb.shape[1], n))
    for p in range(P):
        Gd[Gb.shape[1] * p:Gb.shape[1] * (p + 1), 3 * p:3 * p + 3] = Gb[p]
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-10
    s = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), g, sp.csc_matrix(Gd), hb.reshape(-1),
                               [clarabel.NonnegativeConeT(Gd.shape[0])], st)
    r = s.solve()
    assert str(r.status) == "Solved"
    return np.array(r.x)


def test_mpc_solution_feasible_and_optimal(controller):
    """Walking states (tripod stance, tilt, velocity error, turning): the MPC's forces satisfy the
    pyramid and the normal-force bounds, the KKT conditions hold and Clarabel finds the same optimum."""
    c = controller
    cfg = c.config.mpc
    rng = np.random.default_rng(0)
    for trial in range(3):
        d = _standing_data(c.model, c.spec, rng)
        cmd = np.array([rng.uniform(-0.5, 1.0), rng.uniform(-0.2, 0.2), rng.uniform(-1, 1)])
        k = float(c.config.gait.period_at(np.abs(cmd[0]))) / c.config.gait.period  # the cycle's time scale
        res = _mpc_at(c, d, float(rng.uniform(0, c.config.gait.period)), True, cmd, k)
        assert bool(res.qp.converged)
        F = np.asarray(res.forces)
        st = np.asarray(res.stance)
        assert st.sum(1).min() >= 3 and (~st).any()  # a walking schedule
        mu = cfg.mu / np.sqrt(2)  # inscribed pyramid, as the follower's T6
        tol = 1e-6
        assert np.all(F[~st] == 0)  # swing feet carry nothing
        assert np.all(F[..., 2] >= -tol) and np.all(F[..., 2] <= cfg.fz_max + tol)
        assert np.all(np.abs(F[..., 0]) <= mu * F[..., 2] + tol)
        assert np.all(np.abs(F[..., 1]) <= mu * F[..., 2] + tol)
        # KKT of the QP that was solved
        H, g, Gb, hb = (np.asarray(a) for a in res.problem)
        with _x64():
            stat, prim, dual, comp = (float(v) for v in M.kkt_residuals(*res.problem, res.qp))
        scale = 1.0 + np.abs(g).max()
        assert stat < 1e-8 * scale and prim < 1e-8 and dual == 0.0 and comp < 1e-8 * scale
        # some bound is active (the constraints matter), and Clarabel finds the same optimum
        assert np.asarray(res.qp.z).max() > 1e-3
        xr = _clarabel(H, g, Gb, hb)
        x = np.asarray(res.qp.x)
        obj = lambda u: 0.5 * u @ H @ u + g @ u
        assert abs(obj(x) - obj(xr)) <= 1e-8 * (1 + abs(obj(xr)))
        np.testing.assert_allclose(x, xr, atol=1e-5 * (1 + np.abs(xr).max()))


def test_condensed_prediction_equals_stepping(controller):
    """X = Phi x0 + Gamma U equals stepping x_{k+1} = A_k x_k + B_k u_k, and A_d, B_d are the exact
    zero-order hold of the continuous model (matrix exponential)."""
    import scipy.linalg
    c = controller
    cfg = c.config.mpc
    rng = np.random.default_rng(1)
    with _x64():
        x0 = jnp.asarray(np.r_[rng.normal(0, 0.1, 12), M.GRAVITY])
        ref = M.reference(cfg, x0, jnp.array([0.4, 0.1, 0.5]), 0.19)
        feet = jnp.asarray(rng.normal(0, 0.3, (cfg.horizon, 6, 3)))
        stance = jnp.asarray(rng.random((cfg.horizon, 6)) < 0.6)
        Phi, Gam = M.condense(cfg, c.srb, ref, feet, stance)
        U = rng.normal(0, 50, cfg.horizon * 18)
        X = np.asarray(jnp.einsum("kij,j->ki", Phi, x0) + jnp.einsum("kij,j->ki", Gam, U))
        com = np.concatenate([np.asarray(ref[:1, 3:6]), np.asarray(ref[:-1, 3:6])])
        yaw = np.concatenate([np.asarray(ref[:1, 2] - ref[0, 8] * cfg.dt), np.asarray(ref[:-1, 2])])
        x = np.asarray(x0)
        for k in range(cfg.horizon):
            A, B = (np.asarray(a) for a in M.step_matrices(cfg, c.srb, yaw[k], feet[k] - com[k], stance[k]))
            x = A @ x + B @ U[18 * k:18 * k + 18]
            np.testing.assert_allclose(X[k], x, rtol=1e-10, atol=1e-10)
        # exact ZOH: expm([[Ac, Bc], [0, 0]] dt)
        Ac = np.zeros((13, 13))
        Rz = np.asarray(G.yaw_rot(yaw[0]))
        Ac[0:3, 6:9] = Rz.T
        Ac[3:6, 9:12] = np.eye(3)
        Ac[11, 12] = -1.0
        A0, B0 = (np.asarray(a) for a in M.step_matrices(cfg, c.srb, yaw[0], feet[0] - com[0], stance[0]))
        Bc = B0.copy()
        Bc[:] = 0
        Iw = Rz @ np.asarray(c.srb.inertia) @ Rz.T
        for i in range(6):
            if stance[0, i]:
                r = np.asarray(feet[0, i] - com[0])
                Bc[6:9, 3 * i:3 * i + 3] = np.linalg.solve(Iw, np.asarray(M.skew(jnp.asarray(r))))
                Bc[9:12, 3 * i:3 * i + 3] = np.eye(3) / float(c.srb.mass)
        E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((18, 31))]]) * cfg.dt)
        np.testing.assert_allclose(A0, E[:13, :13], atol=1e-12)
        np.testing.assert_allclose(B0, E[:13, 13:], atol=1e-12)


def test_mpc_standing_forces_carry_the_weight(controller):
    """Standing still at the reference: the first step's forces sum to m g, no net horizontal push."""
    c = controller
    res = _mpc_at(c, _standing_data(c.model, c.spec), 0.0, False, np.zeros(3))
    assert bool(res.qp.converged) and bool(np.all(res.stance))
    F = np.asarray(res.forces[0])
    weight = c.mass * 9.81
    assert abs(F[:, 2].sum() - weight) < 0.03 * weight
    assert np.all(F[:, 2] > 0.2 * weight / 6)  # every foot shares the load
    assert np.abs(F[:, :2].sum(0)).max() < 0.01 * weight


# --- odometry ---------------------------------------------------------------------------------

class _SwayController:
    """PD on a swaying joint pattern (feet stay put, the trunk translates and bobs); runs the
    odometry on the side and records its estimates."""

    name = "sway"

    def __init__(self, use_acc=True):
        self.m = load_model("flat")
        self.spec = robot_spec(self.m)
        self.d = mujoco.MjData(self.m)
        self.cfg = O.OdometryConfig(use_accelerometer=use_acc)
        # every HAA +: all feet move +x relative to the trunk (the left legs' axes are flipped), so the
        # trunk translates in x; HFE + with KFE + 0.54 HFE moves the feet straight down: the trunk bobs
        self.haa = np.zeros(18)
        self.haa[0::3] = 1.0
        self.hfe = np.zeros(18)
        self.hfe[1::3] = 1.0
        self.hfe[2::3] = 0.54

    def reset(self, s):
        self.st = O.init(self.m, self.d, self.spec, self.cfg, s)
        self.est = []

    def __call__(self, s, cmd):
        if s.t > 0:
            self.st = O.update(self.m, self.d, self.spec, self.cfg, self.st, s)
        self.est.append(np.concatenate([self.st.vel, self.st.pos]))
        w = 2 * np.pi * 1.5
        target = self.spec.default_pose + 0.15 * np.sin(w * s.t) * self.haa + 0.1 * np.sin(2 * w * s.t) * self.hfe
        return 80.0 * (target - s.q) - 2.0 * s.qd


def test_odometry_recovers_base_velocity():
    ctrl = _SwayController()
    log = run_episode(ctrl, "flat", np.zeros(3), 1.5)
    assert not log.fell
    est = np.array(ctrl.est)
    k = log.t > 0.3  # after the landing
    v_true, v_est = log.base_lin_vel_world[k], est[k, :3]
    assert np.abs(v_true[:, 0]).max() > 0.15 and np.abs(v_true[:, 2]).max() > 0.03  # it really moves
    rms = np.sqrt(((v_est - v_true) ** 2).mean(0))
    assert rms.max() < 0.02, rms
    assert np.corrcoef(v_true[:, 0], v_est[:, 0])[0, 1] > 0.99
    # height above the ground (the foot points' penetration is a few mm)
    assert np.abs(est[k, 5] - log.base_pos[k, 2]).max() < 0.006
    # dead-reckoned position stays with the truth over the episode
    assert np.abs(est[-1, 3:5] - (log.base_pos[-1, :2] - log.base_pos[0, :2])).max() < 0.02


# --- closed loop --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def controller():
    return MPCWBCController(config=MPCWBCConfig())


EPISODES = {"stand": (0.0, 2.0), "walk": (0.3, 3.0)}  # (forward command m/s, duration s)
LOG_FIELDS = ("t", "base_pos", "base_lin_vel_body", "base_ang_vel_body", "tau", "foot_contact")


def _idlest_cpu() -> int:
    """The allowed CPU with the most idle time over 0.2 s (from /proc/stat)."""
    def idle():
        out = {}
        for line in open("/proc/stat"):
            f = line.split()
            if f[0].startswith("cpu") and f[0] != "cpu":
                out[int(f[0][3:])] = int(f[4])
        return out
    allowed = os.sched_getaffinity(0)
    a = idle()
    time.sleep(0.2)
    b = idle()
    return max(allowed, key=lambda c: b.get(c, 0) - a.get(c, 0))


def _run_episodes(out_dir):
    """(In a child process.) Both closed-loop episodes with one controller; logs to out_dir."""
    c = MPCWBCController(config=MPCWBCConfig())
    for name, (vx, T) in EPISODES.items():
        t0 = time.perf_counter()
        log = run_episode(c, "flat", np.array([vx, 0.0, 0.0]), T)
        wall = time.perf_counter() - t0
        np.savez(os.path.join(out_dir, name + ".npz"), fell=log.fell, wall=wall,
                 tick_median=np.median(log.tick_time), **{k: getattr(log, k) for k in LOG_FIELDS},
                 **{"info_" + k: v for k, v in log.info.items()})


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """The closed-loop episodes, run in a child process pinned to one CPU from its start.

    Why a child: on this shared 2-core machine, XLA's CPU thread pool (sized when the backend
    starts) syncs its two threads on every small op; with another job on one core a whole-body
    tick took ~410 ms median, against ~4 ms when the process had a single CPU from the start
    (pinning threads afterwards did not help: the pool keeps two threads)."""
    out = tmp_path_factory.mktemp("mpc_wbc_episodes")
    cpu = _idlest_cpu()
    code = (f"import os, sys; os.sched_setaffinity(0, {{{cpu}}}); sys.path.insert(0, {os.path.dirname(__file__)!r}); "
            f"import test_mpc_wbc as t; t._run_episodes({str(out)!r})")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    logs = {}
    for name in EPISODES:
        z = np.load(out / f"{name}.npz")
        logs[name] = types.SimpleNamespace(
            **{k: z[k] for k in LOG_FIELDS}, fell=bool(z["fell"]), wall=float(z["wall"]),
            tick_median=float(z["tick_median"]),
            info={k[5:]: z[k] for k in z.files if k.startswith("info_")})
    return logs


@pytest.fixture(scope="module")
def stand_log(episodes):
    return episodes["stand"]


@pytest.fixture(scope="module")
def walk_log(episodes):
    return episodes["walk"]


def _solver_healthy(log, c):
    info = log.info
    assert info["wbc_solves"] > 0 and info["mpc_solves"] > 0
    assert np.all(info["hqp_status"] == 0)
    assert np.all(info["mpc_converged"])
    lim = c.limits.tau_max
    assert np.all(np.abs(log.tau) <= lim + 1e-9)
    # the QP's own torques (before the final clip) respect T3, and stay below the paper's
    # 20 N m hazard threshold once the robot has landed
    assert np.all(info["tau_qp_max"] <= lim.max() * (1 + 1e-6))
    assert np.abs(log.tau[log.t > 0.1]).max() < 20.0


def test_late_touchdown_bookkeeping(controller):
    """A foot whose stance begins in the air: its lowering reference, the gait clock held while it
    searches, the MPC's horizon without it until its next lift-off, and the terrain slope filter's
    plane through the stance feet."""
    c, cfg = controller, controller.config
    # the numpy plane slope is the jnp one's
    xy = FEET_XY
    feet = np.concatenate([xy, (0.02 + 0.3 * xy[:, 0] + 0.1 * xy[:, 1])[:, None]], 1)
    tri = np.array([True, False, True, False, True, False])
    with _x64():
        ref = np.asarray(G.ground_plane(jnp.asarray(feet), jnp.asarray(tri)))[1:]
        np.testing.assert_allclose(MW._plane_slope(feet, tri), ref, atol=1e-12)
        # a given (filtered) slope: the plane has it and passes through the stance feet's centroid
        plane, _ = MW._terrain(cfg, jnp.asarray(feet), jnp.asarray(tri), 0.0, jnp.array([0.1, -0.2]))
        cen = feet[tri].mean(0)
        np.testing.assert_allclose(np.asarray(plane)[1:], [0.1, -0.2])
        assert float(G.on_plane(plane, jnp.asarray(cen[:2]))) == pytest.approx(cen[2], abs=1e-12)
        # the MPC's horizon: RF (tripod A, in stance at t = 0.4 s until its lift-off at 0.6 s)
        # searching carries nothing for the first 0.2 s, then is planned as before
        st = np.ones((cfg.mpc.horizon, 6), bool)
        searching = np.zeros(6, bool)
        searching[0] = True
        out = np.asarray(MW.without_searching(cfg, jnp.asarray(st), 0.4, 1.0, jnp.asarray(searching)))
        steps = np.arange(cfg.mpc.horizon) * cfg.mpc.dt
        np.testing.assert_array_equal(out[:, 0], steps >= 0.2 - 1e-9)
        np.testing.assert_array_equal(out[:, 1:], st[:, 1:])
    # the gait clock waits at the end of a double-support window while a landed foot searches
    saved = {k: getattr(c, k, None) for k in ("t_gait", "touched", "odo", "stance_t0", "stance_p0")}
    try:
        c.t_gait = 0.2995  # tripod B lifts off at 0.3 s (A stands from 0.27 s)
        c.touched = np.ones(6, bool)
        c.touched[0] = False
        c.odo = types.SimpleNamespace(contact=np.zeros(6, bool))
        assert c._must_wait(0.3005)
        assert not c._must_wait(0.2998)  # no lift-off in this step
        c.odo = types.SimpleNamespace(contact=np.array([True] + [False] * 5))
        assert not c._must_wait(0.3005)  # RF senses the ground now
        c.touched[0] = True
        c.odo = types.SimpleNamespace(contact=np.zeros(6, bool))
        assert not c._must_wait(0.3005)
        # the lowering reference: down from where the stance began, at search_speed, to search_depth
        c.stance_t0 = np.full(6, 1.0)
        c.stance_p0 = np.tile([0.3, -0.3, 0.05], (6, 1))
        r = c._search_ref(1.1)
        np.testing.assert_allclose(r[:, 2], 0.05 - cfg.search_speed * 0.1)
        np.testing.assert_allclose(r[:, 3], -cfg.search_speed)
        np.testing.assert_allclose(r[:, :2], c.stance_p0[:, :2])
        r = c._search_ref(3.0)
        np.testing.assert_allclose(r[:, 2], 0.05 - cfg.search_depth)
        np.testing.assert_allclose(r[:, 3], 0.0)
    finally:
        for k, v in saved.items():
            setattr(c, k, v)
    with pytest.raises(ValueError, match="lost_contact"):
        MPCWBCConfig(lost_contact=-1.0).validate()
    # T2 keeps the joints joint_margin inside their mechanical ranges
    mech = np.asarray(c.spec.joint_range, float)
    np.testing.assert_allclose(np.asarray(c.limits.q_min), mech[:, 0] + cfg.joint_margin)
    np.testing.assert_allclose(np.asarray(c.limits.q_max), mech[:, 1] - cfg.joint_margin)
    assert cfg.joint_margin > SafetyConfig().limit_margin  # outside the collision counter's band


def test_searching_foot_is_swing_foot(controller):
    """In the whole-body levels a foot in its scheduled stance that has not touched down is not a
    stance foot (no contact force, no T5) and tracks its lowering reference; once touched down it
    stands."""
    c = controller
    d = _standing_data(c.model, c.spec)
    terms = terms_mujoco(c.model, d, c.spec, refresh=False)
    with _x64():
        tj = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), terms)
        search = np.concatenate([terms.foot_pos - [0.0, 0.0, 0.03], np.full((6, 1), -0.4)], 1)
        args = dict(terms=tj, base_pos=jnp.asarray(d.qpos[:3].copy()), t_gait=0.4, k=1.0, walking=True,
                    contact=jnp.zeros(6, bool), lift_pos=jnp.asarray(terms.foot_pos),
                    plan_forces=jnp.zeros((c.config.mpc.horizon, 6, 3)), plan_age=0.0,
                    cmd=jnp.array([0.3, 0.0, 0.0]), search_ref=jnp.asarray(search))
        touched = np.ones(6, bool)
        touched[0] = False  # RF, tripod A, in its stance phase at t_gait = 0.4
        f = lambda tch: MW.wbc_levels(c.config, c.limits, c.srb, c.com_offset, c.nominal_xy,
                                      touched=jnp.asarray(tch), **args)
        _, _, stance, _, refs = f(touched)
        np.testing.assert_array_equal(np.asarray(stance), [False, False, True, False, True, False])
        np.testing.assert_allclose(np.asarray(refs["p_swing"])[0], search[0, :3])
        _, _, stance, _, _ = f(np.ones(6, bool))
        np.testing.assert_array_equal(np.asarray(stance), [True, False, True, False, True, False])


def test_stands_for_2s(stand_log, controller):
    log = stand_log
    assert not log.fell
    assert log.t[-1] >= 2.0 - 0.003
    z = log.base_pos[:, 2]
    assert abs(z[-250:].mean() - controller.config.body_height) < 0.01
    assert np.ptp(z[log.t > 0.5]) < 0.005
    drift = np.linalg.norm(log.base_pos[-1, :2] - log.base_pos[0, :2])
    assert drift < 0.01
    assert np.all(log.foot_contact[log.t > 0.3])  # all six feet stay down
    _solver_healthy(log, controller)


def test_walks_forward_at_0p3(walk_log, controller):
    log = walk_log
    assert not log.fell
    late = log.t > 1.5
    vx = log.base_lin_vel_body[late, 0].mean()
    assert abs(vx - 0.3) < 0.05, vx
    assert abs(log.base_lin_vel_body[late, 1].mean()) < 0.05
    assert abs(log.base_ang_vel_body[late, 2].mean()) < 0.1
    assert log.base_pos[-1, 0] - log.base_pos[0, 0] > 0.6
    # feet really step: every foot leaves the ground, at least three always carry the robot
    fc = log.foot_contact[log.t > 0.5]
    assert np.all((~fc).any(0))
    assert fc.sum(1).min() >= 3
    z = log.base_pos[late, 2]
    assert abs(z.mean() - controller.config.body_height) < 0.015
    _solver_healthy(log, controller)
