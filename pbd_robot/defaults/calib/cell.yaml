# pbd-robot cell: what the arm must not touch, in the robot base frame (SI: m, rad).
#
# The table is the plane z = height_m (free space above it). The base link stands on
# it and is not checked against it (ignore_links). Boxes are obstacles: centre xyz_m,
# orientation rotvec_rad (UR rotation vector), full edge lengths size_m.
# An arm link closer than clearance_m to the table or a box is a collision; two
# non-adjacent links closer than self_clearance_m are a self collision.
format: pbd-robot.cell
version: 1
table:
  height_m: 0.0
  ignore_links: [base]
clearance_m: 0.005
self_clearance_m: 0.0
boxes: []
# example:
# boxes:
#   - {name: fixture, size_m: [0.30, 0.20, 0.10], xyz_m: [0.45, -0.30, 0.05], rotvec_rad: [0, 0, 0]}
# Process outputs: a demonstration's events (process_on, ...) switch controller outputs at
# their place on the path. Each event names one output (digital_out 0-7, tool_digital_out
# 0-1, analog_out 0-1 with a value 0..1) and lead_ms, how early to command it (the valve's
# latency). On a stop or fault every output used here goes to its safe state (default off;
# set others under safe, e.g. safe: {digital_out[3]: true}).
process:
  events:
    process_on: {digital_out: 0, value: true, lead_ms: 40}
    process_off: {digital_out: 0, value: false, lead_ms: 20}
