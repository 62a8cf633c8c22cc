<mujoco model="beam_10link">
  <!-- A flexible beam of 10 rigid links joined by torsional springs, bending in the horizontal x-y plane: each
       hinge turns about z. Each link is 0.1 m long and weighs 0.1 kg (a uniform rod: COM at its middle, inertia
       m L^2 / 12 ~ 8.3e-5 kg m^2 about y and z). Each joint spring is 5 N m/rad with springref 0 (q = qpos); q = 0 is
       the straight beam along +x, the rest configuration.
       Gravity is 0: the beam lies on a frictionless horizontal table, which carries its weight, so gravity does no
       work on it (with hinge axes parallel to g, the height of every point is constant). The certified bound is
       then eta = lambda_min(K_s) = 5 (gravity bound b = 0). -->
  <!-- Euler integrator (the JAX plant steps the same way); contacts disabled; no damping, no limits. -->
  <option timestep="0.002" integrator="Euler" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <!-- Link 1 is hinged to the world at the origin; link i+1 is hinged at the far end of link i. -->
    <body name="link1" pos="0 0 0">
      <joint name="j1" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
      <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
      <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
      <body name="link2" pos="0.1 0 0">
        <joint name="j2" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
        <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
        <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
        <body name="link3" pos="0.1 0 0">
          <joint name="j3" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
          <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
          <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
          <body name="link4" pos="0.1 0 0">
            <joint name="j4" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
            <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
            <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
            <body name="link5" pos="0.1 0 0">
              <joint name="j5" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
              <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
              <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
              <body name="link6" pos="0.1 0 0">
                <joint name="j6" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
                <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
                <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
                <body name="link7" pos="0.1 0 0">
                  <joint name="j7" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
                  <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
                  <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
                  <body name="link8" pos="0.1 0 0">
                    <joint name="j8" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
                    <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
                    <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
                    <body name="link9" pos="0.1 0 0">
                      <joint name="j9" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
                      <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
                      <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
                      <body name="link10" pos="0.1 0 0">
                        <joint name="j10" type="hinge" axis="0 0 1" pos="0 0 0" stiffness="5" springref="0"/>
                        <inertial pos="0.05 0 0" mass="0.1" diaginertia="1e-6 8.3e-5 8.3e-5"/>
                        <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01" mass="0" contype="0" conaffinity="0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <!-- One torque actuator per joint: a plain motor, gear 1, no control or force limits. -->
  <actuator>
    <motor name="j1" joint="j1" gear="1"/>
    <motor name="j2" joint="j2" gear="1"/>
    <motor name="j3" joint="j3" gear="1"/>
    <motor name="j4" joint="j4" gear="1"/>
    <motor name="j5" joint="j5" gear="1"/>
    <motor name="j6" joint="j6" gear="1"/>
    <motor name="j7" joint="j7" gear="1"/>
    <motor name="j8" joint="j8" gear="1"/>
    <motor name="j9" joint="j9" gear="1"/>
    <motor name="j10" joint="j10" gear="1"/>
  </actuator>
</mujoco>
