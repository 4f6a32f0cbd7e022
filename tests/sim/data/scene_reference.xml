<mujoco model="widowx_bridge">
  <compiler angle="radian"/>

  <option timestep="0.005" integrator="implicitfast" jacobian="dense" iterations="10" ls_iterations="10">
    <flag eulerdamp="disable"/>
  </option>

  <worldbody>
    <geom name="table" size="0 0 0.05" type="plane" conaffinity="28" friction="0.75" rgba="0.55 0.42 0.3 1"/>
    <camera name="third_person" quat="0.79147 0.339913 -0.200454 -0.466746" pos="0 -0.16 0.36" fovy="42.1"/>
    <camera name="third_person_sink" quat="0.772297 0.329757 -0.213216 -0.499356" pos="-0.003 -0.21 0.39" fovy="42.1"/>
    <light name="key" pos="0 0 2" diffuse="0.8 0.8 0.8" type="directional"/>
    <light name="fill" pos="0 0 2" dir="-0.666667 -0.333333 -0.666667" diffuse="0.3 0.3 0.3" type="directional"/>
    <body name="base_link">
      <geom name="base_vis" size="0.06 0.06 0.036" pos="0 0 0.036" type="box" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1"/>
      <body name="waist_link" pos="0 0 0.072" gravcomp="1">
        <joint name="waist" range="-3.14159 3.14159" armature="0.1"/>
        <geom name="shoulder_vis" size="0.035 0.02" pos="0 0 0.02" quat="0 1 0 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1" mass="0.539"/>
        <body name="shoulder_link" pos="0 0 0.03865" gravcomp="1">
          <joint name="shoulder" range="-1.88496 1.98968" armature="0.1" axis="0 1 0"/>
          <geom name="upper_arm_vis" size="0.025 0.127451" pos="0.024875 0 0.125" quat="0.0980591 0 -0.995181 0" type="capsule" contype="4" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1" mass="0.481"/>
          <body name="elbow_link" pos="0.04975 0 0.25" gravcomp="1">
            <joint name="elbow" range="-2.14675 1.6057" armature="0.1" axis="0 1 0"/>
            <geom name="upper_forearm_vis" size="0.022 0.0875" pos="0.0875 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="4" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1" mass="0.431"/>
            <body name="forearm_roll_link" pos="0.175 0 0" gravcomp="1">
              <joint name="forearm_roll" range="-3.14158 3.14158" armature="0.1" axis="1 0 0"/>
              <geom name="lower_forearm_vis" size="0.02 0.0375" pos="0.0375 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="4" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1" mass="0.235"/>
              <body name="wrist_angle_link" pos="0.075 0 0" gravcomp="1">
                <joint name="wrist_angle" range="-1.74533 2.14675" armature="0.1" axis="0 1 0"/>
                <geom name="wrist_vis" size="0.02 0.0325" pos="0.0325 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="4" conaffinity="0" group="1" rgba="0.45 0.45 0.48 1" mass="0.221"/>
                <body name="wrist_rotate_link" pos="0.065 0 0" gravcomp="1">
                  <joint name="wrist_rotate" range="-3.14158 3.14158" armature="0.1" axis="1 0 0"/>
                  <geom name="gripper_vis" size="0.03 0.03 0.02" pos="0.03 0 0" type="box" contype="4" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1" mass="0.085"/>
                  <body name="fingers_link" pos="0.066 0 0" gravcomp="1">
                    <geom name="gripper_bar_vis" size="0.008 0.045 0.012" type="box" contype="0" conaffinity="0" group="1" rgba="0.12 0.12 0.13 1" mass="0.073"/>
                    <site name="tcp" size="0.004" pos="0.027575 0 0"/>
                    <body name="left_finger_link" gravcomp="1">
                      <joint name="left_finger" type="slide" range="0.015 0.037" armature="0.05" axis="0 1 0"/>
                      <geom name="left_finger_pad" size="0.016 0.004 0.011" pos="0.023575 -0.0095 0" type="box" contype="8" conaffinity="0" group="1" priority="1" friction="1.25" solref="0.01" solimp="0.95 0.99" rgba="0.2 0.2 0.22 1" mass="0.0162"/>
                    </body>
                    <body name="right_finger_link" gravcomp="1">
                      <joint name="right_finger" type="slide" range="0.015 0.037" armature="0.05" axis="0 -1 0"/>
                      <geom name="right_finger_pad" size="0.016 0.004 0.011" pos="0.023575 0.0095 0" type="box" contype="8" conaffinity="0" group="1" priority="1" friction="1.25" solref="0.01" solimp="0.95 0.99" rgba="0.2 0.2 0.22 1" mass="0.0162"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="spoon" pos="-1 -0.45 0.013">
      <joint name="spoon_joint" type="free"/>
      <geom name="spoon" size="0.07 0.0173 0.013" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.75 0.75 0.78 1" mass="0.151133"/>
    </body>
    <body name="carrot" pos="-1 -0.15 0.019">
      <joint name="carrot_joint" type="free"/>
      <geom name="carrot" size="0.0575 0.016 0.019" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.95 0.45 0.08 1" mass="0.097888"/>
    </body>
    <body name="green_cube" pos="-1 0.15 0.015">
      <joint name="green_cube_joint" type="free"/>
      <geom name="green_cube" size="0.015 0.015 0.015" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.1 0.7 0.2 1"/>
    </body>
    <body name="eggplant" pos="-1 0.45 0.019">
      <joint name="eggplant_joint" type="free"/>
      <geom name="eggplant" size="0.03915 0.0187 0.019" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.35 0.1 0.45 1" mass="0.044512"/>
    </body>
    <body name="towel" pos="-1.5 -0.45 0.005">
      <joint name="towel_joint" type="free"/>
      <geom name="towel" size="0.05 0.05 0.005" type="box" contype="16" conaffinity="0" group="2" friction="0.5" rgba="0.2 0.35 0.8 1" mass="0.033"/>
    </body>
    <body name="plate" pos="-1.5 -0.15 0.003">
      <joint name="plate_joint" type="free"/>
      <geom name="plate" size="0.055 0.055 0.003" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.92 0.92 0.88 1"/>
    </body>
    <body name="yellow_cube" pos="-1.5 0.15 0.015">
      <joint name="yellow_cube_joint" type="free"/>
      <geom name="yellow_cube" size="0.015 0.015 0.015" type="box" contype="16" conaffinity="8" group="2" friction="0.5" rgba="0.95 0.85 0.1 1"/>
    </body>
    <body name="basket" pos="-1.5 0.45 -2" mocap="true">
      <geom name="basket" size="0.065 0.04 0.001" type="box" contype="0" conaffinity="0" group="2" rgba="0.95 0.8 0.15 1"/>
    </body>
    <body name="sink" pos="0 0 -2" mocap="true">
      <geom name="sink_basin_floor" size="0.0925 0.095 0.02" pos="0.0475 0.08 0.02" type="box" contype="2" conaffinity="8" group="3" friction="0.75" rgba="0.8 0.8 0.8 1"/>
      <geom name="sink_ridge" size="0.1 0.016 0.05" pos="0.04 -0.031 0.05" type="box" contype="2" conaffinity="8" group="3" friction="0.75" rgba="0.8 0.8 0.8 1"/>
      <geom name="sink_basket_floor" size="0.0925 0.049 0.024" pos="0.0475 -0.096 0.024" type="box" contype="2" conaffinity="8" group="3" friction="0.75" rgba="0.8 0.8 0.8 1"/>
      <geom name="sink_basket_wall" size="0.1 0.02 0.0485" pos="0.04 -0.165 0.0485" type="box" contype="2" conaffinity="8" group="3" friction="0.75" rgba="0.8 0.8 0.8 1"/>
    </body>
  </worldbody>

  <contact>
    <pair geom1="spoon" geom2="towel" friction="0.5 0.5"/>
    <pair geom1="carrot" geom2="plate" friction="0.5 0.5"/>
    <pair geom1="green_cube" geom2="yellow_cube" friction="0.5 0.5"/>
    <pair geom1="eggplant" geom2="sink_basin_floor" friction="0.75 0.75"/>
    <pair geom1="eggplant" geom2="sink_ridge" friction="0.75 0.75"/>
    <pair geom1="eggplant" geom2="sink_basket_floor" friction="0.75 0.75"/>
    <pair geom1="eggplant" geom2="sink_basket_wall" friction="0.75 0.75"/>
  </contact>

  <equality>
    <joint name="finger_mimic" joint1="right_finger" joint2="left_finger"/>
  </equality>

  <actuator>
    <general name="waist" joint="waist" ctrlrange="-3.14159 3.14159" forcerange="-200 200" input="pos" biastype="affine" gainprm="1169.79" biasprm="0 -1169.79 -330"/>
    <general name="shoulder" joint="shoulder" ctrlrange="-1.88496 1.98968" forcerange="-200 200" input="pos" biastype="affine" gainprm="730" biasprm="0 -730 -180"/>
    <general name="elbow" joint="elbow" ctrlrange="-2.14675 1.6057" forcerange="-100 100" input="pos" biastype="affine" gainprm="808.46" biasprm="0 -808.46 -152.12"/>
    <general name="forearm_roll" joint="forearm_roll" ctrlrange="-3.14158 3.14158" forcerange="-100 100" input="pos" biastype="affine" gainprm="1229.13" biasprm="0 -1229.13 -309.62"/>
    <general name="wrist_angle" joint="wrist_angle" ctrlrange="-1.74533 2.14675" forcerange="-100 100" input="pos" biastype="affine" gainprm="1272.28" biasprm="0 -1272.28 -201.05"/>
    <general name="wrist_rotate" joint="wrist_rotate" ctrlrange="-3.14158 3.14158" forcerange="-100 100" input="pos" biastype="affine" gainprm="1056.33" biasprm="0 -1056.33 -269.51"/>
    <general name="left_finger" joint="left_finger" ctrlrange="0.014 0.038" forcerange="-60 60" input="pos" biastype="affine" gainprm="1000" biasprm="0 -1000 -200"/>
    <general name="right_finger" joint="right_finger" ctrlrange="0.014 0.038" forcerange="-60 60" input="pos" biastype="affine" gainprm="1000" biasprm="0 -1000 -200"/>
  </actuator>
</mujoco>
