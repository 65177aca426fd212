"""The host end of the link: open the port, handshake, stream a move reliably.

:class:`BoardLink` owns one session over a serial port (pyserial, 250000 baud by
default, or any object with ``read``/``write``/``in_waiting``): it waits out the Uno's
auto-reset, says ``HELLO`` until the board answers with a ``BANNER`` and refuses a
board whose firmware does not match the model (``check_banner``). Sequenced frames go
through a window of 8 with cumulative ACKs, go-back-N on ``NAK(GAP)``, and an adaptive
retransmission timeout (:class:`RtoEstimator`, Jacobson/Karels with Karn's rule, at
least 25 ms). Heartbeats go out when the host has been quiet for 100 ms; 500 ms
without a good frame from the board is a lost link. A ``BANNER``, a ``HEARTBEAT``
with another boot id or ``NAK(NO_SESSION)`` after the handshake mean the board was
reset. :func:`stream_move` keeps the board's queue filled by its credits, sends
``START`` once enough of the move is queued, and waits until the board holds the end.

Every failure is an :class:`~armloop.host.model.errors.ArmloopError` subclass with a clear message:
the CLI exits non-zero. ``docs/protocol.md`` is the contract.
"""

from __future__ import annotations

import csv
import io
import math
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from armloop.codegen.pieces_fixed import fd_widths, quantize_trajectory, setpoint_q8
from armloop.host.link.framing import FLAG_RETX, FrameDecoder, Outcome, ProtocolError
from armloop.host.link.messages import (
    BAUD,
    HANDSHAKE_TIMEOUT_S,
    HEARTBEAT_PERIOD_S,
    HELLO_PERIOD_S,
    JOINTS_PERIOD_S,
    LINK_TIMEOUT_S,
    PROTOCOL_VERSION,
    RETRY_LIMIT,
    RTO_INITIAL_S,
    RTO_MAX_S,
    RTO_MIN_S,
    SEQ_MOD,
    START_LEAD_S,
    STATUS_PERIOD_S,
    WINDOW,
    Ack,
    AckStatus,
    Banner,
    BoardHeartbeat,
    ClearFault,
    Fault,
    FaultCode,
    Hello,
    HostHeartbeat,
    Joints,
    Message,
    MsgType,
    Nak,
    NakReason,
    Piece,
    Start,
    State,
    Status,
    Stop,
    TelemetryRate,
    check_banner,
    decode_message,
    piece_messages,
)
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.pieces import Piece as PolyPiece
from armloop.host.model.trajectory.pieces import PiecewisePolynomial

if TYPE_CHECKING:
    from armloop.codegen.pieces_fixed import FixedPiece
    from armloop.host.model.arm import ArmModel

#: Polling granularity of the session loop (s): the serial read timeout.
POLL_S = 0.002
#: While the board's queue is full, the host asks for its credits this often (s).
CREDIT_PROBE_S = 0.02
#: How close the board's held setpoint must be to a move's first D0: one count, in Q8.
START_TOLERANCE_Q8 = 256


# ----------------------------------------------------------------------------- errors


class LinkError(ArmloopError):
    """The link to the board failed: port, protocol or board trouble."""


class LinkLostError(LinkError):
    """Nothing good came back from the board for too long, or a frame was never ACKed."""


class BoardResetError(LinkError):
    """The board was reset during the session (its boot id changed)."""


class BoardFaultError(LinkError):
    """The board reported a latched fault."""

    def __init__(self, message: str, code: int = 0) -> None:
        self.code = code
        super().__init__(message)


class MoveRefusedError(LinkError):
    """The board refused a frame of the move (a non-zero ACK status)."""

    def __init__(self, message: str, status: int = 0) -> None:
        self.status = status
        super().__init__(message)


def _name(enum: type, value: int) -> str:
    try:
        return enum(value).name
    except ValueError:
        return f"code {value}"


# ----------------------------------------------------------------------------- timeout


@dataclass
class RtoEstimator:
    """Adaptive retransmission timeout (RFC 6298 / Jacobson-Karels), in seconds.

    :meth:`sample` takes one round-trip time of a frame sent only once (Karn);
    :meth:`backoff` doubles the timeout after a timeout, up to ``ceiling``, until the
    next sample. ``rto`` = clamp(SRTT + 4·RTTVAR, floor, ceiling) · 2**backoffs.
    """

    floor: float = RTO_MIN_S
    ceiling: float = RTO_MAX_S
    initial: float = RTO_INITIAL_S
    srtt: float | None = None
    rttvar: float = 0.0
    backoffs: int = 0
    samples: int = 0

    @property
    def base(self) -> float:
        if self.srtt is None:
            return min(max(self.initial, self.floor), self.ceiling)
        return min(max(self.srtt + 4.0 * self.rttvar, self.floor), self.ceiling)

    @property
    def rto(self) -> float:
        return min(self.base * (2.0 ** self.backoffs), self.ceiling)

    def sample(self, r: float) -> None:
        r = max(float(r), 0.0)
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2.0
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r
        self.samples += 1
        self.backoffs = 0

    def backoff(self) -> None:
        if self.base * (2.0 ** self.backoffs) < self.ceiling:
            self.backoffs += 1


# ----------------------------------------------------------------------------- port


class SerialLike(Protocol):
    """What :class:`BoardLink` needs of a port (a ``serial.Serial`` has it)."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def close(self) -> None: ...


def open_port(port: str, baud: int = BAUD, timeout: float = POLL_S) -> Any:
    """Open ``port`` with pyserial (8N1); a clear :class:`LinkError` if it cannot be opened."""
    import serial

    try:
        return serial.Serial(port, baudrate=baud, timeout=timeout, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise LinkError(f"cannot open serial port {port}: {exc}") from None


# ----------------------------------------------------------------------------- telemetry


@dataclass
class TelemetryLog:
    """``JOINTS`` reports, one row per tick once every joint of that tick has arrived.

    Raw columns are the wire's integers (counts Q8, effort ±32767); with a model the
    SI columns follow (rad, N·m). ``host_s``: host clock since the session opened.
    """

    joint_names: list[str]
    rate_hz: float | None = None
    counts_per_rad: list[float] | None = None
    torque_limit: list[float] | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    _partial: dict[int, dict[int, tuple[int, int, int]]] = field(default_factory=dict)

    @classmethod
    def for_model(cls, model: ArmModel) -> TelemetryLog:
        return cls(model.joint_names, model.control.rate_hz,
                   [j.encoder.counts / (2 * math.pi) for j in model.joints],
                   [j.drive.torque_limit for j in model.joints])

    @classmethod
    def for_joints(cls, n: int) -> TelemetryLog:
        return cls([f"j{i}" for i in range(n)])

    def add(self, host_s: float, msg: Joints, state: int | None) -> dict[str, Any] | None:
        """Add one JOINTS frame; the completed row, if this frame completed its tick."""
        n = len(self.joint_names)
        part = self._partial.setdefault(msg.tick, {})
        for k, j in enumerate(msg.joints):
            if msg.joint_first + k < n:
                part[msg.joint_first + k] = j
        if len(part) < n:
            if len(self._partial) > 8:  # a frame of an older tick was lost: forget it
                for t in sorted(self._partial)[:-8]:
                    del self._partial[t]
            return None
        del self._partial[msg.tick]
        row: dict[str, Any] = {"host_s": round(host_s, 6), "tick": msg.tick,
                               "state": "" if state is None else _name(State, state)}
        if self.rate_hz:
            row["t"] = msg.tick / self.rate_hz
        for i, name in enumerate(self.joint_names):
            q, qd, eff = part[i]
            row[f"{name}.q_q8"], row[f"{name}.q_des_q8"], row[f"{name}.effort_raw"] = q, qd, eff
            if self.counts_per_rad:
                row[f"{name}.q"] = q / 256.0 / self.counts_per_rad[i]
                row[f"{name}.q_des"] = qd / 256.0 / self.counts_per_rad[i]
            if self.torque_limit:
                row[f"{name}.effort"] = eff / 32767.0 * self.torque_limit[i]
        self.rows.append(row)
        return row

    def columns(self) -> list[str]:
        cols = ["host_s", "tick"] + (["t"] if self.rate_hz else []) + ["state"]
        for name in self.joint_names:
            cols += [f"{name}.q_q8", f"{name}.q_des_q8", f"{name}.effort_raw"]
            if self.counts_per_rad:
                cols += [f"{name}.q", f"{name}.q_des"]
            if self.torque_limit:
                cols += [f"{name}.effort"]
        return cols

    def to_csv(self, path: str | Path) -> Path:
        """Write the rows as CSV, atomically (a temporary file, then a rename)."""
        path = Path(path)
        if not path.parent.exists():
            raise ArmloopError(f"{path}: folder {path.parent} does not exist")
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.columns(), lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        for row in self.rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(buf.getvalue())
        os.replace(tmp, path)
        return path


# ----------------------------------------------------------------------------- session


@dataclass
class _Outstanding:
    """A sequenced frame the board has not ACKed yet."""

    n: int  # unwrapped sequence number
    msg: Message
    label: str
    opens_slot: bool
    sent: int = 0  # transmissions so far
    first_sent: float = 0.0
    last_sent: float = 0.0
    timeouts: int = 0
    pending: bool = True  # (re)transmission due
    in_board: bool = False  # may have reached the board's sequence check
    refused: bool = False  # answered NAK(QUEUE_FULL): retried every CREDIT_PROBE_S


@dataclass
class LinkStats:
    """Counters of one session (host side)."""

    frames_sent: int = 0
    bytes_sent: int = 0
    sequenced_sent: int = 0
    retransmissions: int = 0
    timeouts: int = 0
    naks: dict[str, int] = field(default_factory=dict)
    acks: int = 0
    duplicate_acks: int = 0
    heartbeats_sent: int = 0
    frames_received: int = 0
    bad_messages: int = 0
    board_frames_lost: int = 0
    rtt_samples: list[float] = field(default_factory=list)

    def as_dict(self, decoder: FrameDecoder | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k != "rtt_samples"}
        if self.rtt_samples:
            s = sorted(self.rtt_samples)
            d["rtt_median_ms"] = 1e3 * s[len(s) // 2]
            d["rtt_max_ms"] = 1e3 * s[-1]
        if decoder is not None:
            d["rx_rejects"] = {o.name.lower(): c for o, c in decoder.counts.items()
                               if o not in (Outcome.OK, Outcome.EMPTY) and c}
        return d


class BoardLink:
    """One session with a board over ``port``. Use :meth:`open` and :meth:`close`.

    ``model`` (with ``model_name``, e.g. the TOML file) is checked against the BANNER;
    without a model no check is made (``armloop monitor``). ``clock`` is in seconds.
    ``link_timeout``, ``heartbeat_period`` and ``retry_limit`` are the protocol's 500 ms,
    100 ms and 8 timeouts of one frame; tests over very lossy links send heartbeats more
    often and allow more retries.
    """

    def __init__(self, port: SerialLike, model: ArmModel | None = None,
                 model_name: str = "the model", port_name: str = "the port",
                 clock: Callable[[], float] = time.monotonic,
                 telemetry: TelemetryLog | None = None,
                 link_timeout: float = LINK_TIMEOUT_S,
                 heartbeat_period: float = HEARTBEAT_PERIOD_S,
                 retry_limit: int = RETRY_LIMIT,
                 rto: RtoEstimator | None = None,
                 rng: random.Random | None = None) -> None:
        self.port = port
        self.model = model
        self.model_name = model_name
        self.port_name = port_name
        self.clock = clock
        self.telemetry = telemetry
        self.link_timeout = link_timeout
        self.heartbeat_period = heartbeat_period
        self.retry_limit = retry_limit
        self.rto = rto or RtoEstimator()
        self.rng = rng or random.Random()
        self.decoder = FrameDecoder()
        self.stats = LinkStats()
        self.banner: Banner | None = None
        self.session = 0
        self.state: int | None = None
        self.fault: int = FaultCode.NONE
        self.tick: int | None = None
        self.last_status: Status | None = None
        self.last_joints: dict[int, tuple[int, int, int]] = {}
        self.last_joints_tick: int | None = None
        self.faults: list[Fault] = []
        self.credits = 0
        self._credits_n = 0  # unwrapped seq the credits refer to
        self._next_n = 1
        self._acked_n = 0
        self._window: list[_Outstanding] = []
        self._last_tx = -math.inf
        self._last_rx = -math.inf
        self._t0 = clock()
        self._board_tx: int | None = None
        self._counters: dict[int, int] = {}
        self._sessions: set[int] = set()
        self.status_count = 0
        self.reports = 0  # board frames that carried a tick (HEARTBEAT, STATUS, JOINTS)
        self.on_message: Callable[[Message], None] | None = None
        self.on_row: Callable[[dict[str, Any]], None] | None = None
        self.on_acked: Callable[[_Outstanding], None] | None = None

    # -- opening ------------------------------------------------------------------------

    @classmethod
    def open(cls, port: str, model: ArmModel | None = None, model_name: str = "the model",
             baud: int = BAUD, handshake_timeout: float = HANDSHAKE_TIMEOUT_S,
             **kw: Any) -> BoardLink:
        """Open ``port``, handshake, check the banner; the ready session."""
        ser = open_port(port, baud)
        link = cls(ser, model, model_name, port_name=port, **kw)
        try:
            link.handshake(handshake_timeout)
        except BaseException:
            link.close()
            raise
        return link

    def close(self) -> None:
        try:
            self.port.close()
        except OSError:
            pass

    def __enter__(self) -> BoardLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- low level ----------------------------------------------------------------------

    def now(self) -> float:
        return self.clock() - self._t0

    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except Exception as exc:  # pyserial raises SerialException/OSError/timeouts
            raise LinkLostError(f"cannot write to {self.port_name}: {exc}") from None
        self._last_tx = self.clock()
        self.stats.frames_sent += 1
        self.stats.bytes_sent += len(data)

    def send_unsequenced(self, msg: Message) -> None:
        """Send an unsequenced message now (HELLO, HEARTBEAT, ESTOP)."""
        counter = self._counters[msg.TYPE] = (self._counters.get(msg.TYPE, -1) + 1) % SEQ_MOD
        self._write(msg.encode(seq=counter))

    def _read_available(self, timeout: float) -> bytes:
        try:
            waiting = self.port.in_waiting
            data = self.port.read(waiting if waiting else 1)
            if not data and timeout > POLL_S:
                data = self.port.read(1)
            if data:
                more = self.port.in_waiting
                if more:
                    data += self.port.read(more)
        except Exception as exc:
            raise LinkLostError(f"cannot read from {self.port_name}: {exc}") from None
        return data

    def poll(self, timeout: float = POLL_S) -> list[Message]:
        """Read what has arrived (waiting up to about ``timeout``), handle it, keep the
        session alive (retransmissions, heartbeat, link watchdog); the messages read."""
        data = self._read_available(timeout)
        out: list[Message] = []
        for frame in self.decoder.feed(data):
            try:
                msg = decode_message(frame)
            except ProtocolError:
                self.stats.bad_messages += 1
                continue
            self._last_rx = self.clock()
            self.stats.frames_received += 1
            if frame.header.type & 0x80:
                if self._board_tx is not None:
                    self.stats.board_frames_lost += (frame.header.seq - self._board_tx - 1
                                                     ) % SEQ_MOD
                self._board_tx = frame.header.seq
            self._handle(msg)
            out.append(msg)
        self._service()
        return out

    def _service(self) -> None:
        now = self.clock()
        # Heartbeats also during the handshake: a board that took a HELLO whose BANNER
        # was lost has opened a session, and its link watchdog counts from there.
        if self.session and now - self._last_tx >= self.heartbeat_period:
            self.send_unsequenced(HostHeartbeat(int(now * 1000) & 0xFFFFFFFF))
            self.stats.heartbeats_sent += 1
        if self.banner is None:
            return
        self._check_timeouts(now)
        self._transmit_pending(now)
        if now - self._last_rx >= self.link_timeout:
            raise LinkLostError(
                f"no frame from the board on {self.port_name} for "
                f"{now - self._last_rx:.2f} s (last state {self.state_name()}"
                f"{'' if self.tick is None else f' at tick {self.tick}'}): the link is lost; "
                f"the board stops and holds the pose on its own")

    def state_name(self) -> str:
        """The board's last reported state, by name."""
        return "unknown" if self.state is None else _name(State, self.state)

    # -- handshake ----------------------------------------------------------------------

    def handshake(self, timeout: float = HANDSHAKE_TIMEOUT_S) -> Banner:
        """Flush the board's decoder, say HELLO every 250 ms until the BANNER for the last
        HELLO arrives (an Uno resets when the port opens and its bootloader waits about a
        second), then check it against the model. Each HELLO carries a fresh session, so
        the answer to an older HELLO is never taken for the last one."""
        start = self.clock()
        self._write(b"\x00")
        next_hello = start
        boot_ids: list[int] = []
        while True:
            now = self.clock()
            if now >= next_hello:
                self.session = self._new_session()
                self.send_unsequenced(Hello(PROTOCOL_VERSION, self.session))
                next_hello = now + HELLO_PERIOD_S
            for msg in self.poll(POLL_S):
                if isinstance(msg, Banner):
                    boot_ids.append(msg.boot_id)
                    if msg.session == self.session and self.banner is not None:
                        return self._accept_banner()
            if now - start > timeout:
                seen = (f"the board answered, but not to the last HELLO (boot ids "
                        f"{sorted(set(boot_ids))})" if boot_ids else
                        "no BANNER arrived")
                raise LinkError(
                    f"no handshake with a board on {self.port_name} within {timeout:g} s: "
                    f"{seen}. Is the armloop firmware flashed, and the baud rate right?")

    def _new_session(self) -> int:
        s = self.session
        while s in (0, self.session) or s in self._sessions:
            s = self.rng.randrange(1, SEQ_MOD)
        self._sessions.add(s)
        return s

    def _accept_banner(self) -> Banner:
        b = self.banner
        assert b is not None
        if self.model is not None:
            check_banner(b, self.model, self.model_name)
        self._next_n, self._acked_n, self._credits_n = 1, 0, 0
        self.credits = b.queue_depth
        self._window.clear()
        self._last_rx = self.clock()
        return b

    # -- message handling ---------------------------------------------------------------

    def _handle(self, msg: Message) -> None:
        if self.on_message is not None:
            self.on_message(msg)
        if isinstance(msg, Banner):
            self._on_banner(msg)
        elif isinstance(msg, Ack):
            self._on_ack(msg)
        elif isinstance(msg, Nak):
            self._on_nak(msg)
        elif isinstance(msg, BoardHeartbeat):
            if self._in_session() and self.banner and msg.boot_id != self.banner.boot_id:
                self._reset_detected(f"a HEARTBEAT with boot id {msg.boot_id}")
            self.state, self.tick = msg.state, msg.tick
            self.reports += 1
        elif isinstance(msg, Status):
            self.last_status = msg
            self.status_count += 1
            self.reports += 1
            self.state, self.tick, self.fault = msg.state, msg.tick, msg.fault
            # Pieces are consumed only while the board runs; otherwise the ACKs' credits
            # are exact. A STATUS may predate frames in flight, so only when none are.
            if msg.state in (State.RUN, State.STOPPING) and not any(
                    e.in_board for e in self._window):
                self.credits, self._credits_n = msg.credits, self._acked_n
        elif isinstance(msg, Fault):
            self.faults.append(msg)
            self.state, self.fault = msg.state, msg.code
        elif isinstance(msg, Joints):
            self.last_joints_tick = msg.tick
            if self.tick is None or (msg.tick - self.tick) % (1 << 32) < (1 << 31):
                self.tick = msg.tick
            self.reports += 1
            for k, j in enumerate(msg.joints):
                self.last_joints[msg.joint_first + k] = j
            if self.telemetry is not None:
                row = self.telemetry.add(self.now(), msg, self.state)
                if row is not None and self.on_row is not None:
                    self.on_row(row)

    def _in_session(self) -> bool:
        return self.banner is not None and self.banner.session == self.session

    def _on_banner(self, msg: Banner) -> None:
        if self._in_session():
            assert self.banner is not None
            if msg.boot_id != self.banner.boot_id:
                self._reset_detected(f"a new BANNER with boot id {msg.boot_id}")
            if msg.session in self._sessions:
                return  # a late answer to an earlier HELLO of this host
            raise LinkError(f"another host opened a session with the board on "
                            f"{self.port_name} (session {msg.session}): the move is aborted")
        self.banner = msg
        self.state = msg.state

    def _reset_detected(self, what: str) -> None:
        old = self.banner.boot_id if self.banner else "?"
        raise BoardResetError(
            f"the board on {self.port_name} was reset during the session (boot id {old}, "
            f"then {what}): the move is aborted and nothing is resent to the new boot; "
            f"check its power and watchdog, then stream again")

    def _unwrap(self, seq: int) -> int:
        ref = self._acked_n
        d = (seq - ref) % SEQ_MOD
        if d >= SEQ_MOD // 2:
            d -= SEQ_MOD
        return ref + d

    def _on_ack(self, msg: Ack) -> None:
        self.stats.acks += 1
        self.state = msg.state
        n = self._unwrap(msg.seq)
        if n >= self._credits_n:
            self.credits, self._credits_n = msg.credits, n
        if n <= self._acked_n:
            self.stats.duplicate_acks += 1
            return
        if n >= self._next_n:  # an ACK for something never sent: not ours
            self.stats.bad_messages += 1
            return
        now = self.clock()
        acked = [e for e in self._window if e.n <= n]
        self._window = [e for e in self._window if e.n > n]
        self._acked_n = n
        newest = acked[-1]
        if newest.n == n and newest.sent == 1:  # Karn: only frames sent once
            r = now - newest.first_sent
            self.rto.sample(r)
            self.stats.rtt_samples.append(r)
        elif self.rto.backoffs:
            self.rto.backoffs = 0
        for e in self._window:
            e.timeouts = 0
        if msg.status != AckStatus.OK:
            e = next((e for e in acked if e.n == n), newest)
            raise MoveRefusedError(self._refusal(e, msg), msg.status)
        for e in acked:
            self._on_acked(e)

    def _refusal(self, e: _Outstanding, msg: Ack) -> str:
        why = _name(AckStatus, msg.status)
        text = f"the board refused {e.label} (seq {e.n % SEQ_MOD}): {why}"
        if msg.status == AckStatus.NOT_AT_START:
            text += (f"; the board holds {self._held_pose_text()}: plan the move from the pose "
                     f"the board holds")
        elif msg.status == AckStatus.BAD_STATE:
            text += f" in state {_name(State, msg.state)}"
        return text

    def _held_pose_text(self) -> str:
        if not self.last_joints:
            return "an unknown pose"
        names = self.model.joint_names if self.model else None
        parts = []
        for j in sorted(self.last_joints):
            q_des = self.last_joints[j][1]
            if self.model is not None and j < self.model.n:
                deg = math.degrees(q_des / 256.0 / (self.model.joints[j].encoder.counts
                                                    / (2 * math.pi)))
                parts.append(f"{names[j] if names else j} {deg:.3f}°")
            else:
                parts.append(f"joint {j} {q_des / 256.0:.2f} counts")
        return ", ".join(parts)

    def _on_acked(self, e: _Outstanding) -> None:
        if self.on_acked is not None:
            self.on_acked(e)

    def _on_nak(self, msg: Nak) -> None:
        reason = _name(NakReason, msg.reason)
        self.stats.naks[reason] = self.stats.naks.get(reason, 0) + 1
        if msg.reason == NakReason.NO_SESSION:
            self._reset_detected("NAK(NO_SESSION): it no longer knows this session")
        e_n = self._unwrap(msg.expected)
        credits = 0 if msg.reason == NakReason.QUEUE_FULL else msg.credits
        if e_n - 1 >= self._credits_n:
            self.credits, self._credits_n = credits, e_n - 1
        if e_n - 1 > self._acked_n and e_n - 1 < self._next_n:
            # A NAK implies everything before `expected` was accepted.
            self._on_ack(Ack((e_n - 1) % SEQ_MOD, msg.credits, AckStatus.OK,
                             self.state if self.state is not None else State.HOLD))
            self.stats.acks -= 1
        for e in self._window:
            if e.n >= e_n:
                e.pending, e.in_board = True, False
                e.refused = msg.reason == NakReason.QUEUE_FULL and e.n == e_n

    def _check_timeouts(self, now: float) -> None:
        sent = [e for e in self._window if e.sent and not e.pending]
        if not sent:
            return
        oldest = sent[0]
        if now - oldest.last_sent < self.rto.rto:
            return
        oldest.timeouts += 1
        self.stats.timeouts += 1
        if oldest.timeouts > self.retry_limit:
            raise LinkLostError(
                f"{oldest.label} (seq {oldest.n % SEQ_MOD}) was not acknowledged after "
                f"{self.retry_limit} retransmissions on {self.port_name} (last board state "
                f"{self.state_name()}): the link is lost")
        self.rto.backoff()
        for e in self._window:
            if e.n >= oldest.n and e.sent:
                e.pending = True

    # -- sequenced sending --------------------------------------------------------------

    @property
    def in_flight(self) -> int:
        return len(self._window)

    def free_slots(self) -> int:
        """Piece slots the host may still open: the last credits less the slots opened by
        frames that may have reached the board since those credits were counted."""
        opened = sum(1 for e in self._window
                     if e.opens_slot and e.in_board and e.n > self._credits_n)
        return self.credits - opened

    def can_send(self, opens_slot: bool) -> bool:
        """Whether a new sequenced frame (one that opens a piece slot or not) may go now."""
        if len(self._window) >= WINDOW:
            return False
        waiting = sum(1 for e in self._window if e.opens_slot and not e.in_board)
        return not opens_slot or self.free_slots() - waiting >= 1

    def send_sequenced(self, msg: Message, label: str = "", opens_slot: bool = False) -> int:
        """Queue ``msg`` for reliable delivery and send it now; its unwrapped sequence number."""
        if not msg.SEQUENCED:
            raise ValueError(f"{type(msg).__name__} is not a sequenced message")
        if len(self._window) >= WINDOW:
            raise LinkError("window full: wait for ACKs before sending more")
        n = self._next_n
        self._next_n += 1
        self._window.append(_Outstanding(n, msg, label or MsgType(msg.TYPE).name, opens_slot))
        self._transmit_pending(self.clock())
        return n

    def _transmit_pending(self, now: float) -> None:
        for e in self._window:
            if not e.pending:
                continue
            if (e.opens_slot and not e.in_board and self.free_slots() < 1
                    and not (e.refused and now - e.last_sent >= CREDIT_PROBE_S)):
                break  # no room on the board for a new slot yet: keep the order
            e.refused = False
            flags = FLAG_RETX if e.sent else 0
            self._write(e.msg.encode(seq=e.n % SEQ_MOD, flags=flags))
            if e.sent:
                self.stats.retransmissions += 1
            else:
                e.first_sent = now
                self.stats.sequenced_sent += 1
            e.sent += 1
            e.last_sent = now
            e.pending = False
            e.in_board = True

    def acked(self, n: int) -> bool:
        return n <= self._acked_n

    def wait_acked(self, n: int, timeout: float) -> None:
        """Poll until sequence ``n`` is ACKed (or raise the link's error)."""
        deadline = self.clock() + timeout
        while not self.acked(n):
            if self.clock() > deadline:
                raise LinkLostError(f"no ACK for seq {n % SEQ_MOD} within {timeout:g} s")
            self.poll(POLL_S)

    def wait_for(self, cond: Callable[[], bool], timeout: float) -> bool:
        """Poll until ``cond()`` holds; False on timeout."""
        deadline = self.clock() + timeout
        while not cond():
            if self.clock() > deadline:
                return False
            self.poll(POLL_S)
        return True

    # -- faults -------------------------------------------------------------------------

    def fault_message(self, code: int, extra: str = "") -> str:
        f = next((f for f in reversed(self.faults) if f.code == code), None)
        where = ""
        if f is not None:
            joint = ("" if f.joint == 0xFF else
                     f" on {self.model.joint_names[f.joint]}" if self.model and f.joint <
                     self.model.n else f" on joint {f.joint}")
            where = f"{joint} at tick {f.tick} (detail {f.detail})"
        return (f"the board reported fault {_name(FaultCode, code)}{where}; it holds the pose "
                f"with gravity feed-forward{extra}")

    def prepare(self, clear_fault: bool = False, timeout: float = 1.0) -> None:
        """Make sure the board is in HOLD without a fault before a move.

        A latched ``LINK_LOSS`` is what the previous host leaves behind when it goes
        away, so it is cleared; any other latched fault (or LIMP) needs ``clear_fault``.
        """
        # The BANNER may be sent before the first control tick (state LIMP until the
        # first hold): decide from a STATUS.
        seen = self.status_count
        if not self.wait_for(lambda: self.status_count > seen, timeout):
            raise LinkError(f"no STATUS from the board on {self.port_name} within "
                            f"{timeout:g} s after the handshake")
        if self.state not in (State.FAULT, State.LIMP) and not self.fault:
            return
        code = self.fault
        if self.state == State.LIMP and not code:
            if not clear_fault:
                raise BoardFaultError("the board is limp (no torque): pass --clear-fault to "
                                      "hold the current pose and stream", 0)
        elif code and code != FaultCode.LINK_LOSS and not clear_fault:
            raise BoardFaultError(self.fault_message(code, ": find the cause, then pass "
                                                     "--clear-fault to clear it and stream"),
                                  code)
        n = self.send_sequenced(ClearFault(int(code)), f"CLEAR_FAULT {_name(FaultCode, code)}")
        self.wait_acked(n, 2.0)
        self.faults.clear()
        seen = self.status_count
        # The ISR takes the command at its next tick: wait for a STATUS sent after that.
        ok = self.wait_for(lambda: self.status_count > seen + 1 or (
            self.status_count > seen and self.state == State.HOLD and not self.fault), timeout)
        if not ok or self.state != State.HOLD or self.fault:
            raise BoardFaultError(f"the board did not return to HOLD after CLEAR_FAULT "
                                  f"(state {self.state_name()}, fault "
                                  f"{_name(FaultCode, self.fault)})", code)
        self.faults.clear()

    def check_fault(self) -> None:
        """Raise :class:`BoardFaultError` if the board reported a fault."""
        code = self.faults[-1].code if self.faults else self.fault
        if code:
            raise BoardFaultError(self.fault_message(code), code)

    def telemetry_rate(self) -> TelemetryRate:
        """The telemetry periods this host asks for: the protocol's defaults, in ticks."""
        rate = self.banner.rate_mhz / 1000.0 if self.banner else 0.0
        return TelemetryRate(max(1, round(JOINTS_PERIOD_S * rate)),
                             max(1, round(STATUS_PERIOD_S * rate)))

    def stop(self, timeout: float = 0.5) -> None:
        """Best-effort controlled stop (STOP) after the host gave up on a move."""
        try:
            if len(self._window) < WINDOW:
                n = self.send_sequenced(Stop(), "STOP")
                self.wait_acked(n, timeout)
        except (LinkError, ProtocolError):
            pass


# ----------------------------------------------------------------------------- streaming


@dataclass
class StreamResult:
    """What :func:`stream_move` did: pieces, frames, board time and the link's counters."""

    pieces: int
    frames: int
    ticks: int
    board_ticks: int | None
    stats: dict[str, Any]
    final_state: str

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class Progress:
    """A one-line progress bar on a terminal; silent when ``stream`` is not a tty."""

    def __init__(self, stream: Any = None, width: int = 30) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self._last = ""

    def update(self, sent: int, total: int, done_ticks: int, ticks: int, state: str) -> None:
        if not self.enabled:
            return
        frac = min(done_ticks / ticks, 1.0) if ticks else 1.0
        bar = "#" * round(frac * self.width)
        line = (f"\r[{bar:<{self.width}}] {100 * frac:5.1f} %  pieces {sent}/{total}  "
                f"{state:<8}")
        if line != self._last:
            self.stream.write(line)
            self.stream.flush()
            self._last = line

    def close(self) -> None:
        if self.enabled and self._last:
            self.stream.write("\n")
            self.stream.flush()


def check_start(link: BoardLink, pieces: Sequence[FixedPiece], wait: float = 0.5) -> None:
    """Refuse a move whose first setpoint is more than one count from the pose the board
    holds (from its JOINTS telemetry; skipped when none arrives within ``wait`` s)."""
    n = len(pieces[0].diffs)
    if not link.wait_for(lambda: all(j in link.last_joints for j in range(n)), wait):
        return

    bad = [j for j in range(n)
           if abs(setpoint_q8(pieces[0].diffs[j][0]) - link.last_joints[j][1])
           > START_TOLERANCE_Q8]
    if bad:
        start = []
        for j in range(n):
            q8 = setpoint_q8(pieces[0].diffs[j][0])
            if link.model is not None:
                cpr = link.model.joints[j].encoder.counts / (2 * math.pi)
                start.append(f"{link.model.joint_names[j]} {math.degrees(q8 / 256 / cpr):.3f}°")
            else:
                start.append(f"joint {j} {q8 / 256:.2f} counts")
        raise MoveRefusedError(
            f"the move starts at {', '.join(start)}, but the board holds "
            f"{link._held_pose_text()}: plan the move from the pose the board holds",
            AckStatus.NOT_AT_START)


def stream_move(link: BoardLink, pieces: Sequence[FixedPiece], progress: Progress | None = None,
                timeout: float | None = None, check_pose: bool = True) -> StreamResult:
    """Stream a move's fixed-point pieces and wait until the board holds its end.

    Piece frames are sent while the window and the board's credits allow; ``START`` goes
    out when the queue holds the whole move or at least 250 ms of it. Returns when the
    board is back in HOLD after the move's ticks; raises on a fault, a refusal, a reset
    or a lost link (after a best-effort STOP where the link still works).
    ``timeout`` (s): give up (with STOP) if the move has not ended by then; default the
    move's duration plus 10 s.
    """
    if not pieces:
        raise ArmloopError("the move has no pieces to stream")
    if link.banner is None:
        raise LinkError("no handshake yet: open the link with BoardLink.open")
    rate = link.banner.rate_mhz / 1000.0
    total_ticks = sum(p.ticks for p in pieces)
    frames: list[tuple[int, Piece]] = []  # (piece index, frame)
    for i, p in enumerate(pieces):
        frames += [(i, m) for m in piece_messages(p, last=i == len(pieces) - 1)]
    last_frame = {i: k for k, (i, _) in enumerate(frames)}
    progress = progress or Progress(io.StringIO())
    timeout = (total_ticks / rate + 10.0) if timeout is None else timeout
    acked = {"frames": 0, "pieces": 0, "ticks": 0}
    frame_of_n: dict[int, int] = {}

    def on_acked(e: _Outstanding) -> None:
        k = frame_of_n.get(e.n)
        if k is None:
            return
        acked["frames"] += 1
        i = frames[k][0]
        if last_frame[i] == k:
            acked["pieces"] += 1
            acked["ticks"] += pieces[i].ticks

    link.check_fault()
    if check_pose:
        check_start(link, pieces)
    link.on_acked = on_acked
    next_frame = 0
    start_n: int | None = None
    start_tick: int | None = None
    start_reports: int | None = None
    seen_run = False
    done_ticks = 0
    deadline = link.clock() + timeout
    lead = min(total_ticks, math.ceil(START_LEAD_S * rate))
    last_probe = -math.inf
    several = len(frames) > len(pieces)
    try:
        while True:
            while next_frame < len(frames):
                i, m = frames[next_frame]
                opens = m.joint_first == 0
                if not link.can_send(opens):
                    break
                label = f"PIECE {i + 1}/{len(pieces)}" + (
                    f" (joints from {m.joint_first})" if several else "")
                frame_of_n[link.send_sequenced(m, label, opens_slot=opens)] = next_frame
                next_frame += 1
            if (next_frame < len(frames) and link.in_flight == 0
                    and link.clock() - last_probe >= CREDIT_PROBE_S):
                # Queue full and nothing in flight: only an ACK tells when a slot frees
                # (STATUS comes every 100 ms). TELEMETRY_RATE with the same periods is
                # the one sequenced frame without an effect: its ACK carries the credits.
                link.send_sequenced(link.telemetry_rate(), "TELEMETRY_RATE (credit probe)")
                last_probe = link.clock()
            queue_full = (next_frame < len(frames) and link.in_flight == 0
                          and not link.can_send(True) and acked["pieces"] > 0)
            if start_n is None and (acked["ticks"] >= lead or acked["pieces"] == len(pieces)
                                    or queue_full):
                if link.can_send(False):
                    start_n = link.send_sequenced(Start(), "START")
            link.poll(POLL_S)
            link.check_fault()
            if start_n is not None and link.acked(start_n):
                if start_tick is None:
                    # The first tick reported after the START was ACKed: never before it.
                    if start_reports is None:
                        start_reports = link.reports
                        link.tick = None
                    elif link.tick is not None and link.reports > start_reports:
                        start_tick = link.tick
                if link.state in (State.RUN, State.STOPPING):
                    seen_run = True
            if start_tick is not None and link.tick is not None:
                done_ticks = (link.tick - start_tick) % (1 << 32)
            progress.update(acked["pieces"], len(pieces), done_ticks, total_ticks,
                            link.state_name())
            if (start_n is not None and link.acked(start_n) and acked["frames"] == len(frames)
                    and link.state == State.HOLD and start_tick is not None
                    and (seen_run or done_ticks >= total_ticks)):
                break
            if link.clock() > deadline:
                raise LinkError(f"the move did not end within {timeout:.1f} s (board state "
                                f"{link.state_name()}, {acked['pieces']}/{len(pieces)} "
                                f"pieces queued)")
    except LinkError as exc:
        if not isinstance(exc, (LinkLostError, BoardResetError, BoardFaultError)):
            link.stop()
        raise
    except KeyboardInterrupt:
        link.stop()
        raise
    finally:
        progress.close()
        link.on_acked = None
    return StreamResult(len(pieces), len(frames), total_ticks, done_ticks,
                        link.stats.as_dict(link.decoder), link.state_name())


def fixed_pieces(model: ArmModel, pp: Any) -> list[FixedPiece]:
    """A trajectory (rad, s) as the firmware's fixed-point pieces, in each joint's counts.

    ``quantize_trajectory`` takes one counts-per-rad; joints with other encoders are
    scaled to it first (the coefficients change by the ratio of their counts, a power
    of two for binary encoders, so exactly). A piece whose differences leave the widths
    the firmware keeps of them is refused (``armloop.codegen.pieces_fixed.check_fd_widths``).
    """
    import numpy as np

    counts = np.array([j.encoder.counts for j in model.joints], dtype=float)
    if pp.pieces[0].coeffs.shape[0] != model.n:
        raise ArmloopError(f"the trajectory has {pp.pieces[0].coeffs.shape[0]} joints, the "
                           f"model {model.n}")
    cpr0 = counts[0] / (2 * math.pi)
    if np.any(counts != counts[0]):
        ratio = (counts / counts[0])[:, None]
        pp = PiecewisePolynomial([PolyPiece(p.duration, p.coeffs * ratio) for p in pp.pieces])
    return quantize_trajectory(pp, cpr0, model.control.rate_hz, widths=fd_widths(model))
