# The default configuration with three listeners read as one (their mean score): one to
# three points better than the default's one listener on the generated splits (level at
# first try and one instruction ahead with clarification on the public files),
# for two to three times its grounding time, which takes the decision close to or past
# the 100 ms budget on a 2-core CPU (docs/grounder.md). Everything else as
# config/default.yaml.
robot_id: sim-1

plugins:
  asr: text
  detector: ssd-objectness   # models/detector.pt (docs/detector.md)
  grounder:
    name: listener
    options:
      checkpoint: [models/grounder-d.pt, models/grounder-b.pt, models/grounder-c.pt]
      shifted_views: false   # five crops each for three listeners: past the time budget
  planner: ompl
  robot: pybullet
  feedback: console

dialogue:
  max_clarifications: 2   # ask at most this often before giving up on an instruction
  object_margin: 0.05     # candidates within this of the best target score are "ambiguous"
                          # (half the listener's training margin: bench/ambiguity_margin.py)
  box_margin: 0.1         # likewise for destination boxes
  ask_objectness: 0.8     # a candidate whose box the detector scored below this (a demoted
                          # second box, a half box) may be chosen but is not asked about
                          # (docs/grounder.md, "Ambiguity margins")
  firm_objectness: 0.5    # a best box scored below this gives way to a box scored at least
                          # this on the same spot (half of the smaller box) within the
                          # object margin: a sure box over a half box (same section)

task:
  pick_retries: 1               # re-tries after a failed pressure check
  pressure_threshold_kpa: -30.0 # a held object reads below this (vacuum is negative)
  seal_timeout_s: 1.0           # how long the cup may take to seal
  release_wait_s: 0.5

bus:
  enabled: true
  mode: peer
  listen: ["tcp/127.0.0.1:7557"]   # loopback only
  connect: []
  multicast_scouting: false        # multicast fails in containers and CI
