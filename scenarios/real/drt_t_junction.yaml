# OSM (DRT demo town): a T junction (arms south, north and west; no east arm), priority, two lanes each
# way. The stock three_agent_hard scenario with the net, the junction and the movements changed, since
# the stock movements need an east arm: the ego turns left from the south arm into the stem (west)
# across the oncoming straight car, while a car from the stem turns left to the north, across both.
# Each other agent is placed so that, at its drawn target speed, it reaches the centre within 1 s of
# the ego: interactions at the ego's conflict points are forced (cf. the paper's Fig. 5).
name: real_drt_t_junction
network:
  net_file: "$SUMO_HOME/tools/game/DRT/osm.net.xml"
  junction: "1560223649"
simulation:
  step_s: 0.1
  time_limit_s: 30
  seed: 2020
drivers:
  regime: decentralized
trials: 50
ego:
  arm: south
  destination: west
  start_distance_m: [45, 55]
  profile: [aggressive, normal]   # the autopilot ego is homogeneous with the traffic
  controller: mtpnav      # autopilot | mpc | mtpnav (MTP predictions + the MTPnav planner)
  control_mode: route
  takeover_radius_m: 25
  arrival_distance_m: 40
agents:
  - arm: north             # oncoming, straight on, across the ego's left turn
    destination: south
    profile: [aggressive, normal]
    arrival_offset_s: [-1.0, 1.0]
  - arm: west              # out of the stem, turns left across both
    destination: north
    profile: [aggressive, normal]
    arrival_offset_s: [-1.0, 1.0]
