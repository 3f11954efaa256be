"""pbd-robot: programming by demonstration for small robot cells.

Stages: vision -> tracker -> demo -> handeye -> kinematics -> trajectory -> dryrun ->
robot / export. Each stage takes and returns plain values. Frames and units are in
docs/frames.md, the files users keep in docs/formats.md.
"""

__version__ = "0.1.0"
