%YAML 1.2
---
format: "pbd-robot.stereo"
version: 1
method: "synthetic-truth"
image_width: 1920
image_height: 1080
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1395., 0., 963.5, 0., 1396.2, 537.79999999999995, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.10199999999999999, 0.050999999999999997,
       0.00040000000000000002, -0.00029999999999999997,
       -0.0080000000000000002 ]
K2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1402., 0., 956.39999999999998, 0., 1401.3, 543.10000000000002,
       0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.096000000000000002, 0.045999999999999999,
       -0.00020000000000000001, 0.00050000000000000001,
       -0.0060000000000000001 ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.92451036399973774, -0.0074631723998105689,
       0.38108383318477734, 0.009657391221222035, 0.99994597067846624,
       -0.0038458443416567382, -0.38103454128447828,
       0.007235798617339714, 0.92453248810763589 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -0.39239033115298966, -0.00232466260250319,
       0.077617162801996875 ]
rms_px: 0.
# TRUE calibration of the synthetic stereo rig (pbd_robot.sim.stereo_rig.default_rig); written by save_stereo. Replace it with your own rig calibration (pbd-robot calibrate stereo).
