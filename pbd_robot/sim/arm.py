"""A UR arm in PyBullet, and the cell it stands in (table plane, boxes).

Frames: PyBullet's world frame is the robot ``base`` frame (as RTDE reports TCP poses);
the arm's URDF root link is ``base``. SI units. Joint order is UR's.

Control: :meth:`PyBulletArm.command` sets a joint position target that the following
:meth:`PyBulletArm.step` calls reach by the end of the control period. Inside a period
the target is interpolated linearly from the previous one over the physics substeps and
each substep is *velocity resolved*: the joint motors (PyBullet velocity constraints,
force limited to the URDF joint efforts, speed limited to the robot's joint velocity
limits) are asked for ``(q_interp - q) / h``. With gravity on and the arm's masses from
the URDF, a target the motors can follow is tracked to well below a micrometre; one they
cannot follow (torque or speed) leaves a visible tracking error, as on the real arm.

The cell (:class:`Cell`, file format ``pbd-robot.cell``) is static collision geometry:
a table plane at a height in the base frame (the base link stands on it and is not
checked against it) and boxes. :meth:`PyBulletArm.contacts` and
:meth:`PyBulletArm.closest` use ``p.getClosestPoints`` on the current joint state
(non-adjacent link pairs of the arm, every arm link against the cell).
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import as_array, as_float, check_format, field, load_document
from ..geometry import make_T, matrix_from_rotvec, xyzw_from_matrix
from ..kinematics import home_q

CELL_FORMAT = "pbd-robot.cell"
N_JOINTS = 6
# physics step at most this long [s]; a control period is split into equal substeps
MAX_PHYSICS_STEP_S = 0.002


# --- the cell ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Box:
    """A box obstacle: ``T_base_box`` (4, 4) pose of its centre in the base frame [m],
    ``size_m`` (3,) full edge lengths along its own x, y, z [m]."""
    name: str
    T_base_box: np.ndarray
    size_m: np.ndarray


@dataclass(frozen=True, eq=False)
class ToolShape:
    """The tool on the flange as a collision body, checked against the table and the boxes.

    kind "cylinder": along the line from the flange to the TCP, ``radius_m``, ending
    ``tip_m`` short of the TCP (the working end, which the taught path puts on the work);
    kind "box": ``size_m`` (3,) full edge lengths, centred at ``T_flange_box`` (4, 4) [m];
    kind "none": no tool body."""
    kind: str = "cylinder"
    radius_m: float = 0.02
    tip_m: float = 0.01
    size_m: np.ndarray | None = None
    T_flange_box: np.ndarray | None = None


TOOL = "tool"      # the tool body's name in contacts


@dataclass(frozen=True, eq=False)
class Cell:
    """The robot's surroundings for collision checks.

    table_z_m : height of the table top in the base frame [m] (the plane z = table_z_m,
        free space above); None: no table
    table_ignore : arm links not checked against the table (the base stands on it)
    boxes : box obstacles
    clearance_m : an arm link closer than this to the table or a box is a collision [m]
    self_clearance_m : two non-adjacent arm links closer than this are a collision [m]
    tool : the tool on the flange (:class:`ToolShape`; default a 20 mm radius cylinder
        from the flange to 10 mm short of the TCP)
    name : where the cell came from (file name), for messages
    """
    table_z_m: float | None = 0.0
    table_ignore: tuple[str, ...] = ("base",)
    boxes: tuple[Box, ...] = ()
    clearance_m: float = 0.005
    self_clearance_m: float = 0.0
    tool: ToolShape = ToolShape()
    name: str = "default cell"


def load_cell(path: str | os.PathLike) -> Cell:
    """Read a cell file (YAML or JSON, ``format: pbd-robot.cell``, version 1)::

        table: {height_m: 0.0, ignore_links: [base]}   # or table: null
        clearance_m: 0.005
        self_clearance_m: 0.0
        boxes:
          - {name: fixture, size_m: [0.2, 0.3, 0.1], xyz_m: [0.4, 0.3, 0.05], rotvec_rad: [0, 0, 0]}
    """
    path = Path(path)
    doc = load_document(path, "cell")
    check_format(doc, path, CELL_FORMAT)
    table = doc.get("table", {"height_m": 0.0})
    if table is None:
        table_z, ignore = None, ()
    elif isinstance(table, dict):
        table_z = as_float(field(table, "height_m", path, "table: "), path, "table.height_m")
        ignore = table.get("ignore_links", ["base"])
        if not isinstance(ignore, list) or not all(isinstance(x, str) for x in ignore):
            raise InputError(f"{path}: table.ignore_links must be a list of link names")
        ignore = tuple(ignore)
    else:
        raise InputError(f"{path}: table must be a mapping with height_m (or null for no table)")
    clearance = as_float(doc.get("clearance_m", 0.005), path, "clearance_m")
    self_clearance = as_float(doc.get("self_clearance_m", 0.0), path, "self_clearance_m")
    if clearance < 0 or self_clearance < 0:
        raise InputError(f"{path}: clearance_m and self_clearance_m must not be negative")
    boxes_doc = doc.get("boxes", []) or []
    if not isinstance(boxes_doc, list):
        raise InputError(f"{path}: boxes must be a list")
    boxes = []
    for i, b in enumerate(boxes_doc):
        if not isinstance(b, dict):
            raise InputError(f"{path}: boxes[{i}] must be a mapping with size_m and xyz_m")
        name = str(b.get("name", f"box {i}"))
        size = as_array(field(b, "size_m", path, f"boxes[{i}]: "), (3,), path, f"boxes[{i}].size_m")
        if np.any(size <= 0):
            raise InputError(f"{path}: boxes[{i}].size_m must be positive, got {size.tolist()}")
        xyz = as_array(field(b, "xyz_m", path, f"boxes[{i}]: "), (3,), path, f"boxes[{i}].xyz_m")
        rv = as_array(b.get("rotvec_rad", [0.0, 0.0, 0.0]), (3,), path, f"boxes[{i}].rotvec_rad")
        boxes.append(Box(name, make_T(matrix_from_rotvec(rv), xyz), size))
    tool = _tool_shape(doc.get("tool", {}), path)
    names = [b.name for b in boxes]
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise InputError(f"{path}: box name {dup[0]!r} is used twice")
    if "table" in names or TOOL in names:
        raise InputError(f"{path}: 'table' and '{TOOL}' are reserved names; rename the box")
    return Cell(table_z_m=table_z, table_ignore=ignore, boxes=tuple(boxes), clearance_m=clearance,
                self_clearance_m=self_clearance, tool=tool, name=str(path))


def _tool_shape(doc, path) -> ToolShape:
    """The cell file's ``tool`` section: {shape: cylinder, radius_m, tip_m} (the default),
    {shape: box, size_m, xyz_m, rotvec_rad} in the flange frame, or null (no tool body)."""
    if doc is None:
        return ToolShape(kind="none")
    if not isinstance(doc, dict):
        raise InputError(f"{path}: tool must be a mapping with shape (cylinder or box), or null")
    kind = doc.get("shape", "cylinder")
    if kind == "cylinder":
        r = as_float(doc.get("radius_m", 0.02), path, "tool.radius_m", positive=True)
        tip = as_float(doc.get("tip_m", 0.01), path, "tool.tip_m")
        if tip < 0:
            raise InputError(f"{path}: tool.tip_m must not be negative")
        return ToolShape("cylinder", radius_m=r, tip_m=tip)
    if kind == "box":
        size = as_array(field(doc, "size_m", path, "tool: "), (3,), path, "tool.size_m")
        if np.any(size <= 0):
            raise InputError(f"{path}: tool.size_m must be positive, got {size.tolist()}")
        xyz = as_array(field(doc, "xyz_m", path, "tool: "), (3,), path, "tool.xyz_m")
        rv = as_array(doc.get("rotvec_rad", [0.0, 0.0, 0.0]), (3,), path, "tool.rotvec_rad")
        return ToolShape("box", size_m=size, T_flange_box=make_T(matrix_from_rotvec(rv), xyz))
    raise InputError(f"{path}: tool.shape must be cylinder or box, got {kind!r}")


@dataclass(frozen=True)
class Contact:
    """Two bodies closer than their clearance: arm link ``a``, arm link or cell object ``b``
    ("table" or a box name), signed distance [m] (negative: penetration)."""
    a: str
    b: str
    distance_m: float

    def __str__(self) -> str:
        what = "penetrates" if self.distance_m < 0 else "is"
        return f"{self.a} {what} {abs(self.distance_m) * 1e3:.1f} mm {'into' if self.distance_m < 0 else 'from'} {self.b}"


# --- the arm ------------------------------------------------------------------------------

class PyBulletArm:
    """A UR arm in PyBullet (p.DIRECT, its own physics client id), from robots/<name>.urdf.

    robot : shipped robot name ("ur5e", ...), robot YAML/URDF, or a loaded RobotModel
    period_s : control period [s] (default: the robot's, 0.002 for the e-Series)
    q0 : (6,) initial joints [rad] (default: a home pose, upper arm up)
    cell : the :class:`Cell` (default: a table plane at z = 0 under the base, no boxes)
    T_flange_tcp : (4, 4) TCP offset [m] (default: the robot description's)
    """

    def __init__(self, robot="ur5e", period_s: float | None = None, q0=None, cell: Cell | None = None,
                 T_flange_tcp=None):
        import pybullet as p
        from ..kinematics import RobotModel, load_robot

        model = robot if isinstance(robot, RobotModel) else load_robot(robot)
        if T_flange_tcp is not None:
            model = model.with_tcp(T_flange_tcp)
        self.model = model
        self.period_s = float(model.period_s if period_s is None else period_s)
        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            raise InputError(f"control period must be a positive number of seconds, got {period_s!r}")
        self.substeps = max(1, int(math.ceil(self.period_s / MAX_PHYSICS_STEP_S - 1e-9)))
        self.physics_step_s = self.period_s / self.substeps
        self.cell = cell if cell is not None else Cell()
        self.time_s = 0.0
        self._p = p
        self._cid = p.connect(p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("PyBullet: cannot start a physics client")
        try:
            self._build()
        except BaseException:
            p.disconnect(self._cid)
            raise
        self.reset(home_q(model.limits) if q0 is None else q0)

    # -- construction
    def _build(self) -> None:
        p, cid = self._p, self._cid
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
        p.setTimeStep(self.physics_step_s, physicsClientId=cid)
        self.body = p.loadURDF(str(self.model.urdf_path), useFixedBase=True, physicsClientId=cid)
        n = p.getNumJoints(self.body, physicsClientId=cid)
        info = [p.getJointInfo(self.body, j, physicsClientId=cid) for j in range(n)]
        revolute = [j for j in range(n) if info[j][2] == p.JOINT_REVOLUTE]
        names = tuple(info[j][1].decode() for j in revolute)
        if names != tuple(self.model.joint_names):
            raise InputError(f"{self.model.urdf_path}: PyBullet joints {list(names)} differ from the description's "
                             f"{list(self.model.joint_names)}")
        self._joints = revolute
        self.effort = np.array([info[j][10] for j in revolute], dtype=float)
        if np.any(self.effort <= 0):
            self.effort = np.where(self.effort > 0, self.effort, 1000.0)
        # link index -> name (-1 = root link)
        self.link_names = {-1: p.getBodyInfo(self.body, physicsClientId=cid)[0].decode()}
        for j in range(n):
            self.link_names[j] = info[j][12].decode()
        # links with collision geometry, and the non-adjacent pairs among them
        self._links = [l for l in sorted(self.link_names)
                       if p.getCollisionShapeData(self.body, l, physicsClientId=cid)]
        adjacent = {frozenset(x) for x in self.model.adjacent_links}
        self._self_pairs = [(a, b) for a, b in itertools.combinations(self._links, 2)
                            if frozenset((self.link_names[a], self.link_names[b])) not in adjacent]
        for j in range(n):  # the default motors would fight ours
            p.setJointMotorControl2(self.body, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=cid)
        # cell bodies: name -> body id
        self._cell_bodies: dict[str, int] = {}
        c = self.cell
        if c.table_z_m is not None:
            shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
            self._cell_bodies["table"] = p.createMultiBody(0.0, shape, basePosition=[0.0, 0.0, c.table_z_m],
                                                           physicsClientId=cid)
        for box in c.boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(np.asarray(box.size_m) / 2).tolist(),
                                           physicsClientId=cid)
            T = np.asarray(box.T_base_box, dtype=float)
            self._cell_bodies[box.name] = p.createMultiBody(
                0.0, shape, basePosition=T[:3, 3].tolist(), baseOrientation=xyzw_from_matrix(T[:3, :3]).tolist(),
                physicsClientId=cid)
        self._tool, self._T_flange_toolbody, tool_extent = self._build_tool()
        unknown = [x for x in c.table_ignore if x not in self.link_names.values()]
        if unknown:
            raise InputError(f"{c.name}: table.ignore_links: {unknown[0]!r} is not a link of {self.model.name} "
                             f"(links: {', '.join(self.link_names.values())})")
        self._table_ignore = {l for l, nm in self.link_names.items() if nm in c.table_ignore}
        self.motion_bound_m = self._motion_bounds(tool_extent)
        self._target = np.zeros(N_JOINTS)
        self._prev_target = np.zeros(N_JOINTS)

    def _build_tool(self):
        """(body id or None, T_flange_body (4, 4), extent [m]: farthest tool point from the
        flange origin). The body takes part in no simulated contact (collision mask 0); it
        is placed with the joints for the collision queries."""
        p, cid = self._p, self._cid
        shape = self.cell.tool
        T_tcp = np.asarray(self.model.T_flange_tcp, dtype=float)
        if shape.kind == "cylinder":
            length = float(np.linalg.norm(T_tcp[:3, 3])) - shape.tip_m
            if length <= 1e-3:
                return None, np.eye(4), 0.0
            axis = T_tcp[:3, 3] / np.linalg.norm(T_tcp[:3, 3])
            z = np.array([0.0, 0.0, 1.0])
            v, c = np.cross(z, axis), float(z @ axis)
            R = np.eye(3) if np.linalg.norm(v) < 1e-12 and c > 0 else (
                np.diag([1.0, -1.0, -1.0]) if np.linalg.norm(v) < 1e-12 else
                matrix_from_rotvec(v / np.linalg.norm(v) * math.acos(max(-1.0, min(1.0, c)))))
            T_body = make_T(R, axis * length / 2)
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=shape.radius_m, height=length, physicsClientId=cid)
            extent = math.hypot(length, shape.radius_m)
        elif shape.kind == "box":
            T_body = np.asarray(shape.T_flange_box, dtype=float)
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=(np.asarray(shape.size_m) / 2).tolist(),
                                         physicsClientId=cid)
            extent = float(np.linalg.norm(T_body[:3, 3]) + np.linalg.norm(shape.size_m) / 2)
        else:
            return None, np.eye(4), 0.0
        body = p.createMultiBody(0.0, col, physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, 0, 0, physicsClientId=cid)
        return body, T_body, extent

    def _place_tool(self, q) -> None:
        if self._tool is None:
            return
        T = self.model.fk(np.asarray(q, dtype=float)) @ self._T_flange_toolbody
        self._p.resetBasePositionAndOrientation(self._tool, T[:3, 3].tolist(), xyzw_from_matrix(T[:3, :3]).tolist(),
                                                physicsClientId=self._cid)

    def _motion_bounds(self, tool_extent: float = 0.0) -> np.ndarray:
        """rho (6,) [m]: no point of the links moved by joint j is farther than rho[j] from
        joint j's axis, in any configuration (joint placements added up along the chain
        plus each link's bounding radius; triangle inequality). A joint change dq then moves
        any arm point by at most sum_j |dq_j| rho[j] relative to any link before joint j."""
        p, cid = self._p, self._cid
        pm = self.model.model
        lengths = np.array([float(np.linalg.norm(pm.jointPlacements[i].translation)) for i in range(1, pm.njoints)])
        radius = {}
        for l in self._links:
            if l < 0:
                continue
            lo, hi = p.getAABB(self.body, l, physicsClientId=cid)
            pos = np.asarray(p.getLinkState(self.body, l, computeForwardKinematics=True, physicsClientId=cid)[4])
            corners = np.array(list(itertools.product(*zip(lo, hi))))
            radius[l] = float(np.linalg.norm(corners - pos, axis=1).max())
        rho = np.zeros(N_JOINTS)
        for j in range(N_JOINTS):
            best = 0.0
            for l, r in radius.items():
                # link l is the child of joint l; its frame is joint l's origin
                if l >= j:
                    chain = float(lengths[j + 1:l + 1].sum()) if l < N_JOINTS else float(lengths[j + 1:].sum())
                    best = max(best, chain + r)
            if tool_extent > 0:   # the tool: the chain to the flange, then its extent
                fl = float(np.linalg.norm(self.model.fk(np.zeros(N_JOINTS))[:3, 3]
                                          - self._joint6_origin(np.zeros(N_JOINTS))))
                best = max(best, float(lengths[j + 1:].sum()) + fl + tool_extent)
            rho[j] = best
        return rho

    def _joint6_origin(self, q) -> np.ndarray:
        import pinocchio as pin
        pm = self.model.model
        data = pm.createData()
        pin.forwardKinematics(pm, data, np.asarray(q, dtype=float))
        return np.asarray(data.oMi[pm.njoints - 1].translation)

    # -- context manager
    def __enter__(self) -> "PyBulletArm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self._cid is not None:
            try:
                self._p.disconnect(self._cid)
            except Exception:  # already gone (e.g. the process is exiting)
                pass
            self._cid = None

    @property
    def connected(self) -> bool:
        return self._cid is not None

    # -- state
    def q(self) -> np.ndarray:
        """(6,) measured joint positions [rad]."""
        st = self._p.getJointStates(self.body, self._joints, physicsClientId=self._client())
        return np.array([s[0] for s in st])

    def qd(self) -> np.ndarray:
        """(6,) measured joint velocities [rad/s]."""
        st = self._p.getJointStates(self.body, self._joints, physicsClientId=self._client())
        return np.array([s[1] for s in st])

    def T_base_tcp(self) -> np.ndarray:
        """(4, 4) measured TCP pose in the base frame [m] (FK of q, with the TCP offset)."""
        return self.model.fk_tcp(self.q())

    @property
    def target(self) -> np.ndarray:
        """(6,) the current joint position target [rad]."""
        return self._target.copy()

    # -- control
    def command(self, q_target) -> None:
        """Joint position target (6,) [rad], reached by the end of the following period."""
        self._target = self._joint_vector(q_target, "target")

    def reset(self, q) -> None:
        """Teleport to joints q (6,) [rad], at rest; the target becomes q."""
        q = self._joint_vector(q, "q")
        cid = self._client()
        for j, x in zip(self._joints, q):
            self._p.resetJointState(self.body, j, float(x), 0.0, physicsClientId=cid)
        self._place_tool(q)
        self._target = q.copy()
        self._prev_target = q.copy()

    def set_joints(self, q) -> None:
        """Kinematic placement for collision queries: joints q (6,) [rad], no validation,
        target untouched. Use :meth:`reset` before stepping again."""
        cid = self._cid
        for j, x in zip(self._joints, q):
            self._p.resetJointState(self.body, j, float(x), 0.0, physicsClientId=cid)
        self._place_tool(q)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` control periods with dynamics (see the module docstring)."""
        p, cid, body, joints = self._p, self._client(), self.body, self._joints
        h, S = self.physics_step_s, self.substeps
        vmax = np.asarray(self.model.limits.qd_max)
        forces = self.effort.tolist()
        for _ in range(int(n)):
            a, b = self._prev_target, self._target
            for s in range(1, S + 1):
                goal = a + (b - a) * (s / S)
                q = np.array([st[0] for st in p.getJointStates(body, joints, physicsClientId=cid)])
                v = np.clip((goal - q) / h, -vmax, vmax)
                p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL, targetVelocities=v.tolist(),
                                            forces=forces, physicsClientId=cid)
                p.stepSimulation(physicsClientId=cid)
            self._prev_target = b.copy()
            self.time_s += self.period_s

    def follow(self, Q: np.ndarray) -> np.ndarray:
        """Stream targets Q (M, 6) [rad], one per control period (as ``command`` + ``step``
        each, without the per-call checks); returns the measured joints (M, 6) [rad] at the
        end of every period."""
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != N_JOINTS or not np.all(np.isfinite(Q)):
            raise InputError(f"{self.model.name}: targets must be finite and of shape Mx{N_JOINTS}, got {Q.shape}")
        p, cid, body, joints = self._p, self._client(), self.body, self._joints
        h, S = self.physics_step_s, self.substeps
        vmax = np.asarray(self.model.limits.qd_max)
        forces = self.effort.tolist()
        VEL = p.VELOCITY_CONTROL
        get, setm, stepsim = p.getJointStates, p.setJointMotorControlArray, p.stepSimulation
        out = np.empty_like(Q)
        q = np.array([st[0] for st in get(body, joints, physicsClientId=cid)])
        a = self._prev_target
        for k in range(len(Q)):
            b = Q[k]
            for s in range(1, S + 1):
                goal = b if s == S else a + (b - a) * (s / S)
                v = np.clip((goal - q) / h, -vmax, vmax)
                setm(body, joints, VEL, targetVelocities=v.tolist(), forces=forces, physicsClientId=cid)
                stepsim(physicsClientId=cid)
                q = np.array([st[0] for st in get(body, joints, physicsClientId=cid)])
            out[k] = q
            a = b
        self._target = Q[-1].copy() if len(Q) else self._target
        self._prev_target = self._target.copy()
        self.time_s += len(Q) * self.period_s
        return out

    # -- collisions
    def contacts(self) -> list[Contact]:
        """Self collisions (non-adjacent links closer than the cell's self clearance) and
        collisions with the cell (closer than its clearance) in the current joint state,
        closest first."""
        out = self._distances(0.0)
        return sorted((c for c, slack in out if slack < 0), key=lambda c: c.distance_m)

    def closest(self, within_m: float) -> tuple[float, Contact | None]:
        """(smallest slack [m], its pair): slack = distance - clearance over every checked
        pair, looking ``within_m`` beyond the clearances; (within_m, None) if nothing is
        that close."""
        best, who = within_m, None
        for c, slack in self._distances(within_m):
            if slack < best:
                best, who = slack, c
        return best, who

    def _distances(self, within_m: float) -> list[tuple[Contact, float]]:
        p, cid, body, names = self._p, self._client(), self.body, self.link_names
        c = self.cell
        out = []
        r_self = c.self_clearance_m + within_m
        for a, b in self._self_pairs:
            pts = p.getClosestPoints(body, body, r_self, linkIndexA=a, linkIndexB=b, physicsClientId=cid)
            if pts:
                d = min(x[8] for x in pts)
                out.append((Contact(names[a], names[b], float(d)), float(d) - c.self_clearance_m))
        r_cell = c.clearance_m + within_m
        for obj, ob in self._cell_bodies.items():
            pts = p.getClosestPoints(body, ob, r_cell, physicsClientId=cid)
            best: dict[int, float] = {}
            for x in pts:
                l = x[3]
                if obj == "table" and l in self._table_ignore:
                    continue
                best[l] = min(best.get(l, math.inf), x[8])
            for l, d in best.items():
                out.append((Contact(names[l], obj, float(d)), float(d) - c.clearance_m))
            if self._tool is not None:
                pts = p.getClosestPoints(self._tool, ob, r_cell, physicsClientId=cid)
                if pts:
                    d = min(x[8] for x in pts)
                    out.append((Contact(TOOL, obj, float(d)), float(d) - c.clearance_m))
        return out

    # -- internals
    def _client(self) -> int:
        if self._cid is None:
            raise RuntimeError("PyBulletArm is closed")
        return self._cid

    def _joint_vector(self, q, what: str) -> np.ndarray:
        try:
            arr = np.asarray(q, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"{self.model.name}: joint {what} must be {N_JOINTS} numbers [rad]") from None
        if arr.shape != (N_JOINTS,) or not np.all(np.isfinite(arr)):
            raise InputError(f"{self.model.name}: joint {what} must be {N_JOINTS} finite numbers [rad], "
                             f"got {np.asarray(q).shape}")
        return arr.copy()

    def __repr__(self) -> str:
        return f"PyBulletArm({self.model.name!r}, period_s={self.period_s:g}, cell={self.cell.name!r})"
