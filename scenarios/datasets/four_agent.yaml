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
# its vType accel and its deceleration is max(accel, decel_floor_mps2) (see two_agent.yaml for why).
# Start distances are drawn per agent with the episode's seed, so that arrival orders vary; the
# episode ends when every agent is end_distance_m past the centre, a timeout at time_limit_s fails.
name: four_agent
network:
  net_file: null
  junction: C
n_agents: 4
seed: 2020
target_speeds_mps: [2.8, 5.6, 8.4]
accels_mps2: {start: 1.0, stop: 5.0, num: 3}
decel_floor_mps2: 3.0
start_distance_m: [35, 65]
end_distance_m: 30
time_limit_s: 60
step_s: 0.1
shard_size: 1000
expected_episodes: 531441
