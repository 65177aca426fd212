"""Native tier: the generated C, built for the host (plain and ASan/UBSan), against the
integer reference: 0 mismatches over >= 100,000 random and edge vectors per function."""

from __future__ import annotations

import json

import numpy as np
import pytest

from armloop.codegen.quantize import quantize
from armloop.hil.targets import native_control as nc
from armloop.host.app.cli import main
from armloop.host.app.commands import hil as hil_cmd
from armloop.host.model.arm import load_model
from tests.support import SEED_ARM, SIX_ARM

ARMS = {"seed": SEED_ARM, "six": SIX_ARM}


@pytest.fixture(scope="module", params=sorted(ARMS))
def arm(request):
    return load_model(ARMS[request.param])


@pytest.mark.native
def test_every_function_bit_exact_100k(arm):
    result = nc.check_target(nc.NativeControl(arm), arm, vectors=100_000, seed=11)
    assert set(result) == set(nc.FUNCTIONS)
    for name, r in result.items():
        assert r["vectors"] >= 100_000, name
        assert r["mismatches"] == 0, (name, r)


@pytest.mark.native
def test_sanitized_build_bit_exact(arm):
    result = nc.check_target(nc.SanitizedControl(arm), arm, vectors=12_000, seed=12)
    assert all(r["mismatches"] == 0 for r in result.values()), result


def test_edge_vectors_reach_the_clamps(arm):
    """The vectors exercise saturation both ways, sign changes and the clamps."""
    f = quantize(arm)
    vec = nc.control_vectors(arm, 4000, seed=3)
    ref = nc.reference_control(f, vec)
    lim = np.array([j.torque_limit for j in f.joints])
    assert (ref.torque == lim).any(0).all() and (ref.torque == -lim).any(0).all()
    e = vec.q_des - vec.q_meas * 256
    e_max = np.array([j.e_max for j in f.joints])
    assert (e > e_max).any(0).all() and (e < -e_max).any(0).all()
    assert (np.abs(e) <= 2).any(0).all()
    il = np.array([j.i_limit for j in f.joints])
    assert (np.abs(ref.state[:, :f.n]) == il).any(0).all()
    assert set(np.unique(vec.mode)) == {0, 1, 2} and set(np.unique(vec.ff)) == {0, 1, 2, 3}


@pytest.mark.native
def test_a_wrong_result_is_counted():
    """A target that differs in one LSB of one output is caught (the check can fail)."""
    model = load_model(SEED_ARM)
    real = nc.NativeControl(model)

    class OffByOne:
        name = "broken"

        def __getattr__(self, item):
            return getattr(real, item)

        def gravity(self, q):
            out = real.gravity(q).copy()
            out[5, 1] += 1
            return out

    result = nc.check_target(OffByOne(), model, vectors=1000)
    assert result["armloop_gravity"]["mismatches"] == 1
    assert result["armloop_control_step"]["mismatches"] == 0


@pytest.mark.native
def test_hil_command_json_and_exit_code(capsys, monkeypatch):
    assert main(["hil", str(SEED_ARM), "--target", "native", "--vectors", "2000", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["mismatches"] == 0
    for r in data["functions"].values():
        assert r["vectors"] == 2000 and r["mismatches"] == 0

    def broken(model):
        t = nc.NativeControl(model)
        real_duty = t.duty
        t.duty = lambda j, tq: real_duty(j, tq) + 1
        return t

    monkeypatch.setitem(hil_cmd.TARGETS, "native", broken)
    assert main(["hil", str(SEED_ARM), "--vectors", "500"]) == 1
    assert "FAIL" in capsys.readouterr().out
