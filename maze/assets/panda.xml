<!--
  Franka Emika Panda, 7-DoF, torque controlled.

  Kinematics: the published modified Denavit-Hartenberg parameters of the Panda (link frames
  i-1 -> i: Rot_x(alpha) Trans_x(a) Rot_z(q) Trans_z(d)), written as body pos/quat.
  Inertias: the identified link masses, centres of mass and inertia tensors of the Panda
  (Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, RA-L 2019), in the same link frames.
  Joint limits, torque limits and viscous friction: the manufacturer's datasheet figures.
  Geometry: capsules around the links, for looks only (they do not collide).
  The arm ends at the flange frame "flange"; the scene builder mounts sensor and tool there.
-->
<mujoco model="panda">
  <compiler angle="radian" balanceinertia="true"/>
  <default>
    <default class="panda">
      <joint armature="0.1" damping="0.5" frictionloss="0.0"/>
      <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.95 0.95 1"/>
      <default class="panda_dark">
        <geom rgba="0.25 0.25 0.25 1"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="panda">
      <geom class="panda_dark" type="cylinder" size="0.06 0.05" pos="0 0 0.05"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684"
                  fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom size="0.06" fromto="0 0 -0.23 0 0 -0.05"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926"
                    fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom size="0.06" fromto="0 0 -0.06 0 0 0.06"/>
          <geom size="0.06" fromto="0 0 0 0 -0.2 0"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom size="0.055" fromto="0 0 -0.1 0 0 -0.02"/>
            <geom size="0.055" fromto="0 0 0 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom class="panda_dark" size="0.055" fromto="0 0 -0.06 0 0 0.06"/>
              <geom size="0.055" fromto="0 0 0 -0.0825 0.1 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0"
                    gravcomp="1">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom size="0.05" fromto="0 0 -0.26 0 0 -0.1"/>
                <geom size="0.045" fromto="0 0.08 -0.1 0 0.08 0"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom class="panda_dark" size="0.05" fromto="0 0 -0.04 0 0 0.04"/>
                  <geom size="0.045" fromto="0 0 0 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0"
                        gravcomp="1">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom class="panda_dark" size="0.045" fromto="0 0 -0.03 0 0 0.09"/>
                    <site name="flange" pos="0 0 0.107" size="0.005"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="joint2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="joint3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="joint4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="joint5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="joint6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="joint7" joint="joint7" ctrlrange="-12 12"/>
  </actuator>
</mujoco>
