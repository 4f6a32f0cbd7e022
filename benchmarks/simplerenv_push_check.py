"""The push-only policy's test in SimplerEnv's own physics: SAPIEN 2 (PhysX), SimplerEnv's collision meshes, densities,
frictions and scene settings, SimplerEnv's `PutOnInSceneEnv.evaluate` rule; the canonical layouts of spoon/towel and
carrot/plate. Answers whether a policy that never grasps can meet SimplerEnv's rule in SimplerEnv's geometry (issue
17 acceptance 2), independently of this project's MuJoCo model.

    pip install --target /tmp/sap sapien==2.2.2 transforms3d "setuptools<70"   # not a project dependency
    git -C <ManiSkill2_real2sim> show HEAD:data/custom/models/<model>/collision.obj > <dir>/<model>.obj  # 4 models
    PYTHONPATH=/tmp/sap:. python benchmarks/simplerenv_push_check.py --models <dir>

What is SimplerEnv's (mani_skill2_real2sim, put_on_in_scene.py / move_near_in_scene.py / base_env.py /
sapien_env.py): the meshes (`add_multiple_collisions_from_file`, scale 1), the densities of
info_bridge_custom_v0.json, object friction 0.5 / 0.5 and restitution 0, the scene's default friction 1.0 (the table),
500 Hz, TGS, 25 position / 1 velocity solver iterations, PCM off, contact offset 5 mm; the drop with x/y rotation
locked, then the settle unlocked; success at the last step: the COM offset's xy within the target's bbox half
diagonal + 3 mm, its z above 0 and at most the two bbox half heights + 2 cm above, and for the carrot no contact with
impulse > 1e-6 with anything but the plate and the robot (the spoon task does not ask it).
What is not: the robot. The closed gripper is one box of this project's closed finger pads (scene.FINGER_PAD_HALF,
3 mm gap), friction 2.0 (SimplerEnv's finger material), locked rotation, 5 kg, its velocity set every 2 ms substep
to track a target moved linearly over each 0.2 s control step (a stiff arm); the arm's links are absent; its xy is
kept within `--reach` of the robot base. The policy is `expert.pusher_action`'s: start 5 cm behind the source on
the line to the target, pads' bottom 4 mm above the table, then each step move the target by the source-to-target
offset, at most 3 cm; 60 steps. The table is SAPIEN's ground plane; the drop is from 5 cm (source) and 2 cm (target)
instead of 0.5 m.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import sapien.core as sapien
from transforms3d.euler import euler2quat
from transforms3d.quaternions import quat2mat

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.sim import scene, tasks

MODELS = {0: ("bridge_spoon_generated_modified", "table_cloth_generated_shorter"),
          1: ("bridge_carrot_generated_modified", "bridge_plate_objaverse_larger")}
REQUIRES_ONLY_TARGET_CONTACT = {0: False, 1: True}  # put_on_in_scene.py: the spoon's evaluate passes False
STEPS, SUBSTEPS, MAX_STEP, STANDOFF, Z_WINDOW = 60, 100, 0.03, 0.05, 0.02


def scene_config() -> sapien.SceneConfig:
    cfg = sapien.SceneConfig()
    cfg.default_dynamic_friction = cfg.default_static_friction = 1.0
    cfg.default_restitution = 0.0
    cfg.contact_offset = 0.005  # MoveNearInSceneEnv's, inherited by PutOnInSceneEnv
    cfg.enable_pcm = False
    cfg.solver_iterations = 25
    cfg.enable_tgs = True
    cfg.solver_velocity_iterations = 1
    return cfg


def run_episode(engine, cfg, task, layout, models_dir, db, reach):
    (sx, sy), syaw, (tx, ty), tyaw = layout
    src_name, tgt_name = MODELS[task]
    sc = engine.create_scene(cfg)
    sc.set_timestep(1 / 500)
    sc.add_ground(0.0)
    material = sc.create_physical_material(0.5, 0.5, 0.0)
    actors = []
    for name, x, y, yaw, z in ((src_name, sx, sy, syaw, 0.05), (tgt_name, tx, ty, tyaw, 0.02)):
        builder = sc.create_actor_builder()
        builder.add_multiple_collisions_from_file(filename=f"{models_dir}/{name}.obj", scale=[1.0] * 3,
                                                  material=material, density=db[name].get("density", 1000))
        actor = builder.build(name=name)
        actor.set_pose(sapien.Pose([x, y, z], euler2quat(0, 0, yaw)))
        actor.lock_motion(0, 0, 0, 1, 1, 0)
        actors.append(actor)
    for _ in range(250):
        sc.step()
    for actor in actors:
        actor.lock_motion(0, 0, 0, 0, 0, 0)
        actor.set_pose(actor.pose)
        actor.set_velocity(np.zeros(3))
        actor.set_angular_velocity(np.zeros(3))
    for _ in range(250):
        sc.step()
    src, tgt = actors

    def com(actor):
        return actor.pose.transform(actor.cmass_local_pose).p

    def half_bbox(actor, name):
        box = db[name]["bbox"]
        return quat2mat(actor.pose.q) @ ((np.asarray(box["max"]) - np.asarray(box["min"])) / 2)

    tgt_half, src_half = half_bbox(tgt, tgt_name), half_bbox(src, src_name)
    pad_x, pad_y, pad_z = scene.FINGER_PAD_HALF  # along the gripper (vertical here), thickness, width
    half = (pad_z, 2 * pad_y + 0.0015, pad_x)
    builder = sc.create_actor_builder()
    builder.add_box_collision(half_size=half, material=sc.create_physical_material(2.0, 2.0, 0.0))
    builder.set_mass_and_inertia(5.0, sapien.Pose(), [1e-2] * 3)
    pusher = builder.build(name="pusher")
    pusher.lock_motion(0, 0, 0, 1, 1, 1)
    push_z = 0.004 + half[2]
    offset = com(tgt)[:2] - com(src)[:2]
    target = np.array([*(com(src)[:2] - STANDOFF * offset / np.linalg.norm(offset)), push_z])
    pusher.set_pose(sapien.Pose(target))

    def success():
        d = com(src) - com(tgt)
        ok = (np.linalg.norm(d[:2]) <= np.linalg.norm(tgt_half[:2]) + 0.003 and d[2] > 0
              and d[2] - tgt_half[2] - src_half[2] <= Z_WINDOW)
        if ok and REQUIRES_ONLY_TARGET_CONTACT[task]:
            for contact in sc.get_contacts():
                names = {contact.actor0.name, contact.actor1.name}
                if src_name in names and not names & {tgt_name, "pusher"} and contact.points:
                    if np.linalg.norm(np.sum([p.impulse for p in contact.points], axis=0)) > 1e-6:
                        ok = False
        return bool(ok)

    ever = False
    for _ in range(STEPS):
        delta = np.array([*(pusher.pose.p[:2] + com(tgt)[:2] - com(src)[:2]), push_z]) - target
        delta *= min(1.0, MAX_STEP / (np.linalg.norm(delta) + 1e-9))
        start, target = target, target + delta
        if np.linalg.norm(target[:2]) > reach:
            target[:2] *= reach / np.linalg.norm(target[:2])
        for k in range(SUBSTEPS):
            goal = start + (k + 1) / SUBSTEPS * (target - start)
            pusher.set_velocity((goal - pusher.pose.p) * 500)
            sc.step()
        ever |= success()
    final = success()
    d = com(src) - com(tgt)
    return final, ever, float(np.linalg.norm(d[:2])), float(d[2])


def main() -> int:
    parser = ArgumentParser()
    parser.add_argument("--models", required=True, help="folder of <model>.obj: SimplerEnv's collision meshes")
    parser.add_argument("--info", default="../shared/data/simplerenv_bridge/info_bridge_custom_v0.json")
    parser.add_argument("--reach", type=float, default=0.55, help="the pusher's xy distance from the base, at most")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    db = json.load(open(args.info))
    layouts = tasks.canonical_layouts()
    engine, cfg = sapien.Engine(), scene_config()
    summary = {}
    for task in MODELS:
        rows = [run_episode(engine, cfg, task, (layouts["source_xy"][task, e], layouts["source_yaw"][task, e],
                                                layouts["target_xy"][task, e], layouts["target_yaw"][task, e]),
                            args.models, db, args.reach) for e in range(tasks.NUM_CANONICAL_EPISODES)]
        summary[tasks.TASK_NAMES[task]] = {"final": [r[0] for r in rows], "ever": [r[1] for r in rows],
                                           "xy": [r[2] for r in rows], "dz": [r[3] for r in rows]}
        print(f"{tasks.TASK_NAMES[task]}: push-only final-step successes {sum(r[0] for r in rows)}/24, "
              f"ever {sum(r[1] for r in rows)}/24; successful episodes {[e for e, r in enumerate(rows) if r[0]]}",
              flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
