<!-- The paper's R-θ-Z direct-drive robot (Liu & Lee 2000, Sec. 3; docs/theory.md §1) for the MJX plant.
     Same masses and inertias as the analytic default (smrlc_jax/plants/rtz.py, ASSUMPTIONS: the
     paper gives none): J(R) = I1 + I2 + (M3 + M4) R², R-axis mass M3 + M4, Z-axis mass M4.
     q = (theta, R, Z) in (rad, m, m). data/models/README.md lists every value and its source. -->
<mujoco model="rtz">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <!-- timestep = Δt / substeps of the default experiment; the plant integrates with its own
       zero-order hold and uses it only through mj_step comparisons. eulerdamp off: MuJoCo's
       Euler step is then exactly the project's semi-implicit Euler substep. Contacts are not
       needed for this robot and are disabled (MJX contact forces are not smooth). -->
  <option timestep="0.00025" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
    <joint limited="false" frictionloss="0" armature="0"/>
  </default>
  <custom>
    <!-- Coulomb friction F_c per joint (N·m, N, N) and the speed v_s of tanh(q̇/v_s) that smooths
         sgn; MuJoCo's frictionloss (a hard constraint) stays 0. -->
    <numeric name="smrlc_coulomb" data="1.5 8 15"/>
    <numeric name="smrlc_v_s" data="0.01"/>
    <!-- forward and inverse kinematics from the analytic plant (checked against the site) -->
    <text name="smrlc_kinematics" data="rtz"/>
  </custom>
  <worldbody>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" pos="0 0 -0.2"/>
    <!-- θ axis: the base column, I1 = 0.1 kg m² about the vertical axis. Its mass (on the axis)
         enters no joint's dynamics; MuJoCo needs it > 0. -->
    <body name="link1">
      <joint name="theta" type="hinge" axis="0 0 1" damping="1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.05 0.05 0.1"/>
      <geom type="cylinder" size="0.04 0.15" pos="0 0 -0.05"/>
      <!-- the R-axis beam, rigid with link 1: I2 = 0.3 kg m² about the θ axis -->
      <body name="link2">
        <inertial pos="0 0 0" mass="1" diaginertia="0.15 0.15 0.3"/>
        <geom type="box" size="0.3 0.02 0.02" pos="0.25 0 0.12"/>
        <!-- R axis: the carriage, M3 = 3 kg, at distance R from the θ axis. MuJoCo needs a
             rotational inertia > 0; 1e-12 kg m² adds 2e-12 to J(R) with the Z stage (relative
             5e-12, below every tolerance in tests/test_mjx.py). -->
        <body name="carriage">
          <joint name="R" type="slide" axis="1 0 0" damping="20"/>
          <inertial pos="0 0 0" mass="3" diaginertia="1e-12 1e-12 1e-12"/>
          <geom type="box" size="0.04 0.04 0.04" pos="0 0 0.12"/>
          <!-- Z axis: the end-effector stage, M4 = 4 kg; armature = the optional reflected
               ball-screw inertia m_z_extra (0 by default) -->
          <body name="z_stage">
            <joint name="Z" type="slide" axis="0 0 1" damping="60"/>
            <inertial pos="0 0 0" mass="4" diaginertia="1e-12 1e-12 1e-12"/>
            <geom type="capsule" size="0.015 0.06" pos="0 0 0.06"/>
            <site name="end_effector" pos="0 0 0" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- u is the joint torque (N·m) or force (N): gear 1, no control limits -->
    <motor name="theta" joint="theta" gear="1"/>
    <motor name="R" joint="R" gear="1"/>
    <motor name="Z" joint="Z" gear="1"/>
  </actuator>
</mujoco>
