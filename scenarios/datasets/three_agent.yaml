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
# its vType accel and its deceleration is max(accel, decel_floor_mps2) (see two_agent.yaml for why).
# Start distances are drawn per agent with the episode's seed, so that arrival orders vary; the
# episode ends when every agent is end_distance_m past the centre, a timeout at time_limit_s fails.
name: three_agent
network:
  net_file: null
  junction: C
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
