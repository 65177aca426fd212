"""The closed loop at the pins: the real firmware on the emulated Uno driving the Python plant.

The rig (``hil/rig``, :class:`armloop.hil.simavr_rig.SimavrRig` in ``--lockstep``) stops the chip
at the end of every control tick and reports what the firmware wrote to its pins (the
signed PWM duty per joint); the host answers with the encoder counts the arm will show
at the next tick, and the chip runs on. :func:`cosimulate` closes that loop through
:class:`PinPlant`, which :mod:`armloop.hil.prediction` drives in exactly the same way, so the
emulated run and the Python prediction see the same plant call for call.

Conventions at the pins (docs/hil.md, "Closing the loop at the pins"):

* Time. Plant time 0 is the chip's reset. Tick k starts at cycle ``c0 + k·P`` (P the
  Timer1 period, exact in CTC mode); the firmware reads its sensors at the start and
  writes the PWM at the end of the tick, ``delay_k`` cycles later (the rig's
  ``period − window``). The drive delivers the previous duty until then (zero before the
  first output). Both instants are rounded to the plant's internal step.
* Duty → torque: the inverse of codegen's torque → duty, the stall model of
  ``[joint.motor]``: τ = duty / 255 · stall torque (without ``[joint.motor]``:
  duty / 255 · ``drive.torque_limit``), then the plant's own saturation and supply.
* Angle → sensor. Quadrature: the HAL counts from 0 at power-up, so the count is taken
  relative to the power-up pose, which sits in the middle of count 0:
  ``floor((q − q_boot)·cpr + 1/2)``. Potentiometer: the raw ADC value
  ``512 + floor(q·1024/2π + 1/2)`` (angle 0 at mid-scale), clamped to 0..1023; the
  firmware reads ``(raw − 512)·2^(bits − 10)`` counts.
* Limit switches (:class:`LimitSwitch`): a digital input (the rig's ``--input``) at its
  active level while the true link angle is at or past its trip angle, sampled at each
  tick start like the counts and sent with them; the first tick reads the power-up level.
  Hard stops (:class:`armloop.host.model.plant.HardStop`) are the plant's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import BoardPin, load_board, resolve_pins
from armloop.codegen.quantize import Formats, quantize
from armloop.hil.simavr_rig import F_CPU, RigOptions, RigReport, SimavrRig, sensors_command
from armloop.hil.wiring import SOUND, Wiring
from armloop.host.model.arm import ArmModel, PinRef
from armloop.host.model.closed_loop import Block, SimResult
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plant import ArmPlant, HardStop, default_nonideal

IO_TIMEOUT = 30.0  # s of wall time to wait for one tick's exchange
# The rig's count minus the firmware's, for a quadrature joint. The rig declares its encoder
# inputs externally driven (plant_pins.c), so the firmware reads the phase the rig drives from
# power-up on, whatever else it writes to the port: 0 (tests/test_cosim.py reads it back).
QUAD_RIG_OFFSET = 0


class CosimError(ArmloopError):
    """The co-simulation could not run (wiring, rig, firmware)."""


# ----------------------------------------------------------------------------- pins


def joint_specs(model: ArmModel, board: str = "uno",
                q_boot: Sequence[float] | None = None) -> list[str]:
    """The rig's ``--joint`` strings (``pwm=OC0B:D5,dir=D7,enc=D2:D4`` or ``...,pot=CH,raw=V``)
    from the model's ``[joint.pins]`` resolved on ``board``: the PWM channel and its pin,
    the ports and bits, the ADC channel all come from the board file
    (``firmware/boards/<board>.toml``); a potentiometer shows the power-up pose ``q_boot``
    (rad). :class:`CosimError` if a joint is not wired."""

    out = []
    raw = power_up_values(model, q_boot)
    for i, (j, w) in enumerate(zip(model.joints, resolve_pins(model, load_board(board)),
                                   strict=True)):
        if w.pwm is None or w.dir is None or (w.analog is None and w.encoder_a is None):
            raise CosimError(f"joint '{j.name}' has no [joint.pins] wiring (pwm, dir and an "
                             "encoder or analog pin): the plant cannot be connected to it")
        spec = f"pwm={w.pwm.pwm}:{w.pwm.port}{w.pwm.bit},dir={w.dir.port}{w.dir.bit}"
        if w.analog is not None:
            spec += f",pot={w.analog.adc},raw={raw[i]}"
        else:
            a, b = w.encoder_a, w.encoder_b
            spec += f",enc={a.port}{a.bit}:{b.port}{b.bit}"
        out.append(spec)
    return out


def duty_torque(formats: Formats, duty: Sequence[int]) -> np.ndarray:
    """Joint torque (N·m) a signed duty (±255) commands: duty / (255 · duty_per_nm)."""
    return np.array([int(d) / (formats.pwm_top * jf.duty_per_nm)
                     for d, jf in zip(duty, formats.joints, strict=True)], dtype=float)


def is_potentiometer(model: ArmModel, i: int) -> bool:
    j = model.joints[i]
    return j.pins is not None and j.pins.analog is not None


def sensor_values(model: ArmModel, formats: Formats, q: Sequence[float],
                  q_boot: Sequence[float]) -> list[int]:
    """What the rig is told for link angles ``q`` (rad): quadrature counts relative to the
    power-up pose ``q_boot``, or raw 10-bit ADC values for potentiometers."""
    out = []
    for i, jf in enumerate(formats.joints):
        if is_potentiometer(model, i):
            raw = 512 + math.floor(q[i] * 1024.0 / (2 * math.pi) + 0.5)
            out.append(min(1023, max(0, raw)))
        else:
            out.append(math.floor((q[i] - q_boot[i]) * jf.counts_per_rad + 0.5))
    return out


def rig_values(model: ArmModel, values: Sequence[int]) -> list[int]:
    """The ``sensors`` arguments that make the firmware read ``values`` (see
    :data:`QUAD_RIG_OFFSET`)."""
    return [int(v) if is_potentiometer(model, i) else int(v) + QUAD_RIG_OFFSET
            for i, v in enumerate(values)]


def power_up_values(model: ArmModel, q_boot: Sequence[float] | None = None) -> list[int]:
    """The sensor values the rig shows until the first exchange: count 0 for an encoder
    (the HAL counts from power-up), the power-up angle's raw ADC value for a potentiometer
    (the rig's ``raw=``)."""
    q = [0.0] * model.n if q_boot is None else list(q_boot)
    return [min(1023, max(0, 512 + math.floor(q[i] * 1024.0 / (2 * math.pi) + 0.5)))
            if is_potentiometer(model, i) else 0 for i in range(model.n)]


def firmware_counts(model: ArmModel, values: Sequence[int]) -> list[int]:
    """The counts the firmware reads from the sensor values (``RT_READ_SENSORS``)."""
    out = []
    for i, v in enumerate(values):
        if is_potentiometer(model, i):
            bits = model.joints[i].encoder.bits
            d = int(v) - 512
            out.append(d << (bits - 10) if bits >= 10 else d >> (10 - bits))
        else:
            out.append(int(v))
    return out


@dataclass(frozen=True)
class LimitSwitch:
    """A limit switch on joint ``joint``'s link, wired to the board's pin ``pin`` (the
    Arduino number printed on the board, 8, or its name, "A2"). It is active while the
    link angle q (rad) is at or past ``angle`` on its ``side``: +1 the upper end of
    travel (q >= angle), -1 the lower end (q <= angle); the pin then reads ``active``
    (0 or 1), else the other level (a switch to ground on a pull-up: ``active=0``)."""

    joint: int
    angle: float
    side: int
    pin: PinRef
    active: int

    def is_active(self, q: float) -> bool:
        return (q - self.angle) * self.side >= 0.0

    def level(self, q: float) -> int:
        """The pin's level at link angle ``q``."""
        return self.active if self.is_active(q) else 1 - self.active


def resolve_switches(model: ArmModel, switches: Sequence[LimitSwitch | tuple],
                     board: str = "uno") -> list[tuple[LimitSwitch, BoardPin]]:
    """Each switch with its pin on ``board`` (``firmware/boards``); :class:`CosimError` for
    a malformed switch, a pin the board lacks, one not on a digital port the rig drives
    (B, C, D), one the UART or a joint uses, or two switches on one pin."""
    if not switches:
        return []
    b = load_board(board)
    taken: dict[int, str] = {}
    for j, w in zip(model.joints, resolve_pins(model, b), strict=True):
        for role in ("encoder_a", "encoder_b", "analog", "pwm", "dir"):
            p = getattr(w, role)
            if p is not None:
                taken[p.number] = f"joint '{j.name}' pins.{role}"
    out = []
    for s in switches:
        try:
            sw = s if isinstance(s, LimitSwitch) else LimitSwitch(*s)
        except TypeError:
            raise CosimError(f"limit switch {s!r}: expected (joint, angle_rad, side, pin, "
                             "active_level)") from None
        if not (isinstance(sw.joint, int) and 0 <= sw.joint < model.n):
            raise CosimError(f"limit switch {s!r}: joint must be 0..{model.n - 1}")
        if sw.side not in (1, -1) or sw.active not in (0, 1) or not math.isfinite(sw.angle):
            raise CosimError(f"limit switch {s!r}: side must be +1 (active for q >= angle) "
                             "or -1 (q <= angle), the active level 0 or 1, the angle finite")
        what = f"limit switch of joint '{model.joints[sw.joint].name}'"
        try:
            p = b.pin(sw.pin, what)
        except ArmloopError as exc:
            raise CosimError(str(exc)) from None
        if p.use:
            raise CosimError(f"{what}: {p.label} is the {b.name}'s {p.use}; choose another pin")
        if p.port not in ("B", "C", "D"):
            raise CosimError(f"{what}: {p.label} is not a digital input the rig can drive "
                             "(ports B, C and D)")
        if p.number in taken:
            raise CosimError(f"{what}: {p.label} is already {taken[p.number]}")
        taken[p.number] = what
        out.append((LimitSwitch(sw.joint, float(sw.angle), int(sw.side), sw.pin,
                                int(sw.active)), p))
    return out


# ----------------------------------------------------------------------------- the plant side


def cosim_nonideal(model: ArmModel) -> frozenset[str]:
    """The plant's default non-idealities at the pins: the model's own, with the drive's
    saturation, without the plant's encoder quantisation (the pins quantise)."""
    return (default_nonideal(model) | {"saturation"}) - {"quantization"}


class PinPlant:
    """The arm as the pins see it: duty in, sensor values out, one control tick at a time.

    ``q0``: the power-up pose (rad); ``block``: links held still (an obstacle) during a time
    window; ``disturbance``: external link torque (N·m), constant or a function of t (s),
    sampled at each tick start; ``wiring``: wiring faults (:class:`armloop.hil.wiring.Wiring`:
    reversed motor leads negate the delivered torque, a dead encoder's reading stays what
    it was at ``dead_at``). :meth:`tick` integrates from the start of tick k to the start of
    tick k + 1 and returns the sensor values there.

    ``switches``: :class:`LimitSwitch` (or ``(joint, angle, side, pin, active)`` tuples)
    on pins of ``board``; :meth:`input_levels` gives their levels at the true link angles
    now (at a tick start after :meth:`tick`, as the sensor values), :attr:`power_up_levels`
    those at the power-up pose, which the firmware's first tick reads. ``hard_stops``:
    :class:`armloop.host.model.plant.HardStop` (or ``(joint, angle, side)``) the links
    cannot pass (the plant's, see :class:`armloop.host.model.plant.ArmPlant`).
    """

    def __init__(self, model: ArmModel, q0: Sequence[float] | None = None,
                 nonideal: Any = None, form: str = "full", step: float | None = None,
                 block: Block | None = None,
                 disturbance: Callable[[float], Any] | Sequence[float] | None = None,
                 wiring: Wiring | None = None, *,
                 switches: Sequence[LimitSwitch | tuple] = (),
                 hard_stops: Sequence[HardStop | tuple] = (), board: str = "uno") -> None:
        self.model = model
        self.formats = quantize(model)
        n = model.n
        self.wiring = (wiring or SOUND).check(n)
        self._sign = self.wiring.torque_sign(n)
        self._dead: list[int] | None = None  # the dead encoders' readings, once dead
        self.q_boot = np.zeros(n) if q0 is None else np.array(q0, dtype=float)
        self.enabled = cosim_nonideal(model) if nonideal is None else nonideal
        dt = model.control.dt
        h = model.plant.step if step is None else float(step)
        self.per_tick = max(1, round(dt / h))
        self.h = dt / self.per_tick
        self.plant = ArmPlant(model, self.enabled, form=form, step=self.h, q0=self.q_boot,
                              stops=hard_stops)
        self.switch_pins = resolve_switches(model, switches, board)
        self.switches = tuple(sw for sw, _ in self.switch_pins)
        self.hard_stops = self.plant.stops
        self.power_up_levels = self.input_levels()
        self.cycles_per_step = self.h * F_CPU
        self.block = block
        self.disturbance = disturbance
        self.k = 0  # the next tick
        self.first_step = 0  # plant step of tick 0's start
        self.applied = np.zeros(n)  # torque the drive delivers now
        self.log: list = [(self.plant.q.tolist(), self.plant.qd.tolist())]
        self.tau_log: list[np.ndarray] = [np.zeros(n)]

    def steps_of(self, cycles: float) -> int:
        """Whole plant steps nearest to ``cycles`` CPU cycles."""
        return int(round(cycles / self.cycles_per_step))

    def _advance(self, tau: np.ndarray, steps: int, t: float) -> None:
        if steps <= 0:
            return
        n = self.model.n
        dist = self.disturbance(t) if callable(self.disturbance) else self.disturbance
        blocked = None
        b = self.block
        if b is not None and b.start <= t < b.end:
            blocked = [i in b.joints for i in range(n)]
        self.plant.advance(tau, steps, dist, blocked, self.log)
        self.tau_log.extend([tau] * steps)

    def power_up(self, first_tick_cycle: float) -> list[int]:
        """Unpowered from reset to the start of tick 0; the sensor values read there."""
        self.first_step = self.steps_of(first_tick_cycle)
        self._advance(np.zeros(self.model.n), self.first_step, 0.0)
        return self.sensors()

    def tick_start(self, k: int) -> float:
        """Plant time (s) of tick k's start."""
        return (self.first_step + k * self.per_tick) * self.h

    def sensors(self) -> list[int]:
        """The sensor values now (at the last plant step integrated)."""
        out = sensor_values(self.model, self.formats, self.plant.q.tolist(), self.q_boot)
        w = self.wiring
        if w.dead_encoder and (len(self.log) - 1) * self.h >= w.dead_at - 1e-12:
            if self._dead is None:
                # the reading at dead_at: the plant step nearest it, from the log
                q = self.log[min(len(self.log) - 1, round(w.dead_at / self.h))][0]
                self._dead = sensor_values(self.model, self.formats, q, self.q_boot)
            for i in w.dead_encoder:
                out[i] = self._dead[i]
        return out

    def input_levels(self) -> dict[int, int]:
        """Arduino pin number -> the level of its limit switch at the true link angles now."""
        q = self.plant.q.tolist()
        return {p.number: sw.level(q[sw.joint]) for sw, p in self.switch_pins}

    def rig_levels(self, levels: dict[int, int]) -> dict[str, int]:
        """``levels`` (pin number -> level) as the rig's ``--input`` pins (port + bit)."""
        return {f"{p.port}{p.bit}": levels[p.number] for _, p in self.switch_pins}

    def tick(self, duty: Sequence[int], delay_steps: int) -> tuple[np.ndarray, list[int]]:
        """Tick k wrote ``duty`` ``delay_steps`` plant steps after its start: integrate to the
        next tick's start; return (the applied torque, the sensor values there)."""
        t = self.tick_start(self.k)
        d = min(self.per_tick, max(0, int(delay_steps)))
        self._advance(self.applied, d, t)
        self.applied = self.plant.applied_torque(self._sign * duty_torque(self.formats, duty))
        self._advance(self.applied, self.per_tick - d, t)
        self.k += 1
        return self.applied, self.sensors()


# ----------------------------------------------------------------------------- results


@dataclass
class CosimResult(SimResult):
    """A closed loop at the pins (emulated or predicted). The :class:`SimResult` arrays and
    metrics, plus per tick k: ``tick_counts`` (the counts the firmware read at its start),
    ``tick_duty`` (the duty it wrote), ``tick_applied`` (N·m delivered after the write),
    ``tick_delay`` (cycles from the tick start to the write), ``tick_inputs`` (Arduino pin
    -> the level of its limit switch the firmware read at each tick start), ``tick_state`` /
    ``tick_setpoint_q8`` when known (the firmware's report or the runtime reference), and
    ``tick_torque`` (the control step's torque, torque Q, after the drive cuts) when the
    runtime reference ran."""

    tick_counts: np.ndarray = field(default=None)  # type: ignore[assignment]
    tick_duty: np.ndarray = field(default=None)  # type: ignore[assignment]
    tick_applied: np.ndarray = field(default=None)  # type: ignore[assignment]
    tick_delay: np.ndarray = field(default=None)  # type: ignore[assignment]
    tick_inputs: dict[int, np.ndarray] = field(default_factory=dict)
    tick_state: list[str] = field(default_factory=list)
    tick_setpoint_q8: np.ndarray | None = None
    tick_torque: np.ndarray | None = None
    first_tick_cycle: int = 0
    report: RigReport | None = None
    wall_seconds: float = 0.0
    status: dict[str, Any] = field(default_factory=dict)

    @property
    def emulated_seconds(self) -> float:
        return float(self.t[-1])

    @property
    def speed(self) -> float:
        """Emulated seconds per wall second."""
        return self.emulated_seconds / self.wall_seconds if self.wall_seconds > 0 else math.inf


def build_result(pp: PinPlant, q_des: Callable[[np.ndarray], np.ndarray] | None,
                 target: Sequence[float] | None, reference_end: float, controller: str,
                 ticks: dict[str, Any]) -> CosimResult:
    """A :class:`CosimResult` from a driven :class:`PinPlant` and its per-tick records."""
    model = pp.model
    n = model.n
    q = np.array([e[0] for e in pp.log])
    qd = np.array([e[1] for e in pp.log])
    t = np.arange(len(pp.log)) * pp.h
    counts = np.asarray(ticks["counts"], dtype=np.int64).reshape(-1, n)
    cpr = np.array([jf.counts_per_rad for jf in pp.formats.joints])
    meas_rad = pp.q_boot + counts / cpr
    tick_t = np.array([pp.tick_start(k) for k in range(len(counts))])
    # the sample in effect at each fine step (before tick 0: tick 0's)
    idx = np.clip(np.searchsorted(tick_t, t, side="right") - 1, 0, max(0, len(counts) - 1))
    q_meas = meas_rad[idx] if len(counts) else np.tile(pp.q_boot, (len(t), 1))
    qdes = (np.tile(pp.q_boot, (len(t), 1)) if q_des is None else np.asarray(q_des(t)))
    tgt = pp.q_boot.copy() if target is None else np.asarray(target, dtype=float)
    duty = np.asarray(ticks["duty"], dtype=np.int64).reshape(-1, n)
    res = np.array([j.encoder.resolution for j in model.joints])
    inputs = ticks.get("inputs", [])[:len(counts)]
    return CosimResult(
        model=model, t=t, q=q, qd=qd, q_meas=q_meas, q_des=qdes, tau=np.array(pp.tau_log),
        tick_t=tick_t, tick_meas=meas_rad, tick_tau=duty_torque_rows(pp.formats, duty),
        q0=pp.q_boot.copy(), target=tgt, reference_end=reference_end,
        enabled=frozenset(pp.enabled), controller=controller, band=res,
        tick_counts=counts, tick_duty=duty,
        tick_applied=np.asarray(ticks["applied"], dtype=float).reshape(-1, n),
        tick_delay=np.asarray(ticks["delay"], dtype=np.int64),
        tick_inputs={p.number: np.array([row[p.number] for row in inputs], dtype=np.int64)
                     for _, p in pp.switch_pins},
        tick_state=list(ticks.get("state", [])),
        tick_setpoint_q8=(None if ticks.get("setpoint_q8") is None
                          else np.asarray(ticks["setpoint_q8"], dtype=np.int64).reshape(-1, n)),
        tick_torque=(None if ticks.get("torque") is None
                     else np.asarray(ticks["torque"], dtype=np.int64).reshape(-1, n)),
        first_tick_cycle=int(ticks.get("first_tick_cycle", 0)),
        report=ticks.get("report"), wall_seconds=float(ticks.get("wall", 0.0)),
        status=dict(ticks.get("status", {})))


def duty_torque_rows(formats: Formats, duty: np.ndarray) -> np.ndarray:
    if duty.size == 0:
        return np.zeros((0, formats.n))
    return np.array([duty_torque(formats, row) for row in duty])


# ----------------------------------------------------------------------------- the loop


class PinLoop:
    """The lockstep exchange with a started rig: at each ``io`` event, the plant's answer.

    :meth:`run` serves ticks until :attr:`limit` ticks are done, the firmware ends the run,
    or :meth:`stop` is called; it may run in a thread of its own while another thread
    talks to the board over its UART (:mod:`armloop.hil.session`); :attr:`limit` may be changed
    meanwhile. The per-tick records (``rec``) feed :func:`build_result`; ``rec["mem"]``
    holds the rig's ``--watch`` bytes of each tick start, ``rec["inputs"]`` the limit
    switches' levels (pin -> level) each tick read, sent to the rig with the counts.
    """

    def __init__(self, model: ArmModel, rig: SimavrRig, pp: PinPlant, limit: int,
                 on_tick: Callable[[int, dict], None] | None = None) -> None:
        self.model = model
        self.rig = rig
        self.pp = pp
        self.limit = limit
        self.on_tick = on_tick
        self.period = round(F_CPU * model.control.dt)
        self.k = 0  # ticks done
        self.ended = False  # the firmware ended the run itself
        self.error: BaseException | None = None
        self._stop = False
        self.rec: dict[str, Any] = {"counts": [], "duty": [], "applied": [], "delay": [],
                                    "mem": [], "inputs": []}

    def stop(self) -> None:
        """End :meth:`run` at the next exchange (the chip stays stopped there)."""
        self._stop = True

    def run(self) -> None:
        """Serve exchanges; errors are kept in :attr:`error` (and raised) so a thread's
        owner sees them."""
        try:
            self._run()
        except BaseException as exc:
            self.error = exc
            raise

    def _run(self) -> None:
        rec, model, pp, rig = self.rec, self.model, self.pp, self.rig
        while self.k < self.limit and not self._stop:
            ev = rig.wait_event(("io", "exit"), IO_TIMEOUT)
            if ev is None:
                raise CosimError(f"the emulated board did not finish tick {self.k} within "
                                 f"{IO_TIMEOUT:.0f} s")
            if ev["event"] == "exit":
                self.ended = True
                return
            k = self.k
            if ev["n"] != k:
                raise CosimError(f"tick exchange {ev['n']} arrived, {k} expected")
            delay = self.period - int(ev["window"])
            if k == 0:
                first = int(ev["cycle"]) - delay
                rec["first_tick_cycle"] = first
                rec["status"] = {"first_read_plant": pp.power_up(first)}
                rec["counts"].append(firmware_counts(model, power_up_values(model, pp.q_boot)))
                rec["inputs"].append(dict(pp.power_up_levels))
            applied, sensors = pp.tick(ev["duty"], pp.steps_of(delay))
            levels = pp.input_levels()
            rec["duty"].append(list(ev["duty"]))
            rec["applied"].append(applied.tolist())
            rec["delay"].append(delay)
            rec["mem"].append(list(ev.get("mem", [])))
            if self.on_tick is not None:
                self.on_tick(k, ev)
            self.k = k + 1
            rec["counts"].append(firmware_counts(model, sensors))
            rec["inputs"].append(levels)
            rig.send(sensors_command(rig_values(model, sensors), pp.rig_levels(levels)))

    def records(self, report: RigReport | None, wall: float) -> dict[str, Any]:
        """The records for :func:`build_result`: one count row per tick done."""
        rec = dict(self.rec)
        rec["counts"] = rec["counts"][:len(rec["duty"])]
        rec["inputs"] = rec["inputs"][:len(rec["duty"])]
        rec["report"] = report
        rec["wall"] = wall
        return rec


def start_rig(model: ArmModel, elf: str | Path | None, pp: PinPlant, *, board: str = "uno",
              uart_log: Path | None = None, watch: Sequence[str] = (),
              flash_file: str | Path | None = None,
              rig_options: dict[str, Any] | None = None) -> SimavrRig:
    """A started rig in ``--lockstep`` with the plant's joints: the application ``elf``, or
    (``elf=None``) the emulated Uno booting the program in ``flash_file`` through Optiboot
    (board mode: the Uno only). The chip is ``board``'s (``uno``: ATmega328P, ``mega``:
    ATmega2560).
    ``watch``: ``ADDR:LEN`` data-space ranges reported at each tick start. The plant's limit
    switches are declared as ``--input`` pins at their power-up levels."""
    extra = dict(rig_options or {})
    inputs = {**pp.rig_levels(pp.power_up_levels), **extra.pop("inputs", {})}
    b = load_board(board)
    pcint = {f"{p.port}{p.bit}": p.pcint for p in b.pins.values() if p.pcint and p.port}
    opts = RigOptions(mcu=b.mcu, joints=joint_specs(model, board, pp.q_boot), pcint=pcint,
                      lockstep=True,
                      hang_periods=50, uart_log=uart_log, watch=tuple(watch), inputs=inputs,
                      **extra)
    try:
        if elf is None:
            rig = SimavrRig(board=True, flash_file=flash_file, options=opts)
        else:
            rig = SimavrRig(elf, options=opts)
        return rig.start()
    except ArmloopError as exc:
        raise CosimError(f"co-simulation: {exc}") from None


def cosimulate(model: ArmModel, elf: str | Path, ticks: int, *, board: str = "uno",
               q0: Sequence[float] | None = None, nonideal: Any = None, form: str = "full",
               step: float | None = None, block: Block | None = None,
               disturbance: Any = None, q_des: Callable[[np.ndarray], np.ndarray] | None = None,
               target: Sequence[float] | None = None, reference_end: float = 0.0,
               uart_log: Path | None = None, on_tick: Callable[[int, dict], None] | None = None,
               rig_options: dict[str, Any] | None = None,
               watch: Sequence[str] = (), wiring: Wiring | None = None,
               switches: Sequence[LimitSwitch | tuple] = (),
               hard_stops: Sequence[HardStop | tuple] = ()) -> CosimResult:
    """Run the firmware ``elf`` on the emulated Uno against the plant for ``ticks`` control
    ticks (or until the firmware ends the run itself, as a probe build does).

    ``q0`` is the arm's pose at power-up (rad); ``wiring``: faults in the cables between
    the board and the arm (:class:`armloop.hil.wiring.Wiring`); ``switches``/``hard_stops``:
    as :class:`PinPlant` (switch pins on ``board``). ``q_des``, ``target`` and
    ``reference_end`` only feed the metrics (the firmware has its own setpoints).
    ``on_tick(k, io)`` is called after each exchange (the ``io`` event). Raises
    :class:`CosimError` when the firmware crashes, hangs or stops answering.
    """
    pp = PinPlant(model, q0, nonideal, form, step, block, disturbance, wiring,
                  switches=switches, hard_stops=hard_stops, board=board)
    wall0 = time.perf_counter()
    rig = start_rig(model, elf, pp, board=board, uart_log=uart_log, watch=watch,
                    rig_options=rig_options)
    loop = PinLoop(model, rig, pp, ticks, on_tick)
    try:
        loop.run()
        report = rig.quit() if rig.running else rig.wait_exit(30.0)
    except CosimError:
        raise
    except ArmloopError as exc:
        raise CosimError(f"co-simulation: {exc}") from None
    finally:
        rig.close()
    if report.status not in ("ok", "done") or not report.ok:
        raise CosimError(f"co-simulation: the firmware {report.describe()}")
    return build_result(pp, q_des, target, reference_end, "firmware (simavr)",
                        loop.records(report, time.perf_counter() - wall0))


__all__ = [
    "CosimError",
    "CosimResult",
    "LimitSwitch",
    "PinLoop",
    "PinPlant",
    "build_result",
    "cosim_nonideal",
    "cosimulate",
    "duty_torque",
    "firmware_counts",
    "joint_specs",
    "power_up_values",
    "resolve_switches",
    "rig_values",
    "sensor_values",
    "start_rig",
]
