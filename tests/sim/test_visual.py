"""SimplerEnv's visual matching (`sim.visual`): the composited frame against the photo resized here with PIL,
the robot's silhouette against REFERENCE 3.7's pinhole model (computed here from the SAPIEN camera pose, not
from the ray caster's camera), and the env's render function as the env's step calls it. (Where the packaged
photos and the colours come from is checked against SimplerEnv's assets by benchmarks/visual_provenance.py,
which needs those assets: nothing here reads outside the repository.)

Host MuJoCo poses the scene (mj_forward), so no MJX step is compiled; one 224x224 render of six scenes (batched)
is compiled once for the module, the env's render function once at 40x30."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from PIL import Image

from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import scene, tasks, visual

SIZE = 224  # the policy's input


def _pose_scene(mj_model, task: int, waist_offset: float = 0.0) -> mujoco.MjData:
    """The task's first canonical layout with the robot at its initial pose (+ a waist rotation), on the host."""
    index = scene.scene_index(mj_model)
    data = mujoco.MjData(mj_model)
    init_q = np.array(scene.INIT_QPOS_SINK if task == tasks.EGGPLANT else scene.INIT_QPOS_FLAT)
    init_q[0] += waist_offset
    data.qpos[index.arm_qpos_adr] = init_q[:6]
    data.qpos[index.finger_qpos_adr] = init_q[6:]
    layouts = tasks.canonical_layouts()
    adr = int(index.source_qpos_adr[task])
    yaw = float(layouts["source_yaw"][task, 0])
    data.qpos[adr:adr + 7] = [*layouts["source_xy"][task, 0], tasks.SOURCE_REST_Z[task], np.cos(yaw / 2), 0, 0,
                              np.sin(yaw / 2)]
    target = [*layouts["target_xy"][task, 0], tasks.TARGET_REST_Z[task]]
    if index.target_qpos_adr[task] >= 0:  # a free target
        adr = int(index.target_qpos_adr[task])
        data.qpos[adr:adr + 7] = [*target, 1, 0, 0, 0]
    else:
        data.mocap_pos[int(index.target_mocap[task])] = target
    mujoco.mj_forward(mj_model, data)
    return data


def _project(points, scene_name: str, width: int, height: int) -> np.ndarray:
    """REFERENCE 3.7's pinhole model: SAPIEN camera pose (axes forward, left, up), fx = fy = 623.588,
    cx = 319.501, cy = 239.545 at 640x480 (pixel centres at integers), scaled to width x height."""
    position, quat = scene.CAMERA_FLAT if scene_name == "flat" else scene.CAMERA_SINK
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(quat) / np.linalg.norm(quat))
    local = (np.asarray(points) - np.asarray(position)) @ rotation.reshape(3, 3)
    forward, left, up = local[..., 0], local[..., 1], local[..., 2]
    col, row = 319.501 + 623.588 * (-left / forward), 239.545 + 623.588 * (-up / forward)
    return np.stack([(col + 0.5) * width / 640 - 0.5, (row + 0.5) * height / 480 - 0.5], -1)


def _photo(scene_name: str, width: int, height: int) -> np.ndarray:
    """The packaged photo resized here with the training pipeline's default (PIL box)."""
    image = Image.open(visual.ASSET_DIR / visual.SCENE_PHOTOS[scene_name]).convert("RGB")
    assert image.size == (640, 480)
    return np.asarray(image.resize((width, height), Image.BOX))


# (task, waist offset): every task at the initial pose, and the arm swung sideways once per scene, so that
# the gripper sits far from the image centre where a wrong horizontal field of view would misplace it.
CASES = ((0, 0.0), (1, 0.0), (2, 0.0), (3, 0.0), (1, 0.35), (3, -0.5))


@pytest.fixture(scope="module")
def frames():
    mj_model = scene.build_model()
    visual_scene = visual.build_visual_scene(mj_model, SIZE, SIZE)
    posed = [_pose_scene(mj_model, task, offset) for task, offset in CASES]
    xpos = jnp.asarray(np.stack([d.geom_xpos for d in posed]), jnp.float32)
    xmat = jnp.asarray(np.stack([d.geom_xmat for d in posed]), jnp.float32)
    task_ids = jnp.asarray([task for task, _ in CASES])
    out = jax.jit(jax.vmap(lambda p, r, t: visual.render_frame(visual_scene, p, r, t)))(xpos, xmat, task_ids)
    return mj_model, posed, jax.device_get(out)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_background_is_the_resized_photo_and_the_gripper_is_where_simpler_env_puts_it(frames, case):
    """Issue 17 acceptance 4."""
    mj_model, posed, out = frames
    task, _ = CASES[case]
    data, rgb, segmentation = posed[case], out.rgb[case], out.segmentation[case]
    scene_name = tasks.SCENE_OF_TASK[task]
    index = scene.scene_index(mj_model)
    background = segmentation < 0
    # Background: the photo, pixel for pixel, and most of the frame.
    matches = np.all(rgb == _photo(scene_name, SIZE, SIZE), axis=-1)
    assert matches[background].mean() >= 0.99, f"case {case}: {matches[background].mean():.4f} of background = photo"
    assert 0.80 <= background.mean() <= 0.99, f"case {case}: background fraction {background.mean():.3f}"
    # What is drawn: robot links and this task's objects only.
    drawn = set(np.unique(segmentation[~background]).tolist())
    allowed = set(index.robot_geoms.tolist()) | {int(index.source_geom[task])}
    if scene_name == "flat":
        allowed.add(int(index.target_geom[task]))
    assert drawn <= allowed, f"case {case}: unexpected geoms {sorted(drawn - allowed)} drawn"

    def pixel(point):
        col, row = np.round(_project(point, scene_name, SIZE, SIZE)).astype(int)
        assert 0 <= row < SIZE and 0 <= col < SIZE, f"case {case}: {point} projects outside the frame"
        return row, col

    # Each finger's centre projects onto that finger (drawn fingers are convex boxes around the pad centres).
    for pad in (int(index.left_pad_geoms[0]), int(index.right_pad_geoms[0])):
        row, col = pixel(data.geom_xpos[pad])
        window = segmentation[max(row - 1, 0):row + 2, max(col - 1, 0):col + 2]
        assert np.any(window == pad), f"case {case}: finger geom {pad} not at its projection ({row}, {col})"
    # The TCP (between the open fingers) lies within the robot's silhouette along its row and its column.
    row, col = pixel(data.site_xpos[index.tcp_site])
    robot = np.isin(segmentation, index.robot_geoms)
    cols, rows = np.nonzero(robot[row])[0], np.nonzero(robot[:, col])[0]
    assert cols.size and cols.min() < col < cols.max(), f"case {case}: TCP ({row}, {col}) outside row span"
    assert rows.size and rows.min() < row, f"case {case}: TCP ({row}, {col}) above the robot"
    # The source object is drawn where the camera model puts its centre.
    source = int(index.source_geom[task])
    row, col = pixel(data.geom_xpos[source])
    assert segmentation[row, col] == source, f"case {case}: source at ({row}, {col}) shows {segmentation[row, col]}"


def test_env_render_fn_composites_over_the_photo():
    """The env's default render function, vmapped as the env's step does, at a small non-square size (the
    fixture above covers 224): the background is the photo resized along both axes, as a policy resizes
    640x480, and the robot is drawn."""
    mj_model = scene.build_model()
    width, height = 40, 30
    render_fn = env_lib.default_render_fn(mj_model, width, height)
    posed = [_pose_scene(mj_model, task) for task in (1, 3)]
    xpos = jnp.asarray(np.stack([d.geom_xpos for d in posed]), jnp.float32)
    xmat = jnp.asarray(np.stack([d.geom_xmat for d in posed]), jnp.float32)
    frames = np.asarray(jax.jit(jax.vmap(render_fn))(xpos, xmat, jnp.asarray([1, 3])))
    assert frames.shape == (2, height, width, 3) and frames.dtype == np.uint8
    for frame, scene_name in zip(frames, ("flat", "sink")):
        equal = np.mean(np.all(frame == _photo(scene_name, width, height), axis=-1))
        assert 0.8 < equal < 0.99, f"{scene_name}: {equal:.3f} of the pixels are the photo's"


def test_resize_photo_is_the_training_resize():
    from anchorvla_jax.data import transforms

    photo = visual.load_photo("sink")
    np.testing.assert_array_equal(visual.resize_photo(photo, 56, 56), transforms.preprocess_image_array(photo, 56))
    with pytest.raises(ValueError, match="PIL only"):
        visual.resize_photo(photo, 56, 42, backend="opencv")
