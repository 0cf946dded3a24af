# Parameters of the driver nodes (requbis_ros/driver_node.py) in simulation, shared by both
# snakes: each driver gets its own `snake` (and namespace /<snake>) on the command line.
#   ros2 run requbis_ros driver --ros-args --params-file config/driver.yaml -r __ns:=/snake_a \
#       -p snake:=snake_a -p use_sim_time:=true
/**:
  ros__parameters:
    backend: sim               # the sim node's servos; the robot: config/driver_dynamixel.yaml
    connect_timeout: 30.0      # s to wait for the sim's joint states at start (it may start later)
    state_timeout: 2.0         # s without a state from the sim that is reported as an error
