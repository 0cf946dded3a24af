# Parameters of the sim node (requbis_sim/sim_node.py documents each one). Read at start.
#   ros2 run requbis_ros sim --ros-args --params-file config/sim.yaml
sim:
  ros__parameters:
    gui: false                 # true: PyBullet GUI; needs a display
    physics_rate: 240.0        # Hz; sim time advances 1/physics_rate per step
    servo_rate: 120.0          # Hz of the servo states (the control period): 2 physics steps
    clock_rate: 20.0           # Hz (sim time) of /clock: each message wakes every node on sim time
    real_time_factor: 1.0      # sim s per wall s; 0 = as fast as possible
    lockstep: true             # step on only when every driver has answered the last states
    lockstep_timeout: 1.0      # wall s to wait for a driver before stepping on without it
    attachment_timeout: 3.0    # sim s for the rack's joint to form or go
    snakes: [snake_a, snake_b]
    ground_truth_rate: 50.0    # Hz (sim time) of /<snake>/ground_truth; 0 = off
    # Coulomb friction against the floor, per link (link_0..7) or one value for all.
    lateral_friction: [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]
    # Scale of the friction along each link's own x (along the body), y, z: one triple for
    # all links or 8 triples flattened. Lateral undulation on flat ground needs low friction
    # along the body, e.g. [0.1, 1.0, 1.0].
    anisotropic_friction: [1.0, 1.0, 1.0]
    self_collision: true       # links of one snake collide (not with their parent)
    # [x, y, z, yaw] of link_0's frame: side by side along +x, centred on x = 0, on the ground
    snake_a:
      spawn: [-0.225, -0.15, 0.02, 0.0]
    snake_b:
      spawn: [-0.225, 0.15, 0.02, 0.0]
