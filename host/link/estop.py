"""The emergency stop: ``ESTOP`` to a board, and the board's report that it took it.

:func:`emergency_stop` sends ``ESTOP`` three times the moment the port is open (it is
unsequenced: no session is needed, and a board that is running a move for another host
takes it at once). It then says ``HELLO`` (for the banner, and for a session in which
``CLEAR_FAULT`` can be sent) and sends ``ESTOP`` three times again: an Uno that the open
reset was still in its bootloader the first time. Then it waits for a ``STATUS`` or
``FAULT`` that shows fault ``ESTOP``.

The firmware latches only the first fault. One latched before (most often ``LINK_LOSS``,
which a host's leaving latches and which ``armloop stream`` clears by itself) would hide
the ESTOP's: so once the board holds, that fault is cleared and ``ESTOP`` sent again,
and the board ends with ``ESTOP`` latched, which only an explicit ``--clear-fault``
releases. A limp board (no torque) is left limp: clearing would hold it, with torque.
"""

from __future__ import annotations

from dataclasses import dataclass

from armloop.host.link.errors import LinkError, code_name
from armloop.host.link.messages import (
    ESTOP_REPEAT,
    HANDSHAKE_TIMEOUT_S,
    ClearFault,
    FaultCode,
    State,
)
from armloop.host.link.session import BoardLink

#: How long to wait for the board's report of the ESTOP after the last one sent (s).
CONFIRM_TIMEOUT_S = 2.0
#: STATUS reports after an ESTOP that show the board has taken it (one may predate it).
STATUS_AFTER = 2


class EstopUnconfirmedError(LinkError):
    """ESTOP was sent, but the board did not report fault ESTOP. Exit status 1."""

    exit_code = 1


@dataclass
class EstopReport:
    """What :func:`emergency_stop` did and saw."""

    port: str
    confirmed: bool  # the board reports fault ESTOP latched (or is limp, without torque)
    sent: int  # ESTOP frames sent
    state: str  # the board's last reported state
    fault: str  # its latched fault, by name
    tick: int | None
    boot_id: int | None
    session: bool  # a session was opened (a BANNER answered the HELLO)
    replaced_fault: str | None = None  # a fault latched before, cleared for ESTOP's
    problem: str = ""  # why it is not confirmed, or what was odd

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _fresh_status(link: BoardLink, since: int, timeout: float) -> bool:
    """Poll until :data:`STATUS_AFTER` STATUS reports have come since ``since`` (or the
    board reported fault ESTOP); False on timeout."""
    return link.wait_for(lambda: link.status_count >= since + STATUS_AFTER
                         or (link.status_count > since and link.fault == FaultCode.ESTOP),
                         timeout)


def emergency_stop(link: BoardLink, handshake_timeout: float = HANDSHAKE_TIMEOUT_S,
                   confirm_timeout: float = CONFIRM_TIMEOUT_S) -> EstopReport:
    """Emergency-stop the board on ``link`` (a :class:`BoardLink` on an open port, before
    any handshake) and wait for its report; never raises a link error after the first
    ESTOP went out: the report says what is known."""
    link.estop()
    sent = ESTOP_REPEAT
    rep = EstopReport(link.port_name, False, sent, "unknown", "unknown", None, None, False)
    try:
        link.handshake(handshake_timeout)
        rep.session = True
        rep.boot_id = link.banner.boot_id if link.banner else None
    except LinkError as exc:
        rep.problem = str(exc)
    try:
        link.estop()
        sent += ESTOP_REPEAT
        seen = link.status_count
        took = _fresh_status(link, seen, confirm_timeout)
        code = link.fault
        if (took and rep.session and code not in (FaultCode.NONE, FaultCode.ESTOP)
                and link.state != State.LIMP):
            rep.replaced_fault = code_name(FaultCode, code)
            n = link.send_sequenced(ClearFault(int(code)), f"CLEAR_FAULT {rep.replaced_fault}")
            link.wait_acked(n, confirm_timeout)
            # ESTOP only once the board has taken the CLEAR_FAULT: in the same tick the
            # ESTOP would be taken first, and the CLEAR_FAULT would undo it.
            seen = link.status_count
            link.wait_for(lambda: link.status_count > seen and link.fault == FaultCode.NONE,
                          confirm_timeout)
            link.estop()
            sent += ESTOP_REPEAT
            took = _fresh_status(link, link.status_count, confirm_timeout)
        if took and link.fault == FaultCode.NONE and link.state != State.LIMP:
            link.estop()  # all three lost on the way: once more
            sent += ESTOP_REPEAT
            took = _fresh_status(link, link.status_count, confirm_timeout)
        if not took and not rep.problem:
            rep.problem = (f"no STATUS from the board within {confirm_timeout:g} s of the "
                           f"ESTOP")
    except LinkError as exc:
        rep.problem = str(exc)
    rep.sent = sent
    rep.state, rep.fault, rep.tick = (link.state_name(), code_name(FaultCode, link.fault),
                                      link.tick)
    heard = link.status_count > 0 or bool(link.faults)
    if not heard:
        rep.fault = "unknown"
    rep.confirmed = heard and (link.fault == FaultCode.ESTOP or link.state == State.LIMP)
    return rep
