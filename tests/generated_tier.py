"""The generator tier's pipeline: one generated arm through every command a user runs.

:func:`run_arm` writes the arm (``armloop generate-arm``'s module), then runs, each as the
command line runs it (``armloop.host.app.cli.main`` in this process, its output captured):
plan (every profile, task space on two joints, a CSV) -> generate -> build -> ``hil
--target native`` -> streams to ``board_native`` on a pty (a profile, waypoints, the
planned CSV, a task line on two joints) -> ``hil --target simavr`` (PIL and every
scenario) -> ``demo``. A stage up to the build that does not pass ends the arm's run;
the stages after it run each whatever became of the others (a failed stream ends only
the streams). A refusal by ``generate`` or ``build`` (exit 2 and a message) is a result,
a failure matching :data:`KNOWN` is an expected failure with its reason, anything else
(a traceback above all) is a failure; the row keeps the worst.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import random
import re
import sys
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from armloop.codegen.arm_generator import generated_arm_dict
from armloop.hil.targets.native_board import NativeBoard
from armloop.host.app.cli import main
from armloop.host.link.resets import STATE_ENV
from armloop.host.model.arm import ArmModel, model_from_dict
from armloop.host.model.generator import toml_text

PROFILES = ("trapezoid", "quintic", "scurve")
#: The rows of the arms run so far in this pytest run (tests/conftest.py prints them).
RESULTS: list[ArmRun] = []
NATIVE_VECTORS = 2000

#: Failures known today, by stage and a pattern of the output: (stage, pattern, reason).
KNOWN: tuple[tuple[str, str, str], ...] = (
    ("stream", r"UNDERRUN", "the board's piece queue ran dry mid-move (UNDERRUN): the "
     "pieces' refill on a shallow queue is not yet kept ahead of the ticks"),
    ("stream", r"DISCONTINUOUS", "the queue ran dry while a piece was being checked: the "
     "board dropped it as an orphan and answered DISCONTINUOUS, an underrun by another "
     "name"),
    ("simavr", r"(?m)^  \S+\s+FAIL\s+\d+ ticks  max Δcount [01]  ", "a scenario fails its "
     "band or window while the emulated board equals the model's prediction within a "
     "count: the thresholds are not yet derived from the arm's closed loop (generated "
     "seed 1000: boot-hold's band 3 counts, the prediction 19 after settling)"),
    ("demo", r"UNDERRUN", "the demo's stream underran (see the stream's UNDERRUN)"),
    ("stream", r"pieces of at least \d+(\.\d+)? (ticks|ms)", "open: a 2-slot queue (three "
     "joints on the Uno beside the measured stack reserve) at a high rate needs pieces of "
     "thousands of ticks, since the board's piece check (1,900 cycles a joint-state) cannot "
     "refill it sooner; a third slot or a cheaper check is needed"),
    ("stream", r"the order-\d difference D\d = .* does not fit", "open: the planned-CSV "
     "refit leaves a 1-tick piece whose differences do not fit the firmware's widths "
     "(5-6 joint Mega arms)"),
    ("demo", r"fault TRACKING on j\d", "open: the demo's move on the emulated board latches "
     "TRACKING on a coupled joint (generated seed 1000: the board equals its prediction; "
     "nothing refuses an arm whose loop does not follow its own plan)"),
    ("demo", r"fault ENCODER", "a fine quadrature encoder at speed gives edges faster than "
     "the board decodes them (a missed edge latches ENCODER); `build` does not refuse it"),
    ("demo", r"fault RUNAWAY", "demo's move on the emulated board latches RUNAWAY "
     "(open, seen on a 4-joint arm at 100 Hz)"),
)


@dataclass
class ArmRun:
    """One arm's row of the tier's table."""

    seed: int
    joints: int
    board: str
    rate_hz: float
    encoders: str
    stage: str = "generate-arm"
    result: str = "pass"  # pass | refused | xfail | FAIL
    reason: str = ""
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def failed(self, stage: str, result: str, reason: str) -> None:
        """Record a stage that did not pass; the row keeps the worst result and the
        first reason of that result."""
        rank = ("pass", "refused", "xfail", "FAIL")
        self.notes.append(f"{stage}: {result}: {reason}")
        if rank.index(result) > rank.index(self.result):
            self.result, self.reason = result, f"{stage}: {reason}"

    def row(self) -> str:
        why = self.reason or "; ".join(self.notes)
        return (f"| {self.seed} | {self.joints} | {self.board} | {self.rate_hz:g} | "
                f"{self.encoders} | {self.stage} | {self.result} | "
                f"{why.replace('|', '/')[:200]} |")


TABLE_HEADER = ("| seed | joints | board | rate Hz | encoders | stage reached | result | reason |\n"
                "|---:|---:|---|---:|---|---|---|---|")


class StageFailed(Exception):
    """A stage did not pass: ``result`` (refused, xfail, FAIL) and the reason."""

    def __init__(self, stage: str, result: str, reason: str) -> None:
        super().__init__(reason)
        self.stage, self.result, self.reason = stage, result, reason


def cli(stage: str, argv: list[str]) -> str:
    """Run ``armloop argv``; its output. :class:`StageFailed` on a non-zero exit or a
    traceback."""
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    except Exception:  # noqa: BLE001 - a traceback is the finding
        tb = traceback.format_exc()
        result, why = _known(stage, tb, "FAIL")
        raise StageFailed(stage, result, "traceback: " + tb.strip().splitlines()[-1]
                          + (f" [known: {why}]" if why else "")) from None
    text = out.getvalue() + err.getvalue()
    if rc != 0:
        lines = [ln for ln in text.splitlines() if ln.strip()]
        last = next((ln for ln in reversed(lines) if "armloop" in ln and "error" in ln),
                    lines[-1] if lines else f"exit {rc}")
        result, why = _known(stage, text, "FAIL")
        raise StageFailed(stage, result, f"exit {rc}: {last.strip()}"
                          + (f" [known: {why}]" if result == "xfail" else ""))
    return text


def _known(stage: str, text: str, default: str) -> tuple[str, str]:
    for st, pattern, why in KNOWN:
        if st == stage and re.search(pattern, text):
            return "xfail", why
    return default, ""


def poses(model: ArmModel, rng: random.Random) -> list[list[float]]:
    """Four poses in degrees, within the limits and at most half a second at ``v_max``
    from 0 each: short moves, so the real-time streams stay cheap."""
    out = []
    for k in range(4):
        pose = []
        for j in model.joints:
            side = j.limits.q_max if k % 2 == 0 else j.limits.q_min
            reach = min(abs(side) * rng.uniform(0.15, 0.4), 0.5 * j.limits.v_max)
            pose.append(round(float(reach if side > 0 else -reach) * 57.29577951308232, 3))
        out.append(pose)
    return out


def _csv(q: list[float]) -> str:
    return ",".join(f"{x:g}" for x in q)


def run_arm(seed: int, tmp: Path, simavr: bool, board: str | None = None) -> ArmRun:
    """The pipeline for the arm of ``seed``; its row (never raises for the arm's sake)."""
    data, board = generated_arm_dict(seed, board=board)
    arm = tmp / f"arm-{seed}.toml"
    arm.write_text(toml_text(data))
    model = model_from_dict(data, str(arm))
    enc = " ".join(("q" if j.encoder.kind == "quadrature" else "p") + str(j.encoder.bits)
                   for j in model.joints)
    run = ArmRun(seed, model.n, board, model.control.rate_hz, enc)
    try:
        _pipeline(run, model, str(arm), board, tmp, simavr)
    except StageFailed as exc:
        result = exc.result
        if (exc.stage in ("generate", "build") and result == "FAIL"
                and "traceback" not in exc.reason):
            result = "refused"
        run.failed(exc.stage, result, exc.reason)
    return run


def _independent(run: ArmRun, stage: str, step) -> None:
    """Run ``step`` (a stage after the build, which no later stage needs); its failure
    is recorded on ``run`` and the next stage runs."""
    run.stage = stage
    try:
        step()
    except StageFailed as exc:
        run.failed(exc.stage, exc.result, exc.reason)


def _pipeline(run: ArmRun, model: ArmModel, arm: str, board: str, tmp: Path,
              simavr: bool) -> None:
    rng = random.Random(f"moves-{run.seed}")
    q1, q2, q3, q4 = poses(model, rng)
    zero = [0.0] * model.n
    run.stage = "plan"
    for profile in PROFILES:
        cli("plan", ["plan", arm, "--from", _csv(zero), "--to", _csv(q1), "--deg",
                     "--profile", profile, "--json"])
    planned = tmp / f"planned-{run.seed}.csv"
    cli("plan", ["plan", arm, "--from", _csv(zero), "--to", _csv(q4), "--deg", "--profile",
                 "scurve", "--csv", str(planned)])
    task = False
    line_end = [q1[0]] + [round(x / 2, 3) for x in q4[1:]]  # the elbow keeps its side
    if model.n == 2:
        try:
            cli("plan", ["plan", arm, "--from", _csv(q4), "--to", _csv(line_end), "--deg",
                         "--space", "task"])
            task = True
        except StageFailed as exc:
            if "traceback" in exc.reason:
                raise
            run.notes.append(f"task line not planned: {exc.reason}")
    run.stage = "generate"
    cli("generate", ["generate", arm, "--out", str(tmp / f"gen-{run.seed}")])
    run.stage = "build"
    cli("build", ["build", arm, "--board", board, "--out", str(tmp / f"fw-{run.seed}"),
                  *([] if simavr else ["--no-measure"])])
    _independent(run, "hil native", lambda: cli("hil native", [
        "hil", arm, "--target", "native", "--vectors", str(NATIVE_VECTORS)]))
    _independent(run, "native board", lambda: _streams(run, model, arm, tmp, q1, q2, q3, q4,
                                                       planned, task, line_end))
    if simavr:
        _independent(run, "simavr", lambda: cli("simavr", ["hil", arm, "--target",
                                                           "simavr"]))
        _independent(run, "demo", lambda: cli("demo", [
            "demo", arm, "--out", str(tmp / f"demo-{run.seed}"), "--quiet"]))


def _streams(run: ArmRun, model: ArmModel, arm: str, tmp: Path, q1, q2, q3, q4,
             planned: Path, task: bool, line_end) -> None:
    """Every stream of the arm, one after the other, to one ``board_native`` on a pty."""
    zero = [0.0] * model.n
    wp = tmp / f"waypoints-{run.seed}.toml"
    wp.write_text(f"deg = true\nposes = [{', '.join(f'[{_csv(q)}]' for q in (q1, q2, q3))}]\n")
    moves = [["--from", _csv(zero), "--to", _csv(q1), "--deg",
              "--profile", PROFILES[run.seed % 3]],
             ["--waypoints", str(wp)],
             ["--from", _csv(q3), "--to", _csv(zero), "--deg"],
             ["--planned", str(planned)]]
    if task:
        moves.append(["--from", _csv(q4), "--to", _csv(line_end), "--deg",
                      "--space", "task"])
    try:
        board_proc = NativeBoard(model)
    except Exception as exc:  # noqa: BLE001 - classified here: no traceback for an arm
        text = f"{type(exc).__name__}: {exc}"
        result, why = _known("native board", text, "FAIL")
        raise StageFailed("native board", result, text + (f" [known: {why}]" if why else "")
                          ) from None
    run.stage = "stream"
    with board_proc:
        for m in moves:
            cli("stream", ["stream", arm, "--port", board_proc.port, *m])


def _main(argv: list[str]) -> int:
    """``python -m tests.generated_tier SEED [--simavr] [--board B]``: one arm through the
    tier's pipeline, each command printed as it runs, its files kept."""
    p = argparse.ArgumentParser(prog="python -m tests.generated_tier")
    p.add_argument("seed", type=int)
    p.add_argument("--simavr", action="store_true", help="also hil --target simavr and demo")
    p.add_argument("--board", default=None)
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix=f"armloop-generated-{a.seed}-"))
    os.environ[STATE_ENV] = str(tmp / "boards.json")  # not the user's board memory
    global cli
    plain = cli

    def echo(stage: str, args: list[str]) -> str:
        print(f"[{stage}] armloop {' '.join(args)}", flush=True)
        return plain(stage, args)

    cli = echo
    run = run_arm(a.seed, tmp, a.simavr, a.board)
    print(TABLE_HEADER, run.row(), *run.notes, f"files in {tmp}", sep="\n")
    return 0 if run.result in ("pass", "refused") else 1


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
