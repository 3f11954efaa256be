"""Stand-ins for the cameras: the synthetic stereo rig.

:mod:`.stereo_rig` — the default rig's true calibration (``default_rig``), the working
volume, lighting conditions, scenes (tool pose, stray reflections, occluders),
``render_stereo`` and the ground truth (``project_markers``).
:mod:`.chessboard` — ``render_chessboard``, ``random_board_poses`` (for calibration).
:mod:`.random_scenes` — ``random_tool_pose``, ``random_distractors``.
:mod:`.render` — the ray caster underneath: per-pixel rays through the lens model,
analytic spheres / cylinders / planes, supersampled edges, the sensor model.
"""
