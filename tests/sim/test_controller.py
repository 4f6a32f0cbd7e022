"""Controller: kinematics against MuJoCo, and commanded end-effector targets reached in the sim."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from anchorvla_jax.sim import controller, scene
from tests.sim.conftest import SMALL_BATCH


def test_forward_kinematics_matches_mujoco_site():
    model = scene.build_model()
    data = mujoco.MjData(model)
    index = scene.scene_index(model)
    rng = np.random.default_rng(0)
    lo = np.array([low for low, _ in scene.JOINT_LIMITS]) * 0.8
    hi = np.array([h for _, h in scene.JOINT_LIMITS]) * 0.8
    fk = jax.jit(controller.tcp_pose)
    for _ in range(5):
        q = rng.uniform(lo, hi)
        data.qpos[index.arm_qpos_adr] = q
        mujoco.mj_kinematics(model, data)
        pos, rot = fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(pos, data.site_xpos[index.tcp_site], atol=1e-5)
        np.testing.assert_allclose(rot, data.xmat[index.gripper_body].reshape(3, 3), atol=1e-5)


def test_rotation_conversions_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(5):
        v = rng.normal(size=3)
        v = v / np.linalg.norm(v) * rng.uniform(0.01, 3.0)
        rot = controller.axis_angle_to_matrix(jnp.asarray(v))
        np.testing.assert_allclose(controller.matrix_to_axis_angle(rot), v, atol=1e-5)
        rpy = rng.uniform(-1.2, 1.2, size=3)
        np.testing.assert_allclose(controller.matrix_to_rpy(controller.rpy_to_matrix(jnp.asarray(rpy))), rpy, atol=1e-5)


def _rotation_angle_deg(a, b):
    return np.degrees(np.linalg.norm(np.asarray(controller.matrix_to_axis_angle(jnp.asarray(a @ b.T)))))


def test_commanded_targets_are_reached_across_the_workspace(physics_env):
    """Each round sends every env one delta action to a new pose (up to 0.2 m and 70 degrees away),
    then holds (zero actions) for 12 steps; the measured TCP must be within 5 mm and 3 degrees of the
    commanded target. The drives are overdamped (kd / kp ~ 0.2-0.3 s, as in SimplerEnv), so large
    jumps need ~2 s to settle."""
    env = physics_env
    state = env.reset(jax.random.PRNGKey(0), np.zeros(SMALL_BATCH, int), np.zeros(SMALL_BATCH, int))
    down = controller.BRIDGE_DEFAULT_ROT
    rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = lambda a: np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rounds = [
        [((0.22, -0.12, 0.05), rz(0.4)), ((0.40, 0.12, 0.04), rz(-0.5)), ((0.30, 0.0, 0.18), np.eye(3)),
         ((0.36, -0.08, 0.10), ry(0.3))],
        [((0.40, -0.10, 0.12), rz(1.2)), ((0.24, 0.10, 0.03), rz(-0.3) @ ry(-0.2)), ((0.33, 0.05, 0.06), rz(0.8)),
         ((0.28, -0.02, 0.14), ry(-0.3))],
    ]
    hold = np.tile(np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32), (SMALL_BATCH, 1))
    for poses in rounds:
        target_pos = np.asarray(state.info["target_pos"])
        target_rot = np.asarray(state.info["target_rot"])
        actions = hold.copy()
        commanded = []
        for b, (p, r) in enumerate(poses):
            rot = r @ down
            commanded.append((np.array(p), rot))
            actions[b, :3] = np.array(p) - target_pos[b]
            actions[b, 3:6] = np.asarray(controller.matrix_to_axis_angle(jnp.asarray(rot @ target_rot[b].T)))
        state = env.step(state, actions)
        for _ in range(12):
            state = env.step(state, hold)
        assert np.asarray(state.info["ik_ok"]).all()
        tcp_pos, tcp_rot = (np.asarray(x) for x in env.tcp(state))
        for b, (p, rot) in enumerate(commanded):
            assert np.linalg.norm(tcp_pos[b] - p) < 5e-3, (b, tcp_pos[b], p)
            assert _rotation_angle_deg(tcp_rot[b], rot) < 3.0, b


def test_gripper_action_mapping():
    lo, hi = scene.FINGER_TARGET_RANGE
    np.testing.assert_allclose(controller.gripper_action_to_finger_target(jnp.array([-1.0, 0.0, 1.0, 5.0])),
                               [lo, (lo + hi) / 2, hi, hi], atol=1e-7)
