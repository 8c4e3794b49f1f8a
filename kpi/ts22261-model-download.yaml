# 3GPP TS 22.261 Table 7.10.1-2, "KPIs for AI/ML model downloading": a second requirement set,
# checked against the same download measurements. Rows: image recognition and speech
# recognition models; weights need 99.9 % reliability.
name: ts22261-model-download
title: 3GPP TS 22.261 Table 7.10.1-2 (AI/ML model downloading)
source:
  document: 3GPP TS 22.261
  version: "Release 18"
  clause: Table 7.10.1-2
requirements:
  - id: image.latency
    kpi: download.latency_ms
    description: image recognition model download latency
    op: "<="
    value: 1000.0
    unit: ms
    statistic: max
  - id: image.data_rate
    kpi: download.data_rate_mbps
    description: image recognition model download data rate (1.1 Gbit/s)
    op: ">="
    value: 1100.0
    unit: Mbps
    statistic: min
  - id: image.data_size
    kpi: download.data_size_mb
    description: image recognition model size the system must carry (138 MB)
    op: ">="
    value: 138.0
    unit: MB
    statistic: max
  - id: speech.latency
    kpi: download.latency_ms
    description: speech recognition model download latency
    op: "<="
    value: 1000.0
    unit: ms
    statistic: max
  - id: speech.data_rate
    kpi: download.data_rate_mbps
    description: speech recognition model download data rate (640 Mbit/s)
    op: ">="
    value: 640.0
    unit: Mbps
    statistic: min
  - id: speech.data_size
    kpi: download.data_size_mb
    description: speech recognition model size the system must carry (80 MB)
    op: ">="
    value: 80.0
    unit: MB
    statistic: max
  - id: weights.reliability
    kpi: download.reliability
    description: share of model downloads delivered intact (weights)
    op: ">="
    value: 99.9
    unit: "%"
    statistic: value
consistency:
  - {size: image.data_size, latency: image.latency, rate: image.data_rate}
  - {size: speech.data_size, latency: speech.latency, rate: speech.data_rate}
