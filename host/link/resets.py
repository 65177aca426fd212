"""Board resets: the reset cause by name, and whether a board restarted since the host
last talked to it.

The ``BANNER`` carries the board's ``boot_id`` (new at every reset) and ``reset_cause``
(the MCU's reset flags at boot: power-on, external, brown-out, watchdog). A restart loses
what the board knew: a quadrature encoder counts from 0 again at boot, so those joints
no longer know their pose. :class:`BoardMemory` keeps, per port, the boot id and the last
tick the host saw, in a small JSON file under the cache folder
(``armloop.host.model.resources.cache_dir() / "boards.json"``, or ``$ARMLOOP_BOARD_STATE``);
:meth:`BoardMemory.check` compares the next session's banner with it, and a boot banner
that arrives after the host opened the port says the board restarted just then (an Uno
resets when a port opens, through DTR).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from armloop.host.link.messages import Banner
from armloop.host.model.resources import cache_dir

if TYPE_CHECKING:
    from armloop.host.model.arm import ArmModel

#: Environment variable naming the state file instead of the cache folder's.
STATE_ENV = "ARMLOOP_BOARD_STATE"

#: The reset flags of the BANNER's ``reset_cause`` (the AVR's MCUSR bits), by bit.
RESET_CAUSES = (
    (0x01, "power-on", "it was powered up, or lost power: check its supply and cable"),
    (0x02, "external reset",
     "its RESET pin was pulled low: the reset button, or a program opening the port (the "
     "Uno's DTR auto-reset)"),
    (0x04, "brown-out", "its supply dipped below the brown-out level: check the power supply "
     "and what the motors draw from it"),
    (0x08, "watchdog", "its watchdog reset it: the firmware's main loop hung"),
)


def reset_cause_names(bits: int) -> list[str]:
    """The causes set in ``bits`` (``["external reset"]``); unknown bits by value."""
    names = [name for bit, name, _ in RESET_CAUSES if bits & bit]
    rest = bits & ~sum(bit for bit, _, _ in RESET_CAUSES)
    if rest:
        names.append(f"flags 0x{rest:02x}")
    return names


def reset_cause_text(bits: int) -> str:
    """``"external reset"``, ``"power-on and brown-out"``, or ``"unknown"`` (no flag set:
    Optiboot clears the flags before it starts the firmware)."""
    names = reset_cause_names(bits)
    return " and ".join(names) if names else "unknown: no reset flag, the bootloader clears them"


def reset_advice(bits: int) -> str:
    """What each cause in ``bits`` means, in a sentence or two."""
    parts = [why for bit, _, why in RESET_CAUSES if bits & bit]
    return "; ".join(parts) if parts else "the board did not say why"


def state_file() -> Path:
    """Where the boards' last boot ids and ticks are kept."""
    explicit = os.environ.get(STATE_ENV)
    return Path(explicit) if explicit else cache_dir() / "boards.json"


def port_key(port: str) -> str:
    """The state file's key of ``port``: its real path (a symlink names the same board)."""
    return os.path.realpath(port)


@dataclass
class Restart:
    """A board that restarted since the host last talked to it on ``port``.

    ``just_now``: its boot banner arrived after this host opened the port (the open reset
    it, or it was reset meanwhile); ``previous_*``: what the host saw last time, if any.
    """

    port: str
    boot_id: int
    reset_cause: int
    just_now: bool
    previous_boot_id: int | None = None
    previous_tick: int | None = None
    previous_time: float | None = None
    previous_pose_deg: list[float] | None = None  # the measured pose the host last saw

    @property
    def cause(self) -> str:
        return reset_cause_text(self.reset_cause)

    def message(self, model: ArmModel | None = None, model_name: str = "ARM.toml") -> str:
        """The plain warning: which joints lost their pose, and what to do."""
        head = f"the board restarted (reset cause {self.cause}"
        if self.previous_boot_id is not None and self.previous_boot_id != self.boot_id:
            head += f"; boot id {self.previous_boot_id}, now {self.boot_id}"
        head += ")"
        if self.just_now:
            head += " when this host opened " + self.port
        elif self.previous_boot_id is not None:
            head += f" since this host last talked to it on {self.port}"
        if model is None:
            text = (f"{head}: quadrature joints lost their pose; home the arm (`armloop home "
                    f"{model_name}`) before moving")
        else:
            quad = [j for j in model.joints if j.encoder.kind == "quadrature"]
            if not quad:
                return (f"{head}: its joints are read by potentiometers, which keep their "
                        f"pose through a reset")
            rest = [j.name for j in quad if j.homing.method == "rest"]
            other = [j.name for j in quad if j.homing.method != "rest"]
            parts = []
            if other:
                parts.append(f"quadrature joints ({', '.join(other)}) lost their pose; home "
                             f"them (`armloop home {model_name}`) before moving")
            if rest:
                parts.append(f"quadrature joints ({', '.join(rest)}) count from their rest "
                             f"pose again, right only if the arm is at rest: else put it "
                             f"there and run `armloop home {model_name} --at-rest`")
            text = f"{head}: " + "; ".join(parts)
        if self.just_now and (self.reset_cause & 0x02 or not self.reset_cause):
            text += ("; to keep the board running between commands, open the port with "
                     "--no-reset (docs/serial-port.md)")
        return text

    def as_dict(self, model: ArmModel | None = None,
                model_name: str = "ARM.toml") -> dict[str, Any]:
        d = asdict(self)
        d.update(reset_causes=reset_cause_names(self.reset_cause),
                 message=self.message(model, model_name))
        return d


class BoardMemory:
    """The last boot id and tick seen on each port, kept in :func:`state_file`."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else state_file()

    def load(self) -> dict[str, dict[str, Any]]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def get(self, port: str) -> dict[str, Any] | None:
        rec = self.load().get(port_key(port))
        return rec if isinstance(rec, dict) else None

    def remember(self, port: str, boot_id: int, tick: int | None,
                 reset_cause: int | None = None, pose_deg: list[float] | None = None,
                 pose_lost: bool | None = None) -> None:
        """Record what the host last saw of the board on ``port`` (atomically; a state file
        that cannot be written only loses the memory, never the session). ``pose_deg``:
        the arm's measured pose (None: keep the one remembered for the same boot);
        ``pose_lost``: the board's pose is not the arm's until it is homed (None: keep)."""
        data = self.load()
        old = data.get(port_key(port))
        old = old if isinstance(old, dict) and old.get("boot_id") == boot_id else {}
        data[port_key(port)] = {
            "boot_id": boot_id, "tick": tick, "reset_cause": reset_cause, "time": time.time(),
            "pose_deg": pose_deg if pose_deg is not None else old.get("pose_deg"),
            "pose_lost": bool(pose_lost if pose_lost is not None else old.get("pose_lost"))}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".boards-", suffix=".json")
            with os.fdopen(fd, "w") as f:
                json.dump(data, f, indent=1, sort_keys=True)
            os.replace(tmp, self.path)
        except OSError:
            pass

    def check(self, port: str, banner: Banner, boot_banner_seen: bool) -> Restart | None:
        """Whether the board behind ``banner`` restarted since the last session on ``port``
        (another boot id than remembered), or just now (``boot_banner_seen``: its boot
        banner arrived after the port was opened). None when neither is known."""
        rec = self.get(port)
        prev_boot = rec.get("boot_id") if rec else None
        changed = isinstance(prev_boot, int) and prev_boot != banner.boot_id
        if not (changed or boot_banner_seen):
            return None
        pose = rec.get("pose_deg") if rec else None
        return Restart(port, banner.boot_id, banner.reset_cause, boot_banner_seen,
                       prev_boot if isinstance(prev_boot, int) else None,
                       rec.get("tick") if rec else None, rec.get("time") if rec else None,
                       pose if isinstance(pose, list) else None)

    def pose_lost(self, port: str, boot_id: int) -> bool:
        """Whether the host marked the pose of the board on ``port`` (this boot) lost."""
        rec = self.get(port)
        return bool(rec and rec.get("boot_id") == boot_id and rec.get("pose_lost"))
