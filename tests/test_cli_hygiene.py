"""The command line's hygiene: a bad input is refused with a message that names the option
and the value, a non-zero exit and no traceback; outputs are checked before any work
starts; a failed command leaves its outputs as they were."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
from contextlib import contextmanager
from types import SimpleNamespace

import pytest

from armloop.codegen.firmware_build import load_board
from armloop.host.app.cli import main
from armloop.host.app.commands import _common as C
from armloop.host.app.commands import build as build_cmd
from armloop.host.app.commands import flash as flash_cmd
from armloop.host.app.commands import monitor as monitor_cmd
from armloop.host.app.commands import plan as plan_cmd
from armloop.host.app.commands import stream as stream_cmd
from armloop.host.app.commands import tune as tune_cmd
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import atomic_path, write_text_atomic
from armloop.host.model.tuning import TuneResult
from tests.support import SEED_ARM

SEED = str(SEED_ARM)
MOVE = ["--from", "0,0", "--to", "1,0"]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _no_work(*_a, **_k):
    pytest.fail("the command started its work before refusing its output")


# ----------------------------------------------------------------------------- helpers


def test_output_file_check(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("x")
    assert C.output_file_problem(tmp_path / "new.csv") is None
    assert C.output_file_problem(tmp_path / "file") is None  # replaced when written
    assert C.output_file_problem(tmp_path / "folder") == "is a folder, not a file"
    assert "does not exist" in C.output_file_problem(tmp_path / "nope" / "x.csv")
    assert "is not a folder" in C.output_file_problem(tmp_path / "file" / "x.csv")
    assert "cannot create files in /proc" in C.output_file_problem("/proc/x.csv")
    assert "not a regular file" in C.output_file_problem("/dev/null")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder"]  # no probe left


def test_output_folder_check(tmp_path):
    (tmp_path / "file").write_text("x")
    assert C.output_dir_problem(tmp_path / "a" / "b") is None  # created when written
    assert C.output_dir_problem(tmp_path) is None
    assert C.output_dir_problem(tmp_path / "file") == "is a file, not a folder"
    assert "is not a folder" in C.output_dir_problem(tmp_path / "file" / "sub")
    assert "cannot create folders in /proc" in C.output_dir_problem("/proc/out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_ranged_numbers():
    rate = C.Ranged(1, 20_000, "Hz", "the timer")
    assert rate("200") == 200.0 and rate.describe() == "between 1 and 20,000 Hz"
    for bad in ("0", "-5", "1e9", "nan", "inf"):
        with pytest.raises(argparse.ArgumentTypeError,
                           match=f"^{bad}: must be between 1 and 20,000 Hz \\(the timer\\)$"):
            rate(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="'fast' is not a number"):
        rate("fast")
    count = C.Ranged(1, 8, "", "the window", integer=True)
    assert count("8") == 8
    with pytest.raises(argparse.ArgumentTypeError, match="'2.5' is not a whole number"):
        count("2.5")
    share = C.Ranged(0, 100, "%", lo_open=True, hi_open=True)
    assert share.describe() == "above 0% and below 100%"
    assert C.Ranged(0, None, "s", lo_open=True).describe() == "above 0 s"
    with pytest.raises(ArmloopError, match="^--rates 0: must be between 1 and 20,000 Hz"):
        rate.check(0, "--rates")


def test_atomic_writer_keeps_the_old_file_on_failure(tmp_path):
    path = tmp_path / "out.csv"
    path.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["out.csv"]
    write_text_atomic(path, "new\n")
    assert path.read_text() == "new\n" and [p.name for p in tmp_path.iterdir()] == ["out.csv"]
    with pytest.raises(ArmloopError, match="cannot write /proc/x.csv"):
        write_text_atomic("/proc/x.csv", "x")
    with pytest.raises(ArmloopError, match="folder .*nope does not exist"):
        write_text_atomic(tmp_path / "nope" / "x.csv", "x")


# ----------------------------------------------------------------------------- outputs first


@pytest.mark.parametrize("argv,module,work", [
    (["stream", SEED, *MOVE, "--telemetry", "/proc/run.csv"], stream_cmd, "board_port"),
    (["stream", SEED, *MOVE, "--telemetry", "{tmp}"], stream_cmd, "board_port"),
    (["monitor", "--port", "emulated", "--csv", "/proc/run.csv"], monitor_cmd, "board_port"),
    (["monitor", "--port", "emulated", "--plot", "{tmp}"], monitor_cmd, "board_port"),
    (["plan", SEED, *MOVE, "--csv", "{tmp}"], plan_cmd, "plan_move"),
    (["flash", SEED, "--flash-file", "/proc/flash.bin"], flash_cmd, "build_firmware"),
    (["tune", SEED, "--joint", "elbow", "--write", "/proc/tuned.toml"], tune_cmd, "tune_joint"),
    (["build", SEED, "--out", "/proc/fw"], build_cmd, "build_firmware"),
])
def test_an_unwritable_output_is_refused_before_any_work(argv, module, work, tmp_path,
                                                         monkeypatch, capsys):
    monkeypatch.setattr(module, work, _no_work)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    option = next(a for a in argv if a.startswith("--") and a not in ("--from", "--to",
                                                                      "--port", "--joint"))
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert option in err and "Traceback" not in err


class _FakeLink:
    banner = dataclasses.make_dataclass(
        "B", ["boot_id", "queue_depth", "rate_mhz", "reset_cause", "tick"])(1, 8, 200_000, 1, 0)
    boot_banners: list = []
    tick = 0
    refuse = True
    last_joints: dict = {}
    last_status = None

    @classmethod
    def open(cls, *_a, **_k):
        return cls()

    def prepare(self, clear_fault=False):
        if self.refuse:
            raise ArmloopError("the board refused the move: FAULT following_error")

    def close(self):
        pass


@pytest.fixture
def fake_board(monkeypatch):
    @contextmanager
    def port(_name, **_kw):
        yield "fake"

    def unwritable(self, path):
        raise ArmloopError(f"cannot write {path}: No space left on device")

    monkeypatch.setattr(stream_cmd, "board_port", port)
    monkeypatch.setattr(stream_cmd, "BoardLink", _FakeLink)
    monkeypatch.setattr(stream_cmd.TelemetryLog, "to_csv", unwritable)
    return monkeypatch


def test_stream_telemetry_failure_does_not_hide_the_moves_error(tmp_path, fake_board, capsys):
    code, _, err = run(capsys, "stream", SEED, *MOVE, "--telemetry", tmp_path / "run.csv")
    assert code == 2 and "Traceback" not in err
    assert "board refused the move" in err.splitlines()[-1]  # the real error is the last word
    assert "telemetry not saved" in err and "No space left" in err


def test_stream_telemetry_failure_after_a_good_move_says_the_move_completed(tmp_path, fake_board,
                                                                          capsys):
    fake_board.setattr(_FakeLink, "refuse", False)
    fake_board.setattr(stream_cmd, "stream_move",
                       lambda link, pieces, progress, **_kw: SimpleNamespace(
                           pieces=len(pieces), final_state="HOLD"))
    code, out, err = run(capsys, "stream", SEED, *MOVE, "--telemetry", tmp_path / "run.csv")
    assert code == 2 and out == "" and "Traceback" not in err
    assert "the move completed" in err and "board HOLD" in err and "No space left" in err


# ----------------------------------------------------------------------------- tune --write


def _fake_tune(kp: float):
    def tune(model, joint, **_k):
        return TuneResult(joint, kp, 0.0, 0.5, 2 * kp, 1.6 * kp, 19.0, 2 * kp, 18.4)
    return tune


@pytest.mark.parametrize("how", ["same", "other-path", "symlink", "hardlink"])
def test_tune_write_onto_its_own_input_needs_force(how, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(tune_cmd, "tune_joint", _fake_tune(7.25))
    src = tmp_path / "arm.toml"
    shutil.copyfile(SEED_ARM, src)
    (tmp_path / "sub").mkdir()
    target = {"same": src, "other-path": tmp_path / "sub" / ".." / "arm.toml",
              "symlink": tmp_path / "link.toml", "hardlink": tmp_path / "hard.toml"}[how]
    if how == "symlink":
        target.symlink_to(src)
    if how == "hardlink":
        os.link(src, target)
    before = src.read_text()
    code, out, err = run(capsys, "tune", src, "--joint", "elbow", "--write", target)
    assert code == 2 and out == ""
    assert f"--write {target}: is the input ARM.toml" in err and "--force" in err
    assert src.read_text() == before
    code, out, err = run(capsys, "tune", src, "--joint", "elbow", "--write", target, "--force")
    assert code == 0 and f"written to {target}" in out
    assert load_model(target).joints[1].gains.kp == 7.25


def test_two_outputs_may_not_be_one_file(tmp_path, capsys):
    code, _, err = run(capsys, "sim", SEED, "--move", "0,0:1,0", "--csv", tmp_path / "a",
                       "--plot", tmp_path / "a")
    assert code == 2 and "--csv and --plot both name" in err


# ----------------------------------------------------------------------------- build


def _tiny_board(name):
    return dataclasses.replace(load_board(name), flash=4000, name="tiny")


@pytest.mark.avr
def test_a_failed_build_leaves_out_as_it_was(tmp_path, monkeypatch, capsys):
    out = tmp_path / "fw"
    out.mkdir()
    (out / "armloop.hex").write_text("the previous build\n")
    (out / "notes.txt").write_text("mine\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(build_cmd, "load_board", _tiny_board)
    code, _, err = run(capsys, "build", SEED, "--out", out, "--no-measure")
    assert code == 2 and "does not fit the tiny: flash" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    code, _, err = run(capsys, "build", SEED, "--out", tmp_path / "new", "--no-measure")
    assert code == 2 and not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fw"]  # no staging folder left

    # a tick that reaches a forbidden routine: refused, --out untouched as well
    monkeypatch.setattr(build_cmd, "load_board", load_board)
    monkeypatch.setattr(build_cmd, "check_isr_code", lambda elf: {
        "forbidden": ["__divsi3"], "indirect": False, "allocators": [], "reachable": []})
    code, _, err = run(capsys, "build", SEED, "--out", out, "--no-measure")
    assert code == 2 and "__divsi3" in err and f"nothing written to {out}" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    monkeypatch.undo()
    code, _, err = run(capsys, "build", SEED, "--out", out, "--no-measure")
    assert code == 0, err
    assert (out / "armloop.hex").read_text().startswith(":")
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "armloop_model.h").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fw"]


# ----------------------------------------------------------------------------- the sweep

MISSING = "{tmp}/missing.toml"
FOLDER = "{tmp}/folder"
BAD_TOML = "{tmp}/bad.toml"
TEXT = "{tmp}/text.csv"
WAYPOINTS = "{tmp}/waypoints.csv"
BINARY = "{tmp}/binary.csv"
BINARY_TOML = "{tmp}/binary.toml"
EMPTY = "{tmp}/empty.csv"

#: (argv, what the message must name): every subcommand with obviously bad inputs.
BAD_INPUTS = [
    (["plan", MISSING, *MOVE], ["missing.toml", "no such file"]),
    (["plan", FOLDER, *MOVE], ["folder", "directory"]),
    (["plan", BAD_TOML, *MOVE], ["bad.toml", "not valid TOML"]),
    (["plan", BINARY_TOML, *MOVE], ["binary.toml", "not a text file"]),
    (["plan", SEED, *MOVE, "--csv", FOLDER], ["--csv", "is a folder"]),
    (["plan", SEED, *MOVE, "--csv", "/proc/x.csv"], ["--csv", "/proc"]),
    (["plan", SEED, *MOVE, "--csv", "{tmp}/nope/x.csv"], ["--csv", "does not exist"]),
    (["plan", SEED, *MOVE, "--csv", SEED], ["--csv", "is the input ARM.toml"]),
    (["plan", SEED, *MOVE, "--rate", "0"], ["--rate", "0", "20,000 Hz", "control tick"]),
    (["plan", SEED, *MOVE, "--rate", "1e9"], ["--rate", "1e9", "20,000 Hz"]),
    (["plan", SEED, *MOVE, "--rate", "-5"], ["--rate", "-5"]),
    (["plan", SEED, "--from", "0,0", "--to", "-1e9,0"], ["outside its limits"]),
    (["plot", SEED, *MOVE, "-o", FOLDER], ["--output", "is a folder"]),
    (["plot", SEED, *MOVE, "-o", "/proc/x.png"], ["--output", "/proc"]),
    (["sim", SEED, "--move", "0,0:1,0", "--duration", "1e9"], ["--duration", "GB", "at most"]),
    (["sim", SEED, "--move", "0,0:1,0", "--duration", "-1"], ["--duration", "-1", "above 0"]),
    (["sim", SEED, "--move", "0,0:1,0", "--rate", "0"], ["--rate", "0"]),
    (["sim", SEED, "--move", "0,0:1,0", "--delay", "1"], ["--delay", "one control period"]),
    (["sim", SEED, "--move", "0,0:1,0", "--step", "0"], ["--step", "0"]),
    (["sim", SEED, "--move", "0,0:1,0", "--step", "0.5"], ["--step", "one control period"]),
    (["sim", SEED, "--move", "0,0:1,0", "--csv", "/proc/x.csv"], ["--csv", "/proc"]),
    (["sim", SEED, "--move", "0,0:1,0", "--plot", FOLDER], ["--plot", "is a folder"]),
    (["sim", SEED, "--headline", "--duration", "1e6"], ["--duration", "GB"]),
    (["analyze", SEED, "--rates", "0,100"], ["--rates", "0", "20,000 Hz"]),
    (["analyze", SEED, "--delay-fraction", "-1"], ["--delay-fraction", "-1", "control tick"]),
    (["analyze", SEED, "--bode", FOLDER], ["--bode", "is a folder"]),
    (["tune", SEED, "--joint", "elbow", "--overshoot", "-5"], ["--overshoot", "-5", "100%"]),
    (["tune", SEED, "--joint", "elbow", "--step-deg", "0"], ["--step-deg", "0", "45°"]),
    (["tune", SEED, "--joint", "elbow", "--payload-error", "nan"], ["--payload-error", "nan"]),
    (["tune", SEED, "--joint", "elbow", "--payload-error", "-5"],
     ["--payload-error -5", "negative payload"]),
    (["tune", SEED, "--joint", "elbow", "--write", FOLDER], ["--write", "is a folder"]),
    (["tune", SEED, "--joint", "elbow", "--write", SEED], ["--write", "--force"]),
    (["tune", SEED, "--joint", "wrist"], ["wrist"]),
    (["diagnose", SEED, "--hold", "-1"], ["--hold", "-1", "above 0 s"]),
    (["diagnose", SEED, "--move-deg", "1e9"], ["--move-deg", "1e9", "360°"]),
    (["diagnose", SEED, "--payload-error", "-5"], ["--payload-error -5"]),
    (["generate", SEED, "--out", SEED], ["--out", "is a file, not a folder"]),
    (["generate", SEED, "--out", "/proc/gen"], ["--out", "/proc"]),
    (["generate", BAD_TOML, "--out", "{tmp}/gen"], ["bad.toml", "not valid TOML"]),
    (["build", SEED, "--out", SEED], ["--out", "is a file"]),
    (["build", SEED, "--out", "/proc/fw"], ["--out", "/proc"]),
    (["build", MISSING], ["missing.toml", "no such file"]),
    (["build", SEED, "--board", "due"], ["unknown board 'due'"]),
    (["flash", SEED, "--flash-file", "/proc/flash.bin"], ["--flash-file", "/proc"]),
    (["flash", SEED, "--flash-file", FOLDER], ["--flash-file", "is a folder"]),
    (["flash", SEED, "--flash-file", "/dev/null"], ["--flash-file", "not a regular file"]),
    (["flash", SEED, "--hex", "{tmp}/none.hex"], ["--hex", "no such file"]),
    (["flash", SEED, "--hex", FOLDER], ["--hex", "is a folder"]),
    (["flash", SEED, "--port", "/dev/ttyACM9", "--baud", "0"], ["--baud", "0", "UART"]),
    (["flash", BAD_TOML], ["bad.toml", "not valid TOML"]),
    (["stream", SEED, *MOVE, "--telemetry", "/proc/t.csv"], ["--telemetry", "/proc"]),
    (["stream", SEED, *MOVE, "--telemetry", FOLDER], ["--telemetry", "is a folder"]),
    (["stream", SEED, *MOVE, "--baud", "-1"], ["--baud", "-1", "2,000,000 baud"]),
    (["stream", SEED, "--waypoints", WAYPOINTS, "--dwell", "-1"], ["--dwell", "-1"]),
    (["stream", SEED, "--waypoints", "{tmp}/none.csv"], ["--waypoints", "no such file"]),
    (["stream", SEED, "--waypoints", BAD_TOML], ["bad.toml", "not valid TOML"]),
    (["stream", SEED, "--waypoints", "{tmp}/dwell-text.toml"], ["dwell", "'x'"]),
    (["stream", SEED, "--waypoints", "{tmp}/dwell-long.toml"], ["dwell 1e+09", "3,600 s"]),
    (["stream", SEED, "--waypoints", "{tmp}/deg-text.toml"], ["deg", "'yes'"]),
    (["stream", SEED, "--planned", FOLDER], ["--planned", "is a folder"]),
    (["stream", SEED, "--planned", TEXT], ["text.csv", "missing column"]),
    (["stream", SEED, "--planned", BINARY], ["binary.csv", "not a CSV file"]),
    (["stream", SEED, "--planned", EMPTY], ["empty.csv", "empty file"]),
    (["stream", SEED, "--waypoints", BINARY], ["binary.csv", "not a CSV file"]),
    (["stream", SEED, "--waypoints", EMPTY], ["empty.csv", "at least two poses"]),
    (["stream", SEED, "--from", "0,0"], ["--from and --to"]),
    (["stream", BAD_TOML, *MOVE], ["bad.toml", "not valid TOML"]),
    (["monitor", "--port", "emulated", "--csv", "/proc/m.csv"], ["--csv", "/proc"]),
    (["monitor", "--port", "emulated", "--plot", FOLDER], ["--plot", "is a folder"]),
    (["monitor", "--port", "emulated", "--duration", "0"], ["--duration", "0", "12 h"]),
    (["monitor", "--port", "emulated", "--baud", "0"], ["--baud", "0"]),
    (["monitor", "--port", "emulated", "--model", MISSING], ["missing.toml", "no such file"]),
    (["monitor", "--replay", "{tmp}/none.csv", "--plot", "{tmp}/r.png"],
     ["--replay", "no such file"]),
    (["monitor", "--replay", TEXT, "--plot", "{tmp}/r.png"], ["text.csv", "not a telemetry"]),
    (["monitor", "--replay", TEXT], ["--replay needs --plot"]),
    (["monitor", "--replay", BINARY, "--plot", "{tmp}/r.png"], ["binary.csv", "not a CSV"]),
    (["hil", SEED, "--vectors", "0"], ["--vectors", "0", "10,000,000"]),
    (["hil", SEED, "--vectors", "-5"], ["--vectors", "-5"]),
    (["hil", SEED, "--seed", "-1"], ["--seed", "-1", "non-negative"]),
    (["hil", SEED, "--target", "native-board", "--window", "9"], ["--window", "9", "8"]),
    (["hil", SEED, "--target", "simavr", "--report", "/proc/r"], ["--report", "/proc"]),
    (["hil", BAD_TOML], ["bad.toml", "not valid TOML"]),
    (["demo", SEED, "--out", "/proc/demo"], ["--out", "/proc"]),
    (["demo", SEED, "--out", SEED], ["--out", "is a file"]),
    (["demo", BAD_TOML, "--out", "{tmp}/demo"], ["bad.toml", "not valid TOML"]),
    (["demo", BINARY_TOML, "--out", "{tmp}/demo"], ["binary.toml", "not a text file"]),
    (["bench", "--only", "nope"], ["--only", "nope"]),
]


@pytest.fixture
def inputs(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "bad.toml").write_text('name = "x"\n[control\nrate_hz = 1\n')
    (tmp_path / "text.csv").write_text("a,b\n1,2\n")
    (tmp_path / "waypoints.csv").write_text("0,0\n0.2,0\n0.4,0\n")
    noise = bytes(range(128, 256)) * 3  # not UTF-8
    (tmp_path / "binary.csv").write_bytes(noise)
    (tmp_path / "binary.toml").write_bytes(noise)
    (tmp_path / "empty.csv").write_bytes(b"")
    poses = "poses = [[0, 0], [0.2, 0], [0.3, 0]]\n"
    (tmp_path / "dwell-text.toml").write_text(poses + 'dwell = "x"\n')
    (tmp_path / "dwell-long.toml").write_text(poses + "dwell = 1e9\n")
    (tmp_path / "deg-text.toml").write_text(poses + 'deg = "yes"\n')
    return tmp_path


@pytest.mark.parametrize("argv,names", BAD_INPUTS,
                         ids=[" ".join(a).replace(SEED, "seed") for a, _ in BAD_INPUTS])
def test_bad_input_is_refused_cleanly(argv, names, inputs, capsys):
    tmp = str(inputs)
    before = sorted(p.name for p in inputs.rglob("*"))
    code, _, err = run(capsys, *[a.replace("{tmp}", tmp) for a in argv])
    assert code != 0
    assert "Traceback" not in err
    for name in names:
        assert name in err, (name, err)
    assert sorted(p.name for p in inputs.rglob("*")) == before  # nothing (half-)written


@pytest.mark.parametrize("argv", [
    ["plan", SEED, *MOVE, "--csv", "/proc/x.csv"],
    ["sim", SEED, "--move", "0,0:1,0", "--duration", "1e9"],
    ["plan", "/nonexistent/arm.toml", *MOVE],
])
def test_the_installed_command_exits_cleanly(argv):
    """The real entry point (a new process): the exit status and stderr as a shell sees."""
    proc = subprocess.run([sys.executable, "-m", "armloop.host.app.cli", *argv],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "error:" in proc.stderr and "Traceback" not in proc.stderr
