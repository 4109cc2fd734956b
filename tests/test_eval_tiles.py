"""``python -m wbcl_jax.eval.tiles`` (the training-grid tile probe) on a shipped PD-follower checkpoint:
one compiled rollout of 0.2 s on two tiles, then the argument errors (no compile)."""

from __future__ import annotations

import csv
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
RMA = str(REPO / "checkpoints" / "rma")  # trained on the terrain grid with the PD follower: the cheapest compile


def test_tile_probe_reports_each_episode_and_its_curriculum_step(tmp_path, capsys):
    from wbcl_jax.eval import tiles

    assert tiles.main(["--checkpoint", RMA, "--type", "flat", "--levels", "0,9", "--seconds", "0.2",
                       "--out", str(tmp_path)]) == 0
    assert "| flat | 0 | no |" in capsys.readouterr().out
    assert (tmp_path / "tiles.md").read_text().startswith("| type | level | fell |")
    rows = list(csv.DictReader(open(tmp_path / "tiles.csv")))
    assert [int(r["level"]) for r in rows] == [0, 9]
    for r in rows:
        walked, asked, level = float(r["walked_m"]), float(r["asked_m"]), int(r["level"])
        assert r["fell"] == "False" and r["fall_time_s"] == "nan" and r["exit_time_s"] == "nan"
        assert asked == pytest.approx(0.5 * 0.2, abs=2e-3)  # the fixed 0.5 m/s for 10 policy steps
        assert 0.0 <= walked < 0.3 and abs(float(r["climbed_m"])) < 0.1
        # the checkpoint's own rule (legged_gym demotion: under half of |command| x elapsed time)
        demoted = walked < 0.5 * 0.5 * 0.2
        assert int(r["next_level"]) == (max(level - 1, 0) if demoted else level)


@pytest.mark.parametrize("args, message", [
    (["--type", "stairs"], "unknown terrain type 'stairs'; the grid's types: smooth_slope"),
    (["--levels", "0,12"], "levels must be in 0..9"),
    (["--levels", "a"], "--levels must be comma-separated integers"),
    (["--torque-cap", "20"], "applies to the whole-body follower"),
    (["--per", "0"], "per must be >= 1"),
])
def test_tile_probe_refuses_bad_arguments(args, message, capsys):
    from wbcl_jax.eval import tiles

    assert tiles.main(["--checkpoint", RMA, *args]) == 2
    assert message in capsys.readouterr().err
