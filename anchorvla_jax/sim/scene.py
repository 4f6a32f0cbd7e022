"""The WidowX Bridge scenes as a `mujoco.MjSpec`, written for MJX-JAX (primitive geoms, few contact pairs).

One model holds the robot, the table, the sink and the objects of all four tasks, so that one compiled step
serves a batch that mixes tasks. Each environment uses the two objects of its own task; the objects of
the other tasks are parked out of the camera's view (free bodies at rest on the table behind the robot;
the mocap basket plane and the sink 2 m below the table).

The world frame of the model is the robot base frame (`base_link`): SimplerEnv's world poses are
converted with the per-scene base pose of REFERENCE 3.2 (flat table: base at (0.147, 0.028, 0.870),
yaw 180 deg; sink: base at (0.127, 0.06, 0.85), yaw 180 deg). The table surface is at z = 0 in both
scenes because the robot stands on it.

Geom groups (the renderer's segmentation relies on them): 0 static scenery, 1 robot links,
2 task objects (sources and targets), 3 collision-only surfaces (the sink).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

# ---------------------------------------------------------------------------------------------------
# Physics settings. 5 ms (40 sub-steps per 5 Hz action) with implicit-in-velocity integration is
# stable for the reference gains (arm kp up to 1272 N m/rad, finger kv 200 on 16 g fingers) and,
# with stiffer finger contacts (FINGER_SOLREF / FINGER_SOLIMP), holds every object. At 10 ms the
# fingers sink ~5 mm into the objects and light ones (the 27 g cube) squirt out while carried.
# MJX-JAX needs ~10 Newton iterations here: with 3-4 a released cube on the yellow cube gained
# energy and bounced off (C MuJoCo was fine with 3).
PHYSICS_TIMESTEP = 0.005
CONTROL_DT = 0.2

GROUP_SCENERY, GROUP_ROBOT, GROUP_OBJECT, GROUP_COLLISION = 0, 1, 2, 3
# Objects dropped and settled at reset, as SimplerEnv does (REFERENCE 3.4: it drops them from 0.5 m and settles
# 1-2.5 s): each object starts DROP_HEIGHT above its resting height and the physics runs SETTLE_STEPS steps (0.5 s)
# with the arm holding its initial pose before the first observation. The poses are yaw-only, so a short drop
# settles as a long one does; the success rules read the settled poses.
DROP_HEIGHT = 0.01
SETTLE_STEPS = 100
# Pyramidal cones: elliptic cones with impratio 10 (the Menagerie WidowX's choice) threw light
# grasped objects away at these time steps.
CONE, IMPRATIO = "pyramidal", 1

# ---------------------------------------------------------------------------------------------------
# WidowX 250 6-DOF (wx250s) kinematics, REFERENCE 3.8: joint origins in the parent frame.
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
JOINT_ORIGINS = (
    (0.0, 0.0, 0.072),
    (0.0, 0.0, 0.03865),
    (0.04975, 0.0, 0.25),
    (0.175, 0.0, 0.0),
    (0.075, 0.0, 0.0),
    (0.065, 0.0, 0.0),
)
JOINT_AXES = ("0 0 1", "0 1 0", "0 1 0", "1 0 0", "0 1 0", "1 0 0")
JOINT_LIMITS = (
    (-np.pi, np.pi),
    (-1.88496, 1.98968),
    (-2.14675, 1.60570),
    (-3.14158, 3.14158),
    (-1.74533, 2.14675),
    (-3.14158, 3.14158),
)
FINGER_RANGE = (0.015, 0.037)
# Gripper action -1..+1 maps linearly to this finger target (REFERENCE 3.6); slightly beyond the
# joint range so that a closed gripper keeps squeezing.
FINGER_TARGET_RANGE = (0.014, 0.038)
# gripper_link -> fingers_link (ee_arm 0.043 + gripper_prop 0.0055 - ... along x, wx250s URDF) and
# the TCP `ee_gripper_link` = gripper_link + 0.093575 m in x.
FINGERS_LINK_OFFSET = 0.066
TCP_OFFSET = 0.093575
LINK_MASSES = (0.539, 0.481, 0.431, 0.235, 0.221, 0.085)  # shoulder ... gripper link
GRIPPER_BAR_MASS = 0.073
FINGER_MASS = 0.0162

# Drive gains (REFERENCE 3.6, ManiSkill2 widowx defaults): explicit kp / kv, force limits.
ARM_STIFFNESS = (1169.79, 730.0, 808.46, 1229.13, 1272.28, 1056.33)
ARM_DAMPING = (330.0, 180.0, 152.12, 309.62, 201.05, 269.51)
ARM_FORCE_LIMITS = (200.0, 200.0, 100.0, 100.0, 100.0, 100.0)
GRIPPER_STIFFNESS, GRIPPER_DAMPING, GRIPPER_FORCE_LIMIT = 1000.0, 200.0, 60.0

# Finger pad: a box whose inner face sits FINGER_INNER_INSET inside the finger joint's position, so
# that the gap between the pads is 2 * (q - inset): 3 mm at the closed limit, 47 mm fully open.
FINGER_INNER_INSET = 0.0135
FINGER_PAD_HALF = (0.016, 0.004, 0.011)  # x (along the gripper), y (thickness), z

# Initial joint positions per scene (REFERENCE 3.2).
INIT_QPOS_FLAT = (-0.01840777, 0.0398835, 0.22242722, -0.00460194, 1.36524296, 0.00153398, 0.037, 0.037)
INIT_QPOS_SINK = (-0.2600599, -0.12875618, 0.04461369, -0.00652761, 1.7033415, -0.26983038, 0.037, 0.037)

# Robot base pose in SimplerEnv's world per scene: position and yaw.
BASE_POSE_FLAT = ((0.147, 0.028, 0.870), np.pi)
BASE_POSE_SINK = ((0.127, 0.06, 0.85), np.pi)


def world_to_base_xy(xy_world, scene: str) -> np.ndarray:
    """SimplerEnv world xy -> robot-base xy (the model's world frame)."""
    (bx, by, _), yaw = BASE_POSE_FLAT if scene == "flat" else BASE_POSE_SINK
    dx, dy = np.asarray(xy_world, np.float64)[..., 0] - bx, np.asarray(xy_world, np.float64)[..., 1] - by
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


# ---------------------------------------------------------------------------------------------------
# Objects, REFERENCE 3.3 (full bbox extents, density). All sources are boxes of their bbox: boxes do
# not roll off a plate the way capsules would, and box-box / box-plane are cheap MJX pairs.


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    name: str
    size: tuple  # full extents (m)
    density: float
    rgba: tuple
    # Fraction of the bbox the real mesh fills: mass = density * bbox volume * fill. A solid box
    # of the spoon's bbox would weigh 151 g; the spoon itself is a thin curved shell.
    fill: float = 1.0

    @property
    def mass(self) -> float:
        return self.density * float(np.prod(self.size)) * self.fill


SPOON = ObjectSpec("spoon", (0.140, 0.0346, 0.026), 1200.0, (0.75, 0.75, 0.78, 1))
CARROT = ObjectSpec("carrot", (0.115, 0.032, 0.038), 700.0, (0.95, 0.45, 0.08, 1))
GREEN_CUBE = ObjectSpec("green_cube", (0.03, 0.03, 0.03), 1000.0, (0.1, 0.7, 0.2, 1))
EGGPLANT = ObjectSpec("eggplant", (0.0783, 0.0374, 0.038), 400.0, (0.35, 0.1, 0.45, 1))
TOWEL = ObjectSpec("towel", (0.100, 0.100, 0.010), 330.0, (0.2, 0.35, 0.8, 1))
PLATE = ObjectSpec("plate", (0.110, 0.110, 0.006), 1000.0, (0.92, 0.92, 0.88, 1))
YELLOW_CUBE = ObjectSpec("yellow_cube", (0.03, 0.03, 0.03), 1000.0, (0.95, 0.85, 0.1, 1))
TARGET_PLANE = ObjectSpec("basket", (0.130, 0.080, 0.002), 1e5, (0.95, 0.8, 0.15, 1))

SOURCE_OBJECTS = (SPOON, CARROT, GREEN_CUBE, EGGPLANT)  # indexed by task id
TARGET_OBJECTS = (TOWEL, PLATE, YELLOW_CUBE, TARGET_PLANE)
# Towel, plate and yellow cube are free bodies (dynamic, as in SimplerEnv); the eggplant's target plane is a
# mocap body lying on the sink's basket floor (SimplerEnv's dummy plane weighs 2 kg on that floor and never moves),
# drawn by nothing and colliding with nothing: the sink's basket floor carries the eggplant.
FREE_TARGETS = (True, True, True, False)

# Where unused objects wait: on the table behind the robot, out of the camera's view (free bodies at rest);
# the basket's plane and the sink, mocap bodies, 2 m below the table.
PARKED_SOURCE_XY = tuple((-1.0, -0.45 + 0.3 * i) for i in range(len(SOURCE_OBJECTS)))
PARKED_TARGET_XY = tuple((-1.5, -0.45 + 0.3 * i) for i in range(len(TARGET_OBJECTS)))
PARKED_MOCAP_Z = -2.0

# ---------------------------------------------------------------------------------------------------
# The sink (eggplant scene), from SimplerEnv's `sink__collision.obj` (82 convex parts, bbox 0.269 x 0.393 x 0.115
# in its own frame; placed at world (-0.16, 0.13, 0.88), identity rotation, REFERENCE 3.2). Its top surface over
# the task's region, read from the mesh's convex parts on a 1 cm grid (sink frame, heights above the sink origin):
# the eggplant's basin floor at 0.040 (sink x -0.03..0.10, y -0.015..0.165), the ridge between basin and basket
# (a wall at y -0.047..-0.031 up to 0.100, on a 0.062 shoulder), the basket's floor at 0.046..0.050 (y
# -0.145..-0.056) and the wall beyond it. Here four boxes in the sink frame (centre xyz, half extents), extended
# in x under the rim (not modelled) so that nothing falls off their ends; their tops are the mesh's heights. The
# ridge is one box of the wall's height, its basket-side face where the mesh's wall has it, thickened over the
# basin-side shoulder (3.2 cm in all): a 1.6 cm wall let an eggplant squeezed against it by the closed gripper pass
# through it within one 5 ms step; the 1.4 cm shoulder on the basket side is left to the basket floor.
SINK_POSE = ((-0.16, 0.13, 0.88), 0.0)  # SimplerEnv world position, yaw


def _sink_box(x_range, y_range, top):
    (x0, x1), (y0, y1) = x_range, y_range
    return ((x0 + x1) / 2, (y0 + y1) / 2, top / 2), ((x1 - x0) / 2, (y1 - y0) / 2, top / 2)


SINK_BOXES = {
    "sink_basin_floor": _sink_box((-0.045, 0.14), (-0.015, 0.175), 0.040),
    "sink_ridge": _sink_box((-0.06, 0.14), (-0.047, -0.015), 0.100),
    "sink_basket_floor": _sink_box((-0.045, 0.14), (-0.145, -0.047), 0.048),
    # the basket's far side, rising to the sink's rim (0.060 at y -0.15, 0.097 from y -0.16): an eggplant released
    # off-centre stays in the basket instead of falling off the floor's edge
    "sink_basket_wall": _sink_box((-0.06, 0.14), (-0.185, -0.145), 0.097),
}
def sink_origin_in_base() -> np.ndarray:
    """The sink frame's origin in the robot base frame (the model's world frame)."""
    (x, y, z), _ = SINK_POSE
    (_, _, bz), _ = BASE_POSE_SINK
    return np.concatenate([world_to_base_xy((x, y), "sink"), [z - bz]])


def sink_yaw_in_base() -> float:
    return SINK_POSE[1] - BASE_POSE_SINK[1]


def sink_surface_z(name: str) -> float:
    """Height of a sink box's top in the base frame."""
    return float(sink_origin_in_base()[2] + 2 * SINK_BOXES[name][1][2])


# Contact friction (MuJoCo takes the larger of two geoms' frictions; the finger pads' own settings win by their
# priority). SAPIEN averages the two materials: fingers 2.0, objects 0.5, table 1.0.
FRICTION_FINGER_OBJECT = 1.25
FRICTION_OBJECT_TABLE = 0.75
FRICTION_OBJECT_OBJECT = 0.5

# What collides (MJX computes every candidate pair at every step, whether near or far, so each pair is chosen):
#   table   x arm links below the shoulder, gripper body, finger pads, all objects;
#   sink    x finger pads, eggplant (explicit pairs);
#   pads    x every object but the towel (1 cm of cloth under the spoon), each source x its own target (pairs).
# The shoulder link cannot reach the table; the sink's rim and walls (but the basket's far wall) are not modelled
# (the arm passes over them in every episode); no robot self-collision. MJX-JAX: 156 contact slots (64 before
# issue 17). Bits of contype / conaffinity (a pair collides when (contype1 & conaffinity2) | (contype2 &
# conaffinity1)):
COLLIDE_TABLE, COLLIDE_SINK, COLLIDE_LINK, COLLIDE_PAD, COLLIDE_OBJECT = 1, 2, 4, 8, 16
TABLE_CONAFFINITY = COLLIDE_LINK | COLLIDE_PAD | COLLIDE_OBJECT
COLLIDING_LINKS = ("upper_arm_vis", "upper_forearm_vis", "lower_forearm_vis", "wrist_vis", "gripper_vis")
OBJECTS_WITHOUT_PAD_CONTACT = ("towel",)
# Finger contacts are stiffer than MuJoCo's default impedance (0.9, 0.95): a light finger squeezing
# with ~10 N otherwise sinks millimetres into the object and the grasp creeps.
FINGER_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
FINGER_ARMATURE = 0.05
# Time constant 2 x the 5 ms step (MuJoCo's stiffest stable choice): MJX-JAX's box-box contacts
# otherwise let the pads sink ~4 mm, and the stored energy throws the object when the gripper opens.
FINGER_SOLREF = (0.01, 1.0)

# Camera (REFERENCE 3.7): positions in the base frame, SAPIEN quaternions (wxyz, axes forward / left
# / up).
CAMERA_FLAT = ((0.0, -0.16, 0.36), (0.8992917, -0.09263245, 0.35892478, 0.23209205))
CAMERA_SINK = ((-0.003, -0.21, 0.39), (-0.907313, 0.0782, -0.36434, -0.194741))
CAMERA_FOVY_DEG = 42.10


def sapien_camera_xyaxes(quat_wxyz) -> np.ndarray:
    """MuJoCo camera x and y axes (world) from a SAPIEN camera orientation.

    SAPIEN's camera looks along its +x with +z up; MuJoCo's looks along -z with +y up, so
    (x, y, z)_mujoco = (-y, +z, -x)_sapien.
    """
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(quat_wxyz, np.float64) / np.linalg.norm(quat_wxyz))
    rot = rot.reshape(3, 3)
    return np.concatenate([-rot[:, 1], rot[:, 2]])


FINGER_PAD_NAMES = ("left_finger_pad", "right_finger_pad")
ROBOT_DARK, ROBOT_GREY = (0.12, 0.12, 0.13, 1.0), (0.45, 0.45, 0.48, 1.0)
FINGER_RGBA = (0.2, 0.2, 0.22, 1.0)

_BOX, _CAPSULE, _PLANE = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_PLANE


def _geom(body: mujoco.MjsBody, name: str, geom_type, size, group: int, rgba, *, pos=(0.0, 0.0, 0.0), fromto=None,
          mass=None, contype: int = 0, conaffinity: int = 0, friction: float = 1.0) -> mujoco.MjsGeom:
    """A geom of `body`; with `fromto` (capsules) the pose comes from the segment, else from `pos`."""
    geom = body.add_geom(name=name, type=geom_type, group=group, rgba=list(rgba), contype=contype,
                         conaffinity=conaffinity, friction=[friction, 0.005, 0.0001])
    geom.size[:len(size)] = size
    if fromto is not None:
        geom.fromto = list(fromto)
    else:
        geom.pos = list(pos)
    if mass is not None:
        geom.mass = mass
    return geom


def _add_robot(world: mujoco.MjsBody) -> None:
    """The arm as a kinematic chain of bodies: capsules and boxes (group 1) that carry the links' masses and collide
    as COLLIDING_LINKS says, and the finger pads."""
    # Visual shapes per link in that link's frame, with the masses of REFERENCE 3.8 (the inertia is derived from
    # these shapes): (name, type, size, fromto or None, pos, colour).
    link_visuals = (
        ("shoulder_vis", _CAPSULE, (0.035,), (0, 0, 0, 0, 0, 0.04), None, ROBOT_DARK),
        ("upper_arm_vis", _CAPSULE, (0.025,), (0, 0, 0, 0.04975, 0, 0.25), None, ROBOT_GREY),
        ("upper_forearm_vis", _CAPSULE, (0.022,), (0, 0, 0, 0.175, 0, 0), None, ROBOT_GREY),
        ("lower_forearm_vis", _CAPSULE, (0.02,), (0, 0, 0, 0.075, 0, 0), None, ROBOT_DARK),
        ("wrist_vis", _CAPSULE, (0.02,), (0, 0, 0, 0.065, 0, 0), None, ROBOT_GREY),
        ("gripper_vis", _BOX, (0.03, 0.03, 0.02), None, (0.03, 0, 0), ROBOT_DARK),
    )
    body = world.add_body(name="base_link")
    _geom(body, "base_vis", _BOX, (0.06, 0.06, 0.036), GROUP_ROBOT, ROBOT_DARK, pos=(0, 0, 0.036))
    for i, name in enumerate(ARM_JOINTS):
        body = body.add_body(name=f"{name}_link", pos=list(JOINT_ORIGINS[i]), gravcomp=1.0)
        body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[float(v) for v in JOINT_AXES[i].split()],
                       range=list(JOINT_LIMITS[i]), armature=0.1)
        vis_name, geom_type, size, fromto, pos, rgba = link_visuals[i]
        _geom(body, vis_name, geom_type, size, GROUP_ROBOT, rgba, fromto=fromto, pos=pos or (0, 0, 0),
              mass=LINK_MASSES[i], contype=COLLIDE_LINK if vis_name in COLLIDING_LINKS else 0)
    # Gripper bar, fingers and TCP site, all in the gripper_link frame.
    fingers = body.add_body(name="fingers_link", pos=[FINGERS_LINK_OFFSET, 0, 0], gravcomp=1.0)
    _geom(fingers, "gripper_bar_vis", _BOX, (0.008, 0.045, 0.012), GROUP_ROBOT, ROBOT_DARK, mass=GRIPPER_BAR_MASS)
    fingers.add_site(name="tcp", pos=[TCP_OFFSET - FINGERS_LINK_OFFSET, 0, 0], size=[0.004, 0.005, 0.005])
    pad_x = TCP_OFFSET - FINGERS_LINK_OFFSET - 0.004  # pad centre: just behind the TCP
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = fingers.add_body(name=f"{side}_finger_link", gravcomp=1.0)
        finger.add_joint(name=f"{side}_finger", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0],
                         range=list(FINGER_RANGE), armature=FINGER_ARMATURE)
        pad = _geom(finger, f"{side}_finger_pad", _BOX, FINGER_PAD_HALF, GROUP_ROBOT, FINGER_RGBA,
                    pos=(pad_x, sign * (-FINGER_INNER_INSET + FINGER_PAD_HALF[1]), 0), mass=FINGER_MASS,
                    contype=COLLIDE_PAD, friction=FRICTION_FINGER_OBJECT)
        # The pads' friction and stiffer impedance hold in every contact of theirs (priority over the other geom).
        pad.priority = 1
        pad.solimp, pad.solref = list(FINGER_SOLIMP), list(FINGER_SOLREF)


def _add_objects(world: mujoco.MjsBody) -> None:
    """Sources and free targets as boxes on free joints (parked on the table); the basket's plane (mocap)."""
    for i, spec in enumerate(SOURCE_OBJECTS + TARGET_OBJECTS):
        half = np.asarray(spec.size) / 2
        is_source = i < len(SOURCE_OBJECTS)
        free = is_source or FREE_TARGETS[i - len(SOURCE_OBJECTS)]
        x, y = PARKED_SOURCE_XY[i] if is_source else PARKED_TARGET_XY[i - len(SOURCE_OBJECTS)]
        if free:
            body = world.add_body(name=spec.name, pos=[x, y, half[2]])
            body.add_freejoint(name=f"{spec.name}_joint")
            pad_contact = 0 if spec.name in OBJECTS_WITHOUT_PAD_CONTACT else COLLIDE_PAD
            _geom(body, spec.name, _BOX, half, GROUP_OBJECT, spec.rgba, mass=spec.mass,  # a solid box's inertia
                  contype=COLLIDE_OBJECT, conaffinity=pad_contact, friction=FRICTION_OBJECT_OBJECT)
        else:
            body = world.add_body(name=spec.name, mocap=True, pos=[x, y, PARKED_MOCAP_Z])
            _geom(body, spec.name, _BOX, half, GROUP_OBJECT, spec.rgba)


def _add_sink(world: mujoco.MjsBody) -> None:
    """The sink's colliding surfaces (hidden group 3: SimplerEnv draws the sink from its photo) on a mocap body in
    the sink frame, placed by the eggplant's envs and parked below the table by the others."""
    body = world.add_body(name="sink", mocap=True, pos=[0.0, 0.0, PARKED_MOCAP_Z])
    for name, (centre, half) in SINK_BOXES.items():
        _geom(body, name, _BOX, half, GROUP_COLLISION, (0.8, 0.8, 0.8, 1.0), pos=centre, contype=COLLIDE_SINK,
              conaffinity=COLLIDE_PAD, friction=FRICTION_OBJECT_TABLE)


def _add_pair(spec: mujoco.MjSpec, geom1: str, geom2: str, friction: float, solimp=None, solref=None) -> None:
    pair = spec.add_pair(geomname1=geom1, geomname2=geom2, condim=3, friction=[friction, friction, 0.005, 0.0001,
                                                                                 0.0001])
    if solimp is not None:
        pair.solimp = list(solimp)
    if solref is not None:
        pair.solref = list(solref)


def _add_contacts(spec: mujoco.MjSpec) -> None:
    """The explicit pairs (the rest comes from contype / conaffinity, see COLLIDE_*): each source on its free target,
    the eggplant on the sink's surfaces."""
    for src, tgt, free in zip(SOURCE_OBJECTS, TARGET_OBJECTS, FREE_TARGETS):
        if free:
            _add_pair(spec, tgt.name, src.name, FRICTION_OBJECT_OBJECT)
    for name in SINK_BOXES:
        _add_pair(spec, name, EGGPLANT.name, FRICTION_OBJECT_TABLE)


def _add_actuators(spec: mujoco.MjSpec) -> None:
    limits = [(name, JOINT_LIMITS[i], ARM_STIFFNESS[i], ARM_DAMPING[i], ARM_FORCE_LIMITS[i])
              for i, name in enumerate(ARM_JOINTS)]
    limits += [(finger, FINGER_TARGET_RANGE, GRIPPER_STIFFNESS, GRIPPER_DAMPING, GRIPPER_FORCE_LIMIT)
               for finger in ("left_finger", "right_finger")]
    for name, ctrl_range, kp, kv, force in limits:
        actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                     ctrlrange=list(ctrl_range), forcerange=[-force, force])
        actuator.set_to_position(kp=kp, kv=kv)


def _add_camera(world: mujoco.MjsBody, name: str, camera) -> None:
    pos, quat = camera
    cam = world.add_camera(name=name, mode=mujoco.mjtCamLight.mjCAMLIGHT_FIXED, pos=list(pos), fovy=CAMERA_FOVY_DEG)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = list(sapien_camera_xyaxes(quat))


def build_spec(timestep: float = PHYSICS_TIMESTEP, solver_iterations: int = 10,
               ls_iterations: int = 10) -> mujoco.MjSpec:
    """The whole scene as a `mujoco.MjSpec` (`build_spec().to_xml()` is its MJCF)."""
    spec = mujoco.MjSpec()
    spec.modelname = "widowx_bridge"
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    opt = spec.option
    opt.timestep = timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL if CONE == "pyramidal" else mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = IMPRATIO
    opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = solver_iterations
    opt.ls_iterations = ls_iterations
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    spec.visual.global_.offwidth, spec.visual.global_.offheight = 640, 480
    world = spec.worldbody
    world.add_light(name="key", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 2], dir=[0, 0, -1],
                    diffuse=[0.8, 0.8, 0.8])
    world.add_light(name="fill", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 2], dir=[-1, -0.5, -1],
                    diffuse=[0.3, 0.3, 0.3])
    _geom(world, "table", _PLANE, (0, 0, 0.05), GROUP_SCENERY, (0.55, 0.42, 0.3, 1), contype=COLLIDE_TABLE,
          conaffinity=TABLE_CONAFFINITY, friction=FRICTION_OBJECT_TABLE)
    _add_camera(world, "third_person", CAMERA_FLAT)
    _add_camera(world, "third_person_sink", CAMERA_SINK)
    _add_robot(world)
    _add_objects(world)
    _add_sink(world)
    mimic = spec.add_equality(name="finger_mimic", type=mujoco.mjtEq.mjEQ_JOINT, name1="right_finger",
                              name2="left_finger", objtype=mujoco.mjtObj.mjOBJ_JOINT)
    mimic.data[:5] = [0, 1, 0, 0, 0]  # polycoef: right = left
    _add_contacts(spec)
    _add_actuators(spec)
    return spec


@functools.lru_cache(maxsize=8)
def build_model(timestep: float = PHYSICS_TIMESTEP, solver_iterations: int = 10,
                ls_iterations: int = 10) -> mujoco.MjModel:
    return build_spec(timestep, solver_iterations, ls_iterations).compile()


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Ids in the compiled model that the env, rules and expert need (host-side ints / arrays)."""

    arm_qpos_adr: np.ndarray  # (6,)
    finger_qpos_adr: np.ndarray  # (2,) left, right
    arm_dof_adr: np.ndarray
    source_body: np.ndarray  # (4,) body id per task
    source_qpos_adr: np.ndarray  # (4,) first qpos index of each source freejoint
    source_dof_adr: np.ndarray
    source_geom: np.ndarray  # (4,)
    target_body: np.ndarray  # (4,) body id per task
    target_qpos_adr: np.ndarray  # (4,) first qpos index of each target's freejoint; -1: a mocap body
    target_mocap: np.ndarray  # (4,) mocap id per task; -1: a free body
    target_geom: np.ndarray  # (4,)
    sink_mocap: int
    table_geom: int
    left_pad_geoms: np.ndarray  # the colliders of each finger
    right_pad_geoms: np.ndarray
    robot_geoms: np.ndarray  # all geoms of robot bodies
    tcp_site: int
    gripper_body: int


def scene_index(model: mujoco.MjModel) -> SceneIndex:
    gid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)
    bid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
    jid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
    robot_bodies = [bid("base_link")] + [bid(f"{n}_link") for n in ARM_JOINTS] + [
        bid("fingers_link"), bid("left_finger_link"), bid("right_finger_link")]
    src_bodies = np.array([bid(s.name) for s in SOURCE_OBJECTS])
    src_joints = [jid(f"{s.name}_joint") for s in SOURCE_OBJECTS]
    return SceneIndex(
        arm_qpos_adr=np.array([model.jnt_qposadr[jid(n)] for n in ARM_JOINTS]),
        finger_qpos_adr=np.array([model.jnt_qposadr[jid("left_finger")], model.jnt_qposadr[jid("right_finger")]]),
        arm_dof_adr=np.array([model.jnt_dofadr[jid(n)] for n in ARM_JOINTS]),
        source_body=src_bodies,
        source_qpos_adr=np.array([model.jnt_qposadr[j] for j in src_joints]),
        source_dof_adr=np.array([model.jnt_dofadr[j] for j in src_joints]),
        source_geom=np.array([gid(s.name) for s in SOURCE_OBJECTS]),
        target_body=np.array([bid(t.name) for t in TARGET_OBJECTS]),
        target_qpos_adr=np.array([model.jnt_qposadr[jid(f"{t.name}_joint")] if free else -1
                                  for t, free in zip(TARGET_OBJECTS, FREE_TARGETS)]),
        target_mocap=np.array([model.body_mocapid[bid(t.name)] for t in TARGET_OBJECTS]),
        sink_mocap=int(model.body_mocapid[bid("sink")]),
        target_geom=np.array([gid(t.name) for t in TARGET_OBJECTS]),
        table_geom=gid("table"),
        left_pad_geoms=np.array([gid("left_finger_pad")]),
        right_pad_geoms=np.array([gid("right_finger_pad")]),
        robot_geoms=np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in robot_bodies]),
        tcp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        gripper_body=bid("wrist_rotate_link"),
    )
