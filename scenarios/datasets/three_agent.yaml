# Three-agent dataset at the paper's full size (appendix "Data generation"): 1,296,000 episodes.
#
# The paper's text and its totals disagree; the totals decide:
#   * configurations: "N_d3 = N_d2 x 2 x 3 = 162": the 27 two-agent configurations, times 2 arms
#     left for agent 2's origin, times 3 destinations for agent 2. Agents 1 and 2 take the other
#     arms as ordered pairs (3 x 2 = 6 origin assignments) x 3^3 destinations = 162.
#   * target speeds: the paper says "7^3, sampled from [2.8-12.5] m/s, step size 2.8 m/s", but a
#     2.8 m/s step from 2.8 gives 4 values up to 11.2 (12.5 is not on it), and only 4^3 = 64 speed
#     combinations reproduce the stated total: 2.8, 5.6, 8.4, 11.2 m/s.
#   * accelerations: "5^3, sampled uniformly from [1-5]": numpy.linspace(1, 5, 5) = 1, 2, 3, 4, 5 m/s^2.
#   162 x 64 x 125 = 1,296,000 = the paper's "about 1.29M" (with 7^3 it would be 6.9M).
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
name: three_agent
network:
  net_file: null
  junction: C
arm_length_m: 500         # the bundled cross with 500 m arms instead of 100 m (see above)
n_agents: 3
seed: 2020
target_speeds_mps: [2.8, 5.6, 8.4, 11.2]
accels_mps2: {start: 1.0, stop: 5.0, num: 5}
decel_floor_mps2: 3.0
start_distance_m: [35, 65]
end_distance_m: 30
time_limit_s: 60
step_s: 0.1
shard_size: 1000
expected_episodes: 1296000
drivers:
  regime: decentralized
  profiles: [cautious, normal, aggressive]
