"""The link's errors, and protocol codes by name for their messages.

Every failure of the link is a :class:`LinkError`, an
:class:`~armloop.host.model.errors.ArmloopError`: the CLI exits non-zero with its message.
"""

from __future__ import annotations

from armloop.host.model.errors import ArmloopError


class LinkError(ArmloopError):
    """The link to the board failed: port, protocol or board trouble."""


class LinkLostError(LinkError):
    """Nothing good came back from the board for too long, or a frame was never ACKed."""


class BoardResetError(LinkError):
    """The board was reset during the session (its boot id changed); ``cause``: the new
    boot's ``reset_cause`` flags, None when its banner was not seen."""

    def __init__(self, message: str, cause: int | None = None) -> None:
        self.cause = cause
        super().__init__(message)


class BoardFaultError(LinkError):
    """The board reported a latched fault (``code``: its ``FaultCode``)."""

    def __init__(self, message: str, code: int = 0) -> None:
        self.code = code
        super().__init__(message)


class MoveRefusedError(LinkError):
    """The board refused a frame of the move (``status``: the ACK's non-zero ``AckStatus``)."""

    def __init__(self, message: str, status: int = 0) -> None:
        self.status = status
        super().__init__(message)


class MoveInterruptedError(LinkError):
    """The user interrupted a move (Ctrl-C): the board was stopped with ``STOP`` and came
    to rest, or (a second Ctrl-C, ``estop``) was sent ``ESTOP``. Exit status 130, as for
    SIGINT."""

    exit_code = 130
    label = "interrupted"

    def __init__(self, message: str, estop: bool = False) -> None:
        self.estop = estop
        super().__init__(message)


def code_name(enum: type, value: int) -> str:
    """``value``'s name in the protocol's ``enum`` (``State``, ``FaultCode``, ...), or
    ``code N`` for a value the enum does not know."""
    try:
        return enum(value).name
    except ValueError:
        return f"code {value}"
