"""The README's main job: ``armloop demo`` runs end to end and writes its report."""

from __future__ import annotations

import pytest

from armloop.host.app.cli import main


@pytest.mark.simavr
def test_demo_writes_report_and_plots(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quiet", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    for heading in ("seed article's figures", "three profiles", "task-space interpolation",
                    "Closed loop", "Loop analysis", "Generated firmware", "Native tier",
                    "On the emulated Arduino Uno"):
        assert heading in report, heading
    assert "**FAIL**" not in report and "**PROBLEM**" not in report
    for png in ("move_trapezoid.png", "move_quintic.png", "move_scurve.png",
                "paths_joint_vs_task.png", "closed_loop_step.png", "closed_loop_full_stack.png",
                "bode.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG", png
        assert f"({png})" in report, png
    assert (out / "firmware" / "armloop.hex").exists()
    assert "0 counts, 0 duty steps" in report  # the emulated board equals the prediction
    assert "| stack (deepest of the run) |" in report  # within the reserve, or the step fails
    assert "report:" in capsys.readouterr().out
