# Parameters of the sim node (requbis_sim/sim_node.py documents each one).
#   ros2 run requbis_ros sim --ros-args --params-file config/sim.yaml
sim:
  ros__parameters:
    gui: false                 # true: PyBullet GUI (GUI_SERVER); needs a display
    physics_rate: 240.0        # Hz; sim time advances 1/physics_rate per step
    real_time_factor: 1.0      # sim s per wall s; 0 = as fast as possible
    shm_key: 12347             # PyBullet shared memory: uses shm_key and shm_key + 1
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
