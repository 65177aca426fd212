"""The board session on a port: open, handshake, heartbeats, commands.

:class:`BoardLink` owns one session over a serial port (pyserial, 250000 baud by
default, opened for this process alone by :func:`armloop.host.link.port.open_port`, or
any object with ``read``/``write``/``in_waiting``): it waits out the Uno's
auto-reset, says ``HELLO`` until the board answers with a ``BANNER`` and refuses a
board whose firmware does not match the model (``check_banner``). Sequenced frames go
through a :class:`~armloop.host.link.transport.Transport` (window, retransmission,
credits); the session writes what it returns and turns its events into errors.
Heartbeats go out when the host has been quiet for 100 ms; 500 ms without a good
frame from the board is a lost link. A ``BANNER``, a ``HEARTBEAT`` with another boot
id or ``NAK(NO_SESSION)`` after the handshake mean the board was reset; the error names
the reset cause the new boot's banner gives. :meth:`BoardLink.estop` sends ``ESTOP``
three times.

Every failure is a :class:`~armloop.host.link.errors.LinkError` with a clear message:
the CLI exits non-zero. ``docs/protocol.md`` is the contract.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from armloop.codegen.envelope import WHAT as ENVELOPE_WHAT
from armloop.codegen.streaming import HOST_POLL_S
from armloop.host.link.errors import (
    BoardFaultError,
    BoardResetError,
    LinkError,
    LinkLostError,
    MoveRefusedError,
    code_name,
)
from armloop.host.link.framing import Frame, FrameDecoder, ProtocolError
from armloop.host.link.messages import (
    BAUD,
    ESTOP_REPEAT,
    HANDSHAKE_TIMEOUT_S,
    HEARTBEAT_PERIOD_S,
    HELLO_PERIOD_S,
    JOINTS_PERIOD_S,
    LINK_TIMEOUT_S,
    PROTOCOL_VERSION,
    RETRY_LIMIT,
    SEQ_MOD,
    STATUS_PERIOD_S,
    WINDOW,
    Ack,
    AckStatus,
    Banner,
    BoardHeartbeat,
    ClearFault,
    Credits,
    EStop,
    Fault,
    FaultCode,
    Hello,
    HostHeartbeat,
    Joints,
    Message,
    Nak,
    State,
    Status,
    Stop,
    TelemetryRate,
    check_banner,
    decode_message,
)
from armloop.host.link.port import open_port
from armloop.host.link.resets import reset_advice, reset_cause_text
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.link.transport import (
    Acked,
    Event,
    GaveUp,
    NoSession,
    Outstanding,
    Refused,
    RtoEstimator,
    Transport,
)

if TYPE_CHECKING:
    from armloop.host.model.arm import ArmModel

#: Polling granularity of the session loop (s): the serial read timeout, the poll period
#: the streaming figures count on.
POLL_S = HOST_POLL_S


class SerialLike(Protocol):
    """What :class:`BoardLink` needs of a port (a ``serial.Serial`` has it)."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def close(self) -> None: ...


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
        self.rng = rng or random.Random()
        self.decoder = FrameDecoder()
        self._unhandled: list[Frame] = []  # frames read but not handled yet (poll)
        self.transport = Transport(retry_limit, rto)
        self.stats = self.transport.stats
        self.banner: Banner | None = None
        self.session = 0
        #: how many times the reported state changed; each joint's JOINTS row is stamped
        #: with it (:meth:`joints_since_state`)
        self.state_changes = 0
        self._state: int | None = None
        self._joints_epoch: dict[int, int] = {}
        self.fault: int = FaultCode.NONE
        self.tick: int | None = None
        self.last_status: Status | None = None
        self.last_joints: dict[int, tuple[int, int, int]] = {}
        self.last_joints_tick: int | None = None
        self.faults: list[Fault] = []
        self.boot_banners: list[Banner] = []  # boot banners (session 0) read on this port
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
        self.on_acked: Callable[[Outstanding], None] | None = None  # each frame ACKed

    @property
    def state(self) -> int | None:
        """The board's state as its last frame that carried one reported it."""
        return self._state

    @state.setter
    def state(self, value: int | None) -> None:
        if value != self._state:
            self.state_changes += 1
        self._state = value

    def joints_since_state(self, n: int) -> bool:
        """Whether joints ``0..n-1`` were each reported (JOINTS) after the board's state last
        changed: the board sends its frames in order, so such a row is of the state the
        board is in now (the setpoint it holds once a move ended in HOLD), not of the move
        it reported before (CREDITS and ACKs bring a HOLD ahead of the next JOINTS)."""
        return all(self._joints_epoch.get(j) == self.state_changes for j in range(n))

    # -- opening ------------------------------------------------------------------------

    @classmethod
    def open(cls, port: str, model: ArmModel | None = None, model_name: str = "the model",
             baud: int = BAUD, handshake_timeout: float = HANDSHAKE_TIMEOUT_S,
             no_reset: bool = False, exclusive: bool = True, **kw: Any) -> BoardLink:
        """Open ``port``, handshake, check the banner; the ready session.

        The port is this process's alone (``exclusive``; another holder is a
        :class:`~armloop.host.link.port.PortInUseError`); ``no_reset`` opens it without
        the DTR drop that resets an Uno (:func:`~armloop.host.link.port.open_port`)."""
        ser = open_port(port, baud, POLL_S, no_reset=no_reset, exclusive=exclusive)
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

    def estop(self, repeat: int = ESTOP_REPEAT) -> None:
        """Send ``ESTOP`` ``repeat`` times (the protocol's three), at once: unsequenced, it
        needs no session and overtakes anything in the window; one lost copy is covered
        by the others. A delimiter first ends any frame half-written before."""
        self._write(b"\x00")
        for _ in range(repeat):
            self.send_unsequenced(EStop())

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
        # Frames read together are handled one by one; one whose handling raises (a
        # refusal, a fault) leaves the frames after it for the next poll, not lost.
        frames = self._unhandled + self.decoder.feed(data)
        self._unhandled = []
        for k, frame in enumerate(frames):
            self._unhandled = frames[k + 1:]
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
        self._unhandled = []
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
        frames, events = self.transport.service(now)
        self._on_events(events)
        self._write_all(frames)
        if now - self._last_rx >= self.link_timeout:
            raise LinkLostError(
                f"no frame from the board on {self.port_name} for "
                f"{now - self._last_rx:.2f} s (last state {self.state_name()}"
                f"{'' if self.tick is None else f' at tick {self.tick}'}): the link is lost; "
                f"the board stops and holds the pose on its own")

    def state_name(self) -> str:
        """The board's last reported state, by name."""
        return "unknown" if self.state is None else code_name(State, self.state)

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
        self.transport.reset(b.queue_depth)
        self._last_rx = self.clock()
        return b

    # -- message handling ---------------------------------------------------------------

    def _handle(self, msg: Message) -> None:
        if self.on_message is not None:
            self.on_message(msg)
        if isinstance(msg, Banner):
            if msg.session == 0:
                self.boot_banners.append(msg)
            self._on_banner(msg)
        elif isinstance(msg, Ack):
            self.state = msg.state
            self._on_events(self.transport.receive(msg, self.clock()))
        elif isinstance(msg, Nak):
            self._on_events(self.transport.receive(msg, self.clock()))
        elif isinstance(msg, BoardHeartbeat):
            if self._in_session() and self.banner and msg.boot_id != self.banner.boot_id:
                self._reset_detected(f"a HEARTBEAT with boot id {msg.boot_id}",
                                     self._boot_cause_since_open())
            self.state, self.tick = msg.state, msg.tick
            self.reports += 1
        elif isinstance(msg, Status):
            self.last_status = msg
            self.status_count += 1
            self.reports += 1
            self.state, self.tick, self.fault = msg.state, msg.tick, msg.fault
            self.transport.receive(msg, self.clock())  # credits; a frame shown lost
        elif isinstance(msg, Credits):
            self.state = msg.state
            self.transport.receive(msg, self.clock())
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
                self._joints_epoch[msg.joint_first + k] = self.state_changes
            if self.telemetry is not None:
                row = self.telemetry.add(self.now(), msg, self.state)
                if row is not None and self.on_row is not None:
                    self.on_row(row)

    def _boot_cause_since_open(self) -> int | None:
        """The reset cause of a boot banner read since the session opened, if one was."""
        if self.banner is not None:
            for b in reversed(self.boot_banners):
                if b.boot_id != self.banner.boot_id:
                    return b.reset_cause
        return None

    def _in_session(self) -> bool:
        return self.banner is not None and self.banner.session == self.session

    def _on_banner(self, msg: Banner) -> None:
        if self._in_session():
            assert self.banner is not None
            if msg.boot_id != self.banner.boot_id:
                self._reset_detected(f"a new BANNER with boot id {msg.boot_id}",
                                     msg.reset_cause)
            if msg.session in self._sessions:
                return  # a late answer to an earlier HELLO of this host
            raise LinkError(f"another host opened a session with the board on "
                            f"{self.port_name} (session {msg.session}): the move is aborted")
        self.banner = msg
        self.state = msg.state

    def _reset_detected(self, what: str, cause: int | None) -> None:
        """Raise :class:`BoardResetError`, with the cause the new boot's banner gives
        (``cause``: its ``reset_cause`` flags; None: the banner was not seen)."""
        old = self.banner.boot_id if self.banner else "?"
        if cause is None:
            why = ("reset cause unknown: its boot banner did not arrive; check its power, "
                   "and whether another program opened the port")
        else:
            why = f"reset cause {reset_cause_text(cause)}: {reset_advice(cause)}"
        raise BoardResetError(
            f"the board on {self.port_name} restarted during the session (boot id {old}, "
            f"then {what}; {why}): the move is aborted and nothing is resent to the new "
            f"boot; quadrature joints lost their pose", cause)

    def _on_events(self, events: list[Event]) -> None:
        for ev in events:
            if isinstance(ev, Acked):
                if self.on_acked is not None:
                    self.on_acked(ev.entry)
            elif isinstance(ev, Refused):
                raise MoveRefusedError(self._refusal(ev), ev.status)
            elif isinstance(ev, NoSession):
                self._reset_detected("NAK(NO_SESSION): it no longer knows this session",
                                     self._boot_cause_since_open())
            elif isinstance(ev, GaveUp):
                e = ev.entry
                raise LinkLostError(
                    f"{e.label} (seq {e.n % SEQ_MOD}) was not acknowledged after "
                    f"{ev.retries} retransmissions on {self.port_name} (last board state "
                    f"{self.state_name()}): the link is lost")

    def _refusal(self, ev: Refused) -> str:
        e = ev.entry
        why = code_name(AckStatus, ev.status)
        text = f"the board refused {e.label} (seq {e.n % SEQ_MOD}): {why}"
        if ev.status == AckStatus.NOT_AT_START:
            text += (f"; the board holds {self.held_pose_text()}: plan the move from the pose "
                     f"the board holds")
        elif ev.status == AckStatus.BAD_STATE:
            text += f" in state {code_name(State, ev.state)}"
        elif ev.status == AckStatus.DISCONTINUOUS and ev.state in (State.STOPPING,
                                                                    State.FAULT):
            fault = f" (fault {code_name(FaultCode, self.fault)})" if self.fault else ""
            return (f"{text}: the board had stopped the move before the piece came (state "
                    f"{code_name(State, ev.state)}{fault}), most often an UNDERRUN: the "
                    f"pieces did not arrive in time; it holds the pose with gravity "
                    f"feed-forward")
        elif ev.status in ENVELOPE_WHAT:
            text += (f": the piece {ENVELOPE_WHAT[ev.status]} (the board's motion envelope, "
                     "docs/safety.md)")
        return text

    def held_pose_text(self) -> str:
        """The pose the board holds (its last JOINTS setpoints), in degrees with a model."""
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

    # -- sequenced sending --------------------------------------------------------------

    @property
    def rto(self) -> RtoEstimator:
        """The transport's retransmission timeout."""
        return self.transport.rto

    @property
    def credits(self) -> int:
        """The board's free piece slots as last counted."""
        return self.transport.credits

    @property
    def in_flight(self) -> int:
        return self.transport.in_flight

    def free_slots(self) -> int:
        """Piece slots the host may still open (:meth:`Transport.free_slots`)."""
        return self.transport.free_slots()

    def can_send(self, opens_slot: bool) -> bool:
        """Whether a new sequenced frame (one that opens a piece slot or not) may go now."""
        return self.transport.can_send(opens_slot)

    def send_sequenced(self, msg: Message, label: str = "", opens_slot: bool = False) -> int:
        """Queue ``msg`` for reliable delivery and send it now; its unwrapped sequence number."""
        n = self.transport.queue(msg, label, opens_slot)
        self._write_all(self.transport.transmit(self.clock()))
        return n

    def _write_all(self, frames: list[bytes]) -> None:
        for f in frames:
            self._write(f)

    def acked(self, n: int) -> bool:
        return self.transport.acked(n)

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
        return (f"the board reported fault {code_name(FaultCode, code)}{where}; it holds the pose "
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
        n = self.send_sequenced(ClearFault(int(code)), f"CLEAR_FAULT {code_name(FaultCode, code)}")
        self.wait_acked(n, 2.0)
        self.faults.clear()
        seen = self.status_count
        # The ISR takes the command at its next tick: wait for a STATUS sent after that.
        ok = self.wait_for(lambda: self.status_count > seen + 1 or (
            self.status_count > seen and self.state == State.HOLD and not self.fault), timeout)
        if not ok or self.state != State.HOLD or self.fault:
            raise BoardFaultError(f"the board did not return to HOLD after CLEAR_FAULT "
                                  f"(state {self.state_name()}, fault "
                                  f"{code_name(FaultCode, self.fault)})", code)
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
            if self.transport.in_flight < WINDOW:
                n = self.send_sequenced(Stop(), "STOP")
                self.wait_acked(n, timeout)
        except (LinkError, ProtocolError):
            pass
