# A 5 x 5 grid of 25 signalized junctions (netgenerate, guessed two-phase programs), used to
# load-test the ROS deployment. Intersection ids are netgenerate's: column letter, row number.
name: grid-5x5

network:
  kind: grid
  rows: 5
  cols: 5
  spacing_m: 200
  lanes: 2
  attach_length_m: 150
  speed_kmh: 50

signal_defaults: {min_green_s: 10, max_green_s: 60}
signal: {yellow_s: 3, all_red_s: 2}
detectors: {range_m: 100}

demand:
  profile_vph: [3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000,
                3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000, 3000]
  scenarios: {peak: {hour: 9}, offpeak: {hour: 21}}
  sources: fringe
  default_turning: {L: 0.15, T: 0.7, R: 0.15}
