# Cellular (LTE / 5G NSA) between a CAV or RSU and the cloud: the V2C fallback link and
# the cloud control plane. Asymmetric: `down` is cloud -> vehicle (the listening side is
# the cloud or a relay in front of it), `up` is vehicle -> cloud.
#
# The paper does not measure its cellular link; every number here is an engineering
# assumption for a commercial LTE / 5G non-standalone (NSA) macro cell with a
# regional cloud behind the operator's core, bounded below by the 3GPP / ITU targets
# cited in `sources` (those are radio-access figures for an unloaded cell: the
# end-to-end path through core and internet is slower).
name: cellular
description: >-
  LTE / 5G NSA vehicle-to-cloud link (fallback for V2I, and the cloud's control plane):
  50 Mbps down / 20 Mbps up, one-way delay 18 ms down / 20 ms up with right-skewed
  jitter (mean RTT ~38 ms), 0.1 % residual loss, deep operator buffers, no range limit.
  Engineering assumptions (the paper gives no cellular figures), above the 3GPP / ITU
  radio-access latency targets.
sources:
  paper: >-
    K. Wang et al., "Augmented Intelligence in Smart Intersections: Local Digital
    Twins-Assisted Hybrid Autonomous Driving" (the project's source paper) Sec. V-B:
    heterogeneous V2X "switching to Wi-Fi-based V2I or cellular networks"; no cellular
    figures are reported.
  latency_floor: >-
    Radio-access user-plane latency targets, one way, unloaded: LTE < 5 ms (3GPP TR
    25.913, E-UTRAN requirements); NR eMBB 4 ms (3GPP TR 38.913 and ITU-R M.2410-0).
    The profile's 18/20 ms one-way add scheduling (uplink grants), HARQ retransmissions,
    the core network and the path to a regional cloud: an engineering assumption.
  delay: >-
    Engineering assumption: down 18 ms + 4 ms paretonormal jitter, up 20 ms + 5 ms
    (uplink waits for a scheduling grant); mean RTT ~38 ms, typical of commercial
    LTE / 5G NSA to a nearby cloud region. Paretonormal because HARQ retransmissions
    (8 ms each in LTE FDD) give a right tail.
  rate: >-
    Engineering assumption: 50 Mbps down / 20 Mbps up, a loaded macro cell's share
    for one user; ITU-R M.2410-0's IMT-2020 user-experienced data rate (dense urban
    eMBB: 100 Mbit/s down, 50 Mbit/s up) is the upper end.
  loss: >-
    Engineering assumption: 0.1 % residual loss (HARQ and RLC acknowledged mode hide
    most radio errors from IP).
  queue_bytes: >-
    Engineering assumption: deep per-user buffers (1 MiB down = 168 ms at 50 Mbps,
    512 KiB up = 210 ms at 20 Mbps), after the bufferbloat observed in cellular networks
    by H. Jiang, Y. Wang, K. Lee, I. Rhee, "Tackling Bufferbloat in 3G/4G Networks",
    ACM IMC 2012.
  mtu: >-
    1500 B, the usual IP MTU of a UE's data bearer (some operators configure
    1400-1450 B to avoid GTP fragmentation; assumption).
  range_m: >-
    None: wide-area coverage is assumed along the whole route (assumption).
down:
  # paretonormal X: E[X] = -0.0176, 99 % quantile 3.295, 99.99 % 3.930 (see wifi-5ghz.yaml)
  #   delay mean 18 - 0.07 = 17.93 ms, 99 % 31.2 ms, 99.99 % 33.7 ms, min ~11 ms
  delay: {base_ms: 18.0, jitter_ms: 4.0, dist: paretonormal, correlation: 0.0}
  loss: {model: bernoulli, p: 0.001}
  # 1 MiB at 50 Mbps: 1048576 * 8 / 50e6 = 168 ms of queue
  rate: {mbps: 50.0, queue_bytes: 1048576}
  mtu: 1500
up:
  #   delay mean 20 - 0.09 = 19.91 ms, 99 % 36.5 ms, 99.99 % 39.6 ms, min ~11 ms
  delay: {base_ms: 20.0, jitter_ms: 5.0, dist: paretonormal, correlation: 0.0}
  loss: {model: bernoulli, p: 0.001}
  # 512 KiB at 20 Mbps: 524288 * 8 / 20e6 = 210 ms of queue
  rate: {mbps: 20.0, queue_bytes: 524288}
  mtu: 1500
