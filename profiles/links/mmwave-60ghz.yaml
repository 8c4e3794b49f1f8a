# 60 GHz mmWave (IEEE 802.11ad class) from an RSU to a CAV: the agent-download link.
# Agent bundles (11-13 MB) travel over TCP.
#
# Calibration targets: the paper's measured agent-download figures (Sec. V-B, table
# "Communications performance of agent downloading and CP services"):
#   download data rate  mean 1240 Mbps, min 711 Mbps
#   download latency    mean 83.9 ms, max 146 ms, for 11-13 MB agents
# Consistency check of those figures: 13 MB * 8 / 146 ms = 712 Mbps, i.e. the paper's
# minimum rate is the biggest agent over the slowest download (rate = size / latency);
# so the model must keep the rate over any whole download (80-150 ms) >= 711 Mbps.
name: mmwave-60ghz
description: >-
  RSU-to-CAV 60 GHz mmWave (802.11ad class) for agent download over TCP, calibrated
  to the paper's field test: capacity trace with mean 1240 Mbps and two body-blockage
  events per 5 s (250-450 ms each, beam re-training gaps, ~790 Mbps on the reflected
  path) whose worst 100 ms window still delivers 750 Mbps (>= the measured 711 Mbps);
  a 13 MB agent downloads in <= 141 ms and a 12 MB one in 81 ms on average (paper:
  <= 146 ms, 83.9 ms mean). MTU 7920 B (802.11ad maximum MSDU); sub-ms delay; 30 m
  V2I range.
sources:
  paper: >-
    K. Wang et al., "Augmented Intelligence in Smart Intersections: Local Digital
    Twins-Assisted Hybrid Autonomous Driving" (the project's source paper). Sec. IV-A:
    "60 GHz mmWave communications" for agent transfer; Sec. V-B: agent size 11-13 MB,
    download data rate >= 711 Mbps (1240 on average), latency <= 146 ms (83.9 on
    average); the paper names no 802.11 amendment, 802.11ad is the assumed class.
  rate: >-
    Paper Sec. V-B (mean 1240 Mbps, min 711 Mbps). The trace
    traces/mmwave-60ghz.trace (made by traces/make_traces.py): line-of-sight goodput
    ~1326 Mbps with 3 % MCS dithering, and blockages at ~787 Mbps; the blocked level is
    solved so that the worst 100 ms window is 750 Mbps. Dithering, blockage rate (one
    per 2.5 s), the 3 ms beam re-training gaps and the blocked level are engineering
    assumptions.
  blockage: >-
    Human-body shadowing of 60 GHz links attenuates them by roughly 20-30 dB for
    hundreds of milliseconds: S. Collonge, G. Zaharia, G. El Zein, "Influence of the
    human activity on wide-band characteristics of the 60 GHz indoor radio channel",
    IEEE Trans. Wireless Commun. 3(6), 2004. Durations 250-450 ms follow that order of
    magnitude; modelling the event as a switch to a reflected path at reduced rate (not
    a link loss) is an engineering assumption consistent with the paper's >= 711 Mbps.
  mtu: >-
    7920 B: the maximum MSDU size of IEEE Std 802.11ad-2012 (DMG), used as the IP MTU
    (a simplification; it also keeps the trace small: 19.6 opportunities per ms).
  delay: >-
    Engineering assumption: 0.5 ms +- 0.1 ms (normal) of MAC/PHY and host stack
    latency; 802.11ad airtime per 7920 B frame is microseconds, and the download time
    is dominated by the 11-13 MB at ~1.2 Gbps (the paper gives no per-packet latency).
  loss: >-
    Engineering assumption: 1e-4 residual loss after 802.11ad MAC retransmissions,
    about 0.15 lost segments per 12 MB agent (the paper reports no mmWave loss).
  queue_bytes: >-
    Engineering assumption: 4 MiB, about 27 ms of queue at 1240 Mbps (a few MB, enough
    for TCP to keep the 1.2 Gbps pipe full across the blockage dips).
  range_m: >-
    Paper Sec. IV-B and Table III: 30 m "communications distance" (V2I range).
range_m: 30.0
both:
  # Delay: 0.5 ms + 0.1 ms * N(0,1): mean 0.5 ms, never below 0 (5 sd).
  delay: {base_ms: 0.5, jitter_ms: 0.1, dist: normal, correlation: 0.0}
  loss: {model: bernoulli, p: 0.0001}
  # Trace: 97,854 opportunities of 7920 B per 5,000 ms:
  #   97854 * 7920 * 8 / 5 s = 1240.006 Mbps (target 1240; N = round(1240e6 * 5 / 63360)).
  # Blockages at ms 536-982 (447 ms) and 4246-4579 (334 ms): 3 ms with no capacity at
  # each edge, ~787 Mbps inside; line of sight ~1326 Mbps elsewhere.
  # Worst 100 ms window (circular): 750.2 Mbps = (97 ms * ~773 Mbps) / 100 ms, i.e. a
  # 3 ms gap then the blocked rate. Worst 1 s window 1085 Mbps.
  # Download time from the trace (start at every ms of the period, TCP segments of
  # 7880 B payload + 40 B headers, delay and handshake not included):
  #   11 MB: mean 74.1, max 118 ms; 12 MB: mean 80.8, max 129 ms; 13 MB: mean 87.4,
  #   max 140 ms  (paper: 83.9 ms mean, 146 ms max; MB = 1e6 bytes).
  rate: {trace: traces/mmwave-60ghz.trace, queue_bytes: 4194304}
  mtu: 7920
