"""The arm description: loading, validation errors that name file and key, hashing."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from armloop.host.model.arm import load_model
from armloop.host.model.errors import ModelError
from tests.support import SEED_ARM, build_model
from tests.support import set_key as _set


def test_seed_arm_matches_the_seed_article(seed_model):
    m = seed_model
    assert m.n == 2 and m.joint_names == ["shoulder", "elbow"]
    assert [j.link.length for j in m.joints] == [0.20, 0.15]
    assert [j.link.mass for j in m.joints] == [0.15, 0.10]
    assert [j.link.com for j in m.joints] == [0.10, 0.075]  # mid-link
    assert m.tip.gripper_mass == 0.15 and m.tip.payload_mass == 0.25
    for j in m.joints:
        assert j.drive.inertia == 0.02 and j.drive.viscous == 0.05
        assert j.limits.v_max == 1.0 and j.limits.a_max == 2.0 and j.limits.j_max > 0
        assert j.encoder.bits == 12 and j.encoder.counts == 4096
        assert (j.gains.kp, j.gains.ki, j.gains.kd, j.gains.i_limit) == (20.0, 40.0, 1.0, 3.0)
        assert j.drive.torque_limit == 8.0
    assert m.control.rate_hz == 200.0
    assert math.isclose(m.reach, 0.35)


def _delete(path):
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return mutate


BAD = [
    (_set(["joint", 0, "limits", "a_max"], 0.0), "joint[0].limits.a_max", "must be > 0"),
    (_set(["joint", 1, "limits", "a_max"], -2.0), "joint[1].limits.a_max", "must be > 0"),
    (_set(["joint", 0, "link", "mass"], -0.1), "joint[0].link.mass", "must be >= 0"),
    (_set(["joint", 0, "limits", "position_min_deg"], 200.0), "joint[0].limits.position_min_deg",
     "reversed"),
    (_set(["joint", 0, "limits", "colour"], "red"), "joint[0].limits.colour", "unknown key"),
    (_set(["controll"], {}), "controll", "unknown key"),
    (_delete(["joint", 0, "drive", "torque_limit"]), "joint[0].drive.torque_limit", "missing"),
    (_delete(["control"]), "control", "missing"),
    (_set(["joint", 0, "link", "length"], "long"), "joint[0].link.length", "must be a number"),
    (_set(["joint", 0, "encoder", "bits"], 12.5), "joint[0].encoder.bits", "must be an integer"),
    (_set(["joint", 0, "encoder", "kind"], "hall"), "joint[0].encoder.kind", "must be one of"),
    (_set(["joint", 0, "gains", "i_limit"], 9.0), "joint[0].gains.i_limit", "exceeds"),
    (_set(["joint", 1, "name"], "shoulder"), "joint[1].name", "duplicate"),
    (_set(["joint"], []), "joint", "1 to 6 joints"),
    (_set(["control", "rate_hz"], -5.0), "control.rate_hz", "must be > 0"),
    (_set(["joint", 0, "link", "com"], 0.5), "joint[0].link.com", "beyond"),
    (_set(["joint", 0, "plant"], {"coulomb": 0.2, "static": 0.1}), "joint[0].plant.static",
     "static friction"),
    (_set(["gravity"], float("inf")), "gravity", "finite"),
]


@pytest.mark.parametrize("mutate,key,problem", BAD)
def test_bad_descriptions_name_the_key_and_the_problem(mutate, key, problem):
    with pytest.raises(ModelError) as info:
        build_model(mutate)
    assert info.value.key == key
    assert problem in info.value.problem
    assert str(info.value).startswith("test.toml: ")


def test_seven_joints_are_refused():
    def mutate(d):
        d["joint"] = [dict(d["joint"][0], name=f"j{i}") for i in range(7)]
    with pytest.raises(ModelError, match="1 to 6 joints"):
        build_model(mutate)


def test_file_errors(tmp_path):
    with pytest.raises(ModelError, match="no such file"):
        load_model(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ModelError, match="not valid TOML"):
        load_model(bad)


def test_user_error_is_one_line_and_exits_non_zero(tmp_path):
    bad = tmp_path / "arm.toml"
    bad.write_text(SEED_ARM.read_text().replace("a_max = 2.0", "a_max = -2.0", 1))
    proc = subprocess.run(
        [sys.executable, "-m", "armloop.host.app.cli", "plan", str(bad),
         "--from", "0,0", "--to", "1,0"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert f"{bad}: joint[0].limits.a_max: must be > 0" in proc.stderr


def test_hash_is_stable_and_sensitive(seed_model):
    again = load_model(SEED_ARM)
    assert again.model_hash() == seed_model.model_hash()
    changed = build_model(_set(["joint", 0, "gains", "kp"], 20.5))
    assert changed.model_hash() != seed_model.model_hash()
    assert len(seed_model.model_hash()) == 64


def test_limits_check(seed_model):
    from armloop.host.model.errors import PlanningError

    seed_model.check_within_limits([0.0, 0.0])
    with pytest.raises(PlanningError, match="shoulder"):
        seed_model.check_within_limits([math.radians(151), 0.0])
