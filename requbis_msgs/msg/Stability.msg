# Static stability of one snake, or of the two joined as a quadruped, by the robot model
# (requbis_ros.core): the joint angles read from the servos with the stance resting on a
# flat floor. Published by the mode manager on /<snake>/stability and, while the snakes
# are joined, on /quadruped/stability.

# Time of the joint states used; frame_id: the support frame "<snake>_support" (or
# "quadruped_support"): z = 0 on the floor, origin at the centroid of the contacts, x along
# link_0's heading (snake_a's link_0 for the quadruped).
std_msgs/Header header
# The stance the model found: "lying", "foot_a", "foot_b", "both_feet", "four_feet",
# "three_feet" (quadruped, one leg lifted), or "" when no stance fits the joint angles.
string stance
# Whole-body centre of mass (m, support frame).
geometry_msgs/Point com
# Support polygon: the convex hull of the contact points on the floor, counter-clockwise.
geometry_msgs/Polygon support_polygon
# Static stability margin (m): signed distance of the CoM's ground projection to the
# nearest polygon edge, positive inside; NaN when no stance fits.
float64 margin
