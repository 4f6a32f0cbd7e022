"""SimplerEnv's "visual matching" for the MJX WidowX scenes: the robot and the task's objects, drawn by the
JAX ray caster (`sim.render`) with SimplerEnv's camera, composited over the real photo of the scene.

What SimplerEnv does (ManiSkill2_real2sim `CustomSceneEnv.get_obs`, REFERENCE 3.7): it renders its 640x480
`3rd_view_camera` (fx = fy = 623.588) and replaces every pixel whose segmentation is not a robot link or a
manipulated object by the pixel of a real photo of the scene, robot and objects removed
(`bridge_real_eval_1.png` for the flat table, `bridge_sink.png` for the sink, whose sink and basket always
come from the photo). The policy then resizes that 640x480 frame to its input.

What we do, inside the jitted step:
* draw only what SimplerEnv keeps: the robot and the task's objects (the eggplant alone in the sink scene);
  nothing else is in the ray caster's scene, so a pixel that no ray hits is background;
* render directly at the policy's size (e.g. 224x224) with SimplerEnv's intrinsics scaled to that size
  (fovx 54.33, fovy 42.10 degrees: non-square pixels, `render.make_camera_from_intrinsics`), i.e. each pixel
  is the ray through the centre of its footprint in the 640x480 frame;
* the background is the photo resized once on the host from 640x480 to the frame size with the training
  pipeline's resize (`data.transforms`, PIL box by default), the resize the policy applies to a 640x480
  frame; per step the composite is one select between the rendered pixel and the stored photo pixel.
Robot and objects are drawn as primitives fitted to SimplerEnv's meshes (the link meshes of its
`wx250s.urdf`, the objects' collision meshes), coloured with the mean colour of SimplerEnv's textures
(`assets/README.md` lists each source). docs/deviations.md records what differs from SimplerEnv's frame.

    visual_scene = build_visual_scene(mj_model, width=224, height=224)
    frame = render_frame(visual_scene, geom_xpos, geom_xmat, task)    # one env; vmap for a batch
    frame.rgb, frame.segmentation                                      # composited uint8, MuJoCo geom ids

A drawn primitive moves with one MuJoCo geom of its body (its "anchor"): its pose is that geom's pose
(`geom_xpos`, `geom_xmat`) composed with a fixed offset computed on the host, and its segmentation id is
the anchor's geom id, so `scene_index(...).robot_geoms` and the objects' geom ids keep their meaning.

Occlusion stress (`BridgeEnvConfig.occlusion = "target"`, issue 19): `render_frame(..., hide_target=True)` draws
the frame without the task's target, as if it had been taken away: the towel, plate or yellow cube is left out of
the ray caster's scene (the photo behind it has no objects, so the table shows through), and the sink scene's
basket, which is part of the photo, is painted out of the photo (`photo_without_target`). The env hides it from
its second frame on, so that only the first frame (the anchor) shows where the target is.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from anchorvla_jax.data import transforms
from anchorvla_jax.data.pipeline import PipelineConfig
from anchorvla_jax.sim import render, scene, tasks

ASSET_DIR = pathlib.Path(__file__).resolve().parent / "assets"
# The photo SimplerEnv composites over, per scene (tasks.SCENE_OF_TASK).
SCENE_PHOTOS = {"flat": "bridge_real_eval_1.png", "sink": "bridge_sink.png"}
SCENES = ("flat", "sink")  # index 0 / 1 in the per-scene tables below
SCENE_CAMERAS = {"flat": "third_person", "sink": "third_person_sink"}

# SimplerEnv's 3rd_view_camera (REFERENCE 3.7): 640x480, intrinsics in pixels.
SIMPLER_ENV_IMAGE_SIZE = (640, 480)  # width, height
# fx, fy; the principal point (319.501, 239.545) is the image centre within 0.05 px and is taken as the centre.
SIMPLER_ENV_FOCAL = (623.588, 623.588)

# Colours (sRGB in [0, 1]) sampled from SimplerEnv's textures; assets/README.md says how each was taken.
ROBOT_RGB = (0.214, 0.215, 0.215)  # interbotix_black.png, mean texel (the texture of every WidowX link)
SPOON_RGB = (0.697, 0.756, 0.398)  # bridge_spoon_generated_modified texture, mean texel
CARROT_RGB = (0.632, 0.326, 0.097)  # bridge_carrot_generated_modified texture, mean of the opaque texels
EGGPLANT_RGB = (0.093, 0.057, 0.127)  # eggplant baked texture, sampled over the mesh's UVs (area-weighted)
TOWEL_RGB = (0.605, 0.720, 0.775)  # table_cloth_generated_shorter Image_0.001.jpg, mean texel
PLATE_RGB = (0.814, 0.871, 0.601)  # bridge_plate_objaverse plate_texture.png, mean texel
GREEN_CUBE_RGB = (0.223, 0.383, 0.293)  # baked_green_cube_3cm: the top face's baked (emission) colour
YELLOW_CUBE_RGB = (0.974, 0.932, 0.530)  # baked_yellow_cube_3cm: the top face's baked (emission) colour


# ------------------------------------------------------------------------------------------------------
# Shapes: primitives in a body's frame.
# ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Shape:
    """One drawn primitive: MuJoCo geom type and size convention, pose in the frame of `body`."""

    body: str
    geom_type: int
    size: tuple  # MuJoCo geom_size (3,)
    pos: tuple  # (3,) in the body frame
    rot: tuple  # (9,) body-from-shape rotation, row-major
    rgb: tuple


_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def _rotation_with_z(axis) -> tuple:
    """A rotation whose z column is `axis` (capsules and cylinders lie along their local z)."""
    z = np.asarray(axis, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return tuple(np.stack([x, np.cross(z, x), z], axis=1).reshape(-1))


def box(body, centre, half, rgb) -> Shape:
    return Shape(body, render.GEOM_BOX, tuple(half), tuple(centre), _IDENTITY, tuple(rgb))


def ellipsoid(body, centre, radii, rgb) -> Shape:
    return Shape(body, render.GEOM_ELLIPSOID, tuple(radii), tuple(centre), _IDENTITY, tuple(rgb))


def capsule(body, start, end, radius, rgb) -> Shape:
    start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
    half_length = 0.5 * float(np.linalg.norm(end - start))
    return Shape(body, render.GEOM_CAPSULE, (radius, half_length, 0.0), tuple(0.5 * (start + end)),
                 _rotation_with_z(end - start), tuple(rgb))


def cylinder(body, centre, radius, half_height, rgb, axis=(0.0, 0.0, 1.0)) -> Shape:
    return Shape(body, render.GEOM_CYLINDER, (radius, half_height, 0.0), tuple(centre), _rotation_with_z(axis),
                 tuple(rgb))


def _finger_shapes(body: str, side: float) -> list[Shape]:
    """A WidowX finger (WXSA-250-M-10-Finger: a slider block and a thinner tip plate), in its finger link's
    frame; `side` is +1 for the left finger (its inner face looks to -y), -1 for the right.

    The mesh's inner face sits 11 mm inside the joint value; the physics pads' inner face sits
    scene.FINGER_INNER_INSET (13.5 mm) inside it, and the drawn finger follows the physics so that a grasped
    object is seen between touching fingers (the drawn finger is 2.5 mm nearer the centre than the mesh)."""
    inner = -scene.FINGER_INNER_INSET  # y of the inner face for the left finger
    block = box(body, (0.002, side * (inner + 0.008), 0.0), (0.014, 0.008, 0.0145), ROBOT_RGB)
    tip = box(body, (0.0296, side * (inner + 0.0045), 0.0), (0.0136, 0.0045, 0.0131), ROBOT_RGB)
    return [block, tip]


# The WidowX 250 links (SimplerEnv's wx250s.urdf meshes, its visual origins applied) as boxes,
# in our body frames (= the URDF link frames: scene.JOINT_ORIGINS are the URDF joint origins, all without
# rotation). Fitted to each link mesh's extents, the tubes to their 20 mm cross-section (probed by ray casts:
# their bounding boxes are set by the wider end blocks); docs/deviations.md gives the silhouette agreement.
ROBOT_SHAPES: tuple[Shape, ...] = (
    # WXSA-250-M-1-Base without its rear tail and narrow front, both out of the camera's view
    box("base_link", (-0.011, 0.0, 0.0358), (0.058, 0.0765, 0.0358), ROBOT_RGB),
    # WXSA-250-M-2-Shoulder: the bracket that holds the shoulder servos (its thin round foot left out)
    box("waist_link", (0.0, 0.0, 0.0233), (0.026, 0.051, 0.0263), ROBOT_RGB),
    # WXSA-250-M-3-UA: the square tube and the core of the elbow bracket (its bounding box reaches into the
    # camera's view where the rounded bracket does not)
    box("shoulder_link", (0.0, 0.0, 0.093), (0.0105, 0.0105, 0.107), ROBOT_RGB),
    box("shoulder_link", (0.02, 0.0, 0.245), (0.025, 0.016, 0.022), ROBOT_RGB),
    # WXSA-250-M-4-UF: the tube and the flange of the forearm-roll servo
    box("elbow_link", (0.0685, 0.0, 0.0), (0.0825, 0.0105, 0.0105), ROBOT_RGB),
    box("elbow_link", (0.163, 0.0, 0.0), (0.012, 0.0212, 0.0212), ROBOT_RGB),
    # WXSA-250-M-5-LF: the wrist-angle servo and its bracket
    box("forearm_roll_link", (0.041, 0.0, 0.0), (0.045, 0.019, 0.0185), ROBOT_RGB),
    # WXSA-250-M-6-Wrist: the wrist-rotate servo
    box("wrist_angle_link", (0.0308, 0.0, 0.012), (0.0342, 0.022, 0.0233), ROBOT_RGB),
    # WXSA-250-M-7-Gripper (the gripper servo) and WXSA-250-M-9-Gripper-Bar (plate and finger rail)
    box("wrist_rotate_link", (0.0215, 0.0, 0.0077), (0.0215, 0.020, 0.0276), ROBOT_RGB),
    box("wrist_rotate_link", (0.0445, 0.0, 0.0107), (0.0021, 0.026, 0.0251), ROBOT_RGB),
    box("wrist_rotate_link", (0.057, 0.0, 0.0), (0.0146, 0.0523, 0.007), ROBOT_RGB),
    *_finger_shapes("left_finger_link", +1.0),
    *_finger_shapes("right_finger_link", -1.0),
)


def _object_shapes() -> dict[str, tuple[Shape, ...]]:
    """The objects as primitives in their body frames (the physics box's centre = the bbox centre), fitted to
    the collision meshes after moving each mesh's bbox centre to the origin (spoon, carrot and eggplant
    meshes are not centred)."""
    half = {spec.name: np.asarray(spec.size) / 2 for spec in scene.SOURCE_OBJECTS + scene.TARGET_OBJECTS}
    return {
        # bowl x in [-0.073, -0.022] (mesh) and a round handle to x = 0.068
        "spoon": (ellipsoid("spoon", (-0.0455, 0.0, -0.004), (0.0245, 0.0173, 0.0065), SPOON_RGB),
                  capsule("spoon", (-0.013, 0.0, 0.0), (0.060, 0.0, 0.0), 0.0105, SPOON_RGB)),
        # a thick body (r 16 mm) that tapers to the tip at -x
        "carrot": (capsule("carrot", (0.002, 0.0, -0.004), (0.040, 0.0, -0.002), 0.0155, CARROT_RGB),
                   capsule("carrot", (-0.048, 0.0, -0.008), (-0.004, 0.0, -0.005), 0.0095, CARROT_RGB)),
        "green_cube": (box("green_cube", (0, 0, 0), half["green_cube"], GREEN_CUBE_RGB),),
        # widest (r 19 mm) at x = +0.01 (mesh), narrowing to the stem at -x
        "eggplant": (ellipsoid("eggplant", (0.0095, 0.0, 0.0), (0.030, 0.0187, 0.019), EGGPLANT_RGB),
                     ellipsoid("eggplant", (-0.024, 0.0, 0.0035), (0.016, 0.0115, 0.0125), EGGPLANT_RGB)),
        "towel": (box("towel", (0, 0, 0), half["towel"], TOWEL_RGB),),
        # a round plate (the mesh is a dish of radius 0.05, scaled x1.1 for `_larger`)
        "plate": (cylinder("plate", (0, 0, 0), float(half["plate"][0]), float(half["plate"][2]), PLATE_RGB),),
        "yellow_cube": (box("yellow_cube", (0, 0, 0), half["yellow_cube"], YELLOW_CUBE_RGB),),
    }


OBJECT_SHAPES = _object_shapes()


def task_shapes(task: int) -> tuple[Shape, ...]:
    """What SimplerEnv keeps in front of the photo for `task`: the robot, the source and the target, except
    the sink scene's basket (target plane), which always comes from the photo."""
    source = scene.SOURCE_OBJECTS[task].name
    shapes = ROBOT_SHAPES + OBJECT_SHAPES[source]
    if tasks.SCENE_OF_TASK[task] != "sink":
        shapes = shapes + OBJECT_SHAPES[scene.TARGET_OBJECTS[task].name]
    return shapes


# ------------------------------------------------------------------------------------------------------
# Lighting: SimplerEnv's light directions (REFERENCE 3.2), intensities chosen for the ray caster's plain
# Lambert sum so that an upward face shows its albedo (the texture colour) and a vertical face ~0.6 of it.
# ------------------------------------------------------------------------------------------------------


def scene_lighting(scene_name: str) -> render.Lighting:
    if scene_name == "flat":
        # SimplerEnv: ambient 0.3; (0, 0, -1) 2.2; (-1, -0.5, -1) 0.7; (1, 1, -1) 0.7.
        return render.make_lighting(ambient=0.5, light_directions=((0, 0, -1), (-1, -0.5, -1), (1, 1, -1)),
                                    light_colors=((0.3,) * 3, (0.15,) * 3, (0.15,) * 3))
    # SimplerEnv: ambient 0.3 and one light (0, 0, -1) 0.3; unused lights keep the tables the same shape.
    return render.make_lighting(ambient=0.6, light_directions=((0, 0, -1), (0, 0, -1), (0, 0, -1)),
                                light_colors=((0.4,) * 3, (0.0,) * 3, (0.0,) * 3))


# ------------------------------------------------------------------------------------------------------
# The scene for the jitted step.
# ------------------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["anchor_geom", "local_pos", "local_rot", "visible", "sizes", "rgb", "cameras", "lighting",
                 "hidden_pos", "backgrounds", "target_slot", "backgrounds_without_target"],
    meta_fields=["geom_types", "type_slices"],
)
@dataclasses.dataclass(frozen=True)
class VisualScene:
    """Per task (leading axis 4): the primitives in fixed slots (the same type layout for every task, so one
    traced task id selects them); per scene (leading axis 2, `SCENES`): camera, lighting, background.

    anchor_geom: (4, P) int32 MuJoCo geom whose pose each primitive follows (its segmentation id).
    local_pos, local_rot: (4, P, 3), (4, P, 3, 3) the primitive in its anchor geom's frame.
    visible: (4, P) bool; a slot that `task` does not use is moved behind the camera (`hidden_pos`).
    sizes, rgb: (4, P, 3).
    cameras, lighting: render.Camera / render.Lighting with a leading axis of 2.
    hidden_pos: (2, 3) a point 1 m behind each scene's camera, where no camera ray can reach.
    backgrounds: (2, H, W, 3) uint8 photos resized to the frame.
    target_slot: (4, P) bool the slots that draw the task's target (none in the sink scene: its basket is photo).
    backgrounds_without_target: (2, H, W, 3) uint8 the photos with the targets they show painted out (the sink's
      basket, `photo_without_target`; the flat photo shows none), or `backgrounds` itself when the scene was built
      without `occlusion`.
    geom_types, type_slices: static slot layout (render.Scene's).
    """

    anchor_geom: jax.Array
    local_pos: jax.Array
    local_rot: jax.Array
    visible: jax.Array
    sizes: jax.Array
    rgb: jax.Array
    cameras: render.Camera
    lighting: render.Lighting
    hidden_pos: jax.Array
    backgrounds: jax.Array
    target_slot: jax.Array
    backgrounds_without_target: jax.Array
    geom_types: tuple = ()
    type_slices: tuple = ()


def _quat_to_matrix(quat) -> np.ndarray:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, np.float64))
    return matrix.reshape(3, 3)


def _anchor_geoms(mj_model: mujoco.MjModel) -> dict[str, int]:
    """The first geom of each body that has one, by body name."""
    anchors: dict[str, int] = {}
    for geom_id in range(mj_model.ngeom):
        body = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_BODY, int(mj_model.geom_bodyid[geom_id]))
        anchors.setdefault(body, geom_id)
    return anchors


def _slot_layout(per_task: Sequence[Sequence[Shape]]):
    """(geom type of each slot, type_slices, per task: slot of each of its shapes). Slots are grouped by type
    (render.Scene needs contiguous type groups); each type gets as many slots as the task that uses most."""
    counts = {t: max(sum(s.geom_type == t for s in shapes) for shapes in per_task)
              for t in render.SUPPORTED_GEOM_TYPES}
    geom_types, type_slices, first_slot = [], [], {}
    for geom_type in render.SUPPORTED_GEOM_TYPES:
        if counts[geom_type]:
            first_slot[geom_type] = len(geom_types)
            type_slices.append((geom_type, len(geom_types), len(geom_types) + counts[geom_type]))
            geom_types += [geom_type] * counts[geom_type]
    assignments = []
    for shapes in per_task:
        used = {t: 0 for t in first_slot}
        slots = []
        for shape in shapes:
            slots.append(first_slot[shape.geom_type] + used[shape.geom_type])
            used[shape.geom_type] += 1
        assignments.append(slots)
    return tuple(geom_types), tuple(type_slices), assignments


def load_photo(scene_name: str) -> np.ndarray:
    """SimplerEnv's 640x480 photo of a scene, uint8 RGB, from the package's assets."""
    from PIL import Image  # host-only

    path = ASSET_DIR / SCENE_PHOTOS[scene_name]
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: the package's sim/assets must hold SimplerEnv's photos "
                                "(reinstall the package; pyproject.toml lists them as package data)")
    photo = np.asarray(Image.open(path).convert("RGB"))
    if photo.shape[:2][::-1] != SIMPLER_ENV_IMAGE_SIZE:
        raise ValueError(f"{path}: expected a {SIMPLER_ENV_IMAGE_SIZE} photo, got {photo.shape[1]}x{photo.shape[0]}")
    return photo


def _default_resize() -> tuple[str, str]:
    """The training pipeline's resize (filter, backend): what the policy applies to a 640x480 frame."""

    defaults = PipelineConfig()
    return defaults.resize_filter, defaults.image_backend


def resize_photo(photo: np.ndarray, width: int, height: int, filter_name: str | None = None,
                 backend: str | None = None) -> np.ndarray:
    """The photo resized as the policy resizes a camera frame (`transforms.preprocess_image_array`, the
    evaluation path; a non-square frame takes the same PIL filter)."""
    from PIL import Image


    default_filter, default_backend = _default_resize()
    filter_name = default_filter if filter_name is None else filter_name
    backend = default_backend if backend is None else backend
    if width == height:
        return transforms.preprocess_image_array(photo, width, filter_name, backend)
    if backend != "pil":
        raise ValueError(f"a non-square frame ({width}x{height}) is resized with PIL only, not {backend!r}")
    return np.asarray(Image.fromarray(photo).resize((width, height), transforms.RESIZE_FILTERS[filter_name]))


def simpler_env_camera(mj_model: mujoco.MjModel, scene_name: str, width: int, height: int) -> render.Camera:
    """SimplerEnv's camera of `scene_name`: the model's camera pose, SimplerEnv's 640x480 intrinsics scaled to
    width x height (the picture of the whole sensor, as if the 640x480 frame were resized)."""
    pose = render.camera_from_model(mj_model, SCENE_CAMERAS[scene_name], width, height)
    return render.make_camera_from_intrinsics(pose.position, pose.rotation, *SIMPLER_ENV_FOCAL,
                                              *SIMPLER_ENV_IMAGE_SIZE, width, height)


def build_visual_scene(mj_model: mujoco.MjModel, width: int = 224, height: int = 224,
                       resize_filter: str | None = None, resize_backend: str | None = None,
                       occlusion: bool = False) -> VisualScene:
    """Everything `render_frame` needs, computed once on the host. resize_filter / resize_backend: the
    policy's resize of the photo (None: the training pipeline's defaults, PIL box). occlusion: also the photos
    without their targets (`render_frame(..., hide_target=...)`; painting the basket out takes ~1 s, once per
    process)."""
    anchors = _anchor_geoms(mj_model)
    per_task = [task_shapes(t) for t in range(tasks.NUM_TASKS)]
    geom_types, type_slices, assignments = _slot_layout(per_task)
    num_slots = len(geom_types)
    anchor_geom = np.zeros((tasks.NUM_TASKS, num_slots), np.int32)
    local_pos = np.zeros((tasks.NUM_TASKS, num_slots, 3), np.float32)
    local_rot = np.tile(np.eye(3, dtype=np.float32), (tasks.NUM_TASKS, num_slots, 1, 1))
    visible = np.zeros((tasks.NUM_TASKS, num_slots), bool)
    sizes = np.full((tasks.NUM_TASKS, num_slots, 3), 0.01, np.float32)
    rgb = np.zeros((tasks.NUM_TASKS, num_slots, 3), np.float32)
    target_slot = np.zeros((tasks.NUM_TASKS, num_slots), bool)
    for task, (shapes, slots) in enumerate(zip(per_task, assignments)):
        for shape, slot in zip(shapes, slots):
            if shape.body not in anchors:
                raise ValueError(f"visual shape on body {shape.body!r}, which has no geom in the model")
            geom = anchors[shape.body]
            # shape-in-geom = inverse(geom-in-body) o shape-in-body
            geom_rot = _quat_to_matrix(mj_model.geom_quat[geom])
            anchor_geom[task, slot] = geom
            local_pos[task, slot] = geom_rot.T @ (np.asarray(shape.pos) - mj_model.geom_pos[geom])
            local_rot[task, slot] = geom_rot.T @ np.asarray(shape.rot).reshape(3, 3)
            visible[task, slot] = True
            sizes[task, slot] = shape.size
            rgb[task, slot] = shape.rgb
            target_slot[task, slot] = shape.body == scene.TARGET_OBJECTS[task].name
    cameras = [simpler_env_camera(mj_model, name, width, height) for name in SCENES]
    stack = lambda *trees: jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)
    hidden_pos = np.stack([np.asarray(c.position) + np.asarray(c.rotation)[:, 2] for c in cameras])
    backgrounds = np.stack([resize_photo(load_photo(name), width, height, resize_filter, resize_backend)
                            for name in SCENES])
    without_target = backgrounds
    if occlusion:
        without_target = np.stack([resize_photo(photo_without_target(name), width, height, resize_filter,
                                                resize_backend) for name in SCENES])
    return VisualScene(
        anchor_geom=jnp.asarray(anchor_geom), local_pos=jnp.asarray(local_pos), local_rot=jnp.asarray(local_rot),
        visible=jnp.asarray(visible), sizes=jnp.asarray(sizes), rgb=jnp.asarray(rgb),
        cameras=stack(*cameras), lighting=stack(*[scene_lighting(name) for name in SCENES]),
        hidden_pos=jnp.asarray(hidden_pos, jnp.float32), backgrounds=jnp.asarray(backgrounds),
        target_slot=jnp.asarray(target_slot), backgrounds_without_target=jnp.asarray(without_target),
        geom_types=geom_types, type_slices=type_slices)


class Frame(NamedTuple):
    rgb: jax.Array  # (H, W, 3) uint8, composited over the photo
    segmentation: jax.Array  # (H, W) int32 MuJoCo geom id of the anchor, -1 where the photo shows
    depth: jax.Array  # (H, W) float32 z-depth in metres, +inf where the photo shows


def scene_of_task(task) -> jax.Array:
    """Index into `SCENES` (0 flat, 1 sink) of a (traced) task id."""
    return (jnp.asarray(task) == tasks.EGGPLANT).astype(jnp.int32)


def render_frame(visual_scene: VisualScene, geom_xpos: jax.Array, geom_xmat: jax.Array, task,
                 hide_target=None) -> Frame:
    """One env's composited frame. geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3) or (ngeom, 9) from mjx.Data;
    task: a (traced) int. hide_target: None, or a (traced) bool: whether the frame leaves the task's target out
    (the occlusion stress, module doc; the scene must be built with `occlusion=True` for the sink's basket to go).
    Pure: jit it, vmap it over a batch."""
    vs = visual_scene
    task = jnp.asarray(task, jnp.int32)
    which = scene_of_task(task)
    pick = lambda tree: jax.tree.map(lambda a: a[which], tree)
    anchor = vs.anchor_geom[task]
    geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
    geom_xmat = jnp.asarray(geom_xmat, jnp.float32).reshape(geom_xpos.shape[0], 3, 3)
    anchor_pos, anchor_rot = geom_xpos[anchor], geom_xmat[anchor]  # (P, 3), (P, 3, 3)
    highest = jax.lax.Precision.HIGHEST  # tiny products; keeps TF32 from moving silhouettes on GPU
    shape_pos = anchor_pos + jnp.einsum("pij,pj->pi", anchor_rot, vs.local_pos[task], precision=highest)
    shape_rot = jnp.einsum("pij,pjk->pik", anchor_rot, vs.local_rot[task], precision=highest)
    visible = vs.visible[task]
    background = vs.backgrounds[which]
    if hide_target is not None:
        hide_target = jnp.asarray(hide_target, bool)
        visible = visible & ~(hide_target & vs.target_slot[task])
        background = jnp.where(hide_target, vs.backgrounds_without_target[which], background)
    shape_pos = jnp.where(visible[:, None], shape_pos, vs.hidden_pos[which])
    num_slots = len(vs.geom_types)
    render_scene = render.Scene(
        geom_ids=jnp.arange(num_slots, dtype=jnp.int32), geom_types=jnp.asarray(vs.geom_types, jnp.int32),
        geom_sizes=vs.sizes[task], geom_rgb=vs.rgb[task], lighting=pick(vs.lighting),
        background_rgb=jnp.zeros(3, jnp.float32), type_slices=vs.type_slices)
    out = render.render(render_scene, pick(vs.cameras), shape_pos, shape_rot)
    drawn = out.segmentation >= 0
    rgb = jnp.where(drawn[..., None], out.rgb, background)
    segmentation = jnp.where(drawn, anchor[jnp.maximum(out.segmentation, 0)], -1)
    return Frame(rgb=rgb, segmentation=segmentation, depth=out.depth)


def make_render_fn(mj_model: mujoco.MjModel, width: int, height: int):
    """The env's render function (geom_xpos, geom_xmat, task) -> composited uint8 RGB (see `render_frame`)."""
    visual_scene = build_visual_scene(mj_model, width, height)

    def render_fn(geom_xpos, geom_xmat, task):
        return render_frame(visual_scene, geom_xpos, geom_xmat, task).rgb

    return render_fn


def make_occluded_render_fn(mj_model: mujoco.MjModel, width: int, height: int):
    """The occlusion-stress env's render function (geom_xpos, geom_xmat, task, hide_target) -> composited uint8
    RGB: `make_render_fn`'s frame, without the task's target where `hide_target` (a traced bool)."""
    visual_scene = build_visual_scene(mj_model, width, height, occlusion=True)

    def render_fn(geom_xpos, geom_xmat, task, hide_target):
        return render_frame(visual_scene, geom_xpos, geom_xmat, task, hide_target).rgb

    return render_fn


# ------------------------------------------------------------------------------------------------------
# The photos without their targets (occlusion stress).
# ------------------------------------------------------------------------------------------------------

# The sink photo's yellow basket: pixels whose colour is its pale yellow (R - B and G - B above these, R above
# BASKET_MIN_RED, in 0..255). The table's wood passes too, in smaller separate patches: the basket is the largest
# connected patch. Its convex hull, grown by BASKET_MARGIN_PX (its blurred rim), is painted out.
BASKET_MIN_RED_MINUS_BLUE = 45
BASKET_MIN_GREEN_MINUS_BLUE = 35
BASKET_MIN_RED = 150
BASKET_MARGIN_PX = 6
INPAINT_SMOOTHING_PASSES = 50


def basket_coloured(photo: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of `photo` (H, W, 3) uint8 in the basket's pale yellow (rule above)."""
    rgb = np.asarray(photo, np.int32)
    red, green, blue = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return ((red - blue > BASKET_MIN_RED_MINUS_BLUE) & (green - blue > BASKET_MIN_GREEN_MINUS_BLUE)
            & (red > BASKET_MIN_RED))


def basket_region(photo: np.ndarray) -> np.ndarray:
    """(H, W) bool: the sink photo's basket (rule above), the region `photo_without_target` paints."""
    from PIL import Image, ImageDraw  # host-only, like scipy's image tools
    from scipy import ndimage, spatial

    rgb = np.asarray(photo)
    yellow = basket_coloured(rgb)
    labels, count = ndimage.label(yellow)
    if count == 0:
        raise ValueError("no basket-coloured pixels in the sink photo")
    sizes = ndimage.sum(yellow, labels, range(1, count + 1))
    rows, cols = np.nonzero(labels == int(np.argmax(sizes)) + 1)
    points = np.stack([cols, rows], axis=1).astype(np.float64)
    hull = points[spatial.ConvexHull(points).vertices]
    mask = Image.new("L", (rgb.shape[1], rgb.shape[0]), 0)
    ImageDraw.Draw(mask).polygon([tuple(p) for p in hull], fill=1)
    return ndimage.binary_dilation(np.asarray(mask) > 0, iterations=BASKET_MARGIN_PX)


def inpaint(photo: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """`photo` (H, W, 3) uint8 with the `hole` (H, W) bool filled from its border inwards: each ring the mean of
    its already known 3x3 neighbours, then INPAINT_SMOOTHING_PASSES 5x5 box blurs inside the hole (a smooth,
    texture-free surface of the surrounding colours)."""
    from scipy import ndimage

    out = np.asarray(photo, np.float32).copy()
    known = ~hole
    while not known.all():
        weight = ndimage.uniform_filter(known.astype(np.float32), 3)
        front = ~known & (weight > 0)
        if not front.any():
            raise ValueError("the hole covers the whole photo")
        for c in range(3):
            total = ndimage.uniform_filter(out[..., c] * known, 3)
            out[..., c][front] = total[front] / weight[front]
        known = known | front
    for _ in range(INPAINT_SMOOTHING_PASSES):
        for c in range(3):
            blurred = ndimage.uniform_filter(out[..., c], 5)
            out[..., c][hole] = blurred[hole]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=None)
def _photo_without_target(scene_name: str) -> np.ndarray:
    photo = load_photo(scene_name)
    if scene_name == "sink":
        photo = inpaint(photo, basket_region(photo))
    photo.setflags(write=False)
    return photo


def photo_without_target(scene_name: str) -> np.ndarray:
    """SimplerEnv's 640x480 photo of `scene_name` without the target it shows: the sink's basket painted out
    (`basket_region`, `inpaint`); the flat table's photo shows no object and is returned as it is. Read-only,
    computed once per process."""
    return _photo_without_target(scene_name)
