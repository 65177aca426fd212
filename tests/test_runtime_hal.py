"""HAL_DRIVE (firmware/src/avr/hal_drive.h, plain C) on every int16 duty, built with the
host gcc: the direction bit is the sign and the OCR gets |duty| bounded by
ARMLOOP_PWM_TOP, for the byte-test form (TOP 255) and the general one."""

from __future__ import annotations

import subprocess

import pytest

from armloop.codegen.toolchain import FIRMWARE_DIR, require

AVR_PORT = FIRMWARE_DIR / "src" / "avr"

PROGRAM = r"""
#include <stdio.h>
#include "hal_drive.h"

int main(void)
{
    long bad = 0;
    int32_t v;
    for (v = -32768; v <= 32767; v++) {
        uint8_t ocr = 0x5A, port = 0xF0;
        int32_t mag = v < 0 ? -v : v;
        HAL_DRIVE((int16_t)v, ocr, port, 3);
        if (ocr != (mag > ARMLOOP_PWM_TOP ? ARMLOOP_PWM_TOP : mag)
            || port != (v < 0 ? 0xF0 : 0xF8)) {
            if (bad++ < 5) {
                printf("duty %ld: ocr %u port 0x%02x\n", (long)v, ocr, port);
            }
        }
    }
    printf("bad %ld\n", bad);
    return bad != 0;
}
"""


@pytest.mark.native
@pytest.mark.parametrize("top", [255, 200])
def test_hal_drive_bounds_every_duty(tmp_path, top):
    gcc = require("gcc", "install the host C compiler")
    (tmp_path / "armloop_model.h").write_text(
        f"#define ARMLOOP_N_JOINTS 1\n#define ARMLOOP_PWM_TOP {top}\n")
    (tmp_path / "t.c").write_text(PROGRAM)
    exe = tmp_path / "t"
    subprocess.run([gcc, "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{tmp_path}",
                   f"-I{AVR_PORT}", str(tmp_path / "t.c"), "-o", str(exe)],
                   check=True, capture_output=True)
    r = subprocess.run([str(exe)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout
