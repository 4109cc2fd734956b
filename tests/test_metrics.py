"""Evaluation metrics on synthetic episode logs with known answers (no simulation)."""

from __future__ import annotations

import numpy as np
import pytest

from wbcl_jax.deploy.interface import EpisodeLog
from wbcl_jax.eval import metrics as M

DT = 0.002


def make_log(duration: float, **arrays) -> EpisodeLog:
    """A standing robot (all feet in contact, nothing moving) with ``arrays`` replaced."""
    T = int(round(duration / DT))
    t = np.arange(T) * DT
    feet = np.array([[0.3, -0.2], [0.0, -0.3], [-0.3, -0.2], [0.3, 0.2], [0.0, 0.3], [-0.3, 0.2]])
    d = dict(
        t=t, base_pos=np.tile([0.0, 0.0, 0.18], (T, 1)), base_quat=np.tile([1.0, 0, 0, 0], (T, 1)),
        base_lin_vel_world=np.zeros((T, 3)), base_lin_vel_body=np.zeros((T, 3)), base_ang_vel_body=np.zeros((T, 3)),
        q=np.tile(np.tile([0.0, 0.6, 0.6], 6), (T, 1)), qd=np.zeros((T, 18)), tau=np.zeros((T, 18)),
        foot_pos=np.tile(np.concatenate([feet, np.zeros((6, 1))], 1), (T, 1, 1)),
        foot_contact=np.ones((T, 6), bool), foot_force=np.zeros((T, 6, 3)), command=np.zeros((T, 3)),
        fell=False, fall_time=None, tick_time=np.zeros(T))
    d.update(arrays)
    return EpisodeLog(**d)


def sliding_foot(duration, slides, foot=0):
    """Foot ``foot`` in stance phases [a, b) sliding ``dist`` m along x, swinging back in between."""
    log = make_log(duration)
    pos, con = log.foot_pos.copy(), log.foot_contact.copy()
    t = log.t
    con[:, foot] = False
    x0 = pos[0, foot, 0]
    for a, b, dist in slides:
        m = (t >= a) & (t < b)
        con[m, foot] = True
        pos[m, foot, 0] = x0 + dist * (t[m] - a) / (b - a - DT)
    pos[~con[:, foot], foot, 2] = 0.05  # lifted while not in contact
    log.foot_pos, log.foot_contact = pos, con
    return log


# ---------------------------------------------------------------------------- hazards
def test_slip_5cm_is_one_hazard_3cm_none():
    assert M.hazard_counts(sliding_foot(1.0, [(0.2, 0.8, 0.05)]))["slip"] == 1
    assert M.hazard_counts(sliding_foot(1.0, [(0.2, 0.8, 0.03)]))["slip"] == 0


def test_slip_several_per_trial_and_swing_motion_ignored():
    log = sliding_foot(2.0, [(0.1, 0.5, 0.05), (0.7, 1.1, 0.06), (1.3, 1.7, 0.02)])
    assert M.hazard_counts(log)["slip"] == 2
    # A foot moving 20 cm while not in contact is no slip.
    log = make_log(1.0)
    log.foot_contact[:, 2] = False
    log.foot_pos[:, 2, 0] += np.linspace(0, 0.2, len(log))
    assert M.hazard_counts(log) == {"slip": 0, "torque": 0, "collision": 0, "slip_loaded": 0}


def test_loaded_slip_needs_a_contact_force():
    """The loaded count: a foot sliding 5 cm under load is one; the same foot inside the 5 mm band but
    unloaded (a scuffing re-step) is a band slip only; a 4 ms load drop-out mid-slide ends that stance."""
    log = sliding_foot(1.0, [(0.2, 0.8, 0.05)])
    assert M.hazard_counts(log)["slip_loaded"] == 0  # make_log's feet carry no force
    force = log.foot_force.copy()
    force[:, 0, 2] = np.where(log.foot_contact[:, 0], 80.0, 0.0)
    log.foot_force = force
    c = M.hazard_counts(log)
    assert c["slip"] == 1 and c["slip_loaded"] == 1
    # Unloaded from 0.4 to 0.6 s (the foot hovers in the band while it moves on): the 5 cm now
    # splits into two loaded phases of under 4 cm each.
    m = (log.t >= 0.4) & (log.t < 0.6)
    force[m, 0, 2] = 0.0
    log.foot_force = force
    c = M.hazard_counts(log)
    assert c["slip"] == 1 and c["slip_loaded"] == 0
    # 3 N is under the 5 N threshold: not loaded.
    force[:, 0, 2] = np.where(log.foot_contact[:, 0], 3.0, 0.0)
    log.foot_force = force
    assert M.hazard_counts(log)["slip_loaded"] == 0


def test_torque_hazards_rising_edges_at_policy_rate():
    log = make_log(2.0)
    t = log.t
    log.tau[(t >= 0.2) & (t < 0.5), 4] = 25.0  # one long exceedance: 1
    log.tau[(t >= 0.8) & (t < 0.9), 4] = -22.0  # |tau|: 1
    # Chattering over/under every other tick for 0.2 s stays "over" at the policy rate: 1, not 50.
    m = (t >= 1.3) & (t < 1.5)
    log.tau[m, 10] = np.where(np.arange(m.sum()) % 2 == 0, 21.0, 19.0)
    log.tau[:, 0] = 19.9  # below the threshold throughout
    assert M.hazard_counts(log)["torque"] == 3
    ev = M.hazard_events(log)
    assert ev["t"][np.flatnonzero(ev["torque"])[0]] == pytest.approx(0.218, abs=0.021)


def test_collision_within_margin_of_the_mechanical_limit():
    jr = M.mechanical_joint_range()
    log = make_log(1.0)
    t = log.t
    log.q[(t > 0.3) & (t < 0.4), 0] = jr[0, 1] - 0.005  # HAA within 0.01 rad of its upper limit
    log.q[(t > 0.6) & (t < 0.7), 8] = jr[8, 0] + 0.02  # 0.02 rad away: not a collision
    assert M.hazard_counts(log)["collision"] == 1
    # A narrower range passed explicitly makes the second excursion one too.
    jr2 = jr.copy()
    jr2[8, 0] = jr[8, 0] + 0.025
    assert M.hazard_counts(log, joint_range=jr2)["collision"] == 2


def test_hazards_after_a_fall_are_not_counted():
    log = sliding_foot(1.0, [(0.2, 0.8, 0.05)])
    log.fell, log.fall_time = True, 0.3
    assert M.hazard_counts(log)["slip"] == 0


# ---------------------------------------------------------------------------- strides
def gait_log(duration=3.0, period=0.5, stance=0.3, step=0.25, slip=0.006, bounce=True):
    """Every foot: stance `stance` s sliding `slip` m backwards, swing forward; touch-downs `step` apart."""
    log = make_log(duration)
    T = len(log)
    t = log.t
    pos, con = log.foot_pos.copy(), np.zeros((T, 6), bool)
    for f in range(6):
        phase0 = 0.25 * period * (f % 2)  # tripod-like offset
        k = np.floor((t - phase0) / period)
        tau = (t - phase0) - k * period
        st = (tau < stance) & (t >= phase0)
        td = pos[0, f, 0] + k * step  # touch-down x of stride k
        x = np.where(st, td - slip * tau / (stance - DT),
                     td - slip + (step + slip) * (tau - stance) / (period - stance))
        x = np.where(t >= phase0, x, pos[0, f, 0])
        pos[:, f, 0] = x
        con[:, f] = st
        if bounce:  # a 3-tick drop-out 10 ms after each touch-down
            b = st & (tau > 0.010) & (tau < 0.010 + 3 * DT)
            con[b, f] = False
    log.foot_pos, log.foot_contact = pos, con
    log.command[:] = [0.5, 0.0, 0.0]
    return log


def test_strides_slip_and_step_length():
    log = gait_log()
    s = M.strides(log)
    # 3 s / 0.5 s: every foot has 5 complete strides (first touch-down at t=0 or t=0.125 is seen
    # only for the offset feet; a stance open at t=0 is dropped).
    assert s["slip"].size >= 6 * 4
    np.testing.assert_allclose(s["step_length"], 0.25, atol=1e-3)
    np.testing.assert_allclose(s["slip"], 0.006, atol=2.5e-4)
    np.testing.assert_allclose(s["t1"] - s["t0"], 0.5, atol=2 * DT)
    assert M.slip_per_stride_mm(log) == pytest.approx(6.0, abs=0.25)
    assert M.step_length_per_stride(log, feet=[0]) == pytest.approx(0.25, abs=1e-3)


def test_strides_without_debounce_split_and_heading_projection():
    log = gait_log()
    # Without bridging the bounces, each stance splits: touch-down-to-touch-down is then 10 ms.
    cfg = M.MetricConfig(max_gap_s=0.0, min_stance_s=0.0)
    assert np.min(M.strides(log, cfg)["t1"] - M.strides(log, cfg)["t0"]) < 0.05
    # Walking sideways (command +y, trunk yaw 0) while the feet advance along x: the effective
    # step along the command is 0.
    log.command[:] = [0.0, 0.4, 0.0]
    np.testing.assert_allclose(M.strides(log)["step_length"], 0.0, atol=1e-9)
    # Trunk yawed by 90 deg: body +y is world -x, so stepping along world +x is a negative step.
    log.base_quat[:] = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    np.testing.assert_allclose(M.strides(log)["step_length"], -0.25, atol=1e-3)


def test_no_complete_stride_is_nan():
    log = make_log(0.5)  # feet in contact from the first tick: no touch-down seen
    assert np.isnan(M.slip_per_stride_mm(log)) and np.isnan(M.step_length_per_stride(log))


# ---------------------------------------------------------------------------- velocity tracking
def test_rise_time_steady_state_error():
    log = make_log(4.0)
    t = log.t
    log.command[t >= 0.5, 0] = 1.0
    v = np.clip((t - 0.5) / 0.5, 0.0, 1.0) * 1.1  # linear rise to 1.1 m/s over 0.5 s
    v = v + 0.1 * np.sin(2 * np.pi * 4.0 * t) * (t > 1.5)  # gait ripple, integer periods below
    log.base_lin_vel_body[:, 0] = v
    # 90 % of 1 m/s is 0.9, reached 0.5 * 0.9 / 1.1 s after the onset (a centred average keeps a ramp).
    assert M.rise_time(log) == pytest.approx(0.5 * 0.9 / 1.1, abs=0.005)
    assert M.rise_time(log, target=0.5) == pytest.approx(0.5 * 0.45 / 1.1, abs=0.005)
    assert np.isnan(M.rise_time(log, target=2.0))
    assert M.steady_state_error(log, start_s=2.0) == pytest.approx(0.1, abs=2e-3)
    log.base_lin_vel_body[:, 1] = 0.2 * (t >= 2.0)  # lateral drift adds to the error vector
    assert M.steady_state_error(log, start_s=2.0) == pytest.approx(np.hypot(0.1, 0.2), abs=2e-3)


def test_roll_range_from_quaternions():
    log = make_log(2.0)
    roll = 0.02 * np.sin(2 * np.pi * log.t)
    yaw = 0.5 * log.t  # turning does not change the roll
    cr, sr, cy, sy = np.cos(roll / 2), np.sin(roll / 2), np.cos(yaw / 2), np.sin(yaw / 2)
    # q = q_yaw * q_roll = (cy cr, cy sr, sy sr, sy cr)
    log.base_quat = np.stack([cy * cr, cy * sr, sy * sr, sy * cr], -1)
    assert M.roll_range(log) == pytest.approx(0.04, abs=1e-4)
    np.testing.assert_allclose(M.euler_zyx(log.base_quat)[:, 2], (yaw + np.pi) % (2 * np.pi) - np.pi, atol=1e-9)


def test_highest_speed_ramp_saturation_spike_and_fall():
    log = make_log(10.0)
    t = log.t
    log.command[:, 0] = 0.3 * t  # ramp 0 -> 3 m/s
    v = np.minimum(0.3 * t, 1.8)
    v[(t > 3.0) & (t < 3.05)] = 3.5  # a 50 ms stumble spike at cmd 0.9: not tracking
    log.base_lin_vel_body[:, 0] = v
    assert M.highest_speed(log) == pytest.approx(1.8, abs=0.01)
    log.fell, log.fall_time = True, 4.0
    assert M.highest_speed(log) == pytest.approx(1.2, abs=0.08)
    # Yaw: ramp 0 -> 3 rad/s, saturating at 2.6.
    log = make_log(10.0)
    log.command[:, 2] = 0.3 * log.t
    log.base_ang_vel_body[:, 2] = np.minimum(0.3 * log.t, 2.6)
    assert M.highest_speed(log, kind="yaw") == pytest.approx(2.6, abs=0.01)
    assert M.highest_speed(make_log(1.0)) == 0.0


# ---------------------------------------------------------------------------- traversal
def test_success_and_distance():
    log = make_log(4.0)
    log.base_pos[:, 0] = 0.9 * log.t
    assert M.success(log, goal_x=3.45) and not M.success(log, goal_x=3.7)
    assert M.distance_covered(log) == pytest.approx(0.9 * log.t[-1])
    log.fell, log.fall_time = True, 2.0
    assert not M.success(log, goal_x=1.0)
    assert M.distance_covered(log) == pytest.approx(0.9 * (2.0 - DT), abs=1e-9)


def test_wilson_interval_of_success_rates():
    lo, hi = M.wilson_interval(6, 10)
    assert lo == pytest.approx(0.3127, abs=1e-3) and hi == pytest.approx(0.8318, abs=1e-3)
    assert M.wilson_interval(0, 10)[0] == 0.0 and 0.25 < M.wilson_interval(0, 10)[1] < 0.3
    assert M.wilson_interval(10, 10)[1] == 1.0 and M.wilson_interval(10, 10)[0] < 1.0
    a, b = M.wilson_interval(60, 100)
    assert lo < a < 0.6 < b < hi  # more trials, a narrower interval around the same rate
    with pytest.raises(ValueError, match="successes"):
        M.wilson_interval(11, 10)


def test_summary_is_finite_for_a_gait():
    s = M.summary(gait_log())
    assert s["hazard_slip"] == 0 and s["slip_per_stride_mm"] == pytest.approx(6.0, abs=0.25)
    assert all(np.isfinite(v) for k, v in s.items() if k != "rise_time_s")


def test_strides_end_at_a_fall():
    log = gait_log()
    all_ = M.strides(log, feet=[0])
    log.fell, log.fall_time = True, 1.1  # foot 0 is in stance 1.0-1.3: that stance never ends
    cut = M.strides(log, feet=[0])
    # The stride 0.5 -> 1.0 s still counts (both touch-downs seen), none after it.
    assert cut["t0"].size == np.sum(all_["t1"] <= 1.1) == 1 and cut["t1"].max() <= 1.1
