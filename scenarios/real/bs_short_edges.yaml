# Braunschweig: a priority junction whose arm edges are 11-136 m long (OSM splits the roads at every
# side street): the paths follow the roads over several edges. One lane each way, 30 km/h.
# The stock three_agent_hard scenario with only network.net_file and network.junction changed.
# Three-agent Hard: aggressive and/or normal agents (paper: U[30,45] / U[20,40] km/h).
# The ego comes from the bottom (south) arm and drives straight north; each other agent is
# placed so that, at its drawn target speed, it reaches the centre within 1 s of the ego:
# interactions at the ego's conflict points are forced (cf. the paper's Fig. 5).
name: real_bs_short_edges
network:
  net_file: "$SUMO_HOME/tools/game/bs3d/bs.net.xml"
  junction: "269964106"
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
  profile: [aggressive, normal]   # the autopilot ego is homogeneous with the traffic
  controller: mtpnav      # autopilot | mpc | mtpnav (MTP predictions + the MTPnav planner)
  control_mode: route
  takeover_radius_m: 25
  arrival_distance_m: 40
agents:
  - arm: north             # oncoming, turns left across the ego's path
    destination: east
    profile: [aggressive, normal]
    arrival_offset_s: [-1.0, 1.0]
  - arm: west             # crosses the ego's path from its left
    destination: east
    profile: [aggressive, normal]
    arrival_offset_s: [-1.0, 1.0]
