"""The product end to end: the host streamer talking to the product firmware on the emulated
Uno over its UART pty, while the Python plant closes the loop at the board's pins.

:func:`run_session` builds the firmware (``armloop.codegen.firmware_build.build_firmware``: the
runtime with the link layer, as ``armloop build``), optionally flashes it into the emulated
board's flash through Optiboot and avrdude (:func:`armloop.hil.flash.flash_emulated`), starts the
rig in lockstep with the plant (:class:`armloop.hil.cosim.PinLoop` in a thread of its own) and,
in the calling thread, opens the rig's pty with pyserial, handshakes (banner checked
against the model), prepares the board and streams the moves (:func:`armloop.host.link.streamer.
stream_move`), with telemetry recorded.

The prediction of the same run (:func:`predict_session`) is :mod:`armloop.hil.prediction`'s
``Runtime`` driven by what the board's main loop actually gave its tick: the rig copies
the runtime's request bytes, the queue indices, the tick counter and the state at the
first instruction of every control tick (``--watch``, addresses from the ELF's symbol
table, :func:`runtime_watches`), so the prediction takes START, STOP, LINK_LOSS and every
committed piece at exactly the tick the firmware did
(:class:`armloop.hil.prediction.RecordedDriver`).
Timing on the host side (wall clock, retransmissions, when a frame arrived) then cannot
make the two runs differ.

Emulated time runs as fast as the plant loop lets it (about real time here); the link's
wall-clock timeouts are the protocol's own, with a generous handshake.
"""

from __future__ import annotations

import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import CLONE_SUFFIX, build_firmware, load_board, wired_board
from armloop.codegen.pieces_fixed import FixedPiece
from armloop.codegen.toolchain import require
from armloop.hil.cosim import CosimError, CosimResult, PinLoop, PinPlant, build_result, start_rig
from armloop.hil.flash import flash_emulated
from armloop.hil.moves import MoveUnavailable, joint_move, joint_target, start_pose, task_line
from armloop.hil.prediction import RAM_WATCH, RecordedDriver, TickInputs, predict
from armloop.hil.simavr_rig import BOARD_MODE_MCU, EMULATED_LINK_TIMEOUT_S
from armloop.hil.wiring import Wiring
from armloop.host.link.errors import LinkError
from armloop.host.link.faults import FaultProxy, Faults
from armloop.host.link.messages import Start, State, piece_messages
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import fixed_pieces, stream_move
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import Block, trapezoid_reference
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plotting import pyplot, save_atomic
from armloop.host.model.trajectory.pieces import PiecewisePolynomial

HANDSHAKE_S = 20.0  # wall s: the board may still be booting, emulated time ~1x
PREPARE_S = 5.0
# Wall s of board silence before the host gives up (the emulated board shares the CPU
# with the plant loop; see armloop.hil.simavr_rig.EMULATED_LINK_TIMEOUT_S).
HOST_LINK_TIMEOUT_S = EMULATED_LINK_TIMEOUT_S
BOOT_S = 0.05  # emulated s of boot hold before the host opens the port
SETTLE_S = 1.0  # emulated s after the last move


class SessionError(ArmloopError):
    """The emulated session could not run (build, rig, symbols)."""


# ----------------------------------------------------------------------------- moves


@dataclass(frozen=True)
class StreamMove:
    """One move for the streamer. ``kind``: ``full`` (stream_move: the last piece carries
    LAST, wait for HOLD), ``partial`` (only the pieces starting before ``fraction`` of the
    move, none with LAST, then START: the queue runs dry, fault UNDERRUN) or ``pull`` (as
    full, through a :class:`armloop.host.link.faults.FaultProxy` whose cable is pulled
    ``pull_after_s`` emulated seconds after the tick that took the START: fault LINK_LOSS).
    ``noise``: the session's link goes through a fault proxy with these byte faults in
    both directions (RNG seed ``noise_seed``); the first move's noise is the session's."""

    name: str
    trajectory: PiecewisePolynomial
    kind: str = "full"
    fraction: float = 1.0
    pull_after_s: float = 0.8
    noise: Faults | None = None
    noise_seed: int = 1

    def pieces(self, model: ArmModel) -> list[FixedPiece]:

        pieces = fixed_pieces(model, self.trajectory)
        if self.kind == "partial":
            total = sum(p.ticks for p in pieces)
            pieces = [p for p in pieces if p.start_tick < self.fraction * total]
        return pieces


@dataclass
class MoveOutcome:
    """What the streamer saw: the result, or the error it raised (a pulled cable, a fault)."""

    name: str
    kind: str
    pieces: int
    result: dict[str, Any] | None = None
    error: str | None = None
    error_type: str | None = None
    wall_s: float = 0.0


@dataclass
class SessionResult:
    """An emulated session: the per-tick records (:class:`armloop.hil.cosim.CosimResult`, with
    the firmware's state after every tick), the moves' outcomes, the streamer's telemetry
    rows, the pieces the board was sent (with LAST), the tick inputs and the firmware."""

    model: ArmModel
    emulated: CosimResult
    moves: list[MoveOutcome]
    sent: list[tuple[FixedPiece, bool]]
    inputs: list[TickInputs]
    telemetry: list[dict[str, Any]]
    firmware: dict[str, Any]
    banner: dict[str, Any]
    flash: dict[str, Any] | None = None
    link_stats: dict[str, Any] = field(default_factory=dict)
    q0: np.ndarray | None = None
    block: Block | None = None
    wiring: Wiring | None = None

    @property
    def start_ticks(self) -> list[int]:
        """Ticks whose start found a START request pending (the move began there)."""
        return [k for k, x in enumerate(self.inputs) if "start" in x.requests]


# ----------------------------------------------------------------------------- symbols


def elf_symbols(elf: str | Path) -> dict[tuple[str | None, str], tuple[int, int]]:
    """(file or None for globals, name) -> (data-space address, size) of the ELF's objects,
    from ``avr-readelf -s`` (a local symbol belongs to the FILE symbol before it)."""

    readelf = require("avr-readelf", "install binutils-avr")
    out = subprocess.run([readelf, "-sW", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    return parse_readelf_symbols(out)


def parse_readelf_symbols(out: str) -> dict[tuple[str | None, str], tuple[int, int]]:
    """:func:`elf_symbols` of an ``avr-readelf -sW`` listing."""

    syms: dict[tuple[str | None, str], tuple[int, int]] = {}
    current: str | None = None
    for line in out.splitlines():
        f = line.split()
        if len(f) < 8 or not f[0].endswith(":"):
            continue
        kind, bind, name = f[3], f[4], f[7]
        if kind == "FILE":
            current = name
        elif kind == "OBJECT":
            value = int(f[1], 16)
            if value >= 0x800000:  # data space
                hit = (value - 0x800000, int(f[2], 0))
                base = CLONE_SUFFIX.sub("", name)
                if base != name:
                    # link-time optimisation: a file's statics become hidden globals with a
                    # suffix, and the FILE symbols are gone; a name two files share is
                    # ambiguous, so it is left out
                    key = (None, base)
                    syms[key] = _AMBIGUOUS if key in syms else hit
                else:
                    syms[(current if bind == "LOCAL" else None, name)] = hit
    return {k: v for k, v in syms.items() if v is not _AMBIGUOUS}


_AMBIGUOUS = (-1, -1)


class _HostPacer:
    """Gives the streamer CPU time while it still has pieces of a move to deliver.

    The emulated board, its plant loop and the host streamer share this machine's CPU
    (and Python's interpreter lock); on a loaded machine the host can fall behind the
    board's queue although a host on a machine of its own would not. While the
    streamer reports pieces not yet acknowledged, each emulated tick yields
    :data:`PACE_S` of wall time (emulated time simply waits: the board sees a faster
    host, never a different one). Moves that are meant to starve the board (a pulled
    cable, an underrun) are not paced.
    """

    def __init__(self) -> None:
        self.pending = False

    def update(self, sent: int, total: int, done_ticks: int, ticks: int, state: str) -> None:
        """The streamer's progress callback: pending while pieces are not all ACKed."""
        self.pending = sent < total

    def close(self) -> None:
        self.pending = False

    def on_tick(self, k: int, event: dict) -> None:
        if self.pending:
            time.sleep(PACE_S)


PACE_S = 0.002  # wall s per emulated tick while the host has pieces to deliver


def runtime_watches(elf: str | Path) -> list[str]:
    """The rig's ``--watch ADDR:LEN`` ranges of :data:`armloop.hil.prediction.RAM_WATCH`."""
    syms = elf_symbols(elf)
    out = []
    for file, name, size, offset in RAM_WATCH:
        hit = syms.get((file, name)) or syms.get((None, name))
        if hit is None:
            raise SessionError(f"the firmware {elf} has no symbol {name}"
                               f"{f' in {file}' if file else ''}: not the armloop runtime?")
        addr, total = hit
        start = addr + (offset if offset >= 0 else total + offset)
        out.append(f"{start}:{size}")
    return out


# ----------------------------------------------------------------------------- the session


def _stream_unfinished(link: Any, pieces: Sequence[FixedPiece], timeout: float) -> None:
    """Send the pieces without LAST, then START; wait for the board's fault (UNDERRUN)."""

    frames = [m for p in pieces for m in piece_messages(p, last=False)]
    link.check_fault()
    deadline = link.clock() + timeout
    i = 0
    start_n = None
    while True:
        while i < len(frames) and link.can_send(frames[i].joint_first == 0):
            link.send_sequenced(frames[i], f"PIECE {i + 1}/{len(frames)}",
                                opens_slot=frames[i].joint_first == 0)
            i += 1
        if i == len(frames) and start_n is None and link.in_flight == 0 and link.can_send(False):
            start_n = link.send_sequenced(Start(), "START")
        link.poll()
        link.check_fault()  # raises BoardFaultError at the UNDERRUN
        if start_n is not None and link.acked(start_n) and link.state == State.HOLD and (
                link.clock() > deadline - timeout / 2):
            return
        if link.clock() > deadline:
            raise ArmloopError(f"the unfinished move did not end within {timeout:.0f} s "
                               f"(board state {link.state_name()})")


def run_session(model: ArmModel, moves: Sequence[StreamMove], *, board: str = "uno",
                flash: bool = False, flash_file: str | Path | None = None,
                q0: Sequence[float] | None = None, block: Block | None = None,
                wiring: Wiring | None = None, settle_s: float = SETTLE_S, max_seconds: float = 60.0,
                progress: Callable[[str], None] | None = None,
                block_from_start: bool = False, boot_s: float = BOOT_S) -> SessionResult:
    """Stream ``moves`` to the product firmware on the emulated board with the plant at its
    pins; the session's records (see :class:`SessionResult`).

    ``flash``: write the firmware into the emulated Uno's flash through Optiboot + avrdude
    first and boot it from there (``flash_file``, default a temporary file); otherwise the
    rig runs the ELF from reset. ``q0``: the arm's power-up pose (rad); ``block``: links held
    still during a window (an obstacle); ``wiring``: faults in the cables to the arm
    (:class:`armloop.hil.wiring.Wiring`), which the prediction then sees too;
    ``block_from_start``: the block's times count from the tick that took the first START
    (the session's :attr:`SessionResult.block` is then the block in plant time); ``boot_s``:
    emulated s of boot hold before the host opens the port. After the last
    move the loop runs ``settle_s`` more; ``max_seconds`` (emulated) bounds the whole
    session.
    """

    say = progress or (lambda _m: None)
    fw = build_firmware(model, board)
    watches = runtime_watches(fw.elf)
    rate = model.control.rate_hz
    tmp = tempfile.TemporaryDirectory(prefix="armloop-session-")
    flash_info = None
    if flash:
        if load_board(board).mcu != BOARD_MODE_MCU:
            tmp.cleanup()
            raise SessionError(f"flashing the emulated {board} is not supported: board mode "
                               "(a bootloader) runs on the emulated Uno only; stream to the "
                               "ELF run from reset instead (flash=False)")
        flash_file = Path(flash_file) if flash_file else Path(tmp.name) / "flash.bin"
        say("flashing the emulated Uno through Optiboot + avrdude")
        fr = flash_emulated(fw.hex, flash_file)
        flash_info = fr.as_dict()
        if not fr.verified:
            tmp.cleanup()
            raise SessionError(f"flashing the emulated Uno failed: {fr.as_dict()}")
    q0 = start_pose(model) if q0 is None else q0
    pp = PinPlant(model, q0, block=None if block_from_start else block, wiring=wiring,
                  board=board)
    wall0 = time.perf_counter()
    say("starting the rig with the plant at the pins")
    # the host's timers (retransmission, heartbeats, link loss) on the board's emulated
    # clock: the rig runs the chip and its plant slower than real time, and on wall time the
    # host would time out frames the board has had no time to answer
    rig = start_rig(model, None if flash else fw.elf, pp, board=board, watch=watches,
                    flash_file=flash_file if flash else None,
                    rig_options={"clock_file": Path(tmp.name) / "clock"})
    pacer = _HostPacer()
    starts = _AtStart(pp, block if block_from_start else None, pacer.on_tick)
    loop = PinLoop(model, rig, pp, round(max_seconds * rate), on_tick=starts)
    thread = threading.Thread(target=run_quietly, args=(loop,), name="pin-loop", daemon=True)
    thread.start()
    outcomes: list[MoveOutcome] = []
    sent: list[tuple[FixedPiece, bool]] = []
    tlog = TelemetryLog.for_model(model)
    proxy = None
    link = None
    banner: dict[str, Any] = {}
    stats: dict[str, Any] = {}
    try:
        wait_ticks(loop, round(max(boot_s, BOOT_S) * rate), 30.0 + 10.0 * boot_s)
        port = rig.pty
        noise = next((m for m in moves if m.noise is not None), None)
        if noise is not None:
            proxy = FaultProxy(rig.pty, to_board=noise.noise, to_host=noise.noise,
                               seed=noise.noise_seed).start()
            port = proxy.port
            starts.proxy = proxy
        elif any(m.kind == "pull" for m in moves):
            proxy = FaultProxy(rig.pty).start()
            port = proxy.port
            starts.proxy = proxy
        # made before the handshake: merging and checking a move's pieces takes a moment
        # the host could not spend silent on an open link (the board's 500 ms watchdog)
        move_pieces = [mv.pieces(model) for mv in moves]
        say(f"handshake on {rig.pty}")
        link = BoardLink.open(port, model, model.name, handshake_timeout=HANDSHAKE_S,
                              telemetry=tlog, link_timeout=HOST_LINK_TIMEOUT_S,
                              clock=rig.clock)
        banner = dict(link.banner.__dict__) if link.banner is not None else {}
        link.prepare(timeout=PREPARE_S)
        lost = False
        for mv, pieces in zip(moves, move_pieces, strict=True):
            say(f"streaming {mv.name} ({len(pieces)} pieces, {mv.kind})")
            out = MoveOutcome(mv.name, mv.kind, len(pieces))
            t0 = time.perf_counter()
            duration = sum(p.ticks for p in pieces) / rate
            try:
                if mv.kind == "partial":
                    sent += [(p, False) for p in pieces]
                    _stream_unfinished(link, pieces, 3 * duration + 20.0)
                else:
                    if mv.kind == "pull" and proxy is not None:
                        starts.pull_after_ticks = round(mv.pull_after_s * rate)
                    sent += [(p, i == len(pieces) - 1) for i, p in enumerate(pieces)]
                    try:
                        out.result = stream_move(
                            link, pieces, timeout=3 * duration + 20.0,
                            on_progress=pacer.update if mv.kind == "full" else None).as_dict()
                    finally:
                        pacer.close()
            except LinkError as exc:
                out.error, out.error_type = str(exc), type(exc).__name__
            except ArmloopError as exc:
                out.error, out.error_type = str(exc), type(exc).__name__
            out.wall_s = time.perf_counter() - t0
            outcomes.append(out)
            if out.error is not None:
                lost = mv.kind == "pull"
                break
        # settle: keep the link alive (heartbeats) while the loop runs on
        loop.limit = min(loop.limit, loop.k + round(settle_s * rate))
        if lost or link is None:
            thread.join(max_seconds * 5)
        else:
            try:
                link.wait_for(lambda: loop.k >= loop.limit or loop.error is not None,
                              max_seconds * 5)
            except ArmloopError:
                pass
        stats = link.stats.as_dict(link.decoder) if link is not None else {}
    finally:
        loop.limit = min(loop.limit, loop.k)
        thread.join(60.0)
        if link is not None:
            link.close()
        if proxy is not None:
            proxy.close()
        try:
            report = rig.quit() if rig.running else rig.wait_exit(30.0)
        finally:
            rig.close()
            tmp.cleanup()
    if loop.error is not None:
        raise CosimError(f"co-simulation: {loop.error}")
    if report.status not in ("ok", "done") or not report.ok:
        raise CosimError(f"co-simulation: the firmware {report.describe()}")
    rec = loop.records(report, time.perf_counter() - wall0)
    inputs = [TickInputs.decode(m, fw.queue_depth) for m in rec["mem"]]
    # the state each tick left is what the next tick found
    rec["state"] = [x.state for x in inputs[1:]]
    emulated = build_result(pp, None, None, 0.0, "product firmware (simavr)", rec)
    emulated.status.update({"state": inputs[-1].state if inputs else "?",
                            "fault": inputs[-1].fault if inputs else 0})
    return SessionResult(model, emulated, outcomes, sent, inputs, list(tlog.rows),
                         fw.as_dict(), banner, flash_info, stats,
                         np.array(pp.q_boot), pp.block if block_from_start else block,
                         pp.wiring)


class _AtStart:
    """A tick hook for what counts from the move's START (the tick that took it, from the
    rig's RAM watch): it places ``block`` (times from the START) in plant time, and pulls
    :attr:`proxy`'s cable :attr:`pull_after_ticks` emulated ticks after the START (emulated
    time: the same point of the move however fast the emulator runs); then calls ``then``."""

    def __init__(self, pp: PinPlant, block: Block | None,
                 then: Callable[[int, dict], None]) -> None:
        self.pp, self.block, self.then = pp, block, then
        self.start_tick: int | None = None
        self.proxy: FaultProxy | None = None
        self.pull_after_ticks: int | None = None

    def __call__(self, k: int, ev: dict) -> None:
        if self.start_tick is None and ev.get("mem") and (
                "start" in TickInputs.decode(ev["mem"]).requests):
            self.start_tick = k
            if self.block is not None:
                t0 = self.pp.tick_start(k)
                self.pp.block = Block(self.block.joints, t0 + self.block.start,
                                      t0 + self.block.end)
        if (self.start_tick is not None and self.proxy is not None
                and self.pull_after_ticks is not None
                and k >= self.start_tick + self.pull_after_ticks):
            self.proxy.pull_cable()
            self.pull_after_ticks = None
        self.then(k, ev)


def run_quietly(loop: PinLoop) -> None:
    """Run the plant loop; its failure stays in ``loop.error`` for the owner to raise."""
    try:
        loop.run()
    except BaseException:  # kept in loop.error for the session's owner
        pass


def wait_ticks(loop: PinLoop, k: int, timeout: float) -> None:
    """Wait until the plant loop has run tick ``k`` (:class:`SessionError` after
    ``timeout`` s; the loop's own failure as :class:`CosimError`)."""
    deadline = time.monotonic() + timeout
    while loop.k < k and loop.error is None and not loop.ended:
        if time.monotonic() > deadline:
            raise SessionError(f"the emulated board did not reach tick {k} in {timeout:.0f} s")
        time.sleep(0.005)
    if loop.error is not None:
        raise CosimError(f"co-simulation: {loop.error}")


def predict_session(s: SessionResult) -> tuple[CosimResult, RecordedDriver]:
    """The Python prediction of the session: the runtime's integer reference fed the tick
    inputs the board recorded, the same plant and the firmware's tick timing."""
    e = s.emulated
    drv = RecordedDriver(s.sent, s.inputs)
    p = predict(s.model, len(e.tick_duty), e.first_tick_cycle, e.tick_delay, drv,
                q0=s.q0, block=s.block, wiring=s.wiring,
                board=s.firmware.get("board", "uno"))
    return p, drv


__all__ = [
    "MoveOutcome",
    "SessionError",
    "SessionResult",
    "StreamMove",
    "elf_symbols",
    "parse_readelf_symbols",
    "predict_session",
    "run_session",
    "demo_moves",
    "run_emulated_demo",
    "runtime_watches",
]


# ----------------------------------------------------------------------------- the demo


def demo_moves(model: ArmModel, line: bool = True) -> list[StreamMove]:
    """The arm's moves (:mod:`armloop.hil.moves`): the joint move, back, and (``line``, where
    the arm has one) the approach to the tip line and the line itself."""

    q0 = start_pose(model)
    q1 = joint_target(model, q0)
    out = StreamMove(f"{model.joint_names[0]} to {np.degrees(q1[0]):.1f}°", joint_move(model))
    back = StreamMove(f"back to {np.degrees(q0[0]):.1f}°", trapezoid_reference(model, q1, q0))
    moves = [out, back]
    if line:
        try:
            moves.append(StreamMove("task-space tip line", task_line(model)))
        except MoveUnavailable:
            pass
    return moves


def _demo_plot(s: SessionResult, p: CosimResult, out_dir: Path) -> list[Path]:

    plt = pyplot()

    e = s.emulated
    model = s.model
    cpr = np.array([j.encoder.counts / (2 * np.pi) for j in model.joints])
    n = min(len(e.tick_counts), len(p.tick_counts))
    t = e.tick_t[:n]
    meas = np.degrees(e.tick_counts[:n] / cpr)
    pred = np.degrees(p.tick_counts[:n] / cpr)
    sp = np.degrees(p.tick_setpoint_q8[:n] / 256.0 / cpr)
    paths = []
    fig, ax = plt.subplots(2, model.n, figsize=(5.5 * model.n, 6.5), sharex=True, squeeze=False)
    for j, name in enumerate(model.joint_names):
        a = ax[0][j]
        a.plot(t, sp[:, j], "k:", lw=1, label="setpoint (firmware)")
        a.plot(t, meas[:, j], lw=1.6, label="emulated (product firmware on simavr)")
        a.plot(t, pred[:, j], "--", lw=1, label="predicted (Python)")
        a.set_ylabel(f"{name} (deg)")
        a.set_title(f"{name}: emulated vs predicted")
        a.legend(fontsize=7)
        b = ax[1][j]
        b.step(t, e.tick_counts[:n, j] - p.tick_counts[:n, j], where="post", lw=1)
        b.set_ylabel("emulated − predicted (counts)")
        b.set_xlabel("time from power-up (s)")
    fig.tight_layout()
    paths.append(out_dir / "emulated_vs_predicted.png")
    save_atomic(fig, paths[-1], dpi=90)
    fig, ax = plt.subplots(1, 1, figsize=(8, 4))
    for j, name in enumerate(model.joint_names):
        ax.plot(t, sp[:, j] - meas[:, j], lw=1, label=name)
    ax.set_ylabel("tracking error, setpoint − measured (deg)")
    ax.set_xlabel("time from power-up (s)")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "tracking_error.png")
    save_atomic(fig, paths[-1], dpi=90)
    return paths


def run_emulated_demo(model: ArmModel, out_dir: str | Path,
                      progress: Callable[[str], None] | None = None,
                      line: bool = True) -> dict[str, Any]:
    """Build, flash the emulated board the arm is wired for (Uno or Mega) through Optiboot +
    avrdude, start the rig with the plant
    at the pins and stream the seed's moves (:func:`demo_moves`); then predict the run and
    compare. Returns the figures (tracking, max count difference, ISR cycles and jitter,
    emulation speed, flash/RAM) and the PNG plots written to ``out_dir``."""
    say = progress or (lambda _m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    say("building the product firmware")
    board = wired_board(model)
    # through the bootloader where the rig emulates one (the Uno's chip), else from reset
    s = run_session(model, demo_moves(model, line), board=board,
                    flash=load_board(board).mcu == "atmega328p", settle_s=0.5, progress=say)
    say("predicting the same run in Python")
    t_pred = time.perf_counter()
    p, drv = predict_session(s)
    predict_s = time.perf_counter() - t_pred
    e = s.emulated
    n = min(len(e.tick_counts), len(p.tick_counts))
    cpr = np.array([j.encoder.counts / (2 * np.pi) for j in model.joints])
    err = p.tick_setpoint_q8[:n] / 256.0 - e.tick_counts[:n]
    run = np.array([st in ("RUN", "STOPPING") for st in p.tick_state[:n]])
    peak = np.abs(err[run]).max(axis=0) if run.any() else np.zeros(model.n)
    say("plotting")
    plots = _demo_plot(s, p, out)
    tick = (e.report.tick if e.report is not None else {}) or {}
    fw = s.firmware
    return {
        "model": model.name,
        "moves": [{"name": m.name, "pieces": m.pieces, "error": m.error,
                   "wall_s": round(m.wall_s, 2)} for m in s.moves],
        "ticks": int(n),
        "max_count_diff": int(np.abs(e.tick_counts[:n] - p.tick_counts[:n]).max()),
        "max_duty_diff": int(np.abs(e.tick_duty[:n] - p.tick_duty[:n]).max()),
        "prediction_mismatches": list(drv.mismatches),
        "tracking": {
            "peak_error_deg": [round(float(np.degrees(x / c)), 3) for x, c in zip(peak, cpr,
                                                                                 strict=True)],
            "final_counts": e.tick_counts[n - 1].tolist(),
            "final_state": e.status.get("state"),
        },
        "isr": {k: tick.get(k) for k in ("period", "worst_cycles", "mean_cycles",
                                         "budget_share", "jitter_pp", "latency_max")},
        "emulated_s": round(e.emulated_seconds, 3),
        "session_wall_s": round(e.wall_seconds, 2),
        "speed": round(e.speed, 3),
        "predict_wall_s": round(predict_s, 2),
        "wall_s": round(time.perf_counter() - wall0, 2),
        "flash": {"flash_bytes": fw["flash_bytes"], "flash_budget": fw["flash_budget"],
                  "ram_bytes": fw["ram_bytes"], "ram_budget": fw["ram_budget"],
                  "flashed": s.flash},
        # the deepest stack of the run (the rig's SP watch) and the RAM the board keeps for it
        "stack": {"bytes": e.report.stack_bytes if e.report is not None else 0,
                  "reserve": load_board("uno").stack_reserve},
        "link": s.link_stats,
        "plots": [str(x) for x in plots],
    }
