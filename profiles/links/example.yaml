name: example
both:
  delay: {base_ms: 5.0, jitter_ms: 1.0, dist: normal, correlation: 0.0}
  loss: {model: bernoulli, p: 0.02}
  rate: {mbps: 32.0, queue_bytes: 262144}
  mtu: 1500
