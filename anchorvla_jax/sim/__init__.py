"""The simulated WidowX Bridge tasks (SimplerEnv's four), on two physics backends (`sim.env`)."""

# The physics backends of the environment, for every flag and config key that picks one ("auto" besides):
# MuJoCo's C engine (`sim.mujoco_env`) and MJX (`sim.env.MjxBridgeEnv`). Here so that reading it imports nothing.
BACKENDS = ("mujoco", "mjx")
# The tasks' occlusion-stress options (`BridgeEnvConfig.occlusion`, eval.py --occlusion): "none", the tasks as
# SimplerEnv has them; "target", every frame after the first lacks the task's target (`sim.visual`).
OCCLUSIONS = ("none", "target")
