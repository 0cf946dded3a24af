# Parameters of the mode manager (requbis_ros.mode_manager); see its module docstring.
# snakes, initial_mode and keyframe_dir are read at start; the others may be set at runtime.
mode_manager:
  ros__parameters:
    snakes: [snake_a, snake_b]
    initial_mode: snake        # what the snakes are when it starts
    settle_time: 0.5           # s held after a keyframe sequence before its end is checked
    tracking_tolerance_deg: 10.0   # joint error at the end of a sequence that is a failure
    fall_tilt_deg: 45.0        # body off the model's stance (sim ground truth): a fall
    upright_tilt_deg: 30.0     # a snake rolled more onto its side is refused to rise (sim)
    joint_state_timeout: 1.0   # s (of node and wall clock both) without joint states: driver gone
    peer_timeout: 1.5          # s (wall) without /clock or the gait node's heartbeat: gone (at least two heartbeats)
    service_timeout: 10.0      # s (wall) for /set_gait and /<snake>/set_attachment answers
    point_period: 0.05         # s between the points of a keyframe trajectory
    lead_time: 0.3             # s from publishing a trajectory to its start (as gait's start_lead)
    stability_rate: 2.0        # Hz of /<snake>/stability (up to 50 ms of model a snake); 0 = off
