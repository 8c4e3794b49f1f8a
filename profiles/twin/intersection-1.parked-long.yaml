# Intersection #1 with the long-parked car: its own labelled scenario (issue: the standard
# matrix's car leaves within a pass). Everything else is intersection-1.yaml's; select it
# by name (intersection-1.parked-long) wherever a twin profile or intersection is asked for.
base: intersection-1
variant: parked-long
description: >
  Intersection #1 (the school crossing) with a car parked on the kerb past the
  south approach's right-turn exit (C2E) for 60-300 s at a time (uniform), longer
  than a 60 s pass: a driver that waits behind it rather than swerving past
  times out.
traffic:
  parked:
    duration_s: [60.0, 300.0]
    gap_s: [5.0, 60.0]
