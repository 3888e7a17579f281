<!-- KCPO/ReacherMujoco-v0: a planar two-link arm driven by joint torques.

     Two hinge joints about the vertical axis (the arm moves in the horizontal plane, so gravity
     exerts no torque), each link a 1 m capsule of 1 kg, viscous joint damping 0.1 N m s/rad.
     The motors have no ctrlrange: the env enforces the episode's torque box.
     One env step (dt = 0.05 s) is 5 MuJoCo steps of 0.01 s (semi-implicit Euler).
     Contacts are disabled (the links pass over each other), so no constraint solver runs and the
     next state depends on (qpos, qvel, ctrl) only. -->
<mujoco model="kcpo_reacher">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable" warmstart="disable"/>
  </option>
  <visual>
    <global offwidth="500" offheight="500"/>
    <quality shadowsize="0"/>
  </visual>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.1" limited="false"/>
    <geom contype="0" conaffinity="0"/>
    <motor gear="1" ctrllimited="false"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.92 0.92 0.92" rgb2="0.85 0.85 0.85"/>
    <material name="grid" texture="grid" texrepeat="5 5"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 0 6" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <camera name="top" pos="0 0 6" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="table" type="plane" size="2.6 2.6 0.1" pos="0 0 -0.1" material="grid"/>
    <geom name="base" type="cylinder" size="0.08 0.05" rgba="0.2 0.2 0.2 1"/>
    <body name="link1">
      <joint name="shoulder"/>
      <geom name="link1" type="capsule" fromto="0 0 0 1 0 0" size="0.05" mass="1"
            rgba="0.16 0.35 0.78 1"/>
      <body name="link2" pos="1 0 0">
        <joint name="elbow"/>
        <geom name="link2" type="capsule" fromto="0 0 0 1 0 0" size="0.05" mass="1"
              rgba="0.16 0.35 0.78 1"/>
        <site name="fingertip" pos="1 0 0" size="0.07" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
    <!-- the goal's fingertip, placed for rendering only (mocap: not part of the dynamics) -->
    <body name="goal" mocap="true" pos="2 0 0">
      <geom name="goal" type="sphere" size="0.09" density="0" rgba="0.24 0.67 0.24 0.8"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder"/>
    <motor name="elbow" joint="elbow"/>
  </actuator>
</mujoco>
