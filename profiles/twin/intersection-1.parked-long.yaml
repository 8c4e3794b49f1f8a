# Intersection #1 with the long-parked car: its own labelled scenario (issue: the standard
# matrix's car leaves within a pass). Everything else is intersection-1.yaml's; select it
# by name (intersection-1.parked-long) wherever a twin profile or intersection is asked for.
base: intersection-1
variant: parked-long
description: >
  Intersection #1 (the school crossing) with a car parked on the kerb 7.5-12 m
  past the south approach's right-turn exit (C2E) for 60-300 s at a time
  (uniform), longer than a 60 s pass: a driver that waits behind it rather than
  swerving past waits inside the local range and times out.
traffic:
  parked:
    # nearer the junction than the standard drop-off (12.5-17 m past the edge, which lies past the
    # local range's exit since the range is centred on the junction): the car stands 7.5-12 m past
    # the edge, so a driver that waits behind it waits inside the range, where its pass goes on
    pos_m: 12.0
    duration_s: [60.0, 300.0]
    gap_s: [5.0, 60.0]
