"""The Elspider-Air MJCF against the public reference description and the facts we rely on."""

from __future__ import annotations

import pathlib
import re

import mujoco
import numpy as np
import pytest

from wbcl_jax import robot

REFERENCE_URDF = pathlib.Path(__file__).resolve().parents[2] / "shared" / "reference" / "elspider_air" / "el_mini.urdf"


@pytest.fixture(scope="module")
def model():
    return robot.load_model("flat")


@pytest.fixture(scope="module")
def reference():
    """The reference URDF compiled by MuJoCo, meshes (not public) stripped."""
    assert REFERENCE_URDF.exists(), f"reference description missing at {REFERENCE_URDF}"
    src = REFERENCE_URDF.read_text()
    src = re.sub(r"<visual>.*?</visual>", "", src, flags=re.S)
    src = re.sub(r"<collision>.*?</collision>", "", src, flags=re.S)
    src = src.replace('<robot name="elspider_air">',
                      '<robot name="elspider_air"><mujoco><compiler fusestatic="false"/></mujoco>')
    return mujoco.MjModel.from_xml_string(src)


def test_spec_numbers(model):
    s = robot.robot_spec(model)
    assert s.joint_names[:3] == ("RF_HAA", "RF_HFE", "RF_KFE") and s.n_joints == 18 and s.n_feet == 6
    assert 30.0 < s.total_mass < 31.0
    np.testing.assert_allclose(model.body_mass[s.trunk_body_id], 15.8991, rtol=1e-6)
    np.testing.assert_allclose(s.torque_limit, 33.5)
    np.testing.assert_allclose(s.velocity_limit, 21.0)
    np.testing.assert_allclose(s.joint_range[0], [-0.785, 0.785])
    np.testing.assert_allclose(s.joint_range[1], [-0.5233, 3.14])
    np.testing.assert_allclose(s.joint_range[2], [-0.6978, 3.925])
    np.testing.assert_allclose(s.default_pose[:3], [0.0, 0.6, 0.6])
    assert s.foot_radius == pytest.approx(0.02)
    assert model.opt.timestep == pytest.approx(0.005)


def test_only_feet_touch_terrain(model):
    s = robot.robot_spec(model)
    assert np.all(model.geom_contype[model.geom_bodyid > 0] == 0)
    assert np.all(model.geom_conaffinity[model.geom_bodyid > 0] == 0)
    pairs = {frozenset((int(a), int(b))) for a, b in zip(model.pair_geom1, model.pair_geom2)}
    assert pairs == {frozenset((int(g), s.terrain_geom_id)) for g in s.foot_geom_ids}


def _full_inertia_world(m, d, b):
    rot = d.ximat[b].reshape(3, 3)
    q = np.zeros(9)
    mujoco.mju_quat2Mat(q, m.body_iquat[b])
    q = q.reshape(3, 3)
    return rot @ q @ np.diag(m.body_inertia[b]) @ q.T @ rot.T


def test_matches_reference_kinematics_and_inertia(model, reference):
    """Same frames, axes, masses and inertias as the reference, at random joint angles."""
    dr, dm = mujoco.MjData(reference), mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        qj = rng.uniform(-0.5, 0.5, 18)
        dr.qpos[:] = qj
        dm.qpos[:7] = [0, 0, 0, 1, 0, 0, 0]
        dm.qpos[7:] = qj
        mujoco.mj_kinematics(reference, dr)
        mujoco.mj_kinematics(model, dm)
        for i in range(reference.nbody):
            name = reference.body(i).name
            if name in ("world", "base"):
                continue
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            assert j >= 0, name
            np.testing.assert_allclose(dm.xpos[j], dr.xpos[i], atol=1e-6, err_msg=name)
            np.testing.assert_allclose(dm.xipos[j], dr.xipos[i], atol=1e-6, err_msg=name)
            np.testing.assert_allclose(model.body_mass[j], reference.body_mass[i], rtol=0.02, err_msg=name)
            scale = max(reference.body_inertia[i].max(), 1e-12)
            np.testing.assert_allclose(_full_inertia_world(model, dm, j) / scale,
                                       _full_inertia_world(reference, dr, i) / scale, atol=0.02, err_msg=name)
        for k in range(reference.njnt):
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, reference.joint(k).name)
            np.testing.assert_allclose(dm.xaxis[j], dr.xaxis[k], atol=1e-6)
            np.testing.assert_allclose(model.jnt_range[j], reference.jnt_range[k], atol=1e-9)


@pytest.mark.parametrize("scene", sorted(robot.SCENES))
def test_scenes_load(scene):
    m = robot.load_model(scene)
    s = robot.robot_spec(m)
    assert m.npair == 6 and s.terrain_geom_id >= 0


def test_low_friction_scene():
    m = robot.load_model("low_friction")
    assert np.allclose(m.pair_friction[:, :2], 0.1)


def test_missing_joint_is_a_clear_error(model):
    xml = (robot.ROBOTS_DIR / "elspider_air" / "elspider_air.xml").read_text()
    broken = xml.replace('<joint name="LB_KFE"', '<joint name="LB_KNEE"').replace('joint="LB_KFE"', 'joint="LB_KNEE"')
    m = mujoco.MjModel.from_xml_string(broken)
    with pytest.raises(robot.RobotModelError, match="LB_KFE"):
        robot.robot_spec(m)


def test_unknown_scene_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown scene"):
        robot.load_model("moon")


def test_generator_reproduces_committed_files(tmp_path, monkeypatch):
    """The committed MJCF is what build.py writes (so nobody edits the output by hand)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("build", robot.ROBOTS_DIR / "elspider_air" / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    assert build.robot_xml() == (robot.ROBOTS_DIR / "elspider_air" / "elspider_air.xml").read_text()


def test_terrain_grid_is_generated_with_sharp_risers():
    """The grid scene's heights come from wbcl_jax.terrain_grid at load, with one-sample (2 cm) risers
    like the Table IV stairs course, and the 5 cm relief of the other tiles kept (design.md)."""
    from wbcl_jax import terrain_grid as tg

    m = robot.load_model("terrain_grid")
    z = m.hfield_data.reshape(m.hfield_nrow[0], m.hfield_ncol[0]) * m.hfield_size[0, 2]
    n = int(round(tg.GRID_TILE / tg.GRID_RES))
    assert z.shape == (tg.GRID_LEVELS * n, len(tg.GRID_TYPES) * n)
    np.testing.assert_allclose(z, tg.training_grid(), atol=1e-6)
    stairs = tg.GRID_TYPES.index("stairs_up")
    for level in (1, 8):
        tile = z[level * n:(level + 1) * n, stairs * n:(stairs + 1) * n]
        riser = 0.02 + 0.12 * level / (tg.GRID_LEVELS - 1)
        steps = np.diff(tile[n // 2])  # a row through the tile's centre
        rising = steps[np.abs(steps) > 1e-6]
        # every riser is one sample wide: each nonzero difference is a whole riser
        np.testing.assert_allclose(np.abs(rising), riser, rtol=1e-5)
        assert len(rising) == 2 * (int(np.floor((tg.GRID_TILE / 2 - tg.STAIRS_LANDING) / tg.STAIRS_TREAD - 1e-9)) + 1)
        # the flat landing around the spawn: the first riser 1 m from the centre, as on the course
        u = (np.arange(n) + 0.5) * tg.GRID_RES - tg.GRID_TILE / 2
        assert np.all(tile[n // 2][np.abs(u) < tg.STAIRS_LANDING] == 0)
        assert np.all(tile[n // 2][np.abs(u) > tg.STAIRS_LANDING] > 0) and tg.STAIRS_LANDING == 1.0
    # the course's own risers have the same width
    stairs_course = robot.load_model("stairs")
    dx = 2 * stairs_course.hfield_size[0, 0] / (stairs_course.hfield_ncol[0] - 1)
    assert abs(dx - 2 * m.hfield_size[0, 0] / (m.hfield_ncol[0] - 1)) < 1e-3
    # the other tiles: their 5 cm relief, resampled (same values at the coarse samples' positions)
    rough = tg.GRID_TYPES.index("rough_flat")
    coarse = tg._tile_at("rough_flat", 5, tg.RELIEF_RES, tg.GRID_TILE, 0)
    fine = z[5 * n:6 * n, rough * n:(rough + 1) * n]
    assert abs(fine.max() - coarse.max()) < 0.1 * coarse.max() and abs(fine.mean() - coarse.mean()) < 1e-3


def test_terrain_grid_shape_mismatch_is_a_clear_error(tmp_path):
    xml = (robot.ROBOTS_DIR / "elspider_air" / "scene_terrain_grid.xml").read_text()
    bad = xml.replace('nrow="3000"', 'nrow="2999"')
    assert bad != xml
    (tmp_path / "elspider_air.xml").write_text((robot.ROBOTS_DIR / "elspider_air" / "elspider_air.xml").read_text())
    (tmp_path / "scene.xml").write_text(bad)
    with pytest.raises(robot.RobotModelError, match="rebuild the scene"):
        robot.load_model(str(tmp_path / "scene.xml"))
