# Two-agent Hard: aggressive and/or normal agents (paper: U[30,45] / U[20,40] km/h).
# The ego comes from the bottom (south) arm and drives straight north; the other agents'
# placements force interactions at its conflict points (cf. the paper's Fig. 5).
name: two_agent_hard
network:
  net_file: null        # the bundled networks/cross.net.xml
  junction: C
simulation:
  step_s: 0.1
  time_limit_s: 30
  seed: 2020
drivers:
  regime: decentralized
trials: 50
ego:
  arm: south
  destination: north
  start_distance_m: [45, 55]
  profile: normal
  controller: mpc
  control_mode: route
  takeover_radius_m: 25
  arrival_distance_m: 40
agents:
  - arm: west             # crosses the ego's straight path from its left
    destination: east
    profile: [aggressive, normal]
    start_distance_m: [45, 75]
