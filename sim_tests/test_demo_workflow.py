"""`pbd-robot demo` end to end: exit 0, the report, and the executed path within 1 mm RMS
of the path the scripted operator drew (tracking + calibrations + planning + execution)."""

from __future__ import annotations

import json

from pbd_robot.cli import main


def test_demo_follows_the_drawn_path_within_a_millimetre(tmp_path, capsys):
    out = tmp_path / "demo_out"
    assert main(["demo", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "report:" in printed and str(out / "report.html") in printed
    assert (out / "report.html").stat().st_size > 2000
    for png in ("paths.png", "deviation.png", "joints.png", "speeds.png", "stages.png"):
        assert (out / png).stat().st_size > 5000
    figures = json.loads((out / "figures.json").read_text())["figures"]
    assert figures["fidelity"]["rms_mm"] < 1.0
    assert figures["fidelity"]["max_mm"] < 3.0
    # Holes: the plan stops and holds where the operator dwelt, so the tip reaches every
    # hole (0.21 mm on SimRobot and through the controller stand-in's servoJ)
    assert max(figures["fidelity"]["holes_mm"]) < 1.0
    assert figures["dryrun"]["passed"] and figures["replay"]["completed"]
    # the process: the operator switched the dispenser on and off along the first row; the
    # output took effect on the executed path within 1.5 mm of where the operator switched it
    # (0.32 / 0.46 mm measured through the stand-in; tracking and both calibrations included)
    process = figures["process"]
    assert set(process) == {"process_on digital_out[0]", "process_off digital_out[0]"}
    for row in process.values():
        assert row["executed_vs_operator_mm"] is not None and row["executed_vs_operator_mm"] < 1.5
    assert "Process: where the outputs switched" in (out / "report.html").read_text()
    # it ran where it was asked to: through the controller stand-in and ur_rtde, on time
    rep = figures["replay"]
    assert rep["backend"] == "controller" and rep["on"].startswith("UR controller stand-in (ur://127.0.0."), rep
    assert "replayed on UR controller stand-in" in printed
    assert rep["streamed_s"] <= rep["planned_s"] * 1.005 + 0.05, rep      # (0.05 s: this machine's pauses)


def test_demo_refuses_a_folder_with_someone_elses_files(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(tmp_path)]) == 1
    assert (tmp_path / "notes.txt").read_text() == "mine"
