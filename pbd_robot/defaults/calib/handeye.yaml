# pbd-robot camera-to-robot calibration of the SYNTHETIC cell (its true T_base_cam, and T_flange_tool: the teaching tool
# as the synthetic cell mounts it on the flange, the robot's default TCP), the default of `--source sim` and `--robot sim`;
# calibrate a real cell with `pbd-robot calibrate handeye` or `pbd-robot calibrate touch`, which write this file.
format: pbd-robot.handeye
version: 1
method: synthetic-truth
date: ''
T_base_cam:
- [-0.9809154952112481, 0.0029139046153452298, -0.19441270641180927, 0.6499999999999999]
- [0.11436446820861643, 0.8172786106473845, -0.5647799934396056, 0.5735764363510458]
- [0.15724363155890309, -0.5762353527320008, -0.8020145002404845, 0.9491520442889914]
- [0.0, 0.0, 0.0, 1.0]
T_flange_tool:
- [0.8660254037844387, -0.49999999999999994, 0.0, 0.0]
- [0.49999999999999994, 0.8660254037844387, 0.0, 0.0]
- [0.0, 0.0, 1.0, 0.16]
- [0.0, 0.0, 0.0, 1.0]
samples:
  used: 0
  dropped: 0
  dropped_samples: []
rms: {position_mm: 0.0, rotation_deg: null}
leave_one_out_spread: {position_mm: 0.0, rotation_deg: 0.0, worst: ''}
residuals: []
warnings: ['the synthetic cell''s TRUE camera pose (pbd_robot.sim.operator.SyntheticCell), not a measurement: calibrate your own cell with `pbd-robot calibrate handeye` or `calibrate touch`']
