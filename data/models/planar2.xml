<!-- Two-link planar arm in a vertical plane, the same robot as smrlc_jax/plants/planar2.py:
     uniform rods l1 = l2 = 0.4 m, m1 = 2.0 kg, m2 = 1.5 kg, centres of mass at mid-length,
     I = m l²/12 about the centre; gravity along −y; q = (q1, q2) in rad, q1 from the x axis,
     q2 relative to link 1. data/models/README.md lists the values (ASSUMPTIONS, a desk-sized arm). -->
<mujoco model="planar2">
  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>
  <!-- timestep = Δt / substeps of the default experiment (used only by mj_step comparisons);
       eulerdamp off so MuJoCo's Euler step is the project's semi-implicit Euler substep;
       contacts are not needed and are disabled. -->
  <option timestep="0.00025" gravity="0 -9.81 0" integrator="Euler">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
    <joint type="hinge" axis="0 0 1" limited="false" frictionloss="0" armature="0"/>
  </default>
  <custom>
    <numeric name="smrlc_coulomb" data="0.4 0.3"/>
    <numeric name="smrlc_v_s" data="0.01"/>
    <text name="smrlc_kinematics" data="planar2"/>
  </custom>
  <worldbody>
    <body name="link1">
      <joint name="q1" damping="0.5"/>
      <!-- a thin rod along x: I_zz = I_yy = m l²/12; I_xx (about the rod) is never excited -->
      <inertial pos="0.2 0 0" mass="2.0" diaginertia="1e-12 0.026666666666666667 0.026666666666666667"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.02"/>
      <body name="link2" pos="0.4 0 0">
        <joint name="q2" damping="0.3"/>
        <inertial pos="0.2 0 0" mass="1.5" diaginertia="1e-12 0.02 0.02"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.015"/>
        <site name="end_effector" pos="0.4 0 0" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="q1" joint="q1" gear="1"/>
    <motor name="q2" joint="q2" gear="1"/>
  </actuator>
</mujoco>
