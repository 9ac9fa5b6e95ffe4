# Three agents on a real junction, for evaluating predictors off the bundled geometry: the Braunschweig
# residential right-before-left junction of scenarios/real/bs_residential.yaml (OSM-derived, one lane
# each way, 30 km/h, arms 30-120 m followed along the road), with the three-agent grid's drivers.
#
# Differences from scenarios/datasets/three_agent.yaml, all forced by the real road:
#   * target speeds 2.8 / 5.6 / 8.3 m/s: 8.3 m/s is the 30 km/h limit (a faster grid speed would be
#     capped to it anyway, and recorded as capped);
#   * starts 30-50 m from the centre and the end 20 m past it: the shortest followed approach and
#     exit of this junction (network junctions lists them) leave no room for the cross's 35-65 m / 30 m;
#   * no arm_length_m (that rebuilds the bundled cross only).
# Recorded in the intersection frame (centre at the origin, arm 0 along -y), as every dataset on a user's net.
name: bs_residential_three_agent
network:
  net_file: "$SUMO_HOME/tools/game/bs3d/bs.net.xml"
  junction: "34814866"
n_agents: 3
seed: 2020
target_speeds_mps: [2.8, 5.6, 8.3]
accels_mps2: {start: 1.0, stop: 5.0, num: 5}
decel_floor_mps2: 3.0
start_distance_m: [30, 50]
end_distance_m: 20
time_limit_s: 60
step_s: 0.1
shard_size: 1000
drivers:
  regime: decentralized
  profiles: [cautious, normal, aggressive]
