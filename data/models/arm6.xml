<!-- A 6-DOF arm: the Unimation PUMA 560 in standard Denavit-Hartenberg form (Paul's link twists),
     with the inertial parameters of Armstrong, Khatib & Burdick (1986) in the consensus set of
     Corke & Armstrong-Hélouvry (1994), as tabulated in Peter Corke's Robotics Toolbox
     (roboticstoolbox/models/DH/Puma560.py). data/models/README.md gives every value, the DH to
     MJCF conversion and the two changes made (link 1's mass and link 3's I_zz).
     Body i moves with joint i about its local z (frame {i-1} of the DH chain); link i's centre of
     mass and inertia are given in frame {i} = body frame · Tz(d_i) Tx(a_i) Rx(α_i). -->
<mujoco model="arm6">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <!-- timestep = Δt / substeps of arm6_joint_mjx.toml (used only by mj_step comparisons);
       eulerdamp off (MuJoCo's Euler step is then the project's semi-implicit Euler substep).
       Contacts are disabled: the arm touches nothing, and MJX contact forces are not smooth.
       Joint limits (Corke's qlim) are left out for the same reason; the trajectory stays inside. -->
  <option timestep="0.0005" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.75 0.75 0.8 1"/>
    <joint type="hinge" axis="0 0 1" limited="false" frictionloss="0"/>
  </default>
  <custom>
    <!-- Coulomb friction at the joint, |T_c| |G| with T_c the motor-side levels averaged over
         both directions (N·m) -->
    <numeric name="smrlc_coulomb" data="25.98 10.62 6.364 1.068 0.8544 0.5544"/>
    <numeric name="smrlc_v_s" data="0.01"/>
  </custom>
  <worldbody>
    <geom name="pedestal" type="cylinder" size="0.08 0.336" pos="0 0 0.336"/>
    <!-- joint 1: d1 = 0.672 m (mounting surface to shoulder), a1 = 0, α1 = π/2 -->
    <body name="link1" pos="0 0 0">
      <!-- armature J_m G², damping B G² (motor-side values reflected through the gear ratio G) -->
      <joint name="j1" armature="0.784" damping="5.802"/>
      <!-- Armstrong give no mass and only I_yy = 0.35 kg m² (about the joint-1 axis, the only one
           link 1 turns about); MuJoCo needs mass > 0 and a physical tensor: 1e-3 kg on the axis
           and I_xx = I_zz = 0.175, neither of which enters any joint torque. -->
      <inertial pos="0 0 0.672" quat="1 1 0 0" mass="0.001" diaginertia="0.175 0.35 0.175"/>
      <!-- joint 2: a2 = 0.4318 m, d2 = 0, α2 = 0 -->
      <body name="link2" pos="0 0 0.672" quat="1 1 0 0">
        <joint name="j2" armature="2.325" damping="9.497"/>
        <!-- m2 = 17.4 kg, r2 = (−0.3638, 0.006, 0.2275) m in frame {2} -->
        <inertial pos="0.068 0.006 0.2275" mass="17.4" diaginertia="0.13 0.524 0.539"/>
        <geom type="capsule" fromto="0 0 0.2 0.4318 0 0.2" size="0.06"/>
        <!-- joint 3: a3 = 0.0203 m, d3 = 0.15005 m, α3 = −π/2 -->
        <body name="link3" pos="0.4318 0 0" quat="1 0 0 0">
          <joint name="j3" armature="0.5769" damping="3.98"/>
          <!-- m3 = 4.8 kg, r3 = (−0.0203, −0.0141, 0.070) m in frame {3}; I_zz raised from the
               published 0.0125 to 0.020 kg m² (see README: the published tensor violates the
               triangle inequality and MuJoCo rejects it) -->
          <inertial pos="0 0.07 0.16415" quat="1 -1 0 0" mass="4.8" diaginertia="0.066 0.086 0.020"/>
          <geom type="capsule" fromto="0.0203 0 0.15005 0.0203 0.4318 0.15005" size="0.04"/>
          <!-- joint 4: a4 = 0, d4 = 0.4318 m, α4 = π/2 -->
          <body name="link4" pos="0.0203 0 0.15005" quat="1 -1 0 0">
            <joint name="j4" armature="0.1908" damping="0.4116"/>
            <!-- m4 = 0.82 kg, r4 = (0, 0.019, 0) m in frame {4} -->
            <inertial pos="0 0 0.4508" quat="1 1 0 0" mass="0.82" diaginertia="0.0018 0.0013 0.0018"/>
            <!-- joint 5: a5 = 0, d5 = 0, α5 = −π/2 -->
            <body name="link5" pos="0 0 0.4318" quat="1 1 0 0">
              <joint name="j5" armature="0.1707" damping="0.4273"/>
              <!-- m5 = 0.34 kg, r5 = 0 -->
              <inertial pos="0 0 0" quat="1 -1 0 0" mass="0.34" diaginertia="0.0003 0.0004 0.0003"/>
              <geom type="sphere" size="0.035"/>
              <!-- joint 6: a6 = 0, d6 = 0, α6 = 0 -->
              <body name="link6" pos="0 0 0" quat="1 -1 0 0">
                <joint name="j6" armature="0.1941" damping="0.2158"/>
                <!-- m6 = 0.09 kg, r6 = (0, 0, 0.032) m in frame {6} -->
                <inertial pos="0 0 0.032" mass="0.09" diaginertia="0.00015 0.00015 0.00004"/>
                <geom type="cylinder" size="0.02 0.01" pos="0 0 0.01"/>
                <!-- frame {6}: the wrist centre, no tool -->
                <site name="end_effector" pos="0 0 0" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- u is the joint torque (N·m): gear 1 (the gearbox appears as armature and friction) -->
    <motor name="j1" joint="j1" gear="1"/>
    <motor name="j2" joint="j2" gear="1"/>
    <motor name="j3" joint="j3" gear="1"/>
    <motor name="j4" joint="j4" gear="1"/>
    <motor name="j5" joint="j5" gear="1"/>
    <motor name="j6" joint="j6" gear="1"/>
  </actuator>
</mujoco>
