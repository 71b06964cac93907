# A local-minimum trap for the leader reference: one obstacle exactly on the straight line from
# the start to the target. On that line the target attraction and the obstacle repulsion are
# collinear and cancel at a point short of the obstacle (a saddle of the potential): without
# the loop-closure force the leader reference stalls there for ever (nothing pushes it off the
# line); with it, the loop-closure force pushes it sideways and it goes round to the target.
#   gcs-formation simulate vehicles/trap.yaml --dt 0.005                    # arrives
#   gcs-formation simulate vehicles/trap.yaml --dt 0.005 --no-loop-closure  # stalls
# The paper's gains (Table 1) with sal's linear zone widened to sqrt(b) = 0.1 m, which keeps the
# law clean at dt = 5 ms (ERRATA.md §1), so this scenario runs in a few seconds.
name: trap

leader:
  start_m: [0, 0, 0]
  target_m: [16, 0, 0]

vehicles:
  - {name: leader, offset_m: [0, 0, 0]}
  - {name: left, offset_m: [-0.5, 0.5, 0]}
  - {name: right, offset_m: [-0.5, -0.5, 0]}

topology: {kind: ring}

obstacles:
  - {center_m: [6, 0, 0], radius_m: 0.5}

control:
  variant: improved
  sal_threshold: 0.1
  seed: 0
