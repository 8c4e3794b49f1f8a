# The base scenario of one networked experiment test (`ldt experiment hil --mode networked`,
# `ldt experiment poc`): the experiment sets rsus[0].intersection and density (the test's route
# and density), cavs[0].direction, agent and episode (the test's agent and run) and the seed;
# everything else (links, CP, download, the pass's limits) comes from here. Run alone
# (`ldt run experiment-pass`) it is test run 0 of local #1 on route #1 at low density.
# The links are the profiles calibrated to the paper's field test (Wi-Fi 5 GHz for CP, mmWave
# 60 GHz for the download, cellular fallback).
name: experiment-pass
description: >-
  One closed-loop pass of the ego through the 15 m local driving range of an RSU-equipped
  intersection, in real time over the emulated links; the world measures the pass on ground truth.
seed: 0                   # the world's traffic seed is seed * 1000 (0: the fast mode's seed 0)
duration_s: 150.0         # a cap: the run ends 1 s after the pass (drive.end_after_pass_s)
warmup_s: 0.0             # the start search (cavs[0].episode) runs the traffic forward itself
rsus:
  - {id: rsu-1, intersection: 1, density: low, agents: agents}
cavs:
  - id: cav-1
    rsu: rsu-1
    direction: right        # with no approach: the intersection's default route (#1 / #2)
    drive: closed           # SUMO's ego, moved by the CAV process's control
    agent: intersection-1-right   # the experiment sets it: local1, local2 or none (conventional)
    episode: 0              # run k: the start of episode seed k (density class, free start spot)
    depart_s: 0.0
    start_before_range_m: 20.0  # at rest, 20 m before the 15 m range (centred on the junction:
                                #  drive.range_reference); on route #1 that is outside the 30 m V2I
                                #  range, so CP and the download start on the way in
links: {wifi: wifi-5ghz, mmwave: mmwave-60ghz, cellular: cellular, backhaul: backhaul}
cp: {mode: objects, max_age_s: 0.15, probe_seconds: 1.0, probe_mbps: 60.0, direct_mirror: true}
download: {transport: tcp, chunk_kib: 256, chunk_timeout_s: 1.0, prefer: [mmwave, wifi, cellular], pipeline: 6}
drive:
  max_pass_s: 60.0        # the fast mode's max_episode_s: a longer pass ends as timed out
  max_approach_s: 120.0   # no pass by then: recorded as never reaching the local range (a cyclist
                          #  waiting at the stop line can hold the queue on route #1 at high density)
  end_after_pass_s: 1.0
faults: []
