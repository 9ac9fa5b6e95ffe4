# Three-agent Easy: cautious and/or aggressive agents (paper: U[10,25] / U[30,45] km/h).
# The ego comes from the bottom (south) arm and drives straight north; the other agents'
# placements force interactions at its conflict points (cf. the paper's Fig. 5).
name: three_agent_easy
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
    profile: [cautious, aggressive]
    start_distance_m: [45, 75]
  - arm: north             # oncoming left turn across the ego's path
    destination: east
    profile: [cautious, aggressive]
    start_distance_m: [40, 70]
