"""The UR servoJ settings a replay streams with, in one place: :class:`~.ur.URRobot` uses
them and the URScript export (:mod:`pbd_robot.export`) writes them into the program."""

# servoJ defaults. The planned trajectories are already jerk-limited, so servoJ needs
# little smoothing of its own: its commanded position lags the target by about the
# lookahead time and rounds corners (UR's range 0.03..0.2 s; UR's ROS driver uses 0.03 s)
SERVOJ_LOOKAHEAD_S = 0.05
SERVOJ_GAIN = 300.0
