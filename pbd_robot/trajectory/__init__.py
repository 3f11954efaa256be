"""From a demonstration to a jerk-limited joint trajectory.

Stages (each a plain function of plain values; :func:`plan` runs them in order):

1. :func:`tcp_poses` — ``T_base_tcp = T_base_cam @ T_cam_tool @ T_tool_tcp`` per sample.
2. :func:`reject_outliers` — poor fit quality, and position/orientation jumps that the
   neighbouring samples do not predict (median over interpolations of sample pairs).
3. :func:`trim_idle` — the still time before the tool starts and after it stops.
4. :func:`smooth_path` — a local cubic fit with Gaussian weights on the actual sample
   times (Savitzky-Golay-like) for positions; the same kind of weights applied in the
   tangent space of SO(3) around each sample for rotations (quaternion components are
   never averaged).
5. The targets. *waypoints*: :func:`find_waypoints` — dwells (tool held within a
   tolerance for a set time) and flagged samples; a dwell's pose is the median position
   and the SO(3) mean rotation of its samples. *continuous*: :func:`collapse_dwells` —
   where the operator held the tool still mid-path the robot stops at the dwell's pose
   and holds; then :func:`decimate` — Douglas-Peucker over position and orientation down
   to the fewest knots within a tolerance (stops kept as knots).
6. IK (``robot.ik_path``) and time parameterisation with ruckig, offline: one
   ``ruckig.Ruckig`` calculation per segment between knots, chained state to state.
   Pass-through velocities and accelerations come from a cubic spline q(t) through the
   knots, timed first by a path-speed profile (forward/backward pass under the joint
   velocity/acceleration and TCP speed limits, :func:`speed_profile`), then stretched
   where the spline itself would exceed a velocity, acceleration or jerk limit
   (:func:`knot_states`); each ruckig segment is at least as long as the spline's, so
   the path is followed, not cut. A joint (PTP) move is ruckig's time-optimal move, or
   where its TCP would be too fast, the straight joint line timed the same way (slowed
   only where the TCP is fast). Samples are taken on the robot's clock
   (t_k = k * period). ``intermediate_positions`` is never used: the community ruckig
   would send those to a web service.
7. Verification: the sampled TCP path (FK of every sample) is compared with the
   reference (the polyline through the smoothed demonstration, or the Cartesian line of
   a linear segment) and the TCP speed with its limit; where either fails, knots are
   added / the path is slowed there and timed again. :func:`check_limits` checks every
   sample by finite differences; a violation is a :class:`PlanError`.

The package: :mod:`.model` (limits, the trajectory value, the limit check),
:mod:`.filtering` (stages 1-4), :mod:`.waypoints` (stage 5), :mod:`.branches` (the arm's
configuration) and :mod:`.timing` (stage 6), :mod:`.deviation` (the path check of stage 7),
:mod:`.planner` (:func:`plan`, stage 7). Its public names are importable from here.
"""

from .model import (DOF, MODES, REL_TOL, SEGMENT_KINDS, JointLimits, Trajectory, Violation, check_limits, finite_differences,
                    trajectory_hash)
from .filtering import FilterSettings, OutlierReport, local_poly_weights, reject_outliers, smooth_path, tcp_poses, trim_idle
from .waypoints import Waypoint, WaypointSettings, collapse_dwells, decimate, find_waypoints
from .timing import Timed, concatenate, knot_states, speed_profile, time_joint_line, time_path, time_ptp
from .planner import PathSettings, PlanRequest, PlanResult, plan

__all__ = ['DOF', 'MODES', 'SEGMENT_KINDS', 'JointLimits', 'Trajectory', 'trajectory_hash', 'Violation',
           'REL_TOL', 'finite_differences', 'check_limits', 'FilterSettings', 'tcp_poses', 'OutlierReport',
           'reject_outliers', 'trim_idle', 'local_poly_weights', 'smooth_path', 'WaypointSettings',
           'Waypoint', 'find_waypoints', 'collapse_dwells', 'decimate', 'Timed', 'speed_profile',
           'knot_states', 'time_path', 'time_ptp', 'time_joint_line', 'concatenate', 'PathSettings', 'PlanRequest',
           'PlanResult', 'plan']
