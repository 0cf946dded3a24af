# Snake gait parameters for the gait node (requbis_ros.core.gaits.SinusoidGait).
# angle(n, t) = ax sin(wx t + n dx) for even n (lateral joints 2, 4)
#             = ay sin(wy t + n dy + phi) for odd n (vertical joints 1, 3, 5)
# Angles in degrees (keys ending in _deg), frequencies in rad/s. Terminal joints 0 and 6
# are held at 0. modifier: apply theta = acos((2/3) cos phi) on joints 1 and 5.
# Starting values: ReBiS (IROS 2014) and the lab's 2020 code, tuned in simulation.
gait:
  ros__parameters:
    snakes: [snake_a, snake_b]
    publish_period: 0.1        # s between trajectory messages
    horizon: 1.0               # s of motion in each message (must exceed publish_period):
                               # the driver plays on that long if this node falls behind
    point_period: 0.05         # s between the points of a message
    start_lead: 0.3            # s from the start pose to the blend (the first message's lag)
    max_speed: 0.0             # speed cap; 0: per gait, the speed at which the fastest
                               # joint reaches its velocity limit (model.velocity_limits)
    gaits:
      linear_progression:
        ax_deg: 0.0
        ay_deg: 60.0
        wy: 2.618              # 5 pi / 6
        dy_deg: 120.0          # 2 pi / 3
        modifier: true
      lateral_undulation:
        ax_deg: 60.0
        ay_deg: 0.0
        wx: 2.618
        dx_deg: 120.0
        modifier: false
      rolling:
        ax_deg: 60.0
        ay_deg: 60.0
        wx: 2.618
        wy: 2.618
        dx_deg: 0.0
        dy_deg: 0.0
        phi_deg: 90.0
        modifier: false
      sidewinding:
        ax_deg: 30.0
        ay_deg: 30.0
        wx: 2.618
        wy: 2.618
        dx_deg: 60.0
        dy_deg: 60.0
        phi_deg: -90.0
        modifier: false
