"""How well the drawn robot (`sim.visual.ROBOT_SHAPES`, boxes) matches SimplerEnv's WidowX link meshes:
silhouette IoU in SimplerEnv's 640x480 camera, for both initial poses and random arm poses.

    MUJOCO_GL=egl PYTHONPATH=. python benchmarks/visual_silhouette.py \\
        --meshes <ManiSkill2_real2sim>/mani_skill2_real2sim/assets/descriptions/widowx_description/meshes_wx250s

The reference is MuJoCo's OpenGL renderer (segmentation) of our scene with the wx250s STL meshes added as
visual geoms at `wx250s.urdf`'s visual origins (the meshes are not part of this project; any checkout of
simpler-env/ManiSkill2_real2sim has them). Ours is `visual.render_frame` at 640x480 (square pixels there).
"""

from __future__ import annotations

import argparse
import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.sim import scene, visual  # noqa: E402

# wx250s.urdf <visual> of each link, by our body name: (mesh, rpy, xyz); mesh scale 0.001.
URDF_VISUALS = {
    "base_link": [("1-Base", (0, 0, np.pi / 2), (0, 0, 0))],
    "waist_link": [("2-Shoulder", (0, 0, np.pi / 2), (0, 0, -0.003))],
    "shoulder_link": [("3-UA", (0, 0, np.pi / 2), (0, 0, 0))],
    "elbow_link": [("4-UF", (0, 0, 0), (0, 0, 0))],
    "forearm_roll_link": [("5-LF", (np.pi, 0, 0), (0, 0, 0))],
    "wrist_angle_link": [("6-Wrist", (0, 0, np.pi / 2), (0, 0, 0))],
    # gripper, gripper_prop and gripper_bar links are fixed to gripper_link (= our wrist_rotate_link)
    "wrist_rotate_link": [("7-Gripper", (0, 0, np.pi / 2), (-0.02, 0, 0)),
                          ("8-Gripper-Prop", (0, 0, np.pi / 2), (0.043 + 0.0055 - 0.0685, 0, 0)),
                          ("9-Gripper-Bar", (0, 0, np.pi / 2), (0.043 - 0.063, 0, 0))],
    "left_finger_link": [("10-Finger", (np.pi, np.pi, 0), (0, 0.005, 0))],
    "right_finger_link": [("10-Finger", (0, np.pi, 0), (0, -0.005, 0))],
}
MESH_GROUP = 4
MIN_VISIBLE_FRACTION = 0.01  # poses where the meshes cover less of the frame are listed but not averaged


def reference_model(mesh_dir: pathlib.Path) -> mujoco.MjModel:
    spec = scene.build_spec()
    names = sorted({mesh for visuals in URDF_VISUALS.values() for mesh, _, _ in visuals})
    for name in names:
        if not (mesh_dir / f"WXSA-250-M-{name}.stl").is_file():
            raise FileNotFoundError(f"{mesh_dir}/WXSA-250-M-{name}.stl not found: "
                                    "pass --meshes <the wx250s mesh folder>")
        spec.add_mesh(name=name, file=str(mesh_dir / f"WXSA-250-M-{name}.stl"), scale=[0.001, 0.001, 0.001])
    # URDF rpy = rotations about the fixed axes x, then y, then z: MuJoCo's extrinsic "XYZ".
    spec.compiler.eulerseq = "XYZ"
    for body_name, visuals in URDF_VISUALS.items():
        body = spec.body(body_name)
        if body is None:
            raise ValueError(f"body {body_name!r} not in scene.build_spec()")
        for mesh, r, p in visuals:
            geom = body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh, pos=list(p), mass=0, contype=0,
                                 conaffinity=0, group=MESH_GROUP)
            geom.alt.type = mujoco.mjtOrientation.mjORIENTATION_EULER
            geom.alt.euler = list(r)
    return spec.compile()


def arm_poses(random_per_scene: int, seed: int):
    """Each scene's initial pose, then random ones: joints + N(0, 0.25) rad, the shoulder leaned forward by
    U(0, 0.8) rad and the elbow bent back by half of it (reaching towards the table, as in an episode: the
    upper arm and forearm come into view), fingers uniform in their range."""
    rng = np.random.default_rng(seed)
    for scene_name, initial in (("flat", scene.INIT_QPOS_FLAT), ("sink", scene.INIT_QPOS_SINK)):
        yield scene_name, np.asarray(initial, float)
        for _ in range(random_per_scene):
            q = np.asarray(initial, float) + np.concatenate([rng.normal(0, 0.25, 6), [0, 0]])
            lean = rng.uniform(0.0, 0.8)
            q[1] += lean
            q[2] -= 0.5 * lean
            q[6:] = rng.uniform(*scene.FINGER_RANGE)
            yield scene_name, q


def set_arm(mj_model, data, q):
    index = scene.scene_index(mj_model)
    data.qpos[index.arm_qpos_adr] = q[:6]
    data.qpos[index.finger_qpos_adr] = q[6:]
    mujoco.mj_forward(mj_model, data)


def main() -> None:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", type=pathlib.Path, required=True, help="folder of WXSA-250-M-*.stl")
    parser.add_argument("--random-poses", type=int, default=7, help="random arm poses per scene")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    width, height = visual.SIMPLER_ENV_IMAGE_SIZE
    ref_model, model = reference_model(args.meshes.resolve()), scene.build_model()
    ref_data, data = mujoco.MjData(ref_model), mujoco.MjData(model)
    renderer = mujoco.Renderer(ref_model, height, width)
    renderer.enable_segmentation_rendering()
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[MESH_GROUP] = 1
    option.sitegroup[:] = 0
    visual_scene = visual.build_visual_scene(model, width, height)
    frame = jax.jit(lambda xpos, xmat, task: visual.render_frame(visual_scene, xpos, xmat, task).segmentation)
    robot_geoms = scene.scene_index(model).robot_geoms
    print(f"{'pose':>4} {'scene':>5} {'IoU':>6} {'mesh px':>8} {'ours px':>8}")
    ious = []
    for i, (scene_name, q) in enumerate(arm_poses(args.random_poses, args.seed)):
        set_arm(ref_model, ref_data, q)
        set_arm(model, data, q)
        renderer.update_scene(ref_data, camera=visual.SCENE_CAMERAS[scene_name], scene_option=option)
        theirs = renderer.render()[..., 0] >= 0
        task = 3 if scene_name == "sink" else 0
        ours = np.isin(np.asarray(frame(jnp.asarray(data.geom_xpos), jnp.asarray(data.geom_xmat), task)), robot_geoms)
        iou = float((ours & theirs).sum() / max((ours | theirs).sum(), 1))
        counted = theirs.mean() >= MIN_VISIBLE_FRACTION
        if counted:
            ious.append(iou)
        print(f"{i:>4} {scene_name:>5} {iou:>6.3f} {int(theirs.sum()):>8} {int(ours.sum()):>8}"
              + ("" if counted else "  (robot < 1% of the frame: not counted)"))
    print(f"mean IoU {np.mean(ious):.3f} over the {len(ious)} poses where the robot covers >= 1% of the frame")


if __name__ == "__main__":
    main()
