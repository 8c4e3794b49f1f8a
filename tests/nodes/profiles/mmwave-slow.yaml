# A slowed-down mmWave link for the fault tests: at 8 Mbps a 0.31 MB bundle takes ~0.3 s,
# long enough for an outage to land in the middle of a download (the real profile takes ~5 ms),
# and lossy (2 %): the TCP relay turns each loss into a retransmission delay.
name: mmwave-slow
range_m: 30.0
both:
  delay: {base_ms: 0.5, jitter_ms: 0.0, dist: normal, correlation: 0.0}
  rate: {mbps: 8.0, queue_bytes: 16384}   # a short queue: an outage stalls the stream at once
  loss: {model: bernoulli, p: 0.02}
  mtu: 7920
