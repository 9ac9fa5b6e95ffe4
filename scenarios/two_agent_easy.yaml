# Two-agent Easy: cautious and/or aggressive agents (paper: U[10,25] / U[30,45] km/h).
# The ego comes from the bottom (south) arm and drives straight north; each other agent is
# placed so that, at its drawn target speed, it reaches the centre within 1 s of the ego:
# interactions at the ego's conflict points are forced (cf. the paper's Fig. 5).
name: two_agent_easy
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
  profile: [cautious, aggressive]   # the autopilot ego is homogeneous with the traffic
  controller: mtpnav      # autopilot | mpc | mtpnav (MTP predictions + the MTPnav planner)
  control_mode: route
  takeover_radius_m: 25
  arrival_distance_m: 40
agents:
  - arm: north             # oncoming, turns left across the ego's path
    destination: east
    profile: [cautious, aggressive]
    arrival_offset_s: [-1.0, 1.0]
