# Four-agent dataset at the paper's full size (appendix "Data generation"): 531,441 episodes.
#
# The paper's text and its totals disagree; the totals decide:
#   * configurations: "N_d4 = 3^4 = 81": one agent per arm (agent i starts on arm i) and every
#     combination of destinations (each agent any arm but its own origin).
#   * target speeds: "3^4, sampled from [2.8-9.7] m/s, step size 2.8 m/s": 2.8, 5.6, 8.4 m/s
#     (the next step, 11.2, is past 9.7).
#   * accelerations: "3^4, sampled uniformly from [1-5]": numpy.linspace(1, 5, 3) = 1, 3, 5 m/s^2.
#   81 x 81 x 81 = 531,441 = the paper's "about 531K".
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
name: four_agent
network:
  net_file: null
  junction: C
arm_length_m: 500         # the bundled cross with 500 m arms instead of 100 m (see above)
n_agents: 4
seed: 2020
target_speeds_mps: [2.8, 5.6, 8.4]
accels_mps2: {start: 1.0, stop: 5.0, num: 3}
decel_floor_mps2: 3.0
start_distance_m: [35, 65]
end_distance_m: 30
time_limit_s: 90          # four agents at 2.8 m/s crossing one after another need just over 60 s
step_s: 0.1
shard_size: 1000
expected_episodes: 531441
drivers:
  regime: decentralized
  profiles: [cautious, normal, aggressive]
