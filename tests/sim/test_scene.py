"""The scene's model as `scene.build_spec` (mujoco.MjSpec) compiles it, against a reviewed reference MJCF
(tests/sim/data/scene_reference.xml): a refactor of the builder that changes the model by accident fails here.

When the model changes on purpose, regenerate the reference and review its diff:
    PYTHONPATH=$PWD python -c "from anchorvla_jax.sim import scene; \
open('tests/sim/data/scene_reference.xml', 'w').write(scene.build_spec().to_xml())"

C engine only (no MJX compile); about a second."""

import pathlib

import mujoco
import numpy as np

from anchorvla_jax.sim import scene

REFERENCE = pathlib.Path(__file__).parent / "data" / "scene_reference.xml"

# Model arrays compared element for element (sizes, poses, masses, contact and actuator settings).
COMPARED_FIELDS = (
    "qpos0", "body_parentid", "body_pos", "body_quat", "body_mass", "body_inertia", "body_mocapid", "body_gravcomp",
    "jnt_type", "jnt_bodyid", "jnt_axis", "jnt_range", "jnt_limited", "dof_armature",
    "geom_type", "geom_bodyid", "geom_size", "geom_pos", "geom_quat", "geom_group", "geom_contype",
    "geom_conaffinity", "geom_condim", "geom_priority", "geom_friction", "geom_solref", "geom_solimp", "geom_rgba",
    "pair_geom1", "pair_geom2", "pair_dim", "pair_friction", "pair_solref", "pair_solimp",
    "actuator_trnid", "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange", "actuator_forcerange",
    "actuator_ctrllimited", "actuator_forcelimited", "eq_type", "eq_obj1id", "eq_obj2id", "eq_data",
    "cam_pos", "cam_quat", "cam_fovy", "site_pos", "site_bodyid",
)
COUNTS = ("nbody", "ngeom", "njnt", "nq", "nv", "nu", "nmocap", "npair", "nexclude", "neq", "ncam", "nsite", "nlight")


def _names(model, obj, count):
    return [mujoco.mj_id2name(model, obj, i) for i in range(count)]


def _assert_same_model(built, reference):
    for count in COUNTS:
        assert getattr(built, count) == getattr(reference, count), count
    for obj, count in ((mujoco.mjtObj.mjOBJ_BODY, "nbody"), (mujoco.mjtObj.mjOBJ_GEOM, "ngeom"),
                       (mujoco.mjtObj.mjOBJ_JOINT, "njnt"), (mujoco.mjtObj.mjOBJ_ACTUATOR, "nu")):
        assert _names(built, obj, getattr(built, count)) == _names(reference, obj, getattr(reference, count)), count
    for field in COMPARED_FIELDS:
        # rtol: the reference MJCF printed masses with 6 significant digits.
        np.testing.assert_allclose(getattr(built, field), getattr(reference, field), rtol=1e-5, atol=1e-9,
                                   err_msg=field)
    for field in ("timestep", "integrator", "cone", "impratio", "jacobian", "solver", "iterations", "ls_iterations",
                  "disableflags", "enableflags"):
        assert getattr(built.opt, field) == getattr(reference.opt, field), field


def test_the_mjspec_scene_compiles_to_the_reference_model():
    built = scene.build_model()
    _assert_same_model(built, mujoco.MjModel.from_xml_string(REFERENCE.read_text()))
    # The spec's own MJCF (what a user would inspect) compiles to the same model.
    _assert_same_model(mujoco.MjModel.from_xml_string(scene.build_spec().to_xml()), built)
