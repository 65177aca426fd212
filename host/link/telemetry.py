"""Telemetry recording: the board's ``JOINTS`` reports as rows, written as CSV.

The board sends one or more ``JOINTS`` frames per reported tick (docs/protocol.md);
:class:`TelemetryLog` joins them into one row per tick, in the wire's integers and, with
a model, in SI units. The board session feeds it (``BoardLink(telemetry=...)``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from armloop.host.link.errors import code_name
from armloop.host.link.messages import Joints, State
from armloop.host.model.files import write_text_atomic

if TYPE_CHECKING:
    from armloop.host.model.arm import ArmModel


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
                               "state": "" if state is None else code_name(State, state)}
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

    def tracking(self) -> dict[str, Any] | None:
        """The move's tracking error (desired − measured), per joint in degrees, from the
        rows: the peak over the rows in RUN or STOPPING and the last row's (the pose the
        board came to rest at); ``rows`` how many were moving. None without a model's
        scale or a moving row. Telemetry samples every few ticks: the peak is the largest
        sampled, at most the true one."""
        if not self.counts_per_rad:
            return None
        moving = [r for r in self.rows if r["state"] in ("RUN", "STOPPING")]
        if not moving:
            return None

        def err(r: dict[str, Any], name: str) -> float:
            return math.degrees(r[f"{name}.q_des"] - r[f"{name}.q"])

        return {"peak_deg": [max(abs(err(r, n)) for r in moving) for n in self.joint_names],
                "final_deg": [err(self.rows[-1], n) for n in self.joint_names],
                "rows": len(moving)}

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
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.columns(), lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        for row in self.rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
        return write_text_atomic(path, buf.getvalue())
