<mujoco model="widowx_bridge">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" impratio="1" jacobian="dense"
          solver="Newton" iterations="10" ls_iterations="10">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light name="key" directional="true" pos="0 0 2" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" directional="true" pos="0 0 2" dir="-1 -0.5 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="table" type="plane" size="0 0 0.05" rgba="0.55 0.42 0.3 1" contype="0" conaffinity="0" group="0"/>
    <camera name="third_person" mode="fixed" pos="0 -0.16 0.36" xyaxes="0.483933048 -0.875105025 1.08993315e-08 0.602557611 0.333214346 0.725184477" fovy="42.1"/>
    <camera name="third_person_sink" mode="fixed" pos="-0.003 -0.21 0.39" xyaxes="0.410364935 -0.911921389 -1.18680022e-07 0.630683463 0.283807678 0.722282197" fovy="42.1"/>
    <body name="base_link" pos="0 0 0">
<geom name="base_vis" type="box" pos="0 0 0.036" size="0.06 0.06 0.036" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/>
<body name="waist_link" pos="0 0 0.072" gravcomp="1">
<joint name="waist" type="hinge" axis="0 0 1" range="-3.141592653589793 3.141592653589793" armature="0.1"/>
<geom name="shoulder_vis" type="capsule" fromto="0 0 0 0 0 0.04" size="0.035" mass="0.539" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/>
<body name="shoulder_link" pos="0 0 0.03865" gravcomp="1">
<joint name="shoulder" type="hinge" axis="0 1 0" range="-1.88496 1.98968" armature="0.1"/>
<geom name="upper_arm_vis" type="capsule" fromto="0 0 0 0.04975 0 0.25" size="0.025" mass="0.481" contype="0" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1"/>
<body name="elbow_link" pos="0.04975 0 0.25" gravcomp="1">
<joint name="elbow" type="hinge" axis="0 1 0" range="-2.14675 1.6057" armature="0.1"/>
<geom name="upper_forearm_vis" type="capsule" fromto="0 0 0 0.175 0 0" size="0.022" mass="0.431" contype="0" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1"/>
<body name="forearm_roll_link" pos="0.175 0 0" gravcomp="1">
<joint name="forearm_roll" type="hinge" axis="1 0 0" range="-3.14158 3.14158" armature="0.1"/>
<geom name="lower_forearm_vis" type="capsule" fromto="0 0 0 0.075 0 0" size="0.02" mass="0.235" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/>
<body name="wrist_angle_link" pos="0.075 0 0" gravcomp="1">
<joint name="wrist_angle" type="hinge" axis="0 1 0" range="-1.74533 2.14675" armature="0.1"/>
<geom name="wrist_vis" type="capsule" fromto="0 0 0 0.065 0 0" size="0.02" mass="0.221" contype="0" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1"/>
<body name="wrist_rotate_link" pos="0.065 0 0" gravcomp="1">
<joint name="wrist_rotate" type="hinge" axis="1 0 0" range="-3.14158 3.14158" armature="0.1"/>
<geom name="gripper_vis" type="box" pos="0.03 0 0" size="0.03 0.03 0.02" mass="0.085" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/>
<body name="fingers_link" pos="0.066 0 0" gravcomp="1"><geom name="gripper_bar_vis" type="box" size="0.008 0.045 0.012" mass="0.073" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/><site name="tcp" pos="0.027575000000000002 0 0" size="0.004"/><body name="left_finger_link" gravcomp="1"><joint name="left_finger" type="slide" axis="0 1 0" range="0.015 0.037" armature="0.05"/><geom name="left_finger_pad" type="box" pos="0.023575000000000002 -0.0095 0" size="0.016 0.004 0.011" mass="0.0162" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.22 1"/></body><body name="right_finger_link" gravcomp="1"><joint name="right_finger" type="slide" axis="0 -1 0" range="0.015 0.037" armature="0.05"/><geom name="right_finger_pad" type="box" pos="0.023575000000000002 0.0095 0" size="0.016 0.004 0.011" mass="0.0162" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.22 1"/></body></body>
</body>
</body>
</body>
</body>
</body>
</body>
</body>
    <body name="spoon" pos="-1.0 -0.45 0.013"><freejoint name="spoon_joint"/><inertial pos="0 0 0" mass="0.151133" diaginertia="2.35913263e-05 0.000255364054 0.000261927752"/><geom name="spoon" type="box" size="0.07 0.0173 0.013" rgba="0.75 0.75 0.78 1" contype="0" conaffinity="0" group="2"/></body>
<body name="carrot" pos="-1.0 -0.15000000000000002 0.019"><freejoint name="carrot_joint"/><inertial pos="0 0 0" mass="0.097888" diaginertia="2.01322987e-05 0.000119659923 0.000116233843"/><geom name="carrot" type="box" size="0.0575 0.016 0.019" rgba="0.95 0.45 0.08 1" contype="0" conaffinity="0" group="2"/></body>
<body name="green_cube" pos="-1.0 0.14999999999999997 0.015"><freejoint name="green_cube_joint"/><inertial pos="0 0 0" mass="0.027" diaginertia="4.05e-06 4.05e-06 4.05e-06"/><geom name="green_cube" type="box" size="0.015 0.015 0.015" rgba="0.1 0.7 0.2 1" contype="0" conaffinity="0" group="2"/></body>
<body name="eggplant" pos="-1.0 0.4499999999999999 0.019"><freejoint name="eggplant_joint"/><inertial pos="0 0 0" mass="0.044512" diaginertia="1.05447406e-05 2.80977819e-05 2.79299717e-05"/><geom name="eggplant" type="box" size="0.03915 0.0187 0.019" rgba="0.35 0.1 0.45 1" contype="0" conaffinity="0" group="2"/></body>
<body name="towel" mocap="true" pos="-1.5 0 -1.0">
<geom name="towel" type="box" size="0.05 0.05 0.005" rgba="0.2 0.35 0.8 1" contype="0" conaffinity="0" group="2"/>
</body>
<body name="plate" mocap="true" pos="-1.8 0 -1.0">
<geom name="plate" type="box" size="0.055 0.055 0.003" rgba="0.92 0.92 0.88 1" contype="0" conaffinity="0" group="2"/>
</body>
<body name="yellow_cube" mocap="true" pos="-2.1 0 -1.0">
<geom name="yellow_cube" type="box" size="0.015 0.015 0.015" rgba="0.95 0.85 0.1 1" contype="0" conaffinity="0" group="2"/>
</body>
<body name="basket" mocap="true" pos="-2.4 0 -1.0">
<geom name="basket" type="box" size="0.065 0.04 0.001" rgba="0.95 0.8 0.15 1" contype="0" conaffinity="0" group="2"/>
<geom name="basket_wall_px" type="box" pos="0.083 0 0.0215" size="0.006 0.064 0.0225" rgba="0.95 0.8 0.15 1" contype="0" conaffinity="0" group="2"/>
<geom name="basket_wall_nx" type="box" pos="-0.083 0 0.0215" size="0.006 0.064 0.0225" rgba="0.95 0.8 0.15 1" contype="0" conaffinity="0" group="2"/>
<geom name="basket_wall_py" type="box" pos="0 0.058 0.0215" size="0.077 0.006 0.0225" rgba="0.95 0.8 0.15 1" contype="0" conaffinity="0" group="2"/>
<geom name="basket_wall_ny" type="box" pos="0 -0.058 0.0215" size="0.077 0.006 0.0225" rgba="0.95 0.8 0.15 1" contype="0" conaffinity="0" group="2"/>
</body>
  </worldbody>
  <equality>
    <joint name="finger_mimic" joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0"/>
  </equality>
  <contact>
    <pair geom1="left_finger_pad" geom2="spoon" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="right_finger_pad" geom2="spoon" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="table" geom2="spoon" condim="3" friction="0.75 0.75 0.005 0.0001 0.0001"/>
<pair geom1="left_finger_pad" geom2="carrot" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="right_finger_pad" geom2="carrot" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="table" geom2="carrot" condim="3" friction="0.75 0.75 0.005 0.0001 0.0001"/>
<pair geom1="left_finger_pad" geom2="green_cube" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="right_finger_pad" geom2="green_cube" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="table" geom2="green_cube" condim="3" friction="0.75 0.75 0.005 0.0001 0.0001"/>
<pair geom1="left_finger_pad" geom2="eggplant" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="right_finger_pad" geom2="eggplant" condim="3" friction="1.25 1.25 0.005 0.0001 0.0001" solimp="0.95 0.99 0.001 0.5 2" solref="0.01 1"/>
<pair geom1="table" geom2="eggplant" condim="3" friction="0.75 0.75 0.005 0.0001 0.0001"/>
<pair geom1="towel" geom2="spoon" condim="3" friction="0.5 0.5 0.005 0.0001 0.0001"/>
<pair geom1="plate" geom2="carrot" condim="3" friction="0.5 0.5 0.005 0.0001 0.0001"/>
<pair geom1="yellow_cube" geom2="green_cube" condim="3" friction="0.5 0.5 0.005 0.0001 0.0001"/>
<pair geom1="basket" geom2="eggplant" condim="3" friction="0.5 0.5 0.005 0.0001 0.0001"/>
  </contact>
  <actuator>
    <position name="waist" joint="waist" kp="1169.79" kv="330.0" ctrlrange="-3.141592653589793 3.141592653589793" forcerange="-200.0 200.0"/>
<position name="shoulder" joint="shoulder" kp="730.0" kv="180.0" ctrlrange="-1.88496 1.98968" forcerange="-200.0 200.0"/>
<position name="elbow" joint="elbow" kp="808.46" kv="152.12" ctrlrange="-2.14675 1.6057" forcerange="-100.0 100.0"/>
<position name="forearm_roll" joint="forearm_roll" kp="1229.13" kv="309.62" ctrlrange="-3.14158 3.14158" forcerange="-100.0 100.0"/>
<position name="wrist_angle" joint="wrist_angle" kp="1272.28" kv="201.05" ctrlrange="-1.74533 2.14675" forcerange="-100.0 100.0"/>
<position name="wrist_rotate" joint="wrist_rotate" kp="1056.33" kv="269.51" ctrlrange="-3.14158 3.14158" forcerange="-100.0 100.0"/>
<position name="left_finger" joint="left_finger" kp="1000.0" kv="200.0" ctrlrange="0.014 0.038" forcerange="-60.0 60.0"/>
<position name="right_finger" joint="right_finger" kp="1000.0" kv="200.0" ctrlrange="0.014 0.038" forcerange="-60.0 60.0"/>
  </actuator>
</mujoco>
