# Wired backhaul from an RSU to the cloud: metro fibre / Ethernet. Not a radio: no range
# and no loss to speak of; its delay is what the metro path and the routers add.
name: backhaul
description: >-
  RSU-to-cloud wired backhaul over metro fibre / Ethernet: 1 Gbps each way, 2 ms
  one-way (+-0.1 ms), no random loss, 1 MiB switch buffer. Engineering assumptions
  around a Gigabit Ethernet line rate; the paper gives no backhaul figures.
sources:
  paper: >-
    K. Wang et al., "Augmented Intelligence in Smart Intersections: Local Digital
    Twins-Assisted Hybrid Autonomous Driving" Sec. II-A: RSUs upload processed
    perception to the central cloud; no backhaul figures are reported.
  rate: >-
    1000 Mbps: the line rate of Gigabit Ethernet (IEEE 802.3, 1000BASE-T/-X), the
    assumed RSU uplink port.
  delay: >-
    Light in silica fibre travels at about c / 1.47, i.e. ~4.9 us per km, so 100 km of
    metro fibre is ~0.5 ms; the rest of the 2 ms one-way (router/switch hops, the
    cloud's ingress) and the 0.1 ms normal jitter are an engineering assumption.
  loss: >-
    Engineering assumption: no random loss (wired links have bit error rates of 1e-12
    or better; congestion loss comes from the bounded queue only).
  queue_bytes: >-
    Engineering assumption: 1 MiB, 8.4 ms at 1 Gbps (a shallow-buffered metro switch
    port).
  mtu: >-
    1500 B, the Ethernet MTU (RFC 894).
both:
  # 2.0 ms + 0.1 ms * N(0,1): never below 0 (20 sd); serialization of 1500 B at 1 Gbps
  # is 12 us.
  delay: {base_ms: 2.0, jitter_ms: 0.1, dist: normal, correlation: 0.0}
  loss: {model: none}
  rate: {mbps: 1000.0, queue_bytes: 1048576}
  mtu: 1500
