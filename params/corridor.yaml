# A five-intersection arterial modelled on the paper's corridor: short, unequal spacing, three
# arterial approach lanes (the left one a left-turn-only pocket), three-phase plans with a
# protected arterial left at the major junctions, two-phase plans at the minor ones.
name: arterial-5

network:
  kind: generated
  arterial_lanes: 3          # per direction: right+through, through, left pocket
  arterial_speed_kmh: 50
  cross_speed_kmh: 40
  entry_length_m: 300        # length of the links feeding the first and last intersection

signal:
  yellow_s: 3
  all_red_s: 2

phase_plans:
  three_phase:
    - {name: arterial_through, movements: [W.T, W.R, E.T, E.R], min_green_s: 15, max_green_s: 70, initial_green_s: 35}
    - {name: arterial_left,    movements: [W.L, E.L],           min_green_s: 6,  max_green_s: 30, initial_green_s: 10}
    - {name: cross,            movements: [N.*, S.*],           min_green_s: 10, max_green_s: 45, initial_green_s: 20}
  two_phase:
    - {name: arterial,         movements: [W.*, E.*],           min_green_s: 15, max_green_s: 70, initial_green_s: 40}
    - {name: cross,            movements: [N.*, S.*],           min_green_s: 8,  max_green_s: 40, initial_green_s: 15}

intersections:               # west to east; x_m is the position along the arterial
  - {id: int1, x_m: 0,   phase_plan: three_phase, cross_lanes: 2}
  - {id: int2, x_m: 160, phase_plan: two_phase,   cross_lanes: 1}
  - {id: int3, x_m: 380, phase_plan: three_phase, cross_lanes: 2}
  - {id: int4, x_m: 520, phase_plan: three_phase, cross_lanes: 2}
  - {id: int5, x_m: 710, phase_plan: two_phase,   cross_lanes: 1}

detectors:
  range_m: 100               # vehicles are counted within this distance of the stop line
  presence_m: 30             # stop-bar presence zone (local actuation `presence`): what holds a green

demand:
  # Total entering volume per hour of a weekday (veh/h), 00:00 first.
  profile_vph: [600, 400, 300, 300, 500, 1200, 2600, 4200, 4600, 4800, 4300, 3800,
                3600, 3500, 3400, 3700, 4200, 4600, 4400, 3500, 2600, 1800, 1300, 900]
  scenarios:
    peak: {hour: 9}          # 09:00-10:00, ~4800 veh/h
    offpeak: {hour: 21}      # 21:00-22:00, ~1800 veh/h
    day: {begin: "00:00", duration_s: 86400}   # the profile itself, hour by hour (65,100 vehicles)
  sources:                   # share of the entering volume per entry point (normalised)
    W: 1300
    E: 1100
    int1.N: 300
    int1.S: 300
    int2.N: 100
    int2.S: 100
    int3.N: 450
    int3.S: 450
    int4.N: 300
    int4.S: 300
    int5.N: 100
    int5.S: 100
  default_turning: {L: 0.3, T: 0.4, R: 0.3}   # any approach not listed below
  turning:
    int1: {W: {L: 0.10, T: 0.80, R: 0.10}, E: {L: 0.12, T: 0.76, R: 0.12}}
    int2: {W: {L: 0.05, T: 0.90, R: 0.05}, E: {L: 0.05, T: 0.90, R: 0.05}}
    int3: {W: {L: 0.20, T: 0.65, R: 0.15}, E: {L: 0.20, T: 0.65, R: 0.15},
           N: {L: 0.25, T: 0.45, R: 0.30}, S: {L: 0.25, T: 0.45, R: 0.30}}
    int4: {W: {L: 0.12, T: 0.76, R: 0.12}, E: {L: 0.10, T: 0.80, R: 0.10}}
    int5: {W: {L: 0.05, T: 0.90, R: 0.05}, E: {L: 0.05, T: 0.90, R: 0.05}}
  randomization_delta: 0.2   # Turning Ratio Randomization: eps ~ U(-delta, delta) per movement

fixed_time:                  # the fixed-time baseline: Webster cycle and splits, green wave
  progression_speed_kmh: 45
  saturation_flow_vphpl: 1800
  lost_time_per_phase_s: 4
  permissive_left_pcu: 2.0   # a left turn yielding to opposing traffic counts as 2 through cars
  right_turn_pcu: 1.2
  min_cycle_s: 60
  max_cycle_s: 150
  periods:                   # time-of-day plans on the day: each runs Webster's plan of its busiest hour
    night: "00:00"
    am_peak: "06:00"
    midday: "10:00"
    pm_peak: "15:00"
    evening: "19:00"
    late_evening: "22:00"

simulation:
  time_to_teleport_s: -1     # teleporting off: jams stay jams
  seed: 0
