<!--
  1/10-scale RC car for the dualguard plant (sim/plant.py).

  Frame: body "car" has its origin at the rear-axle centre at ground level, x forward,
  z up, so the planner state (x, y, theta) is the body's x, y and yaw. Wheelbase 0.235 m,
  track 0.17 m, tyre radius 0.033 m, chassis 0.34 x 0.19 m (visual only), 1.84 kg.

  Contacts: four sphere tyres (contype 2) against the ground plane (conaffinity 2); no
  other pair can collide, so there are exactly four contacts. A sphere touches the plane
  at one point straight below its centre, which lies on the steering axis, so tyre forces
  put no torque on the steering.

  Steering: hinge knuckles with position servos. sim/plant.py maps the bicycle angle
  delta (|delta| <= 25 deg) to Ackermann wheel angles; the inner wheel then needs up to
  29.3 deg, hence the 32 deg joint range (the actuators inherit it as ctrlrange).

  Drive: a velocity servo per wheel; sim/plant.py sets each wheel's spin target to its
  rolling speed on the kinematic turning circle (an electronic differential).

  Options: Euler + CG + sparse Jacobian keeps every MJX solve free of LAPACK calls
  (jaxlib 0.10's batched CPU Cholesky deadlocked at 512+ cars with Newton/implicitfast;
  the C tuning results are the same). C MuJoCo converges in 12 CG iterations on
  average; the cap of 32 lets MJX (float32) converge too, so it stays within 0.1 mm of
  C MuJoCo (float64), where 16 left them 5 mm apart after a sharp turn-in.
-->
<mujoco model="rc_car">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.004" integrator="Euler" cone="pyramidal" solver="CG" jacobian="sparse"
          iterations="32" ls_iterations="8"/>

  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <!-- Stiff, nearly hard contact (time constant 2 physics steps, impedance 0.95-0.99):
         0.1 mm static sinkage and sub-mm/s tyre creep keep the path on the kinematic one. -->
    <default class="tyre">
      <geom type="sphere" size="0.033" contype="2" conaffinity="0" condim="3" group="3"
            friction="1.0 0.005 0.0001" solref="0.008 1" solimp="0.95 0.99 0.001"/>
    </default>
    <!-- Armature: motor and gearbox inertia seen at the wheel; damping: rolling loss. -->
    <default class="wheel">
      <joint type="hinge" axis="0 1 0" damping="1e-5" armature="5e-5"/>
    </default>
    <default class="steer">
      <joint type="hinge" axis="0 0 1" range="-32 32" armature="1e-3"/>
    </default>
  </default>

  <worldbody>
    <geom name="ground" type="plane" size="10 10 0.1" contype="0" conaffinity="2"
          friction="1.0 0.005 0.0001" rgba="0.5 0.5 0.5 1"/>
    <light pos="0 0 3" dir="0 0 -1"/>

    <body name="car" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0.11 0 0.05" mass="1.6" diaginertia="0.0057 0.0163 0.0202"/>
      <geom name="chassis" class="visual" type="box" pos="0.1175 0 0.06" size="0.17 0.095 0.025"
            rgba="0.8 0.2 0.1 1"/>

      <body name="knuckle_fl" pos="0.235 0.085 0.033">
        <joint name="steer_fl" class="steer"/>
        <inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="wheel_fl">
          <joint name="wheel_fl" class="wheel"/>
          <inertial pos="0 0 0" mass="0.05" diaginertia="1.6e-5 2.7e-5 1.6e-5"/>
          <geom name="tyre_fl" class="tyre"/>
          <geom class="visual" type="cylinder" size="0.033 0.0125" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
        </body>
      </body>
      <body name="knuckle_fr" pos="0.235 -0.085 0.033">
        <joint name="steer_fr" class="steer"/>
        <inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="wheel_fr">
          <joint name="wheel_fr" class="wheel"/>
          <inertial pos="0 0 0" mass="0.05" diaginertia="1.6e-5 2.7e-5 1.6e-5"/>
          <geom name="tyre_fr" class="tyre"/>
          <geom class="visual" type="cylinder" size="0.033 0.0125" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
        </body>
      </body>
      <body name="wheel_rl" pos="0 0.085 0.033">
        <joint name="wheel_rl" class="wheel"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1.6e-5 2.7e-5 1.6e-5"/>
        <geom name="tyre_rl" class="tyre"/>
        <geom class="visual" type="cylinder" size="0.033 0.0125" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
      </body>
      <body name="wheel_rr" pos="0 -0.085 0.033">
        <joint name="wheel_rr" class="wheel"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1.6e-5 2.7e-5 1.6e-5"/>
        <geom name="tyre_rr" class="tyre"/>
        <geom class="visual" type="cylinder" size="0.033 0.0125" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
  </worldbody>

  <!-- Servo: critically damped, 95 % of a step in 50 ms (kp 10 N m/rad on 1e-3 kg m^2).
       Motors: kv 0.01 N m s/rad per wheel gives a 0.05 s speed time constant. -->
  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="10" kv="0.2" inheritrange="1"/>
    <position name="steer_fr" joint="steer_fr" kp="10" kv="0.2" inheritrange="1"/>
    <velocity name="drive_fl" joint="wheel_fl" kv="0.01"/>
    <velocity name="drive_fr" joint="wheel_fr" kv="0.01"/>
    <velocity name="drive_rl" joint="wheel_rl" kv="0.01"/>
    <velocity name="drive_rr" joint="wheel_rr" kv="0.01"/>
  </actuator>
</mujoco>
