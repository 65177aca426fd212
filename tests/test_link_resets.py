"""Board resets (host/link/resets.py): the reset cause by name, the memory of each port's
boot id and tick, and the warning `stream` and `monitor` print when the board restarted
since the host last talked to it (the native board on a pty for the commands)."""

from __future__ import annotations

import json
import time

import pytest

from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link.messages import PROTOCOL_VERSION, Banner, model_hash_prefix, rate_mhz
from armloop.host.link.resets import (
    BoardMemory,
    Restart,
    reset_advice,
    reset_cause_names,
    reset_cause_text,
)
from tests.support import SEED_ARM, build_model


def banner(model, boot_id: int, reset_cause: int = 1, session: int = 7) -> Banner:
    return Banner(version=PROTOCOL_VERSION, session=session, boot_id=boot_id,
                  model_hash=model_hash_prefix(model), board=2,
                  rate_mhz=rate_mhz(model.control.rate_hz), n_joints=model.n, queue_depth=4,
                  max_payload=58, state=1, reset_cause=reset_cause)


@pytest.mark.parametrize("bits, text", [
    (0x01, "power-on"), (0x02, "external reset"), (0x04, "brown-out"), (0x08, "watchdog"),
    (0x05, "power-on and brown-out"), (0x00, "unknown: no reset flag, the bootloader clears "
                                             "them"),
    (0x22, "external reset and flags 0x20"),
])
def test_reset_cause_by_name(bits, text):
    assert reset_cause_text(bits) == text


def test_reset_advice_says_what_each_cause_means():
    assert "watchdog reset it" in reset_advice(0x08)
    assert "DTR" in reset_advice(0x02) and "watchdog" not in reset_advice(0x02)
    assert "power supply" in reset_advice(0x04)
    assert reset_cause_names(0x0A) == ["external reset", "watchdog"]


def test_memory_tells_a_restart_from_the_same_boot(seed_model, tmp_path):
    mem = BoardMemory(tmp_path / "boards.json")
    port = "/dev/ttyACM0"
    assert mem.check(port, banner(seed_model, 5), boot_banner_seen=False) is None  # first time
    mem.remember(port, 5, 1234, 2)
    assert mem.get(port)["tick"] == 1234
    assert mem.check(port, banner(seed_model, 5), False) is None  # the same boot
    r = mem.check(port, banner(seed_model, 6, reset_cause=2), False)
    assert (r.boot_id, r.previous_boot_id, r.previous_tick, r.just_now) == (6, 5, 1234, False)
    assert r.cause == "external reset"
    # a boot banner read after the open: it restarted just now, memory or not
    r = mem.check("/dev/ttyUSB1", banner(seed_model, 9), True)
    assert r.just_now and r.previous_boot_id is None


def test_memory_keys_a_port_by_its_real_path(seed_model, tmp_path):
    mem = BoardMemory(tmp_path / "boards.json")
    target = tmp_path / "ttyACM0"
    target.touch()
    alias = tmp_path / "arm"
    alias.symlink_to(target)
    mem.remember(str(alias), 5, 10)
    assert mem.get(str(target))["boot_id"] == 5


def test_memory_that_cannot_be_written_is_only_forgotten(seed_model, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    mem = BoardMemory(blocker / "boards.json")  # a folder that cannot be made
    mem.remember("/dev/ttyACM0", 5, 10)
    assert mem.get("/dev/ttyACM0") is None
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert BoardMemory(bad).get("/dev/ttyACM0") is None


def pot_joints(d):
    for j in d["joint"]:
        j["encoder"]["kind"] = "potentiometer"
        j.pop("pins", None)
        j.pop("homing", None)  # absolute: no homing


def test_the_warning_names_the_cause_the_joints_and_what_to_do(seed_model):
    r = Restart("/dev/ttyACM0", 6, 0x02, just_now=False, previous_boot_id=5)
    assert r.message(seed_model, "seed_arm.toml") == (
        "the board restarted (reset cause external reset; boot id 5, now 6) since this host "
        "last talked to it on /dev/ttyACM0: quadrature joints (shoulder, elbow) count from "
        "their rest pose again, right only if the arm is at rest: else put it there and run "
        "`armloop home seed_arm.toml --at-rest`")
    # joints homed by a search lose their pose outright
    switch = build_model(lambda d: d["joint"][1].__setitem__(
        "homing", {"method": "hard_stop", "direction": "negative", "position_deg": -150.0}))
    assert ("quadrature joints (elbow) lost their pose; home them (`armloop home x.toml`) "
            "before moving; quadrature joints (shoulder) count from their rest pose"
            in r.message(switch, "x.toml"))
    now = Restart("/dev/ttyACM0", 6, 0x02, just_now=True)
    text = now.message(None)
    assert text.startswith("the board restarted (reset cause external reset) when this host "
                           "opened /dev/ttyACM0: quadrature joints lost their pose; home the "
                           "arm (`armloop home ARM.toml`) before moving")
    assert "--no-reset" in text
    assert "--no-reset" not in Restart("p", 6, 0x01, just_now=True).message(None)
    assert "--no-reset" in Restart("p", 6, 0x00, just_now=True).message(None)  # Optiboot's
    pots = build_model(pot_joints)
    assert "potentiometers, which keep their pose" in r.message(pots)
    d = r.as_dict(seed_model, "seed_arm.toml")
    assert d["reset_causes"] == ["external reset"] and d["previous_boot_id"] == 5
    assert d["message"].startswith("the board restarted")


# -- the commands, on the native board -----------------------------------------------------


@pytest.fixture(scope="module")
def board_exe(seed_model):
    return native_board.build_board_native(seed_model)


def started(model, **kw):
    board = native_board.NativeBoard(model, **kw)
    time.sleep(0.3)  # its boot banner is then in the pty before the port opens (flushed)
    return board


@pytest.mark.native
def test_monitor_warns_of_a_board_that_restarted_since_last_time(board_exe, seed_model,
                                                                 board_state, capsys):
    with started(seed_model) as board:
        args = ["monitor", "--port", board.port, "--model", str(SEED_ARM), "--duration",
                "0.4"]
        assert main(args) == 0
        out, err = capsys.readouterr()
        boot = board.info["boot_id"]
        assert f"boot id {boot} (reset cause power-on)" in out
        assert "warning" not in err  # first contact: nothing known, nothing said
        rec = json.loads(board_state.read_text())
        (entry,) = rec.values()
        assert entry["boot_id"] == boot and entry["tick"] > 0  # the last tick seen
        assert main(args) == 0
        assert "warning" not in capsys.readouterr().err  # the same boot: no restart
        # the board this host saw last time on this port had another boot id
        BoardMemory().remember(board.port, boot ^ 1, 777, 1)
        assert main(args) == 0
        err = capsys.readouterr().err
        assert (f"armloop: warning: the board restarted (reset cause power-on; boot id "
                f"{boot ^ 1}, now {boot}) since this host last talked to it on {board.port}: "
                f"quadrature joints (shoulder, elbow) count from their rest pose again, right "
                f"only if the arm is at rest: else put it there and run `armloop home "
                f"seed_arm.toml --at-rest`") in err


@pytest.mark.native
def test_stream_json_names_the_restart(board_exe, seed_model, capsys):
    with started(seed_model, fast=True) as board:
        BoardMemory().remember(board.port, board.info["boot_id"] ^ 1, 10, 1)
        rc = main(["stream", str(SEED_ARM), "--port", board.port, "--from", "0,0", "--to",
                   "10,0", "--deg", "--json", "--no-reset"])
        out, err = capsys.readouterr()
        assert rc == 0, err
        info = json.loads(out)
        assert info["restart"]["boot_id"] == board.info["boot_id"]
        assert info["restart"]["reset_causes"] == ["power-on"]
        assert ("quadrature joints (shoulder, elbow) count from their rest pose again"
                in info["restart"]["message"])
        assert "the board restarted" in err  # said on stderr too
        rc = main(["stream", str(SEED_ARM), "--port", board.port, "--from", "10,0", "--to",
                   "0,0", "--deg", "--json"])
        out, _ = capsys.readouterr()
        assert rc == 0 and json.loads(out)["restart"] is None
