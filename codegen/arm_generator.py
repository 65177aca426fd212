"""A generated arm for a board: the model generator's arm (``armloop.host.model.generator``),
its control rate capped by what the board's CPU sustains, its integral gains lowered
until the fixed-point formats hold them (:func:`representable`), wired to the board's pins.

:func:`generated_arm_dict` is what ``armloop generate-arm`` writes: seeded and
deterministic. The board is ``uno``, ``nano`` or ``mega`` (random when not given: one of
the three for up to :data:`MAX_JOINTS_328P` joints, the Mega beyond: the ATmega328P
boards have four PWM pins off Timer1). Pins come from ``firmware/boards/<board>.toml``
(:func:`wire_joints`): quadrature encoders on two pin-change-interrupt pins of one port,
potentiometers on ADC pins, the H-bridge's PWM on a pin of a PWM timer other than the
control timer, direction on a plain digital pin; never a pin that something else owns
(the UART).

:func:`sustained_rate_hz`: the fastest rate at which the product firmware's tick, the
link's nested UART interrupts included, stays within the 40 % target of the period, from
the figures measured on simavr (docs/firmware.md: ``armloop bench --only avr``).
"""

from __future__ import annotations

import copy
import dataclasses
import random
import re

from armloop.codegen.encoder_rate import edge_rate_limit, joint_edge_rates
from armloop.codegen.firmware_build import (
    TICK_SHARE_TARGET,
    Board,
    BoardPin,
    load_board,
    tick_cycles_estimate,
)
from armloop.codegen.quantize import UnrepresentableModel, quantize
from armloop.host.model.arm import ArmModel, Pins, model_from_dict
from armloop.host.model.errors import ArmloopError
from armloop.host.model.generator import GeneratorError, random_arm_dict, redesign_gains

BOARDS = ("uno", "nano", "mega")
#: Joints an ATmega328P board can wire: one PWM pin each on Timer0 and Timer2's four.
MAX_JOINTS_328P = 4


class WiringError(ArmloopError):
    """The board has no pins left for a joint."""


def sustained_rate_hz(board: Board, joints: int) -> float:
    """Hz: the fastest control rate at which ``joints`` joints' tick (its estimate,
    ``armloop.codegen.firmware_build.tick_cycles_estimate``) stays within the 40 % target
    of the period on ``board``."""
    return TICK_SHARE_TARGET * board.f_cpu / tick_cycles_estimate(joints)


def _free(board: Board) -> list[BoardPin]:
    return [p for p in board.pins.values() if p.use is None]


def wire_joints(joints: list[dict], board: Board, rng: random.Random) -> list[dict]:
    """``[joint.pins]`` tables for ``joints`` (arm-description dicts) on ``board``, drawn
    with ``rng``; :class:`WiringError` when a joint finds no pin left."""
    used: set[int] = set()

    def take(candidates: list[BoardPin], what: str, j: int) -> BoardPin:
        left = [p for p in candidates if p.number not in used]
        if not left:
            raise WiringError(f"the {board.name} has no {what} left for joint {j}: "
                              f"wire fewer joints, or use the mega")
        p = rng.choice(left)
        used.add(p.number)
        return p

    free = _free(board)
    pwm = [p for p in free if p.pwm and int(p.pwm[2]) in board.pwm_timers
           and int(p.pwm[2]) != board.control_timer]
    pwm_numbers = {p.number for p in pwm}
    adc = [p for p in free if p.adc is not None]
    out: list[dict] = [{} for _ in joints]
    # the scarce pins first: encoder pairs (one port), then ADC, then PWM, then direction
    for j, jd in enumerate(joints):
        if jd["encoder"]["kind"] != "quadrature":
            continue
        ports: dict[str, list[BoardPin]] = {}
        for p in free:
            if p.pcint and p.port and p.number not in used and p.number not in pwm_numbers:
                ports.setdefault(p.port, []).append(p)
        pairs = [port for port, ps in sorted(ports.items()) if len(ps) >= 2]
        if not pairs:
            raise WiringError(f"the {board.name} has no two pin-change pins of one port "
                              f"left for joint {j}'s encoder: wire fewer quadrature joints, "
                              "or use the mega")
        a, b = rng.sample(ports[rng.choice(pairs)], 2)
        used.update((a.number, b.number))
        out[j].update(encoder_a=_ref(a), encoder_b=_ref(b))
    for j, jd in enumerate(joints):
        if jd["encoder"]["kind"] == "potentiometer":
            out[j]["analog"] = _ref(take(adc, "analog input", j))
    for j in range(len(joints)):
        out[j]["pwm"] = _ref(take(pwm, "PWM pin off the control timer", j))
    digital = [p for p in free if p.port is not None and p.number not in pwm_numbers]
    for j in range(len(joints)):
        out[j]["dir"] = _ref(take(digital, "digital pin", j))
    return out


def _ref(p: BoardPin) -> int | str:
    """A pin as the arm file names it: the number for a digital pin, "A0" for analog."""
    return p.name if p.name.startswith("A") else p.number


_KI = re.compile(r"joint '(\w+)' ki\b")


def representable(data: dict) -> dict:
    """``data`` with each joint's ``ki`` halved (down to 0) while the fixed-point formats
    cannot hold its integral (``armloop.codegen.quantize``: an integral increment on the
    largest position error of a fine encoder overflows int32); other refusals stand."""
    data = copy.deepcopy(data)
    for _ in range(64):
        try:
            quantize(model_from_dict(data, "generated"))
            return data
        except UnrepresentableModel as exc:
            m = _KI.search(str(exc))
            if m is None:
                raise
            g = next(jd["gains"] for jd in data["joint"] if jd["name"] == m.group(1))
            if g["ki"] == 0:
                raise
            g["ki"] = float(f"{g['ki'] / 2:.6g}") if g["ki"] > 1e-6 else 0.0
    raise GeneratorError(f"{data['name']}: no representable integral gain")


def within_encoder_rate(data: dict) -> dict:
    """``data`` with the fastest quadrature encoder one bit coarser at a time while the
    encoders' edges at ``v_max`` exceed what the board's decoder follows
    (:func:`armloop.codegen.encoder_rate.check_encoder_rates`, which ``build`` refuses)."""
    data = copy.deepcopy(data)
    coarser: set[int] = set()
    for _ in range(64):
        model = model_from_dict(data, "generated")
        if sum(joint_edge_rates(model)) <= edge_rate_limit(model):
            # a coarser count changes what the derivative gain may be: designed again
            return (redesign_gains(data, coarser, f"gains-{data['name']}")
                    if coarser else data)
        rates = joint_edge_rates(model)
        k = max(range(model.n), key=lambda i: rates[i])
        data["joint"][k]["encoder"]["bits"] -= 1
        coarser.add(k)
    raise GeneratorError(f"{data['name']}: no encoder resolution within the decoder's rate")


def unwired_arm(seed: int, joints: int | None = None, max_rate_hz: float = 1000.0
                ) -> ArmModel:
    """The model generator's arm for ``seed`` (no pins), representable in fixed point."""
    data = representable(within_encoder_rate(random_arm_dict(seed, joints, max_rate_hz)))
    return model_from_dict(data, f"generated({seed})")


def generated_arm_dict(seed: int, joints: int | None = None,
                       board: str | None = None) -> tuple[dict, str]:
    """A random arm for ``seed`` wired to ``board`` (random when None): the description
    and the board's name."""
    rng = random.Random(f"board-{seed}")
    if joints is None:
        joints = random.Random(seed).randint(1, 6)
    if board is None:
        board = rng.choice(BOARDS) if joints <= MAX_JOINTS_328P else "mega"
    b = load_board(board)
    data = representable(within_encoder_rate(
        random_arm_dict(seed, joints, sustained_rate_hz(b, joints))))
    wired = copy.deepcopy(data)
    for jd, pins in zip(wired["joint"], wire_joints(wired["joint"], b, rng), strict=True):
        jd["pins"] = pins
    wired["name"] = f"generated-{seed}-{board}"
    return wired, board


def generated_arm(seed: int, joints: int | None = None,
                  board: str | None = None) -> tuple[ArmModel, str]:
    """:func:`generated_arm_dict` loaded as a model, and the board's name."""
    data, name = generated_arm_dict(seed, joints, board)
    return model_from_dict(data, f"generated({seed}, {name})"), name


def with_board_pins(model: ArmModel, board: str, seed: int = 0) -> ArmModel:
    """``model`` with every joint wired to ``board``'s pins (drawn with ``seed``)."""
    joints = [{"encoder": {"kind": j.encoder.kind}} for j in model.joints]
    tables = wire_joints(joints, load_board(board), random.Random(f"pins-{seed}"))
    return dataclasses.replace(model, joints=tuple(
        dataclasses.replace(j, pins=Pins(**t)) for j, t in zip(model.joints, tables,
                                                                  strict=True)))
