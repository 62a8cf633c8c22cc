<mujoco model="arm_3link">
  <!-- A planar 3-link series-elastic arm hanging under gravity. Each link is 0.3 m long and weighs 0.5 kg (a
       uniform rod: COM at its middle, inertia m L^2 / 12 = 0.00375 kg m^2 about x and y). The three hinge joints
       turn about y (the arm swings in the x-z plane); each has a torsional spring of 50 N m/rad (the series
       elasticity) with springref 0, so q = qpos - springref = qpos. At q = 0 the links hang straight down along -z:
       gravity's torque about every joint is zero there, so q = 0 is the (hanging) equilibrium.
       Certified bound (plant_sim.mjcf_bounds): lambda_min(K_s) = 50, gravity Hessian bound b = 8.38, eta = 41.6. -->
  <!-- Euler integrator (the JAX plant steps the same way); contacts disabled; no damping, no limits. -->
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <!-- Link 1: shoulder joint at the origin (fixed to the world). -->
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" pos="0 0 0" stiffness="50" springref="0"/>
      <inertial pos="0 0 -0.15" mass="0.5" diaginertia="0.00375 0.00375 0.0001"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" mass="0" contype="0" conaffinity="0"/>
      <!-- Link 2: elbow joint at the end of link 1. -->
      <body name="link2" pos="0 0 -0.3">
        <joint name="elbow" type="hinge" axis="0 1 0" pos="0 0 0" stiffness="50" springref="0"/>
        <inertial pos="0 0 -0.15" mass="0.5" diaginertia="0.00375 0.00375 0.0001"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" mass="0" contype="0" conaffinity="0"/>
        <!-- Link 3: wrist joint at the end of link 2. -->
        <body name="link3" pos="0 0 -0.3">
          <joint name="wrist" type="hinge" axis="0 1 0" pos="0 0 0" stiffness="50" springref="0"/>
          <inertial pos="0 0 -0.15" mass="0.5" diaginertia="0.00375 0.00375 0.0001"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" mass="0" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <!-- One torque actuator per joint: a plain motor, gear 1, no control or force limits. -->
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1"/>
    <motor name="elbow" joint="elbow" gear="1"/>
    <motor name="wrist" joint="wrist" gear="1"/>
  </actuator>
</mujoco>
