"""The stack never reaches the piece queue: the deepest stack of the product firmware
streaming moves on simavr (the rig reads SP after every instruction) stays within the
board's ``stack_reserve``, the RAM the queue depth leaves free."""

from __future__ import annotations

import pytest

from armloop.codegen.firmware_build import build_firmware, load_board
from armloop.hil.session import demo_moves, run_session
from armloop.host.model.arm import load_model
from armloop.host.model.resources import example
from tests.support import generated_arm, on_uno_pins


@pytest.mark.simavr
@pytest.mark.parametrize("arm", ["seed", "generated 3-joint"])
def test_streaming_stack_stays_within_the_reserve(arm):
    model = (load_model(example("seed_arm.toml")) if arm == "seed"
             else on_uno_pins(generated_arm(7, 3)))
    board = load_board("uno")
    fw = build_firmware(model, "uno")
    s = run_session(model, demo_moves(model), settle_s=0.5, max_seconds=120)
    # the worst case is a move streaming: every move must have streamed to its end
    assert [m.error for m in s.moves] == [None] * len(s.moves), s.moves
    assert len(s.moves) == 3  # the joint move, back, the task-space tip line
    depth = s.emulated.report.stack_bytes
    assert 0 < depth <= board.stack_reserve, depth
    # the stack's lowest byte stays above the end of .data + .bss (the queue among them)
    assert fw.ram + depth <= board.ram
