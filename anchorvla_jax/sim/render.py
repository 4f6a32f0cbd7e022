"""A portable ray-cast renderer for MuJoCo primitive geoms, in pure JAX.

Why this exists: `mjx.render` is implemented only for MuJoCo Warp on NVIDIA GPUs, and `mjx.ray` casts one
ray per call and has no cylinder. This module renders RGB, depth and segmentation images of a scene made
of primitives (plane, sphere, capsule, ellipsoid, cylinder, box) on CPU, GPU or TPU, inside `jit` and under
`vmap` over a batch of simulator states. There is no OpenGL anywhere.

How it works: one primary ray per pixel through the pixel centre of a pinhole camera. Every ray is tested
against every drawable geom analytically (rays x geoms, broadcast, no Python loop over pixels or geoms;
the only Python loop is over the at most six geom *types*, whose geoms are stored contiguously). The nearest
hit gives the segmentation id and the depth; the surface normal is computed once per pixel for the winning
geom only; shading is Lambert diffuse from the model's lights (plus MuJoCo's headlight) and ambient, with an
optional hard shadow from the strongest light.

Conventions (all MuJoCo's):
* Camera frame: the camera looks along its local -z, +y is image-up, +x is image-right. `Camera.rotation`
  is world-from-camera (its columns are the camera axes in world coordinates), exactly `data.cam_xmat`.
* Image: row 0 is the top of the image, column 0 the left; pixel (row i, col j) has its centre at
  (j + 0.5, i + 0.5); the principal point is the image centre. `fovy` is the vertical field of view:
  fy = (height / 2) / tan(fovy / 2) pixels. By default pixels are square (fx = fy, MuJoCo's renderer); a
  camera may instead carry its own horizontal field of view `fovx`, fx = (width / 2) / tan(fovx / 2), so
  that e.g. SimplerEnv's 640x480 camera (fovx 54.33, fovy 42.10) rendered at 224x224 gives exactly the
  picture that a policy sees after resizing the 640x480 frame to 224x224.
* Depth: z-depth in metres, the distance from the camera centre along the camera's viewing axis (-z), the
  same quantity as `mujoco.Renderer`'s depth image. Not the Euclidean distance along the ray. Background
  pixels have depth +inf.
* Segmentation: the MuJoCo geom id (index into the model's geoms), -1 for background.
* Geom frames: `geom_xpos` (ngeom, 3) and `geom_xmat` (ngeom, 3, 3) or (ngeom, 9) straight from
  `mjx.Data` / `mujoco.MjData`; `geom_xmat` is world-from-geom.

Costs: intersection is O(H * W * G) for G drawable geoms, so build the scene with only the geoms that can be
seen (`geom_groups`, `exclude_geom_ids`; alpha-0 geoms are dropped). Shadows double the cost.

Usage (the scene and camera are built once on the host; render runs inside the jitted step):

    scene = scene_from_model(mj_model)
    camera = camera_from_model(mj_model, "third_person", width=224, height=224)
    images = jax.vmap(render, in_axes=(None, None, 0, 0))(
        scene, camera, data.geom_xpos, data.geom_xmat).rgb          # (B, 224, 224, 3) uint8
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from anchorvla_jax.arguments import ArgumentParser

# MuJoCo's geom type codes (mjtGeom), as plain ints so they can live in static metadata.
GEOM_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
GEOM_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
GEOM_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
GEOM_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
GEOM_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
GEOM_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
SUPPORTED_GEOM_TYPES = (GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX)

# MuJoCo's visualiser shows geom groups 0, 1 and 2 by default (mjvOption.geomgroup); groups 3-5 usually hold
# collision-only geometry.
DEFAULT_GEOM_GROUPS = (0, 1, 2)
# MuJoCo's default geom colour; when a geom keeps it and has a material, the material colour is drawn.
_MUJOCO_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)

# Rays closer than this (metres along the camera axis) are not counted as hits: it stops shadow rays from
# hitting the surface they start on, and plays the role of a (tiny) near plane.
_MIN_HIT_DISTANCE = 1e-5
# Shadow rays start this far off the surface, along the normal, so that a surface does not shadow itself.
_SHADOW_BIAS = 1e-4
_HIGHEST = jax.lax.Precision.HIGHEST


# ---------------------------------------------------------------------------------------------------------
# Static descriptions: lighting, scene, camera.
# ---------------------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["ambient", "light_directions", "light_colors", "headlight_color"],
    meta_fields=["shadow_light_index"],
)
@dataclasses.dataclass(frozen=True)
class Lighting:
    """Directional lights plus ambient.

    ambient: (3,) RGB added everywhere.
    light_directions: (L, 3) unit vectors in world coordinates, the direction the light travels (MuJoCo's
      `light_dir`: (0, 0, -1) shines straight down).
    light_colors: (L, 3) diffuse RGB intensity of each light.
    headlight_color: (3,) diffuse RGB of a light that travels along the camera's viewing direction (MuJoCo's
      headlight), zeros to switch it off.
    shadow_light_index: which light casts the hard shadow when shadows are on (static).
    """

    ambient: jax.Array
    light_directions: jax.Array
    light_colors: jax.Array
    headlight_color: jax.Array
    shadow_light_index: int = 0


def make_lighting(
    ambient: Sequence[float] | float = 0.3,
    light_directions: Sequence[Sequence[float]] = ((0.0, 0.0, -1.0),),
    light_colors: Sequence[Sequence[float]] = ((0.7, 0.7, 0.7),),
    headlight: Sequence[float] | float = 0.0,
    shadow_light_index: int = 0,
) -> Lighting:
    """Explicit lighting; scalars are broadcast to grey RGB. Directions are normalised here."""
    directions = np.asarray(light_directions, np.float32).reshape(-1, 3)
    norms = np.linalg.norm(directions, axis=1, keepdims=True)
    if np.any(norms == 0):
        raise ValueError(f"light direction of zero length in {directions.tolist()}")
    colors = np.asarray(light_colors, np.float32)
    if colors.ndim == 1:  # one grey intensity per light
        colors = np.repeat(colors[:, None], 3, axis=1)
    colors = np.broadcast_to(colors.reshape(-1, 3), directions.shape)
    if not 0 <= shadow_light_index < max(len(directions), 1):
        raise ValueError(f"shadow_light_index {shadow_light_index} out of range for {len(directions)} lights")
    return Lighting(
        ambient=jnp.asarray(np.broadcast_to(np.asarray(ambient, np.float32), (3,))),
        light_directions=jnp.asarray(directions / norms),
        light_colors=jnp.asarray(np.array(colors, np.float32)),
        headlight_color=jnp.asarray(np.broadcast_to(np.asarray(headlight, np.float32), (3,))),
        shadow_light_index=int(shadow_light_index),
    )


def simpler_env_flat_table_lighting(scale: float = 1.0 / 2.5) -> Lighting:
    """SimplerEnv's flat-table lights (ambient 0.3; (0,0,-1) 2.2; (-1,-0.5,-1) 0.7; (1,1,-1) 0.7).

    SAPIEN tone-maps these intensities; a plain Lambert sum would saturate every upward face (0.3 + 2.2), so
    they are multiplied by `scale` (default 1/2.5: an upward face at full albedo).
    """
    return make_lighting(
        ambient=0.3 * scale,
        light_directions=((0.0, 0.0, -1.0), (-1.0, -0.5, -1.0), (1.0, 1.0, -1.0)),
        light_colors=((2.2 * scale,) * 3, (0.7 * scale,) * 3, (0.7 * scale,) * 3),
        headlight=0.0,
        shadow_light_index=0,
    )


def lighting_from_model(mj_model: mujoco.MjModel) -> Lighting:
    """The model's active <light>s, treated as directional lights along their direction at qpos0, plus the
    headlight and ambient of `<visual><headlight>`; falls back to a readable default when the model has none.

    Spot and point lights are approximated as directional (no position, cone or attenuation): enough for
    shape-readable images; the scene's lights are static in the WidowX environment.
    """
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, mj_data)
    mujoco.mj_camlight(mj_model, mj_data)
    active = np.asarray(mj_model.light_active, bool).reshape(-1)
    directions = np.asarray(mj_data.light_xdir, np.float32).reshape(-1, 3)[active]
    colors = np.asarray(mj_model.light_diffuse, np.float32).reshape(-1, 3)[active]
    ambient = np.asarray(mj_model.light_ambient, np.float32).reshape(-1, 3)[active].sum(axis=0)
    headlight = mj_model.vis.headlight
    # MuJoCo's OpenGL renderer draws the headlight for any nonzero `active` (the compiled default reads 2 in
    # MuJoCo 4), also when the model has lights of its own.
    headlight_on = int(headlight.active) != 0
    headlight_color = np.asarray(headlight.diffuse, np.float32) if headlight_on else np.zeros(3, np.float32)
    ambient = ambient + (np.asarray(headlight.ambient, np.float32) if headlight_on else 0.0)
    if len(directions) == 0:
        # No scene lights: add a key light from above, in front and to the right, so that shapes still read
        # (a headlight alone lights every silhouette the same way).
        return make_lighting(ambient=np.maximum(ambient, 0.25), light_directions=((0.3, 0.4, -1.0),),
                             light_colors=((0.6, 0.6, 0.6),), headlight=headlight_color)
    brightest = int(np.argmax(colors.sum(axis=1)))
    return make_lighting(ambient=ambient, light_directions=directions, light_colors=colors,
                         headlight=headlight_color, shadow_light_index=brightest)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["geom_ids", "geom_types", "geom_sizes", "geom_rgb", "lighting", "background_rgb"],
    meta_fields=["type_slices"],
)
@dataclasses.dataclass(frozen=True)
class Scene:
    """The drawable geoms of a model, sorted by type so each type is one contiguous slice.

    geom_ids: (G,) int32 MuJoCo geom ids (rows of `geom_xpos` / `geom_xmat` to read; also the segmentation).
    geom_types: (G,) int32 mjtGeom codes.
    geom_sizes: (G, 3) float32 MuJoCo `geom_size` (planes: half extents, 0 = infinite).
    geom_rgb: (G, 3) float32 albedo in [0, 1].
    lighting: Lighting.
    background_rgb: (3,) float32 in [0, 1].
    type_slices: static tuple of (geom_type, start, stop) over the sorted geoms, one per type present.
    """

    geom_ids: jax.Array
    geom_types: jax.Array
    geom_sizes: jax.Array
    geom_rgb: jax.Array
    lighting: Lighting
    background_rgb: jax.Array
    type_slices: tuple[tuple[int, int, int], ...] = ()

    @property
    def num_geoms(self) -> int:
        return int(self.geom_ids.shape[0])


def _effective_rgba(mj_model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """The colour MuJoCo draws: the material's rgba when the geom kept the default rgba and has a material."""
    rgba = np.asarray(mj_model.geom_rgba[geom_id], np.float32)
    material_id = int(mj_model.geom_matid[geom_id])
    if material_id >= 0 and np.allclose(rgba, _MUJOCO_DEFAULT_RGBA):
        rgba = np.asarray(mj_model.mat_rgba[material_id], np.float32)
    return rgba


def scene_from_model(
    mj_model: mujoco.MjModel,
    geom_groups: Sequence[int] | None = None,
    *,
    lighting: Lighting | None = None,
    background_rgb: Sequence[float] = (0.45, 0.55, 0.65),
    exclude_geom_ids: Sequence[int] = (),
    on_unsupported: str = "warn",
) -> Scene:
    """Collects the drawable geoms of `mj_model` on the host.

    geom_groups: geom groups to draw; None means MuJoCo's default visible groups (0, 1, 2).
    lighting: None takes `lighting_from_model(mj_model)`.
    exclude_geom_ids: geoms never drawn (e.g. a floor that a greenscreen replaces).
    on_unsupported: what to do with a visible geom of a type this renderer cannot draw (mesh, hfield, sdf):
      "warn" (skip it with a warning), "skip" (silently), or "error".
    Geoms whose drawn colour has alpha 0 are skipped, as MuJoCo's ray caster does.
    """
    if on_unsupported not in ("warn", "skip", "error"):
        raise ValueError(f"on_unsupported must be 'warn', 'skip' or 'error', got {on_unsupported!r}")
    groups = set(DEFAULT_GEOM_GROUPS if geom_groups is None else (int(g) for g in geom_groups))
    excluded = {int(g) for g in exclude_geom_ids}
    selected: list[tuple[int, int]] = []  # (type, geom id)
    unsupported: list[str] = []
    for geom_id in range(mj_model.ngeom):
        if geom_id in excluded or int(mj_model.geom_group[geom_id]) not in groups:
            continue
        if _effective_rgba(mj_model, geom_id)[3] == 0:
            continue
        geom_type = int(mj_model.geom_type[geom_id])
        if geom_type not in SUPPORTED_GEOM_TYPES:
            name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, geom_id) or f"#{geom_id}"
            unsupported.append(f"{name} ({mujoco.mjtGeom(geom_type).name})")
            continue
        selected.append((geom_type, geom_id))
    if unsupported:
        message = (f"scene_from_model: {len(unsupported)} visible geom(s) of unsupported type are not drawn: "
                   f"{', '.join(unsupported)}. Replace them by primitives or move them to a hidden group.")
        if on_unsupported == "error":
            raise ValueError(message)
        if on_unsupported == "warn":
            warnings.warn(message, stacklevel=2)
    selected.sort()
    geom_ids = np.array([g for _, g in selected], np.int32)
    geom_types = np.array([t for t, _ in selected], np.int32)
    type_slices = []
    for geom_type in SUPPORTED_GEOM_TYPES:
        indices = np.nonzero(geom_types == geom_type)[0]
        if len(indices):
            type_slices.append((geom_type, int(indices[0]), int(indices[-1]) + 1))
    return Scene(
        geom_ids=jnp.asarray(geom_ids),
        geom_types=jnp.asarray(geom_types),
        geom_sizes=jnp.asarray(np.asarray(mj_model.geom_size, np.float32)[geom_ids].reshape(-1, 3)),
        geom_rgb=jnp.asarray(np.array([_effective_rgba(mj_model, g)[:3] for g in geom_ids], np.float32)
                             .reshape(-1, 3)),
        lighting=lighting_from_model(mj_model) if lighting is None else lighting,
        background_rgb=jnp.asarray(np.asarray(background_rgb, np.float32).reshape(3)),
        type_slices=tuple(type_slices),
    )


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["position", "rotation", "fovy_deg", "fovx_deg"],
    meta_fields=["width", "height"],
)
@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera in MuJoCo's convention.

    position: (3,) camera centre in world coordinates.
    rotation: (3, 3) world-from-camera; columns are the camera's x (image right), y (image up) and z axes in
      world coordinates. The camera looks along its -z column.
    fovy_deg: () vertical field of view in degrees.
    fovx_deg: () horizontal field of view in degrees (square pixels: 2 atan(tan(fovy/2) width/height)).
    width, height: image size in pixels (static).
    """

    position: jax.Array
    rotation: jax.Array
    fovy_deg: jax.Array
    fovx_deg: jax.Array
    width: int
    height: int


def _square_pixel_fovx(fovy_deg: float, width: int, height: int) -> float:
    return float(np.degrees(2.0 * np.arctan(np.tan(0.5 * np.radians(fovy_deg)) * width / height)))


def _check_fov(name: str, value: float) -> None:
    if not 0.0 < float(value) < 180.0:
        raise ValueError(f"{name} must be in (0, 180) degrees, got {value}")


def make_camera(position, rotation, fovy_deg: float, width: int = 224, height: int = 224,
                fovx_deg: float | None = None) -> Camera:
    """An explicit camera; `rotation` is (3, 3) world-from-camera or (9,) row-major as in `cam_xmat`.

    fovx_deg: None for square pixels (MuJoCo's renderer), or the horizontal field of view of a camera
    whose picture is resized to width x height (see `make_camera_from_intrinsics`).
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got width={width} height={height}")
    _check_fov("fovy_deg", fovy_deg)
    fovx_deg = _square_pixel_fovx(fovy_deg, int(width), int(height)) if fovx_deg is None else float(fovx_deg)
    _check_fov("fovx_deg", fovx_deg)
    return Camera(
        position=jnp.asarray(position, jnp.float32).reshape(3),
        rotation=jnp.asarray(rotation, jnp.float32).reshape(3, 3),
        fovy_deg=jnp.asarray(fovy_deg, jnp.float32),
        fovx_deg=jnp.asarray(fovx_deg, jnp.float32),
        width=int(width),
        height=int(height),
    )


def make_camera_from_intrinsics(position, rotation, fx: float, fy: float, intrinsics_width: int,
                                intrinsics_height: int, width: int = 224, height: int = 224) -> Camera:
    """A camera given pinhole intrinsics in pixels of an `intrinsics_width` x `intrinsics_height` sensor
    (e.g. SimplerEnv's 3rd_view_camera: fx = fy = 623.588 at 640x480), rendered at `width` x `height`: the
    picture of the full sensor, as if resized. The principal point is taken at the image centre (SimplerEnv's
    cx = 319.501, cy = 239.545 are within 0.05 px of it)."""
    return make_camera(position, rotation, fov_from_focal(fy, intrinsics_height), width, height,
                       fovx_deg=fov_from_focal(fx, intrinsics_width))


def look_at_rotation(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-from-camera rotation (MuJoCo convention) for a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at_rotation: `up` is parallel to the viewing direction; pick another `up`")
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    # Columns: camera x = right, camera y = up, camera z = -forward (the camera looks along -z).
    return np.stack([right, true_up, -forward], axis=1).astype(np.float32)


def _camera_id(mj_model: mujoco.MjModel, camera_name: str) -> int:
    camera_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name)
    if camera_id < 0:
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
        raise ValueError(f"no camera named {camera_name!r} in the model; cameras: {names}")
    return camera_id


def camera_from_model(mj_model: mujoco.MjModel, camera_name: str, width: int = 224, height: int = 224) -> Camera:
    """The model's <camera> for a camera that does not move: fixed mode, on the world or a body welded to it.

    Its world pose is computed on the host by forward kinematics at qpos0 (for a camera on the world body
    this is `cam_pos` / `cam_mat0`). A camera on a moving body or in a tracking mode moves with the state:
    use `camera_from_data` inside the jitted step instead.
    """
    camera_id = _camera_id(mj_model, camera_name)
    body_id = int(mj_model.cam_bodyid[camera_id])
    is_static_body = int(mj_model.body_weldid[body_id]) == 0
    is_fixed_mode = int(mj_model.cam_mode[camera_id]) == int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
    if not (is_static_body and is_fixed_mode):
        raise ValueError(
            f"camera {camera_name!r} moves with the state (body {body_id} welded to world: {is_static_body}, "
            f"fixed mode: {is_fixed_mode}); use camera_from_data(mj_model, data, {camera_name!r}, ...)")
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_kinematics(mj_model, mj_data)
    mujoco.mj_camlight(mj_model, mj_data)
    fovy, fovx = _model_camera_fov(mj_model, camera_id, width, height)
    return make_camera(mj_data.cam_xpos[camera_id], mj_data.cam_xmat[camera_id], fovy, width, height,
                       fovx_deg=fovx)


def _model_camera_fov(mj_model: mujoco.MjModel, camera_id: int, width: int, height: int) -> tuple[float, float]:
    """(fovy, fovx) in degrees of a model camera rendered at width x height.

    A camera with intrinsics (`sensorsize` with `focal` or `focalpixel`) keeps its sensor's two fields of
    view at any output size; a plain `fovy` camera has square pixels. The principal-point offset of
    intrinsic cameras is ignored (the principal point is the image centre).
    """
    sensor_width, sensor_height = (float(v) for v in mj_model.cam_sensorsize[camera_id])
    if sensor_width > 0 and sensor_height > 0:
        focal_x, focal_y = (float(v) for v in mj_model.cam_intrinsic[camera_id][:2])
        fovx = float(np.degrees(2.0 * np.arctan(0.5 * sensor_width / focal_x)))
        fovy = float(np.degrees(2.0 * np.arctan(0.5 * sensor_height / focal_y)))
        return fovy, fovx
    fovy = float(mj_model.cam_fovy[camera_id])
    return fovy, _square_pixel_fovx(fovy, width, height)


def camera_from_data(mj_model: mujoco.MjModel, data, camera_name: str, width: int = 224,
                     height: int = 224) -> Camera:
    """The model's <camera> at its current pose in `data` (an `mjx.Data`, possibly traced, or `MjData`).

    Works inside jit and under vmap (the camera id and fovy are read from the host model).
    """
    camera_id = _camera_id(mj_model, camera_name)
    fovy, fovx = _model_camera_fov(mj_model, camera_id, width, height)
    return Camera(
        position=jnp.asarray(data.cam_xpos[camera_id], jnp.float32).reshape(3),
        rotation=jnp.asarray(data.cam_xmat[camera_id], jnp.float32).reshape(3, 3),
        fovy_deg=jnp.asarray(fovy, jnp.float32),
        fovx_deg=jnp.asarray(fovx, jnp.float32),
        width=int(width),
        height=int(height),
    )


def fov_from_focal(focal_pixels: float, size_pixels: int) -> float:
    """Field of view in degrees across `size_pixels` of a pinhole camera with focal length `focal_pixels`
    (e.g. SimplerEnv's 640x480 camera, fx = fy = 623.588: fovy 42.10, fovx 54.33 degrees)."""
    return float(np.degrees(2.0 * np.arctan(0.5 * size_pixels / focal_pixels)))


# ---------------------------------------------------------------------------------------------------------
# Ray / primitive intersections, in the geom's local frame.
#
# Vectors are passed as (x, y, z) tuples of arrays that broadcast against each other (rays x geoms), never as
# arrays with a trailing xyz axis: a sum over a length-3 axis is a reduction, and on GPU a reduction ends a
# fusion, so every dot product would write an (H, W, G) array to memory. With separate components the whole
# intersection of a type group is elementwise and fuses into its reduction over geoms.
#
# Directions need not be unit length; t is in units of |direction|, so with camera-frame directions of
# z-component -1, t is directly the z-depth.
# ---------------------------------------------------------------------------------------------------------


def _dot(a, b):
    return sum(ai * bi for ai, bi in zip(a, b))


def _nearest_positive(*candidates: jax.Array) -> jax.Array:
    """Elementwise smallest candidate that is > _MIN_HIT_DISTANCE, +inf where there is none."""
    best = None
    for candidate in candidates:
        candidate = jnp.where(candidate > _MIN_HIT_DISTANCE, candidate, jnp.inf)
        best = candidate if best is None else jnp.minimum(best, candidate)
    return best


def _round_roots(origin, direction, radius_squared):
    """Parameters t (near, far) where |origin + t direction| = radius (vectors of any number of components),
    +inf where the line misses; NaN-free.

    The discriminant is computed from the line's perpendicular distance to the centre instead of as
    b^2 - a c: the textbook form cancels catastrophically in float32 when the camera is far compared with
    the radius, which costs ~1e-5 relative depth error and makes results depend on how XLA fuses.
    """
    a = _dot(direction, direction)
    safe_a = jnp.maximum(a, 1e-20)
    half_b = _dot(origin, direction)
    along = half_b / safe_a
    closest = [o - along * d for o, d in zip(origin, direction)]  # point of the line nearest the centre
    discriminant = safe_a * (radius_squared - _dot(closest, closest))
    has_root = (discriminant >= 0) & (a > 1e-20)
    root = jnp.sqrt(jnp.maximum(discriminant, 0.0))
    near = jnp.where(has_root, (-half_b - root) / safe_a, jnp.inf)
    far = jnp.where(has_root, (-half_b + root) / safe_a, jnp.inf)
    return near, far


def _safe_reciprocal(x):
    """1 / x with x nudged away from 0, so slab tests never see 0 * inf."""
    tiny = 1e-12
    return 1.0 / jnp.where(jnp.abs(x) < tiny, jnp.where(x < 0, -tiny, tiny), x)


def _intersect_plane(origin, direction, size):
    """MuJoCo plane: z = 0 in its frame, visible from +z only, finite where size[0:2] > 0."""
    (ox, oy, oz), (dx, dy, dz), (hx, hy, _) = origin, direction, size
    facing = dz < -1e-12  # the ray travels towards the front (+z) face
    t = -oz / jnp.where(facing, dz, -1.0)
    inside_x = (hx <= 0) | (jnp.abs(ox + t * dx) <= hx)
    inside_y = (hy <= 0) | (jnp.abs(oy + t * dy) <= hy)
    return _nearest_positive(jnp.where(facing & inside_x & inside_y, t, jnp.inf))


def _intersect_sphere(origin, direction, size):
    radius = size[0]
    return _nearest_positive(*_round_roots(origin, direction, radius * radius))


def _intersect_ellipsoid(origin, direction, size):
    # Scaling each axis by 1/size maps the ellipsoid onto the unit sphere and leaves t unchanged.
    inverse_size = [1.0 / s for s in size]
    scaled_origin = [o * k for o, k in zip(origin, inverse_size)]
    scaled_direction = [d * k for d, k in zip(direction, inverse_size)]
    return _nearest_positive(*_round_roots(scaled_origin, scaled_direction, 1.0))


def _intersect_box(origin, direction, size):
    """Slab test against the box [-size, size]^3."""
    t_enter = t_exit = None
    for o, d, s in zip(origin, direction, size):
        inverse = _safe_reciprocal(d)
        t_low, t_high = (-s - o) * inverse, (s - o) * inverse
        near, far = jnp.minimum(t_low, t_high), jnp.maximum(t_low, t_high)
        t_enter = near if t_enter is None else jnp.maximum(t_enter, near)
        t_exit = far if t_exit is None else jnp.minimum(t_exit, far)
    hit = t_enter <= t_exit
    return _nearest_positive(jnp.where(hit, t_enter, jnp.inf), jnp.where(hit, t_exit, jnp.inf))


def _intersect_tube(origin, direction, radius, half_height):
    """The side of a z-aligned cylinder of `radius`, only where |z| <= half_height (two candidates)."""
    oz, dz = origin[2], direction[2]
    near, far = _round_roots(origin[:2], direction[:2], radius * radius)
    near = jnp.where(jnp.abs(oz + near * dz) <= half_height, near, jnp.inf)
    far = jnp.where(jnp.abs(oz + far * dz) <= half_height, far, jnp.inf)
    return near, far


def _intersect_cylinder(origin, direction, size):
    """MuJoCo cylinder: radius size[0], half-height size[1], along local z, with flat caps."""
    radius, half_height = size[0], size[1]
    side_near, side_far = _intersect_tube(origin, direction, radius, half_height)
    (ox, oy, oz), (dx, dy, dz) = origin, direction
    inverse_dz = _safe_reciprocal(dz)
    caps = []
    for cap_z in (half_height, -half_height):
        t = (cap_z - oz) * inverse_dz
        x, y = ox + t * dx, oy + t * dy
        caps.append(jnp.where(x * x + y * y <= radius * radius, t, jnp.inf))
    return _nearest_positive(side_near, side_far, *caps)


def _intersect_capsule(origin, direction, size):
    """MuJoCo capsule: a cylinder (radius size[0], half-height size[1]) with hemispherical ends.

    The capsule is the union of the open tube and two full spheres at z = +-half_height; the nearest
    positive intersection with any of them is the entry point into the union.
    """
    radius, half_height = size[0], size[1]
    candidates = list(_intersect_tube(origin, direction, radius, half_height))
    for cap_z in (half_height, -half_height):
        centre_offset = (origin[0], origin[1], origin[2] - cap_z)
        candidates += list(_round_roots(centre_offset, direction, radius * radius))
    return _nearest_positive(*candidates)


_INTERSECTORS = {
    GEOM_PLANE: _intersect_plane,
    GEOM_SPHERE: _intersect_sphere,
    GEOM_CAPSULE: _intersect_capsule,
    GEOM_ELLIPSOID: _intersect_ellipsoid,
    GEOM_CYLINDER: _intersect_cylinder,
    GEOM_BOX: _intersect_box,
}


def _local_normal(geom_type, point, size):
    """Outward surface normal (unnormalised) at `point` (..., 3) on the surface, in the geom frame, for one
    geom per element of the leading shape; `geom_type` selects the formula. Runs once per pixel, not per
    (pixel, geom), so it computes every formula and selects."""
    px, py, pz = point[..., 0], point[..., 1], point[..., 2]
    zeros = jnp.zeros_like(px)
    ones = jnp.ones_like(px)
    radius, half_height = size[..., 0], size[..., 1]
    plane = jnp.stack([zeros, zeros, ones], -1)
    sphere = point
    ellipsoid = point / (size * size)
    # Box: the face whose normalised coordinate is largest in magnitude.
    scaled = jnp.abs(point) / size
    face_axis = jnp.argmax(scaled, axis=-1)
    box = jax.nn.one_hot(face_axis, 3, dtype=point.dtype) * jnp.sign(point)
    # Cylinder: a cap when the point is nearer the cap plane than the side (relative to the sizes).
    radial = jnp.sqrt(px * px + py * py)
    on_cap = (half_height - jnp.abs(pz)) < (radius - radial)
    cylinder = jnp.where(on_cap[..., None], jnp.stack([zeros, zeros, jnp.sign(pz)], -1),
                         jnp.stack([px, py, zeros], -1))
    # Capsule: away from the nearest point on its axis segment.
    capsule = point - jnp.stack([zeros, zeros, jnp.clip(pz, -half_height, half_height)], -1)
    by_type = {GEOM_PLANE: plane, GEOM_SPHERE: sphere, GEOM_CAPSULE: capsule, GEOM_ELLIPSOID: ellipsoid,
               GEOM_CYLINDER: cylinder, GEOM_BOX: box}
    normal = plane
    for code, value in by_type.items():
        normal = jnp.where((geom_type == code)[..., None], value, normal)
    return normal


def _min_and_argmin(t: jax.Array, first_index: int):
    """(min, argmin + first_index) over the last axis in ONE variadic reduction, so the fused intersection
    that produces `t` is evaluated once (jnp.min and jnp.argmin would be two reductions over it). Ties go to
    the lower index."""
    index = jax.lax.broadcasted_iota(jnp.int32, t.shape, t.ndim - 1) + first_index

    def keep_nearer(a, b):
        (t_a, i_a), (t_b, i_b) = a, b
        take_a = (t_a < t_b) | ((t_a == t_b) & (i_a < i_b))
        return jnp.where(take_a, t_a, t_b), jnp.where(take_a, i_a, i_b)

    return jax.lax.reduce((t, index), (jnp.array(jnp.inf, t.dtype), jnp.array(0, jnp.int32)), keep_nearer,
                          (t.ndim - 1,))


def _group_inputs(origin, direction, sizes, start, stop):
    """Slices of the per-geom component arrays for one type group (trailing axis = geoms)."""
    return ([c[..., start:stop] for c in origin], [c[..., start:stop] for c in direction],
            [sizes[start:stop, k] for k in range(3)])


def _nearest_hit(scene: Scene, origin, direction):
    """Nearest hit over all geoms. `origin` and `direction` are (x, y, z) component arrays whose trailing
    axis is the scene's geoms and whose leading axes are the rays (they broadcast).

    Returns (t, index into the scene's geoms (int32), hit), each shaped like the ray axes.
    """
    best_t = best_index = None
    for geom_type, start, stop in scene.type_slices:
        group_origin, group_direction, group_size = _group_inputs(origin, direction, scene.geom_sizes, start,
                                                                  stop)
        t = _INTERSECTORS[geom_type](group_origin, group_direction, group_size)
        group_t, group_index = _min_and_argmin(t, start)
        if best_t is None:
            best_t, best_index = group_t, group_index
        else:
            closer = group_t < best_t
            best_index = jnp.where(closer, group_index, best_index)
            best_t = jnp.where(closer, group_t, best_t)
    return best_t, best_index, jnp.isfinite(best_t)


def _any_hit(scene: Scene, origin, direction):
    """Whether each ray hits any geom (shadow rays); same layout as `_nearest_hit`."""
    blocked = None
    for geom_type, start, stop in scene.type_slices:
        t = _INTERSECTORS[geom_type](*_group_inputs(origin, direction, scene.geom_sizes, start, stop))
        group_blocked = jnp.any(jnp.isfinite(t), axis=-1)
        blocked = group_blocked if blocked is None else blocked | group_blocked
    return blocked


# ---------------------------------------------------------------------------------------------------------
# Rendering.
# ---------------------------------------------------------------------------------------------------------


class RenderOutput(NamedTuple):
    rgb: jax.Array  # (H, W, 3) uint8
    depth: jax.Array  # (H, W) float32 z-depth in metres (distance along the camera axis); +inf background
    segmentation: jax.Array  # (H, W) int32 MuJoCo geom id, -1 background


def _pixel_slopes(camera: Camera) -> tuple[jax.Array, jax.Array]:
    """Camera-frame x of each column (W,) and y of each row (H,) on the plane z = -1 (pixel centres)."""
    height, width = camera.height, camera.width
    focal_y = 0.5 * height / jnp.tan(0.5 * jnp.deg2rad(camera.fovy_deg.astype(jnp.float32)))
    focal_x = 0.5 * width / jnp.tan(0.5 * jnp.deg2rad(camera.fovx_deg.astype(jnp.float32)))
    column_x = (jnp.arange(width, dtype=jnp.float32) + 0.5 - 0.5 * width) / focal_x
    row_y = (0.5 * height - jnp.arange(height, dtype=jnp.float32) - 0.5) / focal_y
    return column_x, row_y


def camera_ray_directions(camera: Camera) -> jax.Array:
    """(H, W, 3) ray directions in the camera frame, with z = -1 (so t along them is the z-depth).

    Pixel (row i, col j) goes through its centre: x = (j + 0.5 - W/2) / fx to the right, y = (H/2 - i - 0.5) / fy
    up (row 0 is the top of the image, camera +y is up), fy = (H/2) / tan(fovy/2), fx = (W/2) / tan(fovx/2).
    """
    column_x, row_y = _pixel_slopes(camera)
    shape = (camera.height, camera.width)
    return jnp.stack([jnp.broadcast_to(column_x[None, :], shape), jnp.broadcast_to(row_y[:, None], shape),
                      -jnp.ones(shape, jnp.float32)], axis=-1)


def _rotate(matrix, vector):
    """(..., 3, 3) @ (..., 3) by broadcast multiply-adds (small per-geom or per-pixel tables only)."""
    return (matrix[..., 0] * vector[..., 0:1] + matrix[..., 1] * vector[..., 1:2]
            + matrix[..., 2] * vector[..., 2:3])


def render(scene: Scene, camera: Camera, geom_xpos: jax.Array, geom_xmat: jax.Array, *,
           shadows: bool = False) -> RenderOutput:
    """Renders one frame. geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3) or (ngeom, 9), from mjx.Data.

    Pure and traceable: use under jax.jit, and jax.vmap(render, in_axes=(None, None, 0, 0)) for a batch of
    states (or in_axes=(None, 0, 0, 0) with a batch of cameras). `shadows` is a Python bool.
    """
    height, width = camera.height, camera.width
    geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
    geom_xmat = jnp.asarray(geom_xmat, jnp.float32).reshape(geom_xpos.shape[0], 3, 3)
    lighting = scene.lighting
    camera_rotation = camera.rotation.astype(jnp.float32)
    camera_position = camera.position.astype(jnp.float32)

    if scene.num_geoms == 0:
        rgb = jnp.broadcast_to(jnp.round(jnp.clip(scene.background_rgb, 0, 1) * 255).astype(jnp.uint8),
                               (height, width, 3))
        return RenderOutput(rgb, jnp.full((height, width), jnp.inf, jnp.float32),
                            jnp.full((height, width), -1, jnp.int32))

    # Per-geom transforms, once per frame: everything is intersected in each geom's own frame.
    positions = geom_xpos[scene.geom_ids]  # (G, 3)
    rotations = geom_xmat[scene.geom_ids]  # (G, 3, 3) world-from-geom
    geom_from_world = jnp.swapaxes(rotations, -1, -2)
    # HIGHEST: on GPU a default-precision float32 matmul may run in TF32 (~1e-3 relative), which would move
    # silhouettes by a fraction of a pixel; these products are tiny, so full precision is free.
    geom_from_camera = jnp.matmul(geom_from_world, camera_rotation, precision=_HIGHEST)  # (G, 3, 3)
    origin_local = _rotate(geom_from_world, camera_position - positions)  # (G, 3): the camera, in each geom

    # The camera-frame direction of pixel (i, j) is (x_j, y_i, -1), so its direction in geom g is
    # M_g (x_j, y_i, -1) = (x_j M_g[:, 0] - M_g[:, 2]) + y_i M_g[:, 1]: a per-column table plus a per-row
    # table, one add per (ray, geom, component) instead of a 3x3 product.
    column_x, row_y = _pixel_slopes(camera)
    origin = tuple(origin_local[:, k] for k in range(3))  # each (G,), broadcast over (H, W, G)
    direction = tuple(
        row_y[:, None, None] * geom_from_camera[None, None, :, k, 1]
        + (column_x[None, :, None] * geom_from_camera[None, None, :, k, 0] - geom_from_camera[None, None, :, k, 2])
        for k in range(3))  # each (H, W, G)
    t, hit_index, hit = _nearest_hit(scene, origin, direction)  # (H, W)

    # Shading, once per pixel for the winning geom only.
    safe_t = jnp.where(hit, t, 0.0)
    hit_type = scene.geom_types[hit_index]
    hit_size = scene.geom_sizes[hit_index]
    hit_rotation = rotations[hit_index]  # (H, W, 3, 3)
    direction_world = _rotate(camera_rotation, camera_ray_directions(camera))  # (H, W, 3)
    point_world = camera_position + safe_t[..., None] * direction_world
    point_local = _rotate(jnp.swapaxes(hit_rotation, -1, -2), point_world - positions[hit_index])
    normal_world = _rotate(hit_rotation, _local_normal(hit_type, point_local, hit_size))
    normal_world = normal_world / jnp.maximum(jnp.linalg.norm(normal_world, axis=-1, keepdims=True), 1e-12)
    # Seen from behind (a camera inside a geom): light the side that faces the camera.
    facing_away = jnp.sum(normal_world * direction_world, -1, keepdims=True) > 0
    normal_world = jnp.where(facing_away, -normal_world, normal_world)

    lambert = jnp.maximum(-jnp.matmul(normal_world, lighting.light_directions.T, precision=_HIGHEST), 0.0)
    if shadows:
        towards_light = -lighting.light_directions[lighting.shadow_light_index]
        shadow_start = point_world + _SHADOW_BIAS * normal_world  # (H, W, 3)
        offset = [shadow_start[..., None, m] - positions[:, m] for m in range(3)]  # each (H, W, G)
        shadow_origin = tuple(sum(geom_from_world[:, k, m] * offset[m] for m in range(3)) for k in range(3))
        shadow_direction = tuple(sum(geom_from_world[:, k, m] * towards_light[m] for m in range(3))
                                 for k in range(3))  # each (G,)
        blocked = _any_hit(scene, shadow_origin, shadow_direction) & hit
        lit = jnp.where(blocked, 0.0, 1.0)
        lambert = lambert.at[..., lighting.shadow_light_index].multiply(lit)
    forward_world = -camera_rotation[:, 2]
    headlight = jnp.maximum(-jnp.sum(normal_world * forward_world, -1), 0.0)[..., None] * lighting.headlight_color
    irradiance = (lighting.ambient + jnp.matmul(lambert, lighting.light_colors, precision=_HIGHEST)
                  + headlight)  # (H, W, 3)
    color = jnp.where(hit[..., None], scene.geom_rgb[hit_index] * irradiance, scene.background_rgb)
    rgb = jnp.round(jnp.clip(color, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    depth = jnp.where(hit, t, jnp.inf)
    segmentation = jnp.where(hit, scene.geom_ids[hit_index], -1)
    return RenderOutput(rgb=rgb, depth=depth, segmentation=segmentation)


def render_batch(scene: Scene, camera: Camera, geom_xpos: jax.Array, geom_xmat: jax.Array, *,
                 shadows: bool = False) -> RenderOutput:
    """Renders a batch of states (B, ngeom, 3) / (B, ngeom, 3, 3) with one shared camera."""
    return jax.vmap(functools.partial(render, shadows=shadows), in_axes=(None, None, 0, 0))(
        scene, camera, geom_xpos, geom_xmat)


def save_png(path, rgb) -> None:
    """Writes an (H, W, 3) uint8 image (numpy or JAX) as PNG."""
    from PIL import Image  # host-only dependency, imported where it is needed

    array = np.asarray(rgb)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
        raise ValueError(f"save_png expects (H, W, 3) uint8, got {array.shape} {array.dtype}")
    Image.fromarray(array).save(path)


# ---------------------------------------------------------------------------------------------------------
# Benchmark.
# ---------------------------------------------------------------------------------------------------------


def benchmark_scene_xml(num_objects: int = 28, seed: int = 0) -> str:
    """An MJCF scene shaped like the WidowX task scene for timing: a floor, a table top, `num_objects` mixed
    primitives scattered over the table (about the geom count of the arm + objects), and a camera."""
    rng = np.random.default_rng(seed)
    kinds = ["sphere", "capsule", "box", "cylinder", "ellipsoid"]
    bodies = []
    for i in range(num_objects):
        kind = kinds[i % len(kinds)]
        x, y = rng.uniform(-0.25, 0.25, 2)
        z = 0.05 + rng.uniform(0, 0.2)
        size = {"sphere": "0.03", "capsule": "0.02 0.04", "box": "0.03 0.02 0.04", "cylinder": "0.025 0.04",
                "ellipsoid": "0.04 0.025 0.02"}[kind]
        r, g, b = rng.uniform(0.2, 1.0, 3)
        bodies.append(f'<body pos="{x:.3f} {y:.3f} {z:.3f}" euler="{rng.uniform(0, 90):.1f} '
                      f'{rng.uniform(0, 90):.1f} 0"><freejoint/><geom type="{kind}" size="{size}" '
                      f'rgba="{r:.2f} {g:.2f} {b:.2f} 1"/></body>')
    return f"""
<mujoco>
  <worldbody>
    <light dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.4 0.4 0.4 1"/>
    <geom name="table" type="box" pos="0 0 0.01" size="0.35 0.35 0.01" rgba="0.7 0.6 0.5 1"/>
    {''.join(bodies)}
    <camera name="benchmark" pos="-0.45 -0.45 0.45" xyaxes="1 -1 0 0.5 0.5 1"/>
  </worldbody>
</mujoco>"""


def benchmark_render(batch_sizes: Sequence[int] = (1, 8), height: int = 224, width: int = 224, *,
                     num_objects: int = 28, shadows: bool = False, repeats: int = 3) -> list[dict]:
    """Times jit(vmap(render)) on the benchmark scene for each batch size; prints and returns frames/s.

    Each batch renders distinct, slightly perturbed states (so nothing is cached across frames).
    """
    mj_model = mujoco.MjModel.from_xml_string(benchmark_scene_xml(num_objects))
    scene = scene_from_model(mj_model)
    camera = camera_from_model(mj_model, "benchmark", width, height)
    mj_data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, mj_data)
    base_xpos = jnp.asarray(mj_data.geom_xpos, jnp.float32)
    base_xmat = jnp.asarray(mj_data.geom_xmat, jnp.float32).reshape(-1, 3, 3)
    render_fn = jax.jit(functools.partial(render_batch, shadows=shadows))
    device = jax.devices()[0]
    print(f"benchmark_render: {scene.num_geoms} geoms, {height}x{width}, shadows={shadows}, "
          f"device={device.platform}:{device.device_kind}")
    print(f"{'batch':>8} {'compile_s':>10} {'ms/batch':>10} {'frames/s':>12}")
    results = []
    for batch_size in batch_sizes:
        offsets = 0.01 * jax.random.normal(jax.random.PRNGKey(batch_size), (batch_size, 1, 3))
        xpos = base_xpos[None] + offsets
        xmat = jnp.broadcast_to(base_xmat, (batch_size,) + base_xmat.shape)
        start = time.perf_counter()
        jax.block_until_ready(render_fn(scene, camera, xpos, xmat))
        compile_s = time.perf_counter() - start
        timings = []
        for repeat in range(repeats):
            xpos_r = xpos + 1e-4 * (repeat + 1)
            start = time.perf_counter()
            jax.block_until_ready(render_fn(scene, camera, xpos_r, xmat))
            timings.append(time.perf_counter() - start)
        seconds = min(timings)
        row = {"batch": batch_size, "height": height, "width": width, "num_geoms": scene.num_geoms,
               "compile_s": compile_s, "seconds_per_batch": seconds, "frames_per_s": batch_size / seconds}
        results.append(row)
        print(f"{batch_size:>8} {compile_s:>10.2f} {1e3 * seconds:>10.2f} {row['frames_per_s']:>12.1f}")
    return results


def main(argv: Sequence[str] | None = None) -> None:
    parser = ArgumentParser(description="Time the JAX renderer (frames/s) on a ~30-geom scene.")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--num-objects", type=int, default=28)
    parser.add_argument("--shadows", action="store_true")
    args = parser.parse_args(argv)
    benchmark_render(args.batch_sizes, args.height, args.width, num_objects=args.num_objects,
                     shadows=args.shadows)


if __name__ == "__main__":
    main()
