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
# its vType accel and its deceleration is max(accel, decel_floor_mps2): the paper varies
# "acceleration/deceleration" together, but a car at 11 m/s braking at 1 m/s^2 needs 60 m to stop,
# longer than its approach, so it could never yield; the floor of 3 m/s^2 (about a normal driver's
# comfortable braking) keeps every agent able to stop from its start.
# Start: each agent's front bumper starts start_distance_m from the centre, drawn uniformly with the
# episode's seed (fixed starts would make equal-speed agents arrive together every time; drawn ones
# vary the order of arrival). The episode ends when every agent is end_distance_m past the centre on
# its exit arm; one that has not by time_limit_s is recorded as failed ("timeout").
name: two_agent
network:
  net_file: null          # the bundled networks/cross.net.xml
  junction: C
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
