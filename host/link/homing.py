"""Homing from the host: ``HOME`` to the board and its report, and the host's rule that no
move starts while the arm's pose is not the board's.

The board knows which joints are homed (``STATUS.homed``) and refuses START until every
one is (``UNHOMED``). What it cannot know is a reset with the arm away from its rest pose:
a ``rest`` joint (``[joint.homing] method = "rest"``) is homed at every boot by the user's
statement that it powers up at rest. So the host keeps the pose it last saw per port
(:class:`armloop.host.link.resets.BoardMemory`); a board that restarted while the arm was
away from rest has lost its pose, and the host refuses to move it (:class:`PoseLostError`)
until ``armloop home ARM.toml --at-rest`` (the arm put back at rest) or a search.

:func:`home` sends ``HOME`` (action 0: search by each joint's method; 1: the rest joints
are at rest now) and waits for the board to leave HOMING with the joints homed, or for
fault ``HOMING``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from armloop.codegen.homing import ACTION_AT_REST, ACTION_SEARCH, search_speed
from armloop.host.link.errors import BoardFaultError, LinkError, code_name
from armloop.host.link.messages import FaultCode, Home, State
from armloop.host.link.resets import BoardMemory, Restart
from armloop.host.link.session import BoardLink
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

SEARCHES = ("switch", "index", "hard_stop")
#: Time allowed beyond the slowest search's whole travel (s).
HOMING_SLACK_S = 5.0


class PoseLostError(ArmloopError):
    """The board's pose of the arm is not known to be the arm's: home it first."""


class HomingError(LinkError):
    """The board could not home (fault HOMING, a refusal, a timeout)."""


def at_rest_tolerance_deg(model: ArmModel, i: int) -> float:
    """How far (°) joint ``i`` may be from its rest pose and still be at rest: 1.5 counts."""
    return 1.5 * 360.0 / model.joints[i].encoder.counts


def needs_homing(model: ArmModel) -> list[int]:
    """Joints that are unhomed after a boot (quadrature, no ``rest`` statement)."""
    return [i for i, j in enumerate(model.joints)
            if j.encoder.kind == "quadrature" and j.homing.method != "rest"]


def unhomed_text(model: ArmModel, homed: int, model_name: str) -> str | None:
    """The refusal for a board whose ``homed`` bits miss a joint, else None."""
    missing = [i for i in range(model.n) if not homed >> i & 1]
    if not missing:
        return None
    parts = []
    for i in missing:
        j = model.joints[i]
        how = (f"by its {j.homing.method.replace('_', ' ')}" if j.homing.method in SEARCHES
               else "only with a [joint.homing] method in the model")
        parts.append(f"{j.name} (homed {how})")
    cmd = (f"`armloop home {model_name}`" if any(model.joints[i].homing.method in SEARCHES
                                                  for i in missing)
           else "`armloop home` after adding [joint.homing] (docs/safety.md, \"Homing\")")
    return (f"the board does not know the pose of {', '.join(parts)}: it refuses motion "
            f"until the joints are homed; run {cmd}")


def pose_lost_text(model: ArmModel, restart: Restart, model_name: str) -> str | None:
    """Why a restart lost the arm's pose, or None: the rest joints count from their rest
    pose again, and the arm was last seen away from it."""
    pose = restart.previous_pose_deg
    if pose is None or len(pose) != model.n:
        return None
    away = []
    for i, j in enumerate(model.joints):
        if j.encoder.kind != "quadrature" or j.homing.method != "rest":
            continue
        rest = math.degrees(j.homing.position)
        if abs(pose[i] - rest) > at_rest_tolerance_deg(model, i):
            away.append(f"{j.name} at {pose[i]:.2f}° (rest {rest:g}°)")
    if not away:
        return None
    return (f"{restart.message(model, model_name).split(':')[0]}: the board counts the "
            f"joints from their rest pose again, but the arm was last at "
            f"{', '.join(away)}. Put the arm at rest and run `armloop home {model_name} "
            f"--at-rest` before moving it")


def pose_deg(link: BoardLink, model: ArmModel) -> list[float] | None:
    """The measured pose (°) of every joint from the board's last JOINTS, or None."""
    if len(link.last_joints) < model.n:
        return None
    out = []
    for i, j in enumerate(model.joints):
        q8 = link.last_joints[i][0]
        out.append(math.degrees(q8 / 256.0 / (j.encoder.counts / (2 * math.pi))))
    return out


def require_pose_known(link: BoardLink, model: ArmModel, model_name: str, port: str,
                       restart: Restart | None, memory: BoardMemory | None = None) -> None:
    """Raise :class:`PoseLostError` unless the board's pose is the arm's: every joint
    homed (its last STATUS), and no restart while the arm was away from its rest pose (this
    boot marked so now or before, in ``memory``)."""
    memory = memory or BoardMemory()
    st = link.last_status
    if st is not None and (text := unhomed_text(model, st.homed, model_name)):
        raise PoseLostError(text)
    assert link.banner is not None
    boot = link.banner.boot_id
    if memory.pose_lost(port, boot):
        raise PoseLostError(
            f"the board on {port} restarted while the arm was away from its rest pose, and "
            f"has not been homed since: put the arm at rest and run `armloop home "
            f"{model_name} --at-rest` before moving it")
    if restart is not None and (text := pose_lost_text(model, restart, model_name)):
        memory.remember(port, boot, link.tick, link.banner.reset_cause, pose_lost=True)
        raise PoseLostError(text)


@dataclass
class HomeReport:
    """What :func:`home` did."""

    joints: list[str]
    action: str  # "search" or "at-rest"
    homed: int  # the board's homed bits at the end
    state: str
    seconds: float
    pose_deg: list[float] | None = None
    events: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def search_seconds(model: ArmModel, joints: list[int]) -> float:
    """The longest time the searches of ``joints`` may take (s): each one's whole travel
    (the range plus 10°) at its search speed, in turn."""
    total = 0.0
    for i in joints:
        j = model.joints[i]
        span = j.limits.q_max - j.limits.q_min + math.radians(10.0)
        total += span / search_speed(model, i)
    return total


def home(link: BoardLink, model: ArmModel, joints: list[int], at_rest: bool,
         on_progress: Callable[[str], None] | None = None,
         timeout: float | None = None) -> HomeReport:
    """Home ``joints`` (indices) on the board of ``link`` (in HOLD, no fault): a search,
    or (``at_rest``) the statement that the rest joints are at rest now."""
    mask = sum(1 << i for i in joints)
    action = ACTION_AT_REST if at_rest else ACTION_SEARCH
    names = [model.joints[i].name for i in joints]
    t0 = link.now()
    n = link.send_sequenced(Home(mask, action), f"HOME {','.join(names)}")
    link.wait_acked(n, 2.0)
    limit = (2.0 if at_rest else search_seconds(model, joints) + HOMING_SLACK_S
             ) if timeout is None else timeout
    seen = link.status_count
    reported = 0
    events: list[str] = []

    def done() -> bool:
        nonlocal reported
        st = link.last_status
        if st is None or link.status_count <= seen + 1:
            return False
        newly = st.homed & mask & ~reported
        for i in joints:
            if newly >> i & 1:
                reported |= 1 << i
                text = f"{model.joints[i].name} homed"
                events.append(text)
                if on_progress is not None:
                    on_progress(text)
        return link.state != State.HOMING or link.fault != FaultCode.NONE

    if not link.wait_for(done, limit):
        raise HomingError(f"homing {', '.join(names)} did not end within {limit:.1f} s "
                          f"(board state {link.state_name()})")
    st = link.last_status
    assert st is not None
    if link.fault != FaultCode.NONE or link.faults:
        code = link.faults[-1].code if link.faults else link.fault
        extra = ""
        if code == FaultCode.HOMING:
            extra = (": no reference found within the joint's whole travel, or the joint "
                     "stalled before it (an obstacle, or the search torque too low for the "
                     "load: [joint.homing] torque)")
        raise BoardFaultError(link.fault_message(code, extra), code)
    if st.homed & mask != mask:
        missing = [model.joints[i].name for i in joints if not st.homed >> i & 1]
        raise HomingError(f"the board did not home {', '.join(missing)} (state "
                          f"{code_name(State, link.state)})")
    link.wait_for(lambda: len(link.last_joints) >= model.n, 0.5)
    return HomeReport(names, "at-rest" if at_rest else "search", st.homed,
                      code_name(State, link.state), link.now() - t0, pose_deg(link, model),
                      events)


__all__ = ["HomeReport", "HomingError", "PoseLostError", "home", "needs_homing",
           "pose_deg", "pose_lost_text", "require_pose_known", "search_seconds", "unhomed_text"]
