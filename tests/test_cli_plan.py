"""The planning commands end to end: plan (text, JSON, CSV), plot, bench, bad input."""

from __future__ import annotations

import csv
import json
import math

import pytest

from armloop.host.app.cli import main
from tests.support import SEED_ARM


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_plan_json_seed_trapezoid(capsys):
    code, out, _ = run(capsys, "plan", SEED_ARM, "--from", "0,0", "--to", "90,0", "--deg",
                       "--profile", "trapezoid", "--json")
    assert code == 0
    info = json.loads(out)
    assert info["duration"] == pytest.approx(2.0708, abs=5e-5)
    shoulder, elbow = info["joints"]
    assert shoulder["peak_velocity"] == pytest.approx(1.0, rel=1e-9)
    assert shoulder["peak_acceleration"] == pytest.approx(2.0, rel=1e-9)
    assert elbow["peak_velocity"] == 0.0


def test_plan_csv_columns_and_values(capsys, tmp_path):
    path = tmp_path / "move.csv"
    code, out, _ = run(capsys, "plan", SEED_ARM, "--from", "0,0", "--to", "90,0", "--deg",
                       "--profile", "quintic", "--csv", path, "--rate", "100")
    assert code == 0 and "wrote" in out
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["t", "shoulder.q", "shoulder.qd", "shoulder.qdd", "shoulder.qddd",
                             "elbow.q", "elbow.qd", "elbow.qdd", "elbow.qddd", "tip.x", "tip.y"]
    assert float(rows[0]["tip.x"]) == pytest.approx(0.35)
    assert float(rows[-1]["shoulder.q"]) == pytest.approx(math.pi / 2, abs=1e-10)
    assert float(rows[-1]["tip.y"]) == pytest.approx(0.35)
    assert float(rows[1]["t"]) == pytest.approx(0.01)


def test_plan_task_space_keeps_the_tip_on_the_line(capsys, tmp_path):
    path = tmp_path / "line.csv"
    code, _, _ = run(capsys, "plan", SEED_ARM, "--from", "30,45", "--to", "-30,45", "--deg",
                     "--space", "task", "--csv", path)
    assert code == 0
    rows = list(csv.DictReader(path.open()))
    x = [float(r["tip.x"]) for r in rows]
    y = [float(r["tip.y"]) for r in rows]
    (x0, y0), (x1, y1) = (x[0], y[0]), (x[-1], y[-1])
    for xi, yi in zip(x, y, strict=True):  # distance from the straight line
        d = abs((x1 - x0) * (y0 - yi) - (x0 - xi) * (y1 - y0)) / math.hypot(x1 - x0, y1 - y0)
        assert d < 1e-4


@pytest.mark.parametrize("argv,needle", [
    (["--from", "0,0", "--to", "170,0", "--deg"], "outside its limits"),
    (["--from", "0", "--to", "1,0"], "expected 2 comma-separated"),
    (["--from", "a,b", "--to", "1,0"], "not a list of numbers"),
])
def test_plan_refuses_bad_moves(capsys, argv, needle):
    code, out, err = run(capsys, "plan", SEED_ARM, *argv)
    assert code == 2
    assert needle in err and "Traceback" not in err
    assert out == ""


def test_plan_refuses_missing_csv_folder(capsys, tmp_path):
    code, _, err = run(capsys, "plan", SEED_ARM, "--from", "0,0", "--to", "1,0",
                       "--csv", tmp_path / "nope" / "x.csv")
    assert code == 2 and "does not exist" in err


def test_plot_writes_a_png(capsys, tmp_path):
    path = tmp_path / "move.png"
    code, out, _ = run(capsys, "plot", SEED_ARM, "--from", "30,45", "--to", "-30,45", "--deg",
                       "--profile", "scurve", "-o", path)
    assert code == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_planning_json(capsys):
    code, out, _ = run(capsys, "bench", "--only", "planning", "--quick", "--json")
    assert code == 0
    figures = json.loads(out)["planning"]
    assert figures["scurve_6joint_plan_us"] > 0 and figures["sample_ns_per_sample"] > 0


def test_every_subcommand_help_has_an_example(capsys):
    from armloop.host.app.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        assert p.epilog and "example:" in p.epilog and "armloop" in p.epilog, name
