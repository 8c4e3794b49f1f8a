# 3GPP TR 22.886 (eV2X), sensor and state map sharing (SSMS): the KPIs the source paper takes
# for its cooperative perception (Table I of the paper, "Communications KPIs of AI/ML based
# automotive networked system and SSMS use cases"), with the paper's own measured values.
name: tr22886-ssms
title: 3GPP TR 22.886 sensor and state map sharing (SSMS), as quoted by the source paper
source:
  document: 3GPP TR 22.886
  version: "as quoted in the source paper (Wang et al., Table I); the TR's own table not consulted here"
  clause: sensor and state map sharing use case (eV2X)
requirements:
  - id: ssms.reliability
    kpi: cp.reliability
    description: probability of successful transmission (packet delivery ratio in the V2I range)
    op: ">="
    value: 90.0
    unit: "%"
    statistic: value
    paper: {value: 96.1, text: "PDR >= 96.1 % (97.3 % mean), PoC Wi-Fi CP"}
  - id: ssms.latency
    kpi: cp.latency_ms
    description: one-way E2E latency of a CP message, application processing excluded
    op: "<="
    value: 10.0
    unit: ms
    statistic: max
    paper: {value: 8.51, text: "<= 8.51 ms (6.57 ms mean)"}
  - id: ssms.peak_data_rate
    kpi: cp.peak_data_rate_mbps
    description: peak data rate the CP link sustains (the saturating capacity probe)
    op: ">="
    value: 25.0
    unit: Mbps
    statistic: value
    paper: {value: 25.9, text: ">= 25.9 Mbps (32.1 Mbps mean)"}
