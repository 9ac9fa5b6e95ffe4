# Two-agent dataset at the paper's full size (appendix "Data generation"): 132,300 episodes.
#
# The grid is configurations x target speeds x accelerations, every combination over agents.
# The paper's text and its totals disagree; the totals decide:
#   * configurations: agent 0 starts on arm 0 (south); agent 1 on arm 1, 2 or 3; each agent takes
#     any destination but its own origin: 3 x 3 x 3 = 27 (the paper's "3^3 = 27").
#   * target speeds: the paper says "7^2, sampled from [2.8-12.5] m/s with step size 1.4 m/s".
#     Seven values with a step of 1.4 m/s from 2.8 end at 11.2 (12.5 is not on that lattice), so:
#     2.8, 4.2, 5.6, 7.0, 8.4, 9.8, 11.2 m/s (7^2 = 49 pairs).
#   * accelerations: "10^2, sampled uniformly from [1-5]": ten evenly spaced values,
#     numpy.linspace(1, 5, 10) m/s^2 (100 pairs).
#   27 x 49 x 100 = 132,300 = the paper's "about 132K".
#
# Per agent: the target speed is its vType maxSpeed and its departure speed; the acceleration is
# its vType accel, and its deceleration is max(accel, decel_floor_mps2). The paper varies
# "acceleration/deceleration" together, but a car at 11.2 m/s braking at 1 m/s^2 needs 63 m to
# stop, more than its whole approach, so it could never yield; the floor of 3 m/s^2 (about a
# normal driver's comfortable braking) keeps every agent able to stop at its line from its start.
#
# Start: each agent's front bumper starts start_distance_m from the centre, drawn uniformly per
# agent with the episode's seed (fixed starts would make agents of equal speed arrive together in
# every episode; drawn ones vary the order of arrival). The low end, 35 m, is the closest start
# from which the fastest agent (11.2 m/s, 3 m/s^2) can still stop at its stop line (11.2 m before
# the centre + 21.5 m of braking); the high end, 65 m, spreads arrivals by up to ~11 s.
# End: the episode ends at the first step at which every agent is end_distance_m past the centre
# on its exit arm; one not finished by time_limit_s is recorded as failed ("timeout").
#
# Arms: speeds differ by up to 4x, so a fast agent drives 100 m past the centre (the end of the
# bundled net's 100 m arms, where SUMO would remove it) long before a slow one has crossed, in
# most episodes. arm_length_m: 500 rebuilds the bundled cross with 500 m arms: the junction, its
# lanes and the frame are identical; an agent that has finished simply drives on.
#
# Drivers: the same decentralized drivers the ego meets in the scenarios (mtp_sumo.sim.drivers.
# DecentralizedDrivers over SUMO's EIDM), each agent's profile drawn uniformly from the three built-in
# ones with the episode's seed, non-yielding drivers included; the grid sets each agent's target speed,
# acceleration and deceleration. Episodes in which cars collide are pruned and counted (manifest
# pruned_collisions), as the paper did. `drivers: {regime: coordinated}` is the paper's protocol (a
# central priority with PID speed tracking).
name: two_agent
network:
  net_file: null          # the bundled networks/cross.net.xml
  junction: C
arm_length_m: 500         # the bundled cross with 500 m arms instead of 100 m (see above)
n_agents: 2
seed: 2020
target_speeds_mps: [2.8, 4.2, 5.6, 7.0, 8.4, 9.8, 11.2]
accels_mps2: {start: 1.0, stop: 5.0, num: 10}
decel_floor_mps2: 3.0
start_distance_m: [35, 65]
end_distance_m: 30
time_limit_s: 60
step_s: 0.1               # 10 Hz, as in the paper
shard_size: 1000
expected_episodes: 132300
drivers:
  regime: decentralized
  profiles: [cautious, normal, aggressive]
