# The CAV's control loop: inference (encode + policy + decode) and control output at 10 Hz,
# the rate the source paper's local agents run at (Sec. IV: control at 10 Hz; inference 38.4 ms mean).
name: control-loop
title: control loop at 10 Hz (source paper, Sec. IV)
source:
  document: source paper (Wang et al.), Sec. IV-C and V
  version: "-"
  clause: local agent inference and control at 10 Hz
requirements:
  - id: control.inference
    kpi: control.inference_ms
    description: local agent inference per control step (encode + policy + decode)
    op: "<="
    value: 100.0
    unit: ms
    statistic: max
    paper: {value: 38.4, text: "38.4 ms mean"}
  - id: control.deadlines
    kpi: control.deadline_misses
    description: world steps (10 Hz) that ended after their deadline
    op: "<="
    value: 0
    unit: steps
    statistic: value
