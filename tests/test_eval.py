"""``python -m wbcl_jax.eval`` end to end on the CPU (--quick, very short episodes) and the baseline registry.

Test checkpoints are made without training from shrunk configs (cpu_small, e2e, rma on flat
ground), saved with the config in meta.json as train.py does. The whole evaluation runs once per
module (``--quick``: the extreme variants only, every follower config is a compile); the tests
read its files.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import pathlib
import re

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
SHRINK = {"num_envs": 2, "unroll_length": 2, "total_steps": 4,
          "env": {"scene": "flat", "history_length": 4, "episode_length": 10, "terrain_curriculum": False},
          "ppo": {"num_epochs": 1, "num_minibatches": 1}}
DURATION = "0.02"  # s per episode: 10 follower ticks, 1 policy step (a WBC tick costs up to 1 s on the loaded CPU)


def _config(name: str):
    from wbcl_jax.rl import config as config_lib

    d = json.loads((REPO / "experiments" / f"{name}.json").read_text())
    d.update({k: v for k, v in SHRINK.items() if k != "env"})
    d["env"] = dict(d.get("env", {}), **SHRINK["env"])
    d["curriculum"] = dict(d.get("curriculum", {}), penalty_ramp_iters=2)
    return config_lib.from_dict(d, where=name)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """A step-0 checkpoint per learned method: the real networks of each (shrunk) config, untrained.

    The saved TrainState holds what ``Policy.from_checkpoint`` reads (parameters, normaliser) and
    no env state: building that needs the env's reset compiled (~30 s of this CPU, an eighth of
    the test budget) and the evaluation never reads it.
    """
    import jax
    import jax.numpy as jnp

    from wbcl_jax.rl import checkpoint
    from wbcl_jax.rl.networks import Networks
    from wbcl_jax.rl.train import TrainState

    root = tmp_path_factory.mktemp("ckpts")
    out = {}
    for i, (method, cfg_name) in enumerate((("ours", "cpu_small"), ("e2e", "e2e"), ("rma", "rma"))):
        cfg = _config(cfg_name)
        nets = Networks(cfg.networks)
        params = nets.init(jax.random.PRNGKey(i), cfg.env_config().history_length)
        state = TrainState(params=params, opt_state={}, normalizer=jax.tree_util.tree_map(jnp.asarray,
                                                                                           nets.init_normalizer()),
                           curriculum={}, env_state=None, ep_return=jnp.zeros(1), ep_length=jnp.zeros(1),
                           rng=jax.random.PRNGKey(i), iteration=jnp.zeros((), jnp.int32))
        checkpoint.save(root / method / "checkpoints", state, 0, meta={"config": cfg.to_dict()})
        out[method] = root / method
    return out


def _main(argv):
    from wbcl_jax.eval.__main__ import main

    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main(argv)
    return rc, so.getvalue(), se.getvalue()


@pytest.fixture(scope="module")
def evaluated(ckpts, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    argv = ["--experiment", "all", "--quick", "--duration", DURATION, "--out", str(out), "--no-progress", "--video",
            "--methods", "ours", "e2e", "rma",
            "--checkpoint", f"ours={ckpts['ours']}", f"e2e={ckpts['e2e']}", f"rma={ckpts['rma']}"]
    rc, stdout, stderr = _main(argv)
    assert rc == 0, stderr[-3000:]
    return out, stdout


def _csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _finite(rows, keys):
    for r in rows:
        for k in keys:
            v = float(r[k])
            assert math.isfinite(v), (k, r)


# ---------------------------------------------------------------------------- the command end to end
def test_all_files_written(evaluated):
    out, _ = evaluated
    for name in ("table", "friction", "rom", "followers"):
        for suffix in (".md", ".csv", "_episodes.csv", ".json"):
            p = out / f"{name}{suffix}"
            assert p.is_file() and p.stat().st_size > 0, p
    pngs = {p.stem for p in out.glob("*.png")}
    assert pngs == {"table_speed", "friction_rf_foot", "rom_rf_hip", "followers"}
    for p in out.glob("*.png"):
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p


def test_video_of_each_scenarios_first_trial(evaluated):
    """--video: one GIF per scenario's first trial (every table scenario of every method, every
    variant of the other experiments), named in its episode record."""
    out, _ = evaluated
    for name in ("table", "friction", "rom", "followers"):
        eps = _csv(out / f"{name}_episodes.csv")
        first = [e for e in eps if int(e["seed"]) == 0]
        assert first and all(e["video"] for e in first), name
        for e in first:
            data = (out / e["video"]).read_bytes()
            assert data[:6] in (b"GIF87a", b"GIF89a") and len(data) > 1000, e["video"]
        assert all(not e["video"] for e in eps if int(e["seed"]) != 0)
    assert {f"table_{m}_{sc}.gif" for m in ("ours", "e2e", "rma") for sc in ("speed_linear", "speed_yaw", "slope", "stairs")} \
        <= {p.name for p in out.glob("*.gif")}


def test_table_rows_and_columns(evaluated, ckpts):
    out, stdout = evaluated
    rows = _csv(out / "table.csv")
    assert [r["method"] for r in rows] == ["ours", "e2e", "rma"]
    _finite(rows, ["highest_linear_mps", "highest_yaw_radps", "slope_success", "stairs_success", "hazard_slip",
                   "hazard_collision", "hazard_torque", "hazard_slip_per_trial", "hazard_slip_loaded", "falls"])
    for r in rows:
        assert 0 <= float(r["slope_success"]) <= 1 and int(r["trials"]) == 1
        for scene in ("slope", "stairs"):  # one trial: the interval of 0/1 or 1/1
            lo, hi, rate = (float(r[f"{scene}_success{s}"]) for s in ("_lo", "_hi", ""))
            assert (lo, hi) == pytest.approx((0.0, 0.793) if rate == 0 else (0.207, 1.0), abs=1e-3)
        assert float(r["highest_linear_mps"]) >= 0 and int(r["hazard_slip"]) >= 0
    eps = _csv(out / "table_episodes.csv")
    assert len(eps) == 3 * 4  # per method: two ramps, one slope and one stairs trial
    assert {e["scenario"] for e in eps} == {"speed_linear", "speed_yaw", "slope", "stairs"}
    for e in eps:
        assert float(e["simulated_s"]) == pytest.approx(float(DURATION), abs=0.005)
    md = (out / "table.md").read_text()
    assert "| method | max linear (m/s) | max yaw (rad/s) | slopes | stairs | slippage | collision | torque |" in md
    assert re.search(r"\| ours \| [^|]+ \| [^|]+ \| (0 % \(0-79\)|100 % \(21-100\)) \|", md)
    assert md.count("\n| ours |") == 1 and "machine:" in md and "![table_speed](table_speed.png)" in md
    assert "| ours |" in stdout and "| rma |" in stdout  # printed at the end
    meta = json.loads((out / "table.json").read_text())
    assert meta["checkpoints"]["e2e"].endswith("step_00000000") and len(meta["rows"]) == 3


def test_friction_rom_followers_rows(evaluated):
    out, stdout = evaluated
    fr = _csv(out / "friction.csv")
    assert [r["variant"] for r in fr] == ["T6 off", "mu estimated"]
    _finite(fr, ["hazard_slip", "hazard_slip_loaded", "speed_mps", "strides"])
    assert {"slip_mm", "step_length_m", "slip_mm_RF", "step_length_m_RF"} <= set(fr[0])
    rom = _csv(out / "rom.csv")
    assert [r["variant"] for r in rom] == ["ROM 15 deg"]
    _finite(rom, ["limit_lo_deg", "limit_hi_deg", "q_min_deg", "q_max_deg", "overrun_deg", "speed_mps",
                  "hazard_collision"])
    assert float(rom[0]["limit_lo_deg"]) == pytest.approx(-7.5) and float(rom[0]["limit_hi_deg"]) == pytest.approx(7.5)
    fo = _csv(out / "followers.csv")
    assert [r["follower"] for r in fo] == ["pd", "wbc"]
    _finite(fo, ["steady_state_error_mps", "roll_range_rad", "hazard_collision", "hazard_torque", "hazard_slip",
                 "hazard_slip_loaded"])
    assert all(int(r["hazard_slip_loaded"]) <= int(r["hazard_slip"]) for r in fr + fo)
    assert {"rise_time_s", "slip_mm"} <= set(fo[0])
    eps = _csv(out / "followers_episodes.csv")
    assert [e["label"] for e in eps] == ["pd", "wbc"] and all(e["scene"] == "low_friction" for e in eps)
    for title in ("Foot-terrain constraint", "Hip range of motion", "PD vs whole-body follower"):
        assert title in stdout


# ---------------------------------------------------------------------------- errors and registry
def test_missing_checkpoint_of_a_named_method_is_an_error(tmp_path):
    missing = tmp_path / "nope"
    rc, _, err = _main(["--experiment", "table", "--quick", "--methods", "rma", "--checkpoint", f"rma={missing}",
                        "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and "'rma'" in err and str(missing) in err
    assert not (tmp_path / "o" / "table.md").exists()
    rc, _, err = _main(["--experiment", "rom", "--checkpoint", f"policy={missing}", "--out", str(tmp_path / "o")])
    assert rc == 2 and str(missing) in err
    rc, _, err = _main(["--experiment", "table", "--checkpoint", "bogus=x", "--out", str(tmp_path / "o")])
    assert rc == 2 and "bogus" in err


def test_default_checkpoints_are_shipped_and_of_their_method():
    from wbcl_jax import baselines as B

    for method in ("ours", "e2e", "rma"):
        assert B.load_policy(None, method).cfg.networks.method == B.POLICY_METHOD[method]
    assert B.DEFAULT_CHECKPOINTS["ours"] == "checkpoints/rough_air_stairs_high"


def test_unnamed_methods_without_checkpoints_are_skipped(ckpts, tmp_path, monkeypatch):
    from wbcl_jax import baselines as B
    from wbcl_jax.eval import experiments as E

    monkeypatch.setattr(B, "REPO", tmp_path)  # no default checkpoints there
    opts = E.EvalOptions(checkpoints=(("ours", str(ckpts["ours"])),))
    run, skipped = E.resolve_methods(opts)
    assert run[:1] == ["ours"] and "e2e" not in run and "rma" not in run
    assert any("'e2e'" in s and str(tmp_path / "checkpoints/e2e") in s for s in skipped)
    with pytest.raises(E.EvalError, match="'e2e'"):
        E.resolve_methods(dataclasses.replace(opts, methods=("ours", "e2e")))


def test_registry_builds_each_learned_method_and_checks_its_kind(ckpts):
    from wbcl_jax import baselines as B

    for m, follower in (("ours", "wbc"), ("e2e", "pd"), ("rma", "pd")):
        c = B.make_controller(m, ckpts[m])
        assert c.name == m and c.kind == follower and c.control_dt == pytest.approx(0.002)
    assert B.make_controller("ours", ckpts["ours"], follower="pd").kind == "pd"
    with pytest.raises(ValueError, match=r"'rma'.*'e2e'"):
        B.load_policy(ckpts["e2e"], "rma")
    with pytest.raises(ValueError, match="unknown method"):
        B.make_controller("bogus")
    assert B.needs_checkpoint("e2e") and not B.needs_checkpoint("mpc_wbc")


def test_follower_config_file_reaches_every_wbc_of_ours(ckpts, tmp_path):
    """--follower-config: validated at start-up, applied under each WBC of ours, variants win."""
    from wbcl_jax import baselines as B
    from wbcl_jax.eval import __main__ as cli
    from wbcl_jax.eval import experiments as E

    f = tmp_path / "stiff.toml"
    f.write_text("[follower_config]\nkp = 2000.0\nkd = 90.0\ntorque_cap = 20.0\n")
    opts = cli.options(cli.build_parser().parse_args(["--follower-config", str(f), "--quick"]))
    assert opts.wbc() == {"kp": 2000.0, "kd": 90.0, "torque_cap": 20.0}
    assert opts.wbc({"kp": 500.0})["kp"] == 500.0 and E.EvalOptions().wbc() is None
    c = B.make_controller("ours", ckpts["ours"], overrides=opts.wbc({"fixed_friction": 0.2}))
    assert (c.config.kp, c.config.kd, c.config.torque_cap, c.config.fixed_friction) == (2000.0, 90.0, 20.0, 0.2)
    assert B.make_controller("ours", ckpts["ours"], overrides=opts.wbc()).config.fixed_friction is None
    # the model-based baseline takes the constraint fields only (its own T4 gains)
    from wbcl_jax.baselines.mpc_wbc import MPCWBCConfig

    fc = opts.mpc_wbc()["follower"]
    assert fc.torque_cap == 20.0 and fc.control_dt == 0.002 and fc.kp == MPCWBCConfig().follower.kp != 2000.0
    assert dataclasses.replace(opts, wbc_overrides=(("kp", 1.0),)).mpc_wbc() == {}
    bad = tmp_path / "bad.json"
    for text, field in (('{"kp": -1.0}', "kp"), ('{"kpp": 1.0}', "kpp"), ("{", "parse")):
        bad.write_text(text)
        rc, _, err = _main(["--experiment", "rom", "--follower-config", str(bad), "--out", str(tmp_path / "o")])
        assert rc == 2 and "--follower-config" in err and field in err, err


def test_course_goals_from_the_terrain():
    from wbcl_jax.eval import experiments as E

    # Slope: 20 deg ramp from x = 1 m up to a 2 m plateau; stairs: 8 treads of 0.3 m from x = 1 m.
    assert E.goal_x("slope") == pytest.approx(1 + 2 / np.tan(np.radians(20)) + E.HALF_TRUNK, abs=0.06)
    assert E.goal_x("stairs") == pytest.approx(1 + 7 * 0.3 + E.HALF_TRUNK, abs=0.03)
    with pytest.raises(ValueError, match="no course"):
        E.goal_x("flat")


def test_commands_and_trial_perturbations():
    from wbcl_jax.eval import experiments as E

    ramp = E.ramp_command((3.0, 0, 0), 0.5, 2.5)
    assert ramp(0.2)[0] == 0 and ramp(1.5)[0] == pytest.approx(1.5) and ramp(9.0)[0] == pytest.approx(3.0)
    step = E.step_command((1.0, 0, 0), 0.5)
    assert step(0.49)[0] == 0 and step(0.5)[0] == 1.0
    assert E.trial_init(0, 0) is None
    a, b = E.trial_init(0, 1), E.trial_init(0, 2)
    assert a != b and abs(a["xy"][1]) <= 0.3 and abs(a["yaw"]) <= 0.1 and a == E.trial_init(0, 1)
    assert E.rom_range(40.0) == pytest.approx((-np.radians(20), np.radians(20)))
    # A course trial: trial N's start pose and seed, the command after settling, the goal as its end.
    kw = E.course_trial("stairs", 2, seed=0, speed=0.5, settle=0.5, operator=None)
    assert kw["seed"] == 2 and kw["init"] == b and kw["steer"] is None
    assert kw["command"](0.4)[0] == 0 and kw["command"](0.6)[0] == 0.5
    stop = kw["stop_when"]

    class Truth:
        def __init__(self, x):
            self.base_pos = np.array([x, 0.0, 0.3])

    assert not stop(Truth(E.goal_x("stairs") - 0.01)) and stop(Truth(E.goal_x("stairs")))


def test_hazards_match_the_deploy_monitor():
    """metrics.hazard_counts on the log equals the deploy SafetyMonitor run online in the same episode."""
    from wbcl_jax import robot as R
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.deploy.monitor import SafetyMonitor
    from wbcl_jax.eval import metrics as M

    spec = R.robot_spec(R.load_model("flat"))

    class Kicker:  # PD on the default pose, the right legs' HFE kicked with 30 N m every other 40 ms
        name, control_dt = "kicker", 0.002

        def reset(self, sensors):
            pass

        def __call__(self, s, command):
            tau = np.clip(80.0 * (spec.default_pose - s.q) - 2.0 * s.qd, -33.5, 33.5)
            if int(s.t / 0.04) % 2:
                tau[[1, 4, 7]] = 30.0
            return tau

    log = run_episode(Kicker(), "low_friction", np.zeros(3), 0.5, monitor=SafetyMonitor(spec))
    mine = M.hazard_counts(log)
    assert mine["torque"] >= 5 and mine["slip"] >= 1  # the kicks make feet slide on mu 0.1
    assert mine == {k: int(log.hazards[f"hazard_{k}"]) for k in ("slip", "torque", "collision", "slip_loaded")}
    assert 0 <= mine["slip_loaded"] <= mine["slip"]  # the loaded rule only drops band contacts


def test_all_checks_every_experiment_before_running_any(ckpts, tmp_path):
    # The table could run (e2e given) but the single-policy experiments' policy is missing: nothing runs.
    rc, _, err = _main(["--experiment", "all", "--methods", "e2e", "--checkpoint", f"e2e={ckpts['e2e']}",
                        f"policy={tmp_path / 'none'}", "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and str(tmp_path / "none") in err
    assert not (tmp_path / "o").exists()


def test_operator_steers_course_trials_back_to_the_centre_line():
    """The course trials' operator: the yaw-rate command turns the heading towards y = 0, is capped,
    leaves vx / vy and the standing phase alone; off with --no-operator."""
    from types import SimpleNamespace

    from wbcl_jax.eval import experiments as E

    op = E.Operator()

    def truth(y, yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        return SimpleNamespace(base_pos=np.array([1.0, y, 0.2]), base_rot=np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]))

    cmd = np.array([0.5, 0.1, 0.0])
    assert op(truth(0.0, 0.0), cmd)[2] == 0.0
    assert op(truth(0.0, 0.2), cmd)[2] == pytest.approx(-0.3)  # heading left of the line's direction: turn right
    assert op(truth(1.0, 0.0), cmd)[2] < 0 < op(truth(-1.0, 0.0), cmd)[2]  # off the line: head back to it
    assert op(truth(0.0, 3.0), cmd)[2] == -op.max_yaw_rate
    assert op(truth(1.0, 3.0), cmd)[2] == op.max_yaw_rate  # error -3.35 rad wraps to +2.93: the shorter way
    np.testing.assert_array_equal(op(truth(0.3, 0.2), cmd)[:2], cmd[:2])
    np.testing.assert_array_equal(op(truth(1.0, 0.3), np.zeros(3)), np.zeros(3))  # standing: untouched
    from wbcl_jax.eval.__main__ import build_parser, options

    assert options(build_parser().parse_args(["--no-operator"])).operator is None
    assert options(build_parser().parse_args([])).operator == E.Operator()


def test_plant_options_reach_every_episode(monkeypatch):
    """--plant-noslip N / --plant-impratio R: the eval's episodes run on a plant with those MuJoCo options."""
    from wbcl_jax.deploy import interface
    from wbcl_jax.deploy.controllers import StandController
    from wbcl_jax.eval import experiments as E
    from wbcl_jax.eval.__main__ import build_parser, options

    assert options(build_parser().parse_args([])).plant() is None
    opts = options(build_parser().parse_args(["--plant-noslip", "10"]))
    assert opts.plant().noslip_iterations == 10
    with pytest.raises(E.EvalError, match="--plant-noslip"):
        options(build_parser().parse_args(["--plant-noslip", "-1"]))
    with pytest.raises(E.EvalError, match="--plant-impratio"):
        options(build_parser().parse_args(["--plant-impratio", "0"]))
    assert options(build_parser().parse_args(["--plant-impratio", "100"])).plant().impratio == 100.0
    seen, real = [], interface.run_episode

    def spy(*a, **kw):
        seen.append(kw.get("plant"))
        return real(*a, **kw)

    monkeypatch.setattr(interface, "run_episode", spy)
    runner = E.Runner("t", 1, False, None, opts.plant())
    runner.run(StandController(), "flat", np.zeros(3), 0.02, label="stand", scenario="s")
    assert seen == [opts.plant()] and len(runner.records) == 1


def test_stairs_study_summary_line_counts_tops_with_the_tables_interval():
    import importlib.util

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "stairs_approach_study.py"
    spec = importlib.util.spec_from_file_location("stairs_study", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    tops = [True] * 19 + [False] * 11
    assert study.summary_line(0.0, tops) == "start x 0.00 m: 19 of 30 reached the top, 63 % (46-78)"
    assert study.summary_line(0.7, [False, False]).startswith("start x 0.70 m: 0 of 2 reached the top, 0 % (0-")
